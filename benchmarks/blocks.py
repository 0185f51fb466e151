"""Block sizes of the pair sums and of SPME spreading/interpolation against N (CPU).

The velocity a step evaluates (memory.step_velocity: far field, and the near field over the list's
near pairs; phi 0.3, tol 1e-4, float64) traced with each pair of block sizes (slots per pair-sum
block, neighbors.PAIR_BLOCK_SLOTS_CPU; spheres per stencil block, ewald.STENCIL_BLOCK_CPU) and timed
interleaved with the order reversed every other round; paired medians over the first case, the
blocks dipjax used until 2026-12-25 (2048 rows of the real-space list, whatever its width: given
here as 2048 x M slots, so the narrower near list then gets more rows than it did). Also the real
space alone for each pair-sum block. Positions are memory.py's cached random packings.
Writes benchmarks/results/blocks.json.

    python benchmarks/blocks.py [--n 1000 10000 100000]
"""
import argparse
import json
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from dipjax import ewald, hostmemory, neighbors  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import memory  # noqa: E402
from environment import describe, interleaved_times, paired_median, patched, write_json  # noqa: E402

#: "rows" stands for 2048 rows of the real-space list (the blocks used before).
SLOTS = ("rows", 2**15, 2**16, 2**17)
SPHERES = (512, 1024, 2048)


def _cases(width):
    """(pair-block slots, stencil spheres): every SLOTS with today's stencil block, every SPHERES with
    today's pair block; the first is the old reference."""
    slots = [2048 * width if s == "rows" else s for s in SLOTS]
    cases = [(s, ewald.STENCIL_BLOCK_CPU) for s in slots]
    return cases + [(neighbors.PAIR_BLOCK_SLOTS_CPU, s) for s in SPHERES if s != ewald.STENCIL_BLOCK_CPU]


def _traced(cases, fn, args):
    """{'slots/spheres': (compiled fn, args)}, each traced with its block sizes (read when tracing)."""
    programs = {}
    for slots, spheres in cases:
        with patched(neighbors, "PAIR_BLOCK_SLOTS_CPU", slots), patched(ewald, "STENCIL_BLOCK_CPU", spheres):
            # a new function object each time: jax caches traces by function, not by these constants
            programs[f"{slots}/{spheres}"] = (jax.jit(lambda *a: fn(*a)).lower(*args).compile(), args)
    return programs


def timed(n, rounds):
    scene, x, nbrs = memory.velocity_inputs(n)
    width = nbrs.idx.shape[1]
    cases = _cases(width)
    step = _traced(cases, memory.step_velocity, (x, nbrs, scene))
    c_s, c_t = scene.kernel_coefficients
    wrapped = jnp.mod(x, scene.box)

    def real(x, idx):
        return ewald.real_space_velocity(x, idx, scene.box, scene.xi, scene.field, scene.r_cut, c_s, c_t)

    real_space = _traced([c for c in cases if c[1] == ewald.STENCIL_BLOCK_CPU], real, (wrapped, nbrs.idx))
    out = {"n": n, "rounds": rounds, "list_width": width, "grid": list(scene.grid), "order": scene.order}
    for name, programs in (("step_velocity", step), ("real_space", real_space)):
        values = {k: f(*a) for k, (f, a) in programs.items()}
        times = interleaved_times(programs, rounds)
        first = next(iter(programs))
        out[name] = {"best_ms": {k: min(v) * 1e3 for k, v in times.items()},
                     "paired_over_first": {k: paired_median(times, k, first) for k in times},
                     "max_abs_difference": {k: float(jnp.max(jnp.abs(v - values[first]))) for k, v in values.items()}}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000, 100000])
    args = ap.parse_args()
    hostmemory.reuse_large_blocks()
    rows = []
    for n in args.n:
        rows.append(timed(n, 30 if n <= 1000 else 12 if n <= 10_000 else 5))
        print(json.dumps(rows[-1]), flush=True)
    write_json(HERE / "results" / "blocks.json",
               {"environment": describe("float64"), "phi": memory.PHI, "tol": memory.TOL,
                "malloc_reuses_large_blocks": True, "cases": "pair-block slots / stencil-block spheres",
                "chosen": [neighbors.PAIR_BLOCK_SLOTS_CPU, ewald.STENCIL_BLOCK_CPU], "runs": rows})


if __name__ == "__main__":
    main()
