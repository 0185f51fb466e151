"""What the near field and the contact projection cost in a full step, side by side in one process
(issue 14 item 3).

Steps/s of integrate.rollout at N = 1000, float64, tol 1e-4, with and without the near field, at
phi = 0.3 and 0.6 (L from phi), interleaved and repeated (minimum). The contact projection's share:
on STEPS consecutive frames of the near-field run (their realistic overlaps), the time of
contact.project on each frame's Euler move against that of mobility.velocity on the same frames.
Writes benchmarks/results/near_field_cost.json.
"""
import json
import math
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

from dipjax import Scene, contact, integrate, mobility, packing  # noqa: E402
from environment import describe  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
N, STEPS, REPEATS = 1000, 20, 3


def main():
    programs = {}
    for phi in (0.3, 0.6):
        L = (N * 4 / 3 * math.pi / phi) ** (1 / 3)
        x = packing.random_packing(N, (L, L, L), seed=0)
        for near in (False, True):
            scene = Scene.create(N, (L, L, L), tol=1e-4, near_field=near)
            state = integrate.init_state(scene, x)
            run = jax.jit(lambda s, scene=scene: integrate.rollout(s, scene, STEPS))
            jax.block_until_ready(run(state))
            programs[(phi, near)] = (run, state)
            if near:
                programs[(phi, "contact")], programs[(phi, "velocity")] = _projection_programs(scene, state)
    best = {k: float("inf") for k in programs}
    for _ in range(REPEATS):
        for k, (run, state) in programs.items():
            t = time.perf_counter()
            jax.block_until_ready(run(state))
            best[k] = min(best[k], time.perf_counter() - t)
    rows = [dict(phi=phi, near_field=near, steps_per_s=STEPS / best[(phi, near)]) for phi, near in programs
            if isinstance(near, bool)]
    extra = {str(phi): best[(phi, True)] / best[(phi, False)] - 1 for phi in (0.3, 0.6)}
    projection = {str(phi): dict(project_ms=1e3 * best[(phi, "contact")] / STEPS,
                                 velocity_ms=1e3 * best[(phi, "velocity")] / STEPS,
                                 step_ms=1e3 * best[(phi, True)] / STEPS,
                                 adds_to_velocity=best[(phi, "contact")] / best[(phi, "velocity")])
                  for phi in (0.3, 0.6)}
    out = dict(environment=describe("float64"), n=N, steps=STEPS, repeats=REPEATS, rows=rows,
               near_field_adds=extra, contact_projection=projection,
               targets=dict(steps_per_s_phi03=60, near_field_adds=0.10, contact_projection_adds_phi06=0.25))
    print(json.dumps(out, indent=1))
    (ROOT / "benchmarks" / "results" / "near_field_cost.json").write_text(json.dumps(out, indent=1))


def _projection_programs(scene, state):
    """Two jitted programs over the same STEPS frames of a run from `state`: the contact projection
    of each frame's Euler move x + dt u, and the velocity evaluation at each frame."""
    frames = jax.jit(lambda s: integrate.advance_frames(s, scene, STEPS, 1))
    state, (pos, vel, _), *_ = frames(state)
    idx = state.nbrs.idx
    project = jax.jit(lambda p, v: jax.lax.map(lambda f: contact.project(f[0] + scene.dt * f[1], idx, scene)[0],
                                                (p, v)))
    velocity = jax.jit(lambda p: jax.lax.map(lambda x: mobility.velocity(x, idx, scene), p))
    jax.block_until_ready(project(pos, vel))
    jax.block_until_ready(velocity(pos))
    return (lambda _: project(pos, vel), None), (lambda _: velocity(pos), None)


if __name__ == "__main__":
    main()
