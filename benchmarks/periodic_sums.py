"""Cost of the public ewald.periodic_sums against its own jitted core, side by side in one process.

N = 1000 hard spheres, L = 20, tol 1e-6 (both sums). Timed, interleaved and repeated (minimum):
* core: the two jitted ewald_sum calls on a prebuilt neighbour list (argument, not a constant);
* fn: periodic_sums_fn(box, n, tol)(x), the cached fast path, same positions every call;
* fn_new_positions: the same, alternating between two configurations (the list is rebuilt);
* periodic_sums: the convenience wrapper (dictionary look-up of the cached function + fn);
* fft_round_trip: a 64^3 float64 rfftn + irfftn, the machine yardstick.
Two phases in one process, as in spme_levers.py: glibc malloc's default, then
dipjax.hostmemory.reuse_large_blocks().
Writes benchmarks/results/periodic_sums.json.
"""
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax_md import partition, space  # noqa: E402

from dipjax import ewald, packing  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
L, N, TOL, REPEATS = 20.0, 1000, 1e-6, 10


def main():
    box_np = np.array([L, L, L])
    xs = [jnp.asarray(packing.random_packing(N, tuple(box_np), seed=s)) for s in (0, 1)]
    fn = ewald.periodic_sums_fn(tuple(box_np), N, TOL)
    choices = fn.choices
    builder = partition.neighbor_list(space.periodic(box_np)[0], box_np, max(c.r_cut for c in choices),
                                      format=partition.Dense, disable_cell_list=True)
    idx = builder.allocate(xs[0]).idx
    box, field = jnp.asarray(box_np), jnp.asarray([0.0, 0.0, 1.0])

    @jax.jit
    def core(x, idx):
        return tuple(ewald.ewald_sum(x, idx, box, c.xi, field, c.r_cut, c.grid, c.order, *k)
                     for c, k in zip(choices, ((1.0, 0.0), (0.0, 1.0))))

    from environment import fft_round_trip_program
    round_trip, mesh = fft_round_trip_program()
    flip = [0]

    def new_positions():
        flip[0] ^= 1
        return fn(xs[flip[0]])

    cases = dict(core=lambda: core(xs[0], idx), fn=lambda: fn(xs[0]), fn_new_positions=new_positions,
                 periodic_sums=lambda: ewald.periodic_sums(xs[0], tuple(box_np), TOL),
                 fft_round_trip=lambda: round_trip(mesh))
    from environment import describe, under_both_malloc_settings
    phases = under_both_malloc_settings(lambda: _phase(cases))
    out = dict(environment=describe("float64"), n=N, box=L, tol=TOL, repeats=REPEATS,
               timing="minimum of interleaved repeats", phases=phases)
    print(json.dumps(out, indent=1))
    (ROOT / "benchmarks" / "results" / "periodic_sums.json").write_text(json.dumps(out, indent=1))


def _phase(cases):
    """Interleaved minimum over REPEATS of every case (ms) and the ratios to the core."""
    best = {}
    for name, call in cases.items():
        jax.block_until_ready(call())
        best[name] = float("inf")
    for _ in range(REPEATS):
        for name, call in cases.items():
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            best[name] = min(best[name], time.perf_counter() - t0)
    ms = {k: v * 1e3 for k, v in best.items()}
    return dict(ms=ms, fn_over_core=ms["fn"] / ms["core"], periodic_sums_over_core=ms["periodic_sums"] / ms["core"],
                fn_new_positions_over_core=ms["fn_new_positions"] / ms["core"],
                core_over_fft_round_trip=ms["core"] / ms["fft_round_trip"])


if __name__ == "__main__":
    main()
