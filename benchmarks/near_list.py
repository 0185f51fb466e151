"""The near list (issue 14): the near field and contact over the pairs kept with the neighbour list.

A scene with a near field keeps, with each build of its list, the pairs closer than 4 + skin
(neighbors, `near_idx`). Without it each step finds the listed pairs closer than 4 and packs them
(mobility._near_field's search). Measured at N = 1000, phi 0.3 and 0.6, tol 1e-4, float64,
interleaved over rounds in one process (minima, and the paired median of each round's ratio):

* rollouts of STEPS steps: far field + contact; the near field searched per step (the same state
  with its near list dropped, so mobility takes the search); the near field over the near list;
* the near field alone (mobility._near_field), searched and over the near list: less exposed to
  the machine's slow minutes than the rollouts, whose difference is a tenth of their time;
* one list build with and without the near list (what each rebuild pays for it), and the steps
  between rebuilds in a run from the packing (the rollouts' rebuilds are counted in them too).

Writes benchmarks/results/near_list.json. Run: python benchmarks/near_list.py
"""
import dataclasses
import json
import math
import pathlib

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from dipjax import Scene, hostmemory, integrate, mobility, packing  # noqa: E402
from environment import describe, interleaved_times, paired_median, write_json  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
N, STEPS, ROUNDS, REBUILD_STEPS = 1000, 20, 40, 400


def without_near_list(state):
    """The state with its list's near list dropped (the step then searches its rows per step)."""
    nbrs = state.nbrs
    return dataclasses.replace(state, nbrs=dataclasses.replace(nbrs, near_idx=jnp.zeros((N, 0), jnp.int32)))


def rebuilds_in(state, scene, steps):
    """Rebuilds of the list in `steps` steps from `state` (a count, independent of the load)."""
    def body(s, _):
        new = integrate.step(s, scene)[0]
        return new, jnp.any(new.nbrs.reference_position != s.nbrs.reference_position)
    return int(jnp.sum(jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps)[1])(state)))


def main():
    hostmemory.reuse_large_blocks()
    rows = []
    for phi in (0.3, 0.6):
        L = (N * 4 / 3 * math.pi / phi) ** (1 / 3)
        x = packing.random_packing(N, (L, L, L), seed=0)
        far = Scene.create(N, (L, L, L), tol=1e-4, near_field=False)
        near = Scene.create(N, (L, L, L), tol=1e-4, near_field=True)
        s_far, s_near = integrate.init_state(far, x), integrate.init_state(near, x)
        s_search = without_near_list(s_near)
        far_rollout = jax.jit(lambda s: integrate.rollout(s, far, STEPS))
        near_rollout = jax.jit(lambda s: integrate.rollout(s, near, STEPS))  # traced once per list shape
        build = jax.jit(lambda nb, p: nb.update(p, box=near.box, rebuild=True))
        wrapped = integrate.wrap(s_near.positions, near)
        nbrs = s_near.nbrs
        alone_searched = jax.jit(lambda p: mobility._near_field(p, nbrs.idx, near)[0])
        alone_listed = jax.jit(lambda p: mobility._near_field(p, nbrs.idx, near, mobility.near_list(nbrs))[0])
        programs = {"far field + contact": (far_rollout, (s_far,)),
                    "near field searched per step": (near_rollout, (s_search,)),
                    "near field over the near list": (near_rollout, (s_near,)),
                    "build without near list": (build, (s_search.nbrs, wrapped)),
                    "build with near list": (build, (s_near.nbrs, wrapped)),
                    "near field alone, searched": (alone_searched, (s_near.positions,)),
                    "near field alone, over the near list": (alone_listed, (s_near.positions,))}
        times = interleaved_times(programs, ROUNDS)
        best = {k: min(v) for k, v in times.items()}
        for name in ("far field + contact", "near field searched per step", "near field over the near list"):
            assert not bool(programs[name][0](*programs[name][1])[1].overflow), name
        base = best["far field + contact"]
        rollouts = [k for k in best if not k.startswith(("build", "near field alone"))]
        rebuilds = rebuilds_in(s_near, near, REBUILD_STEPS)
        rows.append(dict(phi=phi, list_slots=int(s_near.nbrs.max_occupancy),
                         near_list_width=int(s_near.nbrs.near_idx.shape[1]),
                         steps_per_s={k: STEPS / best[k] for k in rollouts},
                         near_field_adds={k: best[k] / base - 1 for k in rollouts if k != "far field + contact"},
                         near_field_adds_paired_median={k: paired_median(times, k, "far field + contact") - 1
                                                        for k in rollouts if k != "far field + contact"},
                         near_list_over_search_paired_median=paired_median(
                             times, "near field over the near list", "near field searched per step"),
                         build_ms={k: 1e3 * best[k] for k in best if k.startswith("build")},
                         near_field_alone_ms={k: 1e3 * best[k] for k in best if k.startswith("near field alone")},
                         rebuilds_in_steps=[rebuilds, REBUILD_STEPS],
                         near_list_build_cost_per_step_ms=1e3 * (best["build with near list"]
                                                                 - best["build without near list"])
                         * rebuilds / REBUILD_STEPS))
        print(json.dumps(rows[-1]))
    out = dict(environment=describe("float64"), n=N, steps=STEPS, rounds=ROUNDS, rows=rows)
    write_json(ROOT / "benchmarks" / "results" / "near_list.json", out)


if __name__ == "__main__":
    main()
