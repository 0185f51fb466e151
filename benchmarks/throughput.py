"""Far-field throughput against N (issue 14, item 8): particle-evaluations per second.

For every N and each accuracy contract of the issue (tol 1e-4 in float32, tol 1e-6 in float64),
the SPME far field as a run meets it: ewald.velocity with the neighbour list's update check,
jitted, on memory.py's cached phi 0.3 positions (random packings, a jittered lattice above
--lattice-above). Two ways: single calls (dispatch included) and SCAN_LENGTH evaluations inside one
lax.scan (per evaluation; each moves the spheres a little, so nothing is loop-invariant), all four
programs of one N interleaved over the rounds. particle_evaluations_per_second = N / seconds (the
fastest round; the median beside it). The Ewald parameters are the tuner's, whose cost model is
calibrated on the 2-core CPU (calibrate_costs.py refits it on a device). Up to --check-up-to spheres
the achieved error is measured too: relative RMS difference from a float64 evaluation tuned for
tol / REFERENCE_MARGIN. The best published Stokes-Ewald figure is about 8e6 particle-evaluations/s at
9 digits on one H200 (issue 14).

    python benchmarks/throughput.py [--n 10000 100000 1000000] [--rounds 5] [--check-up-to 100000]

Defaults: N = 1e4, 1e5, 1e6 on an accelerator, 1e3, 1e4 on CPU. Writes
benchmarks/results/throughput_<platform>.json after every N, replacing its rows of that N and keeping
the others.
"""
import argparse
import json
import pathlib
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dipjax import ewald, hostmemory, integrate  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import memory  # noqa: E402
from environment import describe, interleaved_times, relative_rms, write_json  # noqa: E402

#: (dtype, tol): the issue's two accuracy contracts.
CONTRACTS = (("float32", 1e-4), ("float64", 1e-6))
SCAN_LENGTH = 8
#: The reference evaluation is tuned for tol / REFERENCE_MARGIN, so its own error is negligible.
REFERENCE_MARGIN = 100.0
#: Each evaluation in the scan moves the spheres by this times their velocity (lengths in radii).
SCAN_MOVE = 1e-6


def scene_and_inputs(n, dtype, tol, positions):
    """(Scene, positions (n, 3) in its dtype wrapped into the box, its neighbour list)."""
    scene, x, nbrs = memory.velocity_inputs(n, positions, tol=tol, dtype=dtype, near_field=False)
    return scene, integrate.wrap(x, scene), nbrs


def one_call(scene):
    """jitted (x, nbrs) -> (velocity (N, 3), nbrs): the list's update check, then the far field."""
    @jax.jit
    def call(x, nbrs):
        nbrs = nbrs.update(x)
        return ewald.velocity(x, nbrs.idx, scene), nbrs
    return call


def in_scan(scene, length=SCAN_LENGTH):
    """jitted (x, nbrs) -> (x, nbrs) after `length` evaluations of one_call's body in one lax.scan."""
    def body(carry, _):
        x, nbrs = carry
        nbrs = nbrs.update(x)
        u = ewald.velocity(x, nbrs.idx, scene)
        return (x + jnp.asarray(SCAN_MOVE, x.dtype) * u, nbrs), None

    return jax.jit(lambda x, nbrs: jax.lax.scan(body, (x, nbrs), None, length=length)[0])


def achieved_error(x64, dtype, tol, u):
    """Relative RMS error of u (N, 3) at positions x64 (N, 3) float64, against the reference."""
    reference, xr, nbrs = scene_and_inputs(x64.shape[0], "float64", tol / REFERENCE_MARGIN, x64)
    return relative_rms(u, ewald.jit_velocity(xr, nbrs.idx, reference))


def measure(n, positions, rounds, check):
    """Rows of one N: per contract, the tuned parameters, single-call and in-scan times, throughput."""
    programs, scenes = {}, {}
    for dtype, tol in CONTRACTS:
        scene, x, nbrs = scene_and_inputs(n, dtype, tol, positions)
        if nbrs.did_buffer_overflow:
            raise RuntimeError(f"N = {n}, {dtype}: the neighbour list overflowed at allocation")
        scenes[dtype] = (scene, x, nbrs)
        programs[f"{dtype} call"] = (one_call(scene), (x, nbrs))
        programs[f"{dtype} scan"] = (in_scan(scene), (x, nbrs))
    start = time.perf_counter()
    times = interleaved_times(programs, rounds)  # compiles each program at its warm-up call
    wall = time.perf_counter() - start
    rows = []
    for dtype, tol in CONTRACTS:
        scene, x, nbrs = scenes[dtype]
        call = times[f"{dtype} call"]
        scan = [t / SCAN_LENGTH for t in times[f"{dtype} scan"]]
        row = dict(n=n, dtype=dtype, tol=tol, xi=float(scene.xi), r_cut=scene.r_cut, grid=list(scene.grid),
                   order=scene.order, list_width=int(nbrs.idx.shape[1]), predicted_error=scene.predicted_error,
                   call_seconds=dict(best=min(call), median=statistics.median(call)),
                   in_scan_seconds_per_evaluation=dict(best=min(scan), median=statistics.median(scan)),
                   particle_evaluations_per_second=dict(call=n / min(call), in_scan=n / min(scan),
                                                        in_scan_median=n / statistics.median(scan)))
        if n <= check:
            u = programs[f"{dtype} call"][0](x, nbrs)[0]
            row["achieved_error"] = achieved_error(jnp.asarray(positions, jnp.float64), dtype, tol, u)
        rows.append(row)
        print(f"N = {n}, {dtype} tol {tol:g}: {row['particle_evaluations_per_second']['in_scan']:.3g} particle-"
              f"evaluations/s in a scan, {row['particle_evaluations_per_second']['call']:.3g} by single calls"
              + (f", achieved error {row['achieved_error']:.2g}" if "achieved_error" in row else ""), flush=True)
    return rows, wall


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=None)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--check-up-to", type=int, default=100_000, help="measure the achieved error up to this N")
    ap.add_argument("--lattice-above", type=int, default=100_000)
    args = ap.parse_args()
    accelerator = jax.default_backend() != "cpu"
    sizes = args.n or ([10_000, 100_000, 1_000_000] if accelerator else [1000, 10_000])
    if min(sizes) < 2 or args.rounds < 1:
        ap.error("--n needs at least 2 spheres and --rounds at least 1")
    if not accelerator:
        hostmemory.reuse_large_blocks()  # as the dipjax command does on CPU
    path = HERE / "results" / f"throughput_{jax.default_backend()}.json"
    for n in sizes:
        positions = np.load(memory.positions_file(n, lattice=n > args.lattice_above))
        rows, wall = measure(n, positions, args.rounds, args.check_up_to)
        for row in rows:
            row.update(positions="jittered cubic lattice" if n > args.lattice_above else "random hard-sphere packing",
                       seconds_of_this_n=wall, rounds=args.rounds, environment=describe(row["dtype"]),
                       measured=time.strftime("%Y-%m-%d %H:%M"))
        write_json(path, merged(path, rows))  # after every N: a long run keeps what it has measured


def merged(path, rows):
    """The results file's content with `rows` replacing its rows of the same (n, dtype): runs for
    other N are kept (each row records its own environment and time)."""
    old = json.loads(path.read_text()) if path.exists() else {}
    earlier = [dict(r, environment=r.get("environment", old.get("environment"))) for r in old.get("runs", [])]
    fresh = {(r["n"], r["dtype"]) for r in rows}
    runs = sorted([r for r in earlier if (r["n"], r["dtype"]) not in fresh] + rows, key=lambda r: (r["n"], r["dtype"]))
    return dict(phi=memory.PHI, scan_length=SCAN_LENGTH, reference_margin=REFERENCE_MARGIN,
                published_best="about 8e6 particle-evaluations/s at 9 digits, one H200", runs=runs)


if __name__ == "__main__":
    main()
