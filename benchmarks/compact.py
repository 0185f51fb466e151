"""neighbors.compact (packing the masked slots of each row of a Dense list) against the running-count
scatter it replaced (the neighbors.py of --baseline-commit), side by side in one process (CPU).

Alone, on the shapes dipjax compacts: a contact projection's candidate selection (1000 rows of the
near list or of the full list to 16 slots), the near list from the full list (to its width), and
one block of a list build (27 cells x cell capacity candidates to the row capacity). In the calls
that use it: contact.project on STEPS consecutive frames at phi = 0.6 (near_field_cost.py's frames
and candidates) and a forced list rebuild at N = 1e4 and 1e5 (memory.py's packings, phi 0.3), each
traced once with either compact (a new function object per case: jax caches traces by function).
Interleaved rounds, the order reversed every other round; best times and paired medians.
Writes benchmarks/results/compact.json.

    python benchmarks/compact.py [--baseline-commit 7951ae3] [--n 10000 100000]
"""
import argparse
import math
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dipjax import integrate, neighbors  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import memory  # noqa: E402
import near_field_cost  # noqa: E402
from environment import describe, interleaved_times, module_at_commit, paired_median, patched, write_json  # noqa: E402

REPEATS, ROUNDS = 30, 9


def _traced(fn, args, compact):
    """fn jitted and compiled with neighbors.compact set to `compact` while tracing."""
    with patched(neighbors, "compact", compact):
        return jax.jit(lambda *a: fn(*a)).lower(*args).compile()


def _compare(name, fn, args, compacts, rounds):
    """{'best_ms': {...}, 'new_over_old_paired_median': r, 'equal': bool} of fn traced with each compact."""
    programs = {k: (_traced(fn, args, c), args) for k, c in compacts.items()}
    values = {k: f(*a) for k, (f, a) in programs.items()}
    equal = all(bool(jnp.all(a == b)) for a, b in zip(jax.tree_util.tree_leaves(values["new"]),
                                                       jax.tree_util.tree_leaves(values["old"])))
    times = interleaved_times(programs, rounds)
    out = dict(best_ms={k: 1e3 * min(v) for k, v in times.items()},
               new_over_old_paired_median=paired_median(times, "new", "old"), equal=equal)
    print(name, out, flush=True)
    return out


def _alone(rows, m, k, density, compacts, seed=0):
    """REPEATS compactions of a random (rows, m) list to k slots in one program, per compact."""
    rng = np.random.default_rng(seed)
    idx = jnp.asarray(rng.integers(0, 10 * rows, (rows, m)), jnp.int32)
    mask = jnp.asarray(rng.random((rows, m)) < density)

    def repeated(i, mk):  # each call's mask depends on the last result, so none is hoisted
        return jax.lax.fori_loop(0, REPEATS, lambda _, acc: acc + neighbors.compact(
            i, mk ^ (acc < 0), k, 10 * rows)[0][:, 0].max(), 0)

    out = _compare(f"alone {rows}x{m}->{k}", repeated, (idx, mask), compacts, ROUNDS)
    out["best_ms"] = {key: v / REPEATS for key, v in out["best_ms"].items()}
    return dict(rows=rows, m=m, k=k, density=density, **out)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-commit", default="7951ae3")
    parser.add_argument("--n", type=int, nargs="*", default=[10_000, 100_000], help="list rebuild sizes")
    args = parser.parse_args()
    compacts = {"new": neighbors.compact,
                "old": module_at_commit("dipjax/neighbors.py", args.baseline_commit).compact}
    result = dict(environment=describe("float64"), baseline_commit=args.baseline_commit, alone=[], calls={})

    # the contact projection at phi = 0.6 on realistic frames, and the shapes of its selection
    from dipjax import Scene, packing

    n, phi = 1000, 0.6
    L = (n * 4 / 3 * math.pi / phi) ** (1 / 3)
    scene = Scene.create(n, (L, L, L), tol=1e-4, near_field=True)
    state = integrate.init_state(scene, packing.random_packing(n, (L, L, L), seed=0))
    projections = {}
    for key, c in compacts.items():
        with patched(neighbors, "compact", c):  # _projection_programs traces and compiles on the call
            program = near_field_cost._projection_programs(scene, state)["contact"][0]
        projections[key] = (lambda program=program: program(None), ())
    width, near_width = state.nbrs.idx.shape[1], state.nbrs.near_idx.shape[1]
    times = interleaved_times(projections, ROUNDS)
    result["calls"]["contact_projection_phi06"] = dict(
        best_ms_per_frame={k: 1e3 * min(v) / near_field_cost.STEPS for k, v in times.items()},
        new_over_old_paired_median=paired_median(times, "new", "old"))
    print(result["calls"], flush=True)
    for rows, m, k, density in ((n, near_width, 16, 0.1), (n, width, 16, 0.045), (n, width, near_width, 0.4)):
        result["alone"].append(_alone(rows, m, k, density, compacts))

    for size in args.n:
        scene, x, nbrs = memory.velocity_inputs(size)
        u = integrate.wrap(x, scene)
        fns = neighbors.neighbor_fn(scene)
        result["calls"][f"list_rebuild_{size}"] = dict(
            list_width=nbrs.idx.shape[1], **_compare(f"rebuild {size}", lambda p, s: fns.update(
                p, s, box=scene.box, rebuild=True).idx, (u, nbrs), compacts, ROUNDS if size < 1e5 else 5))
        if nbrs.cell_list_capacity is not None:  # 27 cells at these sizes
            candidates = 27 * nbrs.cell_list_capacity
            rows = max(1, neighbors.BUILD_BLOCK_ENTRIES // candidates)
            result["alone"].append(_alone(rows, candidates, nbrs.idx.shape[1], nbrs.idx.shape[1] / candidates,
                                          compacts))
    write_json(HERE / "results" / "compact.json", result)


if __name__ == "__main__":
    main()
