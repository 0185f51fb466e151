"""Block sizes of the pair sums and of SPME spreading/interpolation against N (CPU).

One velocity evaluation (mobility.velocity: far field and near field, phi 0.3, tol 1e-4, float64)
traced with each pair of block sizes (rows per pair-sum block, spheres per stencil block) and timed
interleaved with the order reversed every other round; paired medians over the first case, the
sizes dipjax used before (16384 / 8192). Positions are memory.py's cached random packings.
Writes benchmarks/results/blocks.json.

    python benchmarks/blocks.py [--n 1000 2500 10000 100000]
"""
import argparse
import json
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from dipjax import ewald, hostmemory, mobility, neighbors  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import memory  # noqa: E402
from environment import describe, interleaved_times, paired_median, write_json  # noqa: E402

#: (rows per pair-sum block, spheres per stencil block); the first is the reference.
CASES = ((16384, 8192), (neighbors.PAIR_ROW_BLOCK_CPU, ewald.STENCIL_BLOCK_CPU), (1024, 2048), (4096, 2048))


def timed(n, rounds):
    scene, x, nbrs = memory.velocity_inputs(n)
    programs, values = {}, {}
    saved = neighbors.PAIR_ROW_BLOCK_CPU, ewald.STENCIL_BLOCK_CPU
    try:
        for rows, spheres in CASES:
            neighbors.PAIR_ROW_BLOCK_CPU, ewald.STENCIL_BLOCK_CPU = rows, spheres  # read when tracing
            f = jax.jit(lambda x, i: mobility.velocity(x, i, scene))
            values[f"{rows}/{spheres}"] = f(x, nbrs.idx)
            programs[f"{rows}/{spheres}"] = (f, (x, nbrs.idx))
    finally:
        neighbors.PAIR_ROW_BLOCK_CPU, ewald.STENCIL_BLOCK_CPU = saved
    times = interleaved_times(programs, rounds)
    first = next(iter(programs))
    return {"n": n, "rounds": rounds, "grid": list(scene.grid), "order": scene.order,
            "best_ms": {k: min(v) * 1e3 for k, v in times.items()},
            "paired_over_first": {k: paired_median(times, k, first) for k in times},
            "max_abs_difference": {k: float(jnp.max(jnp.abs(v - values[first]))) for k, v in values.items()}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 2500, 10000, 100000])
    args = ap.parse_args()
    hostmemory.reuse_large_blocks()
    rows = []
    for n in args.n:
        rows.append(timed(n, 20 if n <= 10_000 else 5))
        print(json.dumps(rows[-1]), flush=True)
    write_json(HERE / "results" / "blocks.json",
               {"environment": describe("float64"), "phi": memory.PHI, "tol": memory.TOL,
                "malloc_reuses_large_blocks": True, "cases_rows_over_stencil_spheres": [list(c) for c in CASES],
                "chosen": [neighbors.PAIR_ROW_BLOCK_CPU, ewald.STENCIL_BLOCK_CPU], "runs": rows})


if __name__ == "__main__":
    main()
