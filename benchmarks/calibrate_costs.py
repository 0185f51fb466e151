"""Measure the cost-model constants of dipjax.tuning (ns per listed pair, per stencil point, per mesh
point) on this machine, float64, N = 1000 hard spheres at phi = 0.3. Prints the fitted constants and
writes benchmarks/results/cost_constants.json. Run: python benchmarks/calibrate_costs.py
"""
import json
import math
import os

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype
import jax.numpy as jnp
import numpy as np

from dipjax import Scene, ewald, neighbors, packing
from ewald_time_vs_error import time_call as best_time  # same best-of-3 timing


def main():
    n, phi = 1000, 0.3
    L = (n * 4 / 3 * math.pi / phi) ** (1 / 3)
    box = jnp.asarray([L, L, L])
    x = jnp.asarray(packing.random_packing(n, (L, L, L), seed=3))
    e = jnp.asarray([0.0, 0.0, 1.0])
    rows = []
    for rc in (3.0, 4.0, 5.0, 6.0):
        scene = Scene.create(n, (L, L, L), tol=1e-1, xi=1.2, r_cut=rc, grid=(64, 64, 64), order=8, skin=0.5)
        idx = neighbors.neighbor_fn(scene).allocate(x).idx
        t = best_time(jax.jit(lambda x, i: ewald.real_space_velocity(x, i, box, 0.5, e, rc, -1.1, -0.4)), x, idx)
        pairs = n * (n / L**3) * 4 / 3 * math.pi * scene.list_cutoff**3
        rows.append(dict(kind="real", r_cut=rc, seconds=t, pairs=pairs, slots=int(idx.size)))
    mesh = []
    for p in (4, 6, 8):
        for K in (24, 32, 48, 64):
            f = jax.jit(lambda x: ewald.reciprocal_velocity(x, box, 0.5, e, (K, K, K), p, -1.1, -0.4))
            mesh.append(dict(order=p, K=K, seconds=best_time(f, x)))
    A = np.array([[n * r["order"] ** 3, r["K"] ** 3, 1.0] for r in mesh])
    b = np.array([r["seconds"] for r in mesh])
    coef, *_ = np.linalg.lstsq(A, b, rcond=None)
    pair_ns = float(np.median([r["seconds"] / r["pairs"] for r in rows]) * 1e9)
    from environment import describe
    result = dict(environment=describe("float64"), pair_ns=pair_ns, stencil_ns=float(coef[0] * 1e9), grid_ns=float(coef[1] * 1e9),
                  overhead_us=float(coef[2] * 1e6), real=rows, mesh=mesh)
    print(json.dumps({k: v for k, v in result.items() if k.endswith(("ns", "us"))}, indent=1))
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    with open(os.path.join(os.path.dirname(__file__), "results", "cost_constants.json"), "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
