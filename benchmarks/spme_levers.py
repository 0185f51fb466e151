"""SPME velocity at N = 1000, L = 20, tol 1e-4, float64: the issue-14 target (<= 5 ms, about 3x a
64^3 float64 rfftn + irfftn round trip timed in the same process), with and without the float32
mesh (ewald_sum's opt-in mesh_dtype), and the previous per-point spreading/interpolation (ewald.py
of commit BEFORE, loaded from git) against the current row-wise one, interleaved and repeated
(minimum), neighbour list built, update check included. Writes benchmarks/results/spme_levers.json.
"""
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from dipjax import Scene, ewald, neighbors, packing  # noqa: E402
from environment import describe, fft_round_trip_seconds, module_at_commit  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
N, L, TOL, REPEATS = 1000, 20.0, 1e-4, 15
#: The commit whose ewald.py spreads and interpolates point by point (p^3 scatter/gather entries a sphere).
BEFORE = "c241aec"


def main():
    scene = Scene.create(N, (L, L, L), tol=TOL)
    x = jnp.asarray(packing.random_packing(N, (L, L, L), seed=11))
    nbrs = neighbors.neighbor_fn(scene).allocate(x)
    c_s, c_t = scene.kernel_coefficients

    def program(mesh_dtype, module=ewald):
        @jax.jit
        def velocity(pos, nbrs):
            nbrs = nbrs.update(pos)
            return module.ewald_sum(pos, nbrs.idx, scene.box, scene.xi, scene.field, scene.r_cut, scene.grid,
                                    scene.order, c_s, c_t, mesh_dtype), nbrs
        return velocity

    cases = {"float64 mesh": program(jnp.float64), "float32 mesh": program(jnp.float32),
             f"float64 mesh, per-point stencil ({BEFORE})": program(jnp.float64, module_at_commit("dipjax/ewald.py", BEFORE))}
    best = {k: float("inf") for k in cases}
    for f in cases.values():
        jax.block_until_ready(f(x, nbrs))
    fft = []
    for _ in range(REPEATS):
        fft.append(fft_round_trip_seconds(repeat=3))
        for name, f in cases.items():
            t = time.perf_counter()
            jax.block_until_ready(f(x, nbrs))
            best[name] = min(best[name], time.perf_counter() - t)
    u64, u32, before = (cases[k](x, nbrs)[0] for k in cases)
    diff = float(jnp.sqrt(jnp.mean((u64 - u32) ** 2) / jnp.mean(u64**2)))
    diff_before = float(jnp.sqrt(jnp.mean((u64 - before) ** 2) / jnp.mean(u64**2)))
    yard = min(fft)
    out = dict(environment=describe("float64 (mesh float64 or float32)"), n=N, L=L, tol=TOL, grid=scene.grid,
               order=scene.order, r_cut=scene.r_cut, xi=float(scene.xi), repeats=REPEATS,
               ms={k: v * 1e3 for k, v in best.items()}, fft_round_trip_64_ms=yard * 1e3,
               over_fft_round_trip={k: v / yard for k, v in best.items()},
               float32_mesh_relative_difference=diff, per_point_relative_difference=diff_before,
               target_ms=5.0, target_over_fft_round_trip=3.0)
    print(json.dumps(out, indent=1))
    (ROOT / "benchmarks" / "results" / "spme_levers.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
