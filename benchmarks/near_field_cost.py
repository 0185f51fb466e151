"""What the near field and the contact projection cost in a full step, side by side in one process
(issue 14 item 3).

Steps/s of integrate.rollout at N = 1000, float64, tol 1e-4, with and without the near field, at
phi = 0.3 and 0.6 (L from phi), interleaved and repeated (minimum, and the paired median of each
round's ratio, which the machine's slow minutes cancel from); the near field also with its
series at full (1e-10) accuracy rather than cut for the scene's tol (nearfield.NEAR_SERIES_TOL_FRACTION),
the length every scene used before; and the near-field rollout with the opt-in float32 mesh
(Scene.create's mesh_dtype). The contact projection's share:
on STEPS consecutive frames of the near-field run (their realistic overlaps), the time of
contact.project on each frame's Euler move, with the candidates a step gives it (the pairs of its
velocity evaluation, integrate.contact_candidates) and from the full list, against that of the velocity a step
evaluates (over the near list) on the same frames.
With --baseline-commit C, the contact.py of git commit C is timed beside it on the same frames, and
the near field is also timed with the mobility.py and nearfield.py of commit C (one with the near
list: 159645e or later): in the rollout (traced with them in place of the current ones) and alone
(mobility._near_field over the near list, NEAR_REPEATS calls in one program: a change of a tenth of
the near field is a percent of a step, below the rollouts' spread here).
Two phases in one process, as in spme_levers.py: glibc malloc's default, then
dipjax.hostmemory.reuse_large_blocks() (what the `dipjax` command sets).
Writes benchmarks/results/near_field_cost.json.

    python benchmarks/near_field_cost.py [--baseline-commit 9e46723]
"""
import argparse
import dataclasses
import json
import math
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

from dipjax import Scene, contact, integrate, mobility, nearfield, packing  # noqa: E402
from environment import (describe, interleaved_times, module_at_commit, paired_median, patched,  # noqa: E402
                         under_both_malloc_settings)

ROOT = pathlib.Path(__file__).resolve().parents[1]
N, STEPS, REPEATS, NEAR_REPEATS = 1000, 20, 12, 50


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-commit", default=None,
                        help="also time this commit's contact projection and near field")
    args = parser.parse_args()
    baseline = baseline_near = None
    if args.baseline_commit is not None:
        baseline = module_at_commit("dipjax/contact.py", args.baseline_commit)
        baseline_near = module_at_commit("dipjax/mobility.py", args.baseline_commit)
        baseline_near.nearfield = module_at_commit("dipjax/nearfield.py", args.baseline_commit)
        baseline_near.nearfield._DATA = nearfield._DATA  # its tables: the same shipped files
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
                mesh32 = Scene.create(N, (L, L, L), tol=1e-4, near_field=True, mesh_dtype="float32")
                programs[(phi, "float32_mesh")] = (jax.jit(lambda s, scene=mesh32: integrate.rollout(s, scene, STEPS)),
                                                   integrate.init_state(mesh32, x))
                jax.block_until_ready(programs[(phi, "float32_mesh")][0](programs[(phi, "float32_mesh")][1]))
                full = dataclasses.replace(scene, tol=1e-12)  # tol enters the rollout only through the series
                programs[(phi, "full_series")] = (jax.jit(lambda s, scene=full: integrate.rollout(s, scene, STEPS)),
                                                  state)
                jax.block_until_ready(programs[(phi, "full_series")][0](state))
                programs.update({(phi, k): v for k, v in _projection_programs(scene, state, baseline).items()})
                if baseline_near is not None:
                    programs[(phi, "baseline_near_field")] = (_traced_with(integrate, "mobility", baseline_near,
                                                                           scene, state), state)
                    for name, module in (("near_field_alone", mobility), ("baseline_near_field_alone", baseline_near)):
                        programs[(phi, name)] = (_near_field_alone(module, scene, state), state)
    phases = under_both_malloc_settings(lambda: _measure(programs, args.baseline_commit))
    out = dict(environment=describe("float64"), n=N, steps=STEPS, repeats=REPEATS, phases=phases,
               targets=dict(steps_per_s_phi03=60, near_field_adds=0.10, contact_projection_adds_phi06=0.25))
    print(json.dumps(out, indent=1))
    (ROOT / "benchmarks" / "results" / "near_field_cost.json").write_text(json.dumps(out, indent=1))


def _measure(programs, baseline_commit):
    """Interleaved minimum over REPEATS of every program; the rows and shares of the JSON."""
    times = interleaved_times({k: (run, (state,)) for k, (run, state) in programs.items()}, REPEATS)
    best = {k: min(v) for k, v in times.items()}
    rows = [dict(phi=phi, near_field=near, steps_per_s=STEPS / best[(phi, near)]) for phi, near in programs
            if isinstance(near, bool)]
    extra = {str(phi): best[(phi, True)] / best[(phi, False)] - 1 for phi in (0.3, 0.6)}
    extra_paired = {str(phi): paired_median(times, (phi, True), (phi, False)) - 1 for phi in (0.3, 0.6)}
    extra_full = {str(phi): best[(phi, "full_series")] / best[(phi, False)] - 1 for phi in (0.3, 0.6)}
    mesh32 = {str(phi): dict(steps_per_s=STEPS / best[(phi, "float32_mesh")],
                             speedup=best[(phi, True)] / best[(phi, "float32_mesh")]) for phi in (0.3, 0.6)}
    projection = {str(phi): dict(project_ms=1e3 * best[(phi, "contact")] / STEPS,
                                 project_full_list_ms=1e3 * best[(phi, "contact_full_list")] / STEPS,
                                 velocity_ms=1e3 * best[(phi, "velocity")] / STEPS,
                                 step_ms=1e3 * best[(phi, True)] / STEPS,
                                 adds_to_velocity=best[(phi, "contact")] / best[(phi, "velocity")])
                  for phi in (0.3, 0.6)}
    baseline_near = {}
    if baseline_commit is not None:
        baseline_near = {str(phi): dict(
            baseline_commit=baseline_commit,
            near_field_adds=best[(phi, "baseline_near_field")] / best[(phi, False)] - 1,
            near_field_adds_paired_median=paired_median(times, (phi, "baseline_near_field"), (phi, False)) - 1,
            this_over_baseline_paired_median=paired_median(times, (phi, True), (phi, "baseline_near_field")),
            alone_ms=1e3 * best[(phi, "near_field_alone")] / NEAR_REPEATS,
            baseline_alone_ms=1e3 * best[(phi, "baseline_near_field_alone")] / NEAR_REPEATS,
            alone_this_over_baseline_paired_median=paired_median(times, (phi, "near_field_alone"),
                                                                 (phi, "baseline_near_field_alone")),
            alone_over_far_field_step=best[(phi, "near_field_alone")] / NEAR_REPEATS / (best[(phi, False)] / STEPS))
            for phi in (0.3, 0.6)}
        for phi in (0.3, 0.6):
            projection[str(phi)].update(baseline_commit=baseline_commit,
                                        baseline_project_ms=1e3 * best[(phi, "baseline")] / STEPS,
                                        baseline_adds_to_velocity=best[(phi, "baseline")] / best[(phi, "velocity")])
    return dict(rows=rows, near_field_adds=extra, near_field_adds_paired_median=extra_paired,
                near_field_adds_full_series=extra_full, baseline_near_field=baseline_near,
                float32_mesh_with_near_field=mesh32, contact_projection=projection)


def _near_field_alone(module, scene, state):
    """NEAR_REPEATS calls of module._near_field over the state's near list in one jitted program
    (each feeding the next, so none is elided), compiled on this call; a function of the state."""
    nbrs = state.nbrs

    def repeated(s):
        return jax.lax.fori_loop(0, NEAR_REPEATS, lambda i, x: x + 1e-9 * module._near_field(
            x, nbrs.idx, scene, module.near_list(nbrs))[0], s.positions)

    run = jax.jit(repeated)
    jax.block_until_ready(run(state))
    return run


def _traced_with(module, name, replacement, scene, state):
    """The jitted near-field rollout traced (and compiled, on this call) while module.name is
    `replacement`; the patch is undone before returning."""
    with patched(module, name, replacement):
        run = jax.jit(lambda s: integrate.rollout(s, scene, STEPS))
        jax.block_until_ready(run(state))
    return run


def _projection_programs(scene, state, baseline=None):
    """Jitted programs over the same STEPS frames of a run from `state`: the contact projection of
    each frame's Euler move x + dt u ("contact"; "baseline" with the baseline module too), and the
    velocity evaluation at each frame ("velocity"). Each maps a dummy argument to its timed call."""
    frames = jax.jit(lambda s: integrate.advance_frames(s, scene, STEPS, 1))
    state, (pos, vel, _), *_ = frames(state)
    idx, near = state.nbrs.idx, mobility.near_list(state.nbrs)
    # the step's candidates: the pairs its velocity evaluation hands on (the near list kept with the
    # neighbour list, and those of its pairs closer than contact.TOUCH_REACH), frame by frame
    pairs = jax.jit(lambda p: jax.lax.map(lambda x: mobility.velocity_and_near_pairs(x, idx, scene, near)[1], p))(pos)

    def with_candidates(f):
        x, v, pairs = f
        return contact.project(x + scene.dt * v, idx, scene, **integrate.contact_candidates(pairs, scene.dt * v))[0]

    def from_full_list(module):
        return jax.jit(lambda p, v: jax.lax.map(lambda f: module.project(f[0] + scene.dt * f[1], idx, scene)[0],
                                                (p, v)))

    programs = {"contact": jax.jit(lambda p, v: jax.lax.map(with_candidates, (p, v, pairs))),
                "contact_full_list": from_full_list(contact)}
    if baseline is not None:
        programs["baseline"] = from_full_list(baseline)
    velocity = jax.jit(lambda p: jax.lax.map(lambda x: mobility.velocity_and_near_pairs(x, idx, scene, near)[0], p))
    out = {}
    for name, program in programs.items():
        jax.block_until_ready(program(pos, vel))
        out[name] = (lambda _, program=program: program(pos, vel), None)
    jax.block_until_ready(velocity(pos))
    out["velocity"] = (lambda _: velocity(pos), None)
    return out


if __name__ == "__main__":
    main()
