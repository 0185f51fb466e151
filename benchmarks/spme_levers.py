"""SPME velocity at N = 1000, L = 20, tol 1e-4, float64: the issue-14 target (<= 5 ms, about 3x a
64^3 float64 rfftn + irfftn round trip timed in the same process), neighbour list built, update
check included.

Cases, interleaved and repeated (minimum): one jitted call per evaluation with the float64 mesh,
the opt-in float32 mesh (ewald_sum's mesh_dtype), the previous per-point spreading and
interpolation (ewald.py of commit BEFORE, loaded from git), the interpolation by z-rows (ewald.py
of commit ROWS), the real space with jax.scipy's erfc (tensors.py of commit ERFC), today's code with
the parameters tuning.py of commit TUNER chose (its cost model, with its own neighbour list); and INSCAN
evaluations inside one lax.scan (per evaluation), as a run's steps meet them. Two phases in one process: first glibc
malloc's default, then dipjax.hostmemory.reuse_large_blocks() (what the `dipjax` command sets),
which keeps XLA's per-call temporaries in the heap instead of faulting them in afresh. The setting
cannot be undone in a process, hence phases rather than interleaving; each phase times its own
FFT yardstick (best of 3 calls at the start of every round, compiled once: until 2026-12-25 it was
compiled anew in every round, just before the first case). Each case's ratio to the yardstick is
given from the best times and as the median over rounds of the ratio to that round's yardstick.
Without the repository's history (a copy of the working tree, as a lent device machine gets) the
earlier-code cases are skipped and the JSON says so. Writes benchmarks/results/spme_levers.json.
"""
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from dipjax import Scene, ewald, neighbors, packing  # noqa: E402
from environment import (commit_available, describe, fft_round_trip_seconds, module_at_commit,  # noqa: E402
                         paired_median, under_both_malloc_settings)

ROOT = pathlib.Path(__file__).resolve().parents[1]
N, L, TOL, REPEATS, INSCAN = 1000, 20.0, 1e-4, 30, 20
#: The commit whose ewald.py spreads and interpolates point by point (p^3 scatter/gather entries a sphere).
BEFORE = "c241aec"
#: The last commit whose ewald.py interpolates by p^2 gathered z-rows (3, p) at every N, not one (3, p, p, p)
#: block a sphere. Since 2026-12-25 today's code does so again up to one block of spheres (N = 1000 here),
#: so this case now differs from today's only in that commit's other mesh code.
ROWS = "0148038"
#: The last commit whose real space calls jax.scipy.special.erfc and exp (its ewald.py is today's).
ERFC = "d446aaa"
#: The last commit whose tuner priced a pair at 46 ns and a mesh point at 22 ns, whatever the mesh size.
TUNER = "d6551f8"
IN_SCAN = "float64 mesh, in a scan (per evaluation)"
TUNED_THEN = f"float64 mesh, parameters tuned by {TUNER}"
PER_POINT = f"float64 mesh, per-point stencil ({BEFORE})"
#: The commits the earlier-code cases load: without the repository's history (a copy of the working
#: tree on a lent device) those cases are skipped, and the JSON says so.
HISTORY = (BEFORE, ROWS, ERFC, TUNER)


def _with_tensors_of(commit):
    """ewald.py of `commit` calling the tensors.py of the same commit."""
    module = module_at_commit("dipjax/ewald.py", commit)
    module.tensors = module_at_commit("dipjax/tensors.py", commit)
    return module


def scene_tuned_then():
    """The scene with the Ewald parameters that tuning.py of commit TUNER chose."""
    today = Scene.create(N, (L, L, L), tol=TOL)
    c = module_at_commit("dipjax/tuning.py", TUNER).choose_ewald(N, (L, L, L), TOL, *today.kernel_coefficients,
                                                                 today.short_range_cutoff, today.skin)
    return Scene.create(N, (L, L, L), tol=TOL, xi=c.xi, r_cut=c.r_cut, grid=c.grid, order=c.order)


def _programs(scene, x):
    def velocity_of(mesh_dtype, module=ewald, scene=scene):
        c_s, c_t = scene.kernel_coefficients

        def velocity(pos, nbrs):
            nbrs = nbrs.update(pos)
            return module.ewald_sum(pos, nbrs.idx, scene.box, scene.xi, scene.field, scene.r_cut, scene.grid,
                                    scene.order, c_s, c_t, mesh_dtype), nbrs
        return velocity

    one = velocity_of(jnp.float64)

    @jax.jit
    def in_scan(pos, nbrs):
        def body(carry, _):
            x, nbrs = carry
            u, nbrs = one(x, nbrs)
            return (x + 1e-9 * u, nbrs), None  # a new configuration each step: nothing is loop-invariant
        return jax.lax.scan(body, (pos, nbrs), None, length=INSCAN)[0]

    cases = {"float64 mesh": jax.jit(one), "float32 mesh": jax.jit(velocity_of(jnp.float32)), IN_SCAN: in_scan}
    if not all(commit_available(c) for c in HISTORY):
        return cases
    then = scene_tuned_then()
    nbrs_then = neighbors.neighbor_fn(then).allocate(x)
    tuned_then = jax.jit(velocity_of(jnp.float64, scene=then))
    return {**cases, TUNED_THEN: lambda pos, nbrs: tuned_then(pos, nbrs_then),  # its own list (its r_cut)
            PER_POINT: jax.jit(velocity_of(jnp.float64, module_at_commit("dipjax/ewald.py", BEFORE))),
            f"float64 mesh, interpolation by z-rows ({ROWS})":
                jax.jit(velocity_of(jnp.float64, module_at_commit("dipjax/ewald.py", ROWS))),
            f"float64 mesh, jax.scipy erfc ({ERFC})": jax.jit(velocity_of(jnp.float64, _with_tensors_of(ERFC)))}


def _phase(cases, x, nbrs):
    """Best seconds per evaluation of each case, the best FFT round trip, and each case's paired median
    (over rounds) of its time over the float64 mesh's, interleaved (the order reversed every other
    round)."""
    times = {k: [] for k in cases}
    for f in cases.values():
        jax.block_until_ready(f(x, nbrs))
    fft = []
    order = list(cases.items())
    for r in range(REPEATS):
        fft.append(fft_round_trip_seconds(repeat=3))
        for name, f in (order if r % 2 == 0 else order[::-1]):  # no case always follows the FFTs
            t = time.perf_counter()
            jax.block_until_ready(f(x, nbrs))
            times[name].append((time.perf_counter() - t) / (INSCAN if name == IN_SCAN else 1))
    best = {k: min(v) for k, v in times.items()}
    yard = min(fft)
    times["fft"] = fft
    return dict(ms={k: v * 1e3 for k, v in best.items()}, fft_round_trip_64_ms=yard * 1e3,
                over_fft_round_trip={k: v / yard for k, v in best.items()},
                paired_over_fft_round_trip={k: paired_median(times, k, "fft") for k in cases},
                paired_over_float64_mesh={k: paired_median(times, k, "float64 mesh") for k in cases})


def main():
    scene = Scene.create(N, (L, L, L), tol=TOL)
    x = jnp.asarray(packing.random_packing(N, (L, L, L), seed=11))
    nbrs = neighbors.neighbor_fn(scene).allocate(x)
    cases = _programs(scene, x)
    phases = under_both_malloc_settings(lambda: _phase(cases, x, nbrs))
    u64 = cases["float64 mesh"](x, nbrs)[0]
    rel = lambda name: float(jnp.sqrt(jnp.mean((u64 - cases[name](x, nbrs)[0]) ** 2) / jnp.mean(u64**2)))  # noqa: E731
    temp = jax.jit(cases["float64 mesh"]).lower(x, nbrs).compile().memory_analysis()
    out = dict(environment=describe("float64 (mesh float64 or float32)"), n=N, L=L, tol=TOL, grid=scene.grid,
               order=scene.order, r_cut=scene.r_cut, xi=float(scene.xi), repeats=REPEATS, in_scan_length=INSCAN,
               temporaries_bytes_per_call=getattr(temp, "temp_size_in_bytes", None), phases=phases,
               float32_mesh_relative_difference=rel("float32 mesh"),
               per_point_relative_difference=rel(PER_POINT) if PER_POINT in cases else None,
               earlier_code_cases="timed" if PER_POINT in cases else "skipped: no git history of " + ", ".join(HISTORY),
               target_ms=5.0, target_over_fft_round_trip=3.0)
    print(json.dumps(out, indent=1))
    (ROOT / "benchmarks" / "results" / "spme_levers.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
