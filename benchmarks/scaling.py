"""Cost of one velocity evaluation against N, every N in one process, interleaved.

memory.py times each N in its own fresh process (it must, for ru_maxrss), so its cost exponent
mixes the machine's speed at different minutes: here single processes a minute apart ran the same
N = 1e4 evaluation at 105-118 ms and at 180-193 ms. This script compiles the velocity a step
evaluates (memory.step_velocity: far field, and the near field over the list's near pairs; until
2026-12-25 mobility.velocity, which searches the whole list for them; phi 0.3, tol 1e-4, float64,
dipjax.hostmemory.reuse_large_blocks() as the `dipjax` command sets it) for every N and calls them in turn, round after round (the order
reversed every other round), so slow minutes hit every N alike. The exponent is the least-squares
slope of log(time) against log(N), from the fastest call per N and from the median.
Positions are memory.py's cached random packings. With --baseline-commit C the same velocity is
also timed with dipjax/ewald.py, dipjax/tuning.py and the pair-sum blocks of dipjax/neighbors.py as they
were at commit C (its tuner's choice, its mesh and real-space code; the near field today's), beside today's, with the paired median of their ratio per N.
Writes benchmarks/results/scaling.json.

    python benchmarks/scaling.py [--n 1000 10000 100000] [--rounds 8] [--baseline-commit C]
"""
import argparse
import functools
import json
import pathlib
import statistics
import sys

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from dipjax import hostmemory, mobility  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import memory  # noqa: E402
from environment import describe, interleaved_times, module_at_commit, paired_median, write_json  # noqa: E402


def program(n):
    scene, x, nbrs = memory.velocity_inputs(n)
    return jax.jit(memory.step_velocity), (x, nbrs, scene)


def baseline_program(n, ewald_then, tuning_then):
    """program(n) with an earlier ewald module and the Ewald parameters an earlier tuning module chose."""
    from dipjax import integrate, neighbors
    from dipjax.scene import Scene

    today, x, _ = memory.velocity_inputs(n)
    box = tuple(float(b) for b in today.box)
    c = tuning_then.choose_ewald(n, box, memory.TOL, *today.kernel_coefficients, today.short_range_cutoff, today.skin)
    scene = Scene.create(n, box, tol=memory.TOL, xi=c.xi, r_cut=c.r_cut, grid=c.grid, order=c.order, skin=today.skin)
    nbrs = neighbors.neighbor_fn(scene).allocate(integrate.wrap(x, scene), box=scene.box)
    def velocity(x, nbrs, scene):
        near = functools.partial(mobility._near_field, near=mobility.near_list(nbrs))
        return mobility._combined(x, nbrs.idx, scene, ewald_then.velocity, near)[0]

    return jax.jit(velocity), (x, nbrs, scene)


def exponent(ns, seconds):
    return float(np.polyfit(np.log(ns), np.log(seconds), 1)[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--baseline-commit", default=None)
    args = ap.parse_args()
    hostmemory.reuse_large_blocks()
    programs = {str(n): program(n) for n in args.n}
    if args.baseline_commit:
        ewald_then = module_at_commit("dipjax/ewald.py", args.baseline_commit)
        # its pair-sum blocks too (neighbors.map_row_blocks; the near field's are today's)
        ewald_then.neighbors = module_at_commit("dipjax/neighbors.py", args.baseline_commit)
        tuning_then = module_at_commit("dipjax/tuning.py", args.baseline_commit)
        programs.update({f"{n} at {args.baseline_commit}": baseline_program(n, ewald_then, tuning_then) for n in args.n})
    times = interleaved_times(programs, args.rounds)
    best = [min(times[str(n)]) for n in args.n]
    median = [statistics.median(times[str(n)]) for n in args.n]
    out = {"environment": describe("float64"), "phi": memory.PHI, "tol": memory.TOL, "rounds": args.rounds,
           "malloc_reuses_large_blocks": True, "n": args.n, "best_seconds": best, "median_seconds": median,
           "seconds": {k: v for k, v in times.items()},
           "exponent_from_best": exponent(args.n, best), "exponent_from_median": exponent(args.n, median),
           "target": "exponent <= 1.1 from N = 1e3 to 1e5"}
    if args.baseline_commit:
        keys = [f"{n} at {args.baseline_commit}" for n in args.n]
        then_best, then_median = [min(times[k]) for k in keys], [statistics.median(times[k]) for k in keys]
        out["baseline"] = {"commit": args.baseline_commit, "best_seconds": then_best, "median_seconds": then_median,
                           "exponent_from_best": exponent(args.n, then_best),
                           "exponent_from_median": exponent(args.n, then_median),
                           "today_over_baseline_paired_median": [paired_median(times, str(n), k)
                                                                 for n, k in zip(args.n, keys)]}
    print(json.dumps({k: out[k] for k in ("n", "best_seconds", "median_seconds", "exponent_from_best",
                                          "exponent_from_median") + (("baseline",) if args.baseline_commit else ())}))
    write_json(HERE / "results" / "scaling.json", out)


if __name__ == "__main__":
    main()
