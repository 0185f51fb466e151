"""Analysis throughput of dipjax.observables: frames per second at N = 1000, each observable alone
and all together, optionally against the cost of simulating (one AB2 step of dipjax.integrate).

    python benchmarks/observables.py [--n 1000] [--phi 0.3] [--frames 8] [--repeat 3] [--no-sim]

Writes benchmarks/results/observables.json. Per-frame work is jitted and run over a batch of frames
with lax.scan, so the numbers are steady-state (compilation excluded).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype
import jax.numpy as jnp
import numpy as np

import dipjax
from dipjax import observables as ob

HERE = os.path.dirname(os.path.abspath(__file__))
Z = jnp.array([0.0, 0.0, 1.0])


def lattice_frames(n, phi, frames, seed=0):
    """Jittered simple-cubic frames of n spheres at volume fraction phi (non-overlapping)."""
    m = round(n ** (1 / 3))
    if m**3 != n:
        raise ValueError("n must be a cube for the lattice configuration")
    box = (n * 4 / 3 * np.pi / phi) ** (1 / 3)
    d = box / m
    jitter = 0.45 * (d - 2.0)
    if jitter <= 0:
        raise ValueError(f"phi={phi} too dense for a jittered cubic lattice")
    g = (np.arange(m) + 0.5) * d
    base = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    x = base[None] + rng.uniform(-jitter, jitter, (frames, n, 3))
    return jnp.asarray(x), jnp.full(3, box)


def make_tasks(n, box, window):
    volume = float(jnp.prod(box))
    r_max = float(box[0]) / 2
    pairs = 6 * n                                         # a contact list of ~6 neighbours per sphere
    pidx = jnp.stack([jnp.arange(pairs) % n, (jnp.arange(pairs) * 7 + 1) % n], 1)
    pvec = jnp.ones((pairs, 3))
    blocker = ob.block_accumulator((3, 3))
    blk = blocker.init()
    cyl = ob.histogram_accumulator("cylindrical", (60, 60), r_max)
    rad = ob.histogram_accumulator("radial", 100, r_max)
    msd_acc = ob.correlator_accumulator("msd", window, n, 1.0)
    vacf_acc = ob.correlator_accumulator("vacf", window, n, 1.0)

    def stress_both(carry, x):
        s = ob.stresslets(x, box, Z)
        sig = ob.particle_stress(s.icep, volume) + ob.particle_stress(s.h, volume)
        return blocker.update(carry, sig), None

    def stress_icep(carry, x):
        return blocker.update(carry, ob.particle_stress(ob.stresslet_icep(x, box, Z), volume)), None

    def stress_h(carry, x):
        return blocker.update(carry, ob.particle_stress(ob.stresslet_h(x, box, Z), volume)), None

    def stress_p(carry, x):
        s = ob.interparticle_stresslet(pvec * x[0, 0], pvec, pidx, n)
        return blocker.update(carry, ob.particle_stress(s, volume)), None

    def pair_distribution(carry, x):
        return cyl.update(carry, x, box), None

    def radial(carry, x):
        return rad.update(carry, x, box), None

    def gap(carry, x):
        return carry + ob.mean_gap(x, box), None

    def msd(carry, x):
        return msd_acc.update(carry, x), None

    def vacf(carry, x):
        return vacf_acc.update(carry, x), None

    def all_(carry, x):
        c_stress, c_hist, c_gap, c_msd, c_vacf = carry
        c_stress = stress_both(c_stress, x)[0]
        c_hist = pair_distribution(c_hist, x)[0]
        c_gap = gap(c_gap, x)[0]
        c_msd = msd(c_msd, x)[0]
        c_vacf = vacf(c_vacf, x)[0]
        return (c_stress, c_hist, c_gap, c_msd, c_vacf), None

    hist, corr = cyl.init(), msd_acc.init()
    return {
        "pressure+stress_icep+stress_h": (stress_both, blk),
        "stress_icep": (stress_icep, blk),
        "stress_h": (stress_h, blk),
        "stress_p (6N pairs)": (stress_p, blk),
        "pair_distribution (60x60)": (pair_distribution, hist),
        "radial_distribution (100)": (radial, rad.init()),
        "mean_gap": (gap, jnp.zeros(())),
        f"msd (window {window})": (msd, corr),
        f"vacf (window {window})": (vacf, corr),
        "all": (all_, (blk, hist, jnp.zeros(()), corr, corr)),
    }


def time_scan(body, init, frames, repeat):
    run = jax.jit(lambda c, xs: jax.lax.scan(body, c, xs)[0])
    jax.block_until_ready(run(init, frames))              # compile
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(run(init, frames))
        best = min(best, time.perf_counter() - t0)
    return best / frames.shape[0]


def time_simulation(n, phi, frames, repeat):
    """Seconds per AB2 step of the full simulation at the same size, or the error it raised."""
    try:
        from dipjax import integrate
        scene = dipjax.Scene.from_phi(n, phi)
        state = integrate.init_state(scene, frames[0])
        roll = jax.jit(lambda s: integrate.rollout(s, scene, 4)[0])
        jax.block_until_ready(roll(state).positions)
        best = np.inf
        for _ in range(repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(roll(state).positions)
            best = min(best, time.perf_counter() - t0)
        return best / 4, None
    except Exception as exc:   # the simulator is another module; report, do not fail the benchmark
        return None, f"{type(exc).__name__}: {exc}"[:300]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--phi", type=float, default=0.3)
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--window", type=int, default=100)
    p.add_argument("--no-sim", action="store_true", help="skip timing the simulation step")
    p.add_argument("--out", default=os.path.join(HERE, "results", "observables.json"))
    args = p.parse_args(argv)

    frames, box = lattice_frames(args.n, args.phi, args.frames)
    results = {}
    for name, (body, init) in make_tasks(args.n, box, args.window).items():
        sec = time_scan(body, init, frames, args.repeat)
        results[name] = {"ms_per_frame": 1e3 * sec, "frames_per_s": 1.0 / sec}
        print(f"{name:32s} {1e3 * sec:9.2f} ms/frame  {1 / sec:9.1f} frames/s", flush=True)
    out = {
        "benchmark": "observables analysis throughput",
        "n": args.n, "phi": args.phi, "box": float(box[0]), "frames_per_batch": args.frames,
        "device": str(jax.devices()[0]), "platform": platform.platform(), "cpu_count": os.cpu_count(),
        "jax": jax.__version__, "dipjax": dipjax.__version__, "default_chunk": ob._default_chunk(args.n, None),
        "results": results,
        "note": "best of --repeat runs; on a shared CPU the numbers are upper bounds on the cost",
    }
    if not args.no_sim:
        step_s, err = time_simulation(args.n, args.phi, frames, args.repeat)
        out["simulation"] = {"s_per_step": step_s, "error": err}
        if step_s is not None:
            all_s = results["all"]["ms_per_frame"] / 1e3
            # analysing one frame every `save_every` steps costs all_s / (save_every * step_s)
            out["simulation"]["analysis_fraction_per_saved_frame"] = {
                str(k): all_s / (k * step_s) for k in (1, 10, 50, 100)}
            print(f"simulation {step_s * 1e3:.1f} ms/step; analysis/simulation at save_every=50: "
                  f"{all_s / (50 * step_s):.3f}")
        else:
            print("simulation not timed:", err)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
