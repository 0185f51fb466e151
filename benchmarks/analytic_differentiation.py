"""A lever measured and not kept (issue 14): SPME with analytically differentiated splines.

The Fourier multiplier splits as B(k) = along_k(k) k + along_e(k) e (tensors.fourier_components), so
u = e psi + grad phi: one rfftn, two irfftn (psi and phi) and two gathered fields, with grad phi
taken from the derivative of the B-spline weights, instead of dipjax's one rfftn, three irfftn and
three gathered fields ("ik" differentiation). The mean of the mesh velocity is removed (the
analytic gradient does not conserve it exactly; the true mean is zero).

At N = 1000, L = 20 (phi 0.52), tol-1e-4 parameters (xi from the tuner): the mesh error of both
schemes against a 2x finer order-8 ik mesh, at orders 4, 6, 8 and grids 36-54, relative to the
RMS velocity; and the reciprocal-space time of both at the tuned grid (45^3, order 8), and of the
analytic scheme at the coarsest grid that matches ik's error there, interleaved (minimum).
Writes benchmarks/results/analytic_differentiation.json. Run: python benchmarks/analytic_differentiation.py
"""
import json
import pathlib

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from dipjax import Scene, ewald, hostmemory, neighbors, packing, tensors  # noqa: E402
from environment import describe, interleaved_minimum, write_json  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
N, L, TOL, ROUNDS = 1000, 20.0, 1e-4, 60
_GATHER2 = jax.lax.GatherDimensionNumbers(offset_dims=(3, 4), collapsed_slice_dims=(1, 2),
                                          start_index_map=(0, 1, 2, 3))


def _weights_and_derivatives(positions, box, grid, order):
    """ewald._stencil's start (N, 3) and weights (N, 3, p), and the weights' derivatives in grid units:
    d/du M_p(u - m) = M_{p-1}(u - m) - M_{p-1}(u - m - 1)."""
    grid_arr = jnp.asarray(grid, jnp.int32)
    u = positions / box * grid_arr.astype(positions.dtype)
    base = jnp.floor(u)
    frac = u - base
    w = ewald.bspline_weights(frac, order)
    lower = ewald.bspline_weights(frac, order - 1)
    zero = jnp.zeros_like(lower[..., :1])
    dw = jnp.concatenate([lower, zero], -1) - jnp.concatenate([zero, lower], -1)
    start = (base.astype(jnp.int32) - (order - 1)) % grid_arr
    return start, w[..., ::-1], dw[..., ::-1]


def analytic_reciprocal(positions, box, xi, field, grid, order, c_s, c_t):
    """The mesh part by analytic differentiation; positions (N, 3) wrapped -> (N, 3)."""
    dtype = positions.dtype
    scale = grid[0] * grid[1] * grid[2] / (box[0] * box[1] * box[2])
    empty = jnp.zeros((grid[0], grid[1], grid[2] + order), dtype)
    charge = ewald._spread(empty, positions, jnp.ones(positions.shape[0], dtype), box, grid, order)
    spectrum = jnp.fft.rfftn(ewald._fold(charge, grid, order))
    kx, ky, kz = ewald._wave_numbers(grid, box)
    bx, by, bz = (jnp.asarray(b, dtype) for b in ewald._mesh_constants(tuple(grid), order))
    euler = bx[:, None, None] * by[None, :, None] * bz[None, None, :]
    along_k, along_e = (part * euler for part in tensors.fourier_parts(kx, ky, kz, field, xi, c_s, c_t))
    # -i B S = e (-i along_e S) + (i k)(-along_k S): psi and phi
    influence = jnp.stack([jnp.broadcast_to(-1j * along_e, euler.shape), jnp.broadcast_to(-along_k + 0j, euler.shape)])
    fields = jnp.fft.irfftn(influence * spectrum[None], s=grid, axes=(1, 2, 3))
    fields = jnp.concatenate([fields, fields[..., :order]], axis=3)
    start, w, dw = _weights_and_derivatives(positions, box, grid, order)
    index = ewald._slab_indices(start, grid, order)
    index = jnp.concatenate([jnp.zeros(index.shape[:-1] + (1,), index.dtype), index], axis=-1)
    rows = jax.lax.gather(fields, index, _GATHER2, slice_sizes=(2, 1, 1, order), mode="promise_in_bounds")
    psi_z = jnp.einsum("nabc,nc->nab", rows[:, :, :, 0], w[:, 2])
    phi_z = jnp.einsum("nabc,nc->nab", rows[:, :, :, 1], w[:, 2])
    phi_dz = jnp.einsum("nabc,nc->nab", rows[:, :, :, 1], dw[:, 2])
    psi = jnp.einsum("nab,na,nb->n", psi_z, w[:, 0], w[:, 1])
    grad = jnp.stack([jnp.einsum("nab,na,nb->n", phi_z, dw[:, 0], w[:, 1]),
                      jnp.einsum("nab,na,nb->n", phi_z, w[:, 0], dw[:, 1]),
                      jnp.einsum("nab,na,nb->n", phi_dz, w[:, 0], w[:, 1])], axis=-1)
    u = (psi[:, None] * field + grad * (jnp.asarray(grid, dtype) / box)) * scale
    return u - jnp.mean(u, axis=0)


def main():
    hostmemory.reuse_large_blocks()
    scene = Scene.create(N, (L, L, L), tol=TOL, near_field=False)
    x = jnp.mod(jnp.asarray(packing.random_packing(N, (L, L, L), seed=0)), scene.box)
    c_s, c_t = scene.kernel_coefficients
    args = (scene.box, scene.xi, scene.field)
    nbrs = neighbors.neighbor_fn(scene).allocate(x)
    u = jax.jit(lambda p: ewald.velocity(p, nbrs.idx, scene))(x)
    rms = float(jnp.sqrt(jnp.mean(jnp.sum(u**2, 1))))
    fine = tuple(2 * k for k in scene.grid)
    ref = jax.jit(lambda p: ewald.reciprocal_velocity(p, *args, fine, 8, c_s, c_t))(x)

    def error(v):
        return float(jnp.sqrt(jnp.mean(jnp.sum((v - ref) ** 2, 1)))) / rms

    rows = []
    for order in (4, 6, 8):
        for k in (36, 40, 45, 50, 54):
            g = (k, k, k)
            ik = jax.jit(lambda p: ewald.reciprocal_velocity(p, *args, g, order, c_s, c_t))(x)
            ad = jax.jit(lambda p: analytic_reciprocal(p, *args, g, order, c_s, c_t))(x)
            rows.append(dict(order=order, grid=k, ik_error=error(ik), analytic_error=error(ad),
                             ratio=error(ad) / error(ik)))
            print(rows[-1])
    at_tuned = next(r["ik_error"] for r in rows if r["order"] == scene.order and r["grid"] == scene.grid[0])
    matched = min(r["grid"] for r in rows if r["order"] == scene.order and r["analytic_error"] <= at_tuned)
    programs = {"ik": jax.jit(lambda p: ewald.reciprocal_velocity(p, *args, scene.grid, scene.order, c_s, c_t)),
                "analytic": jax.jit(lambda p: analytic_reciprocal(p, *args, scene.grid, scene.order, c_s, c_t)),
                f"analytic at grid {matched} (its error <= ik's at the tuned grid)":
                    jax.jit(lambda p: analytic_reciprocal(p, *args, (matched,) * 3, scene.order, c_s, c_t))}
    best = interleaved_minimum({k: (f, (x,)) for k, f in programs.items()}, ROUNDS)
    out = dict(environment=describe("float64"), n=N, L=L, tol=TOL, xi=float(scene.xi), tuned_grid=scene.grid,
               tuned_order=scene.order, reference_grid=fine, velocity_rms=rms, errors=rows,
               reciprocal_ms={k: 1e3 * v for k, v in best.items()})
    print(json.dumps(out["reciprocal_ms"]))
    write_json(ROOT / "benchmarks" / "results" / "analytic_differentiation.json", out)


if __name__ == "__main__":
    main()
