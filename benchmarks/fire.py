"""packing's hand-written FIRE quench against jax-md's minimize.fire_descent (issue 9, the house).

The same task for both: uniformly random centres of N = 400 spheres at phi = 0.3 (periodic box),
harmonic overlaps at the diameter d = 2 (1 + 1e-3) with unit stiffness, relaxed until no pair is
closer than 2 (the quench of packing.random_packing). The FIRE parameters are the same (dt 0.1,
dt_max 0.5, alpha 0.1, f_inc 1.1, f_dec 0.5, n_min 5). jax-md's energy is soft_sphere_pair
(epsilon / alpha) (1 - r / sigma)^alpha with alpha = 2, sigma = d, epsilon = d^2 (unit stiffness),
all pairs (N = 400 needs no list), jitted in blocks of BLOCK steps with the stopping test between
blocks. Times are wall seconds in one process on the shared, loaded CPU; compile time is separate.
Writes benchmarks/results/fire.json. Run: python benchmarks/fire.py
"""
import jax

jax.config.update("jax_enable_x64", True)

import json
import os
import platform
import time

import jax.numpy as jnp
import numpy as np
from jax_md import energy, minimize, space

from dipjax import packing

HERE = os.path.dirname(os.path.abspath(__file__))
N, PHI, SEED, BLOCK = 400, 0.3, 0, 10
D = 2.0 * (1.0 + 1e-3)


def start():
    box = (N * packing.SPHERE_VOLUME / PHI) ** (1.0 / 3.0) * np.ones(3)
    x = np.random.default_rng(SEED).uniform(0.0, 1.0, (N, 3)) * box
    return x, box


def hand(x, box):
    geo = packing._Geometry(box, False)
    t0 = time.perf_counter()
    out, ok = packing._fire(x, geo, D, 2.0, 20_000)
    seconds = time.perf_counter() - t0
    return dict(seconds=seconds, converged=bool(ok), min_distance=packing.min_distance(out, box))


def with_jax_md(x, box):
    displacement, shift = space.periodic(jnp.asarray(box))
    energy_fn = energy.soft_sphere_pair(displacement, sigma=D, epsilon=D * D, alpha=2.0)
    init, apply = minimize.fire_descent(energy_fn, shift, dt_start=0.1, dt_max=0.5, n_min=5, f_inc=1.1,
                                        f_dec=0.5, alpha_start=0.1, f_alpha=0.99)
    metric = space.canonicalize_displacement_or_metric(displacement)
    dist = space.map_product(metric)

    @jax.jit
    def block(state):
        return jax.lax.fori_loop(0, BLOCK, lambda _, s: apply(s), state)

    @jax.jit
    def min_distance(r):
        d = dist(r, r)
        return jnp.min(jnp.where(jnp.eye(r.shape[0], dtype=bool), jnp.inf, d))

    state = init(jnp.asarray(x))
    t0 = time.perf_counter()
    jax.block_until_ready(block(state))
    float(min_distance(state.position))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    steps = 0
    while float(min_distance(state.position)) < 2.0 and steps < 20_000:
        state = block(state)
        steps += BLOCK
    seconds = time.perf_counter() - t0
    return dict(seconds=seconds, compile_seconds=compile_s, steps=steps,
                min_distance=float(min_distance(state.position)))


def main():
    x, box = start()
    a = hand(x, box)
    b = with_jax_md(x, box)
    a2 = hand(x, box)  # again, after jax-md: the machine's load drifts
    out = dict(task=f"FIRE quench N={N} phi={PHI} to min distance 2 (d = {D})", hand_numpy=[a, a2], jax_md=b,
               device=str(jax.devices()[0]), jax_version=jax.__version__, dtype="float64",
               platform=platform.platform(), machine_shared_and_loaded=True)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "fire.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
