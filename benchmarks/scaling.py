"""Cost of one velocity evaluation against N, every N in one process, interleaved.

memory.py times each N in its own fresh process (it must, for ru_maxrss), so its cost exponent
mixes the machine's speed at different minutes: here single processes a minute apart ran the same
N = 1e4 evaluation at 105-118 ms and at 180-193 ms. This script compiles mobility.velocity (far
field and near field, phi 0.3, tol 1e-4, float64, dipjax.hostmemory.reuse_large_blocks() as the
`dipjax` command sets it) for every N and calls them in turn, round after round (the order
reversed every other round), so slow minutes hit every N alike. The exponent is the least-squares
slope of log(time) against log(N), from the fastest call per N and from the median.
Positions are memory.py's cached random packings. Writes benchmarks/results/scaling.json.

    python benchmarks/scaling.py [--n 1000 10000 100000] [--rounds 8]
"""
import argparse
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
from environment import describe, interleaved_times, write_json  # noqa: E402


def program(n):
    scene, x, nbrs = memory.velocity_inputs(n)
    return jax.jit(mobility.velocity), (x, nbrs.idx, scene)


def exponent(ns, seconds):
    return float(np.polyfit(np.log(ns), np.log(seconds), 1)[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--rounds", type=int, default=8)
    args = ap.parse_args()
    hostmemory.reuse_large_blocks()
    times = interleaved_times({str(n): program(n) for n in args.n}, args.rounds)
    best = [min(times[str(n)]) for n in args.n]
    median = [statistics.median(times[str(n)]) for n in args.n]
    out = {"environment": describe("float64"), "phi": memory.PHI, "tol": memory.TOL, "rounds": args.rounds,
           "malloc_reuses_large_blocks": True, "n": args.n, "best_seconds": best, "median_seconds": median,
           "seconds": {k: v for k, v in times.items()},
           "exponent_from_best": exponent(args.n, best), "exponent_from_median": exponent(args.n, median),
           "target": "exponent <= 1.1 from N = 1e3 to 1e5"}
    print(json.dumps({k: out[k] for k in ("n", "best_seconds", "median_seconds", "exponent_from_best",
                                          "exponent_from_median")}))
    write_json(HERE / "results" / "scaling.json", out)


if __name__ == "__main__":
    main()
