"""Neighbour-list builds and update checks against the neighbors.py of --baseline-commit, side by side
in one process (CPU, float64).

At each N (memory.py's cached random packings, phi 0.3, tol 1e-4, the scene's list cutoff): a forced
rebuild (update(..., rebuild=True): one jitted call) and an update check that finds the list fresh,
for today's code and the baseline's, interleaved with the order reversed every other round (best
times and paired medians), and the lists compared. Also the wall time of one allocation (the
occupancy pass and the build, as `allocate` runs them) for each. Writes
benchmarks/results/list_build.json.

    python benchmarks/list_build.py [--baseline-commit 7951ae3] [--n 1000 10000 100000]
"""
import argparse
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from dipjax import integrate, neighbors  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import memory  # noqa: E402
from environment import describe, interleaved_times, module_at_commit, paired_median, write_json  # noqa: E402


def _allocation_seconds(module, scene, u):
    """Wall seconds of module.neighbor_fn(scene).allocate(u) (compiled on a first call), and the list."""
    fns = module.neighbor_fn(scene)
    jax.block_until_ready(fns.allocate(u, box=scene.box).idx)
    t = time.perf_counter()
    nbrs = fns.allocate(u, box=scene.box)
    jax.block_until_ready(nbrs.idx)
    return time.perf_counter() - t, fns, nbrs


def measure(n, baseline, rounds):
    scene, x, _ = memory.velocity_inputs(n)
    u = integrate.wrap(x, scene)
    programs, lists, allocation = {}, {}, {}
    for name, module in (("today", neighbors), ("baseline", baseline)):
        allocation[name], fns, nbrs = _allocation_seconds(module, scene, u)
        rebuild = jax.jit(lambda p, s, fns=fns: fns.update(p, s, box=scene.box, rebuild=True))
        check = jax.jit(lambda p, s, fns=fns: fns.update(p + 1e-9, s, box=scene.box))  # well within the skin
        programs[f"{name} rebuild"] = (rebuild, (u, nbrs))
        programs[f"{name} check"] = (check, (u, nbrs))
        lists[name] = rebuild(u, nbrs)
    same = all(bool(jnp.array_equal(getattr(lists["today"], k), getattr(lists["baseline"], k)))
               for k in ("idx", "near_idx", "error"))
    times = interleaved_times(programs, rounds)
    out = dict(n=n, list_width=int(lists["today"].idx.shape[1]), near_width=int(lists["today"].near_idx.shape[1]),
               cells=lists["today"].cell_list_capacity is not None, rounds=rounds, lists_equal=same,
               best_ms={k: 1e3 * min(v) for k, v in times.items()},
               rebuild_today_over_baseline=paired_median(times, "today rebuild", "baseline rebuild"),
               check_today_over_baseline=paired_median(times, "today check", "baseline check"),
               allocation_s=allocation)
    print(out, flush=True)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-commit", default="7951ae3")
    parser.add_argument("--n", type=int, nargs="*", default=[1000, 10_000, 100_000])
    args = parser.parse_args()
    baseline = module_at_commit("dipjax/neighbors.py", args.baseline_commit)
    rows = [measure(n, baseline, 10 if n < 100_000 else 4) for n in args.n]
    write_json(HERE / "results" / "list_build.json",
               dict(environment=describe("float64"), baseline_commit=args.baseline_commit, rows=rows))


if __name__ == "__main__":
    main()
