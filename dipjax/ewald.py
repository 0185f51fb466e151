"""Smooth particle-mesh Ewald (SPME) sums of the far-field dipolophoresis kernel.

For every sphere a it computes u(x_a) = sum_b sum_p K(x_b - x_a + p):ee with K = c_S S + c_T T,
the coefficients set by the Scene's switches (tensors.kernel_coefficients). Hasimoto splitting:

* real space: the screened kernel tensors.real_space_ee over the Scene's neighbour list, r < r_cut;
* reciprocal space: every sphere carries the same unit ee source, so ONE structure factor serves
  S and T, DEP and ICEP. Unit charges are spread with cardinal B-splines onto the mesh, one rfftn,
  one combined influence function -i B(k) |b(k)|^2 (B the Fourier kernel, |b|^2 the B-spline Euler
  factor), three irfftn, and interpolation back with the same splines.

The k = 0 mode is removed (zero mean velocity). Parameters come from tuning.choose_ewald through
the Scene; `retune_for` checks them a posteriori on a configuration (velocity scale, mesh error).
`ewald_sum(..., mesh_dtype=jnp.float32)` runs the mesh in float32 inside a float64 sum (opt-in).
Everything is differentiable in positions, box lengths, field direction and xi.

Fast path for the two bare sums: `periodic_sums_fn(box, n, tol)` returns a cached function of
positions (tuned once, its neighbour list kept); `periodic_sums(positions, box, tol)` calls it.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import neighbors, tensors, tuning
from dipjax.scene import Scene


def bspline_weights(frac, order, xp=jnp):
    """Cardinal B-spline weights M_p(frac + j), j = 0..p-1, for frac in [0, 1); (...,) -> (..., p).

    xp: the array module (jnp inside programs, np for host-side constants).
    """
    w = [xp.ones_like(frac)] + [xp.zeros_like(frac)] * (order - 1)
    for n in range(2, order + 1):
        new = []
        for j in range(order):
            x = frac + j
            left = x * w[j]
            right = (n - x) * w[j - 1] if j > 0 else 0.0
            new.append((left + right) / (n - 1))
        w = new
    return xp.stack(w, axis=-1)


def euler_factor(grid_size: int, order: int) -> np.ndarray:
    """|b(m)|^2 of Essmann et al. (1995) for m = 0..K-1 (float64, host); zero where undefined."""
    m = np.arange(grid_size)
    knots = np.arange(order - 1)
    # M_p at the integers 1..p-1, from the same recursion.
    mp = bspline_weights(np.zeros(()), order, xp=np)[1:]  # M_p(j), j = 1..p-1
    denom = np.abs(np.sum(mp[None, :] * np.exp(2j * np.pi * np.outer(m, knots) / grid_size), axis=1)) ** 2
    return np.where(denom > 1e-14, 1.0 / np.maximum(denom, 1e-300), 0.0)


@functools.lru_cache(maxsize=64)
def _mesh_constants(grid: tuple, order: int):
    """Per-axis Euler factors (rfft layout on the last axis), with odd-kernel Nyquist modes zeroed."""
    factors = []
    for axis, k in enumerate(grid):
        b2 = euler_factor(k, order)
        if k % 2 == 0:
            b2[k // 2] = 0.0  # an odd kernel has no real Nyquist component
        if axis == 2:
            b2 = b2[: k // 2 + 1]
        factors.append(b2)
    return tuple(factors)


def _wave_numbers(grid, box):
    """k-vectors of the rfft layout: three arrays broadcasting to (Kx, Ky, Kz//2+1), box's dtype."""
    m = [np.fft.fftfreq(grid[0], d=1.0 / grid[0]), np.fft.fftfreq(grid[1], d=1.0 / grid[1]),
         np.fft.rfftfreq(grid[2], d=1.0 / grid[2])]
    kx, ky, kz = (2 * np.pi * jnp.asarray(mi, box.dtype) / box[i] for i, mi in enumerate(m))
    return kx[:, None, None], ky[None, :, None], kz[None, None, :]


def influence_function(grid, order, box, xi, field, c_s, c_t, dtype):
    """-i B(k) |b(k)|^2 on the rfft grid, shape (3, Kx, Ky, Kz//2+1) complex."""
    kx, ky, kz = _wave_numbers(grid, box)
    bx, by, bz = (jnp.asarray(b, dtype) for b in _mesh_constants(tuple(grid), order))
    euler = bx[:, None, None] * by[None, :, None] * bz[None, None, :]
    B = tensors.fourier_components(kx, ky, kz, field, xi, c_s, c_t)
    return jnp.stack([jnp.broadcast_to(b * euler, euler.shape) for b in B]) * (-1j)


def _stencil(positions, box, grid, order):
    """Each sphere's B-spline stencil as a p x p x p block: its lowest grid index (N, 3) int32 and the
    per-axis weights (N, 3, p) of grid points start + j, j = 0..p-1."""
    grid_arr = jnp.asarray(grid, jnp.int32)
    u = positions / box * grid_arr.astype(positions.dtype)  # grid coordinates
    base = jnp.floor(u)
    w = bspline_weights(u - base, order)[:, :, ::-1]  # M_p(frac + j) belongs to point base - j
    start = (base.astype(jnp.int32) - (order - 1)) % grid_arr
    return start, w


def _slab_indices(start, grid, order):
    """(N, p, p, 3) indices of the stencil's z-rows: (x, y) wrapped, z the row's first point in a mesh
    padded by p along z (so that every row is one contiguous slice)."""
    n = start.shape[0]
    offsets = jnp.arange(order, dtype=jnp.int32)
    ix = (start[:, 0, None] + offsets) % grid[0]
    iy = (start[:, 1, None] + offsets) % grid[1]
    shape = (n, order, order)
    return jnp.stack([jnp.broadcast_to(ix[:, :, None], shape), jnp.broadcast_to(iy[:, None, :], shape),
                      jnp.broadcast_to(start[:, 2, None, None], shape)], axis=-1)


_SPREAD = jax.lax.ScatterDimensionNumbers(update_window_dims=(3,), inserted_window_dims=(0, 1),
                                          scatter_dims_to_operand_dims=(0, 1, 2))
_GATHER_ROWS = jax.lax.GatherDimensionNumbers(offset_dims=(3, 4), collapsed_slice_dims=(1, 2),
                                              start_index_map=(0, 1, 2, 3))
_GATHER_BLOCKS = jax.lax.GatherDimensionNumbers(offset_dims=(1, 2, 3, 4), collapsed_slice_dims=(),
                                                start_index_map=(0, 1, 2, 3))


def _spread(padded, positions, weight, box, grid, order):
    """Add the spheres' stencils (times weight (N,)) to a z-padded charge mesh (Kx, Ky, Kz + p): one
    scatter of p^2 contiguous rows of p points per sphere (2x faster on CPU than p^3 single points)."""
    start, w = _stencil(positions, box, grid, order)
    w = w * weight[:, None, None]
    rows = w[:, 0, :, None, None] * w[:, 1, None, :, None] * w[:, 2, None, None, :]
    return jax.lax.scatter_add(padded, _slab_indices(start, grid, order), rows, _SPREAD, mode="promise_in_bounds")


def _fold(padded, grid, order):
    """z-padded mesh (Kx, Ky, Kz + p) -> periodic mesh (Kx, Ky, Kz)."""
    return padded[:, :, : grid[2]].at[:, :, :order].add(padded[:, :, grid[2]:])


def _interpolate(fields_padded, positions, box, grid, order, rows):
    """The padded fields (_field_padding) at the spheres, (N, 3), contracted with the z weights first.

    rows: one gather of p^2 z-rows (3, p) a sphere from fields padded along z; else one gather of each
    sphere's whole (3, p, p, p) block from fields padded along every axis. In a whole velocity call
    the rows take 0.90-0.91x the time at N = 1000 (one block of spheres; tol 1e-4 and 1e-6, grids 40
    and 45, p 8), the blocks 0.93-0.96x at N = 1e4 / 1e5 in mesh-cell order (grids 75 / 162, p 6).
    """
    start, w = _stencil(positions, box, grid, order)
    if rows:
        index = _slab_indices(start, grid, order)
        index = jnp.concatenate([jnp.zeros(index.shape[:-1] + (1,), index.dtype), index], axis=-1)
        gathered = jax.lax.gather(fields_padded, index, _GATHER_ROWS, slice_sizes=(3, 1, 1, order),
                                  mode="promise_in_bounds")  # (N, p, p, 3, p)
        along_z = jnp.einsum("nabic,nc->nabi", gathered, w[:, 2])
        return jnp.einsum("nabi,na,nb->ni", along_z, w[:, 0], w[:, 1])
    index = jnp.concatenate([jnp.zeros((start.shape[0], 1), start.dtype), start], axis=-1)
    blocks = jax.lax.gather(fields_padded, index, _GATHER_BLOCKS, slice_sizes=(3, order, order, order),
                            mode="promise_in_bounds")  # (N, 3, p, p, p)
    along_z = jnp.einsum("niabc,nc->niab", blocks, w[:, 2])
    return jnp.einsum("niab,na,nb->ni", along_z, w[:, 0], w[:, 1])


def _field_padding(order, rows):
    """jnp.pad widths of the fields (3, Kx, Ky, Kz) for _interpolate: p along z for rows, else p
    along every axis (periodic copies, so that every row or block is one slice)."""
    return ((0, 0), (0, 0 if rows else order), (0, 0 if rows else order), (0, order))


#: Spheres per block of spreading and interpolation, on CPU and on accelerators: bounds the stencil
#: arrays (N p^3 rows and weights) so that memory stays linear in the mesh, not in N p^3, for N ~ 1e5;
#: on CPU also sized for the cache (benchmarks/blocks.py).
STENCIL_BLOCK_CPU, STENCIL_BLOCK_ACCELERATOR = 1024, 8192


def _stencil_block():
    return neighbors.block_size(STENCIL_BLOCK_CPU, STENCIL_BLOCK_ACCELERATOR)


def _mesh_fields(charge, box, xi, field, grid, order, c_s, c_t, rows):
    """Charge mesh (Kx, Ky, Kz) -> the three velocity fields, padded for _interpolate(..., rows)
    (_field_padding): one rfftn, the combined influence function, three irfftn."""
    spectrum = jnp.fft.rfftn(charge)
    influence = influence_function(grid, order, box, xi, field, c_s, c_t, charge.dtype)
    fields = jnp.fft.irfftn(influence * spectrum[None], s=grid, axes=(1, 2, 3))
    return jnp.pad(fields, _field_padding(order, rows), mode="wrap")


def interpolates_by_rows(n: int) -> bool:
    """Whether reciprocal_velocity interpolates n spheres by z-rows (one block of spheres) or by whole
    stencil blocks (_interpolate)."""
    return n <= _stencil_block()


def reciprocal_velocity(positions, box, xi, field, grid, order, c_s, c_t):
    """Mesh (reciprocal-space) part of the Ewald sum; positions (N, 3) -> (N, 3).

    Up to STENCIL_BLOCK_CPU (on accelerators _ACCELERATOR) spheres spreading and interpolation run
    at once; beyond, block by block (lax.scan / lax.map), the spheres in mesh-cell order (at N = 1e4 /
    1e5 0.93x / 0.85x the time in their own order).
    """
    dtype = positions.dtype
    scale = grid[0] * grid[1] * grid[2] / (box[0] * box[1] * box[2])
    n = positions.shape[0]
    empty = jnp.zeros((grid[0], grid[1], grid[2] + order), dtype)
    if interpolates_by_rows(n):
        charge = _spread(empty, positions, jnp.ones(n, dtype), box, grid, order)
        fields = _mesh_fields(_fold(charge, grid, order), box, xi, field, grid, order, c_s, c_t, rows=True)
        return _interpolate(fields, positions, box, grid, order, rows=True) * scale

    # In mesh-cell order, each block's stencils share cache lines of a mesh that outgrows the caches.
    in_cell_order = mesh_cell_order(positions, box, grid)
    blocks, real = neighbors.padded_blocks(positions[in_cell_order], _stencil_block())  # pads with copies

    def add_block(charge, block):
        x, mask = block
        return _spread(charge, x, mask.astype(dtype), box, grid, order), None

    charge = jax.lax.scan(add_block, empty, (blocks, real))[0]
    fields = _mesh_fields(_fold(charge, grid, order), box, xi, field, grid, order, c_s, c_t, rows=False)
    gathered = jax.lax.map(lambda x: _interpolate(fields, x, box, grid, order, rows=False), blocks)
    return jnp.zeros((n, 3), dtype).at[in_cell_order].set(gathered.reshape(-1, 3)[:n] * scale)


def mesh_cell_order(positions, box, grid):
    """The permutation (N,) of integers that sorts the spheres, positions (N, 3) wrapped into box, by the
    mesh cell holding them (x slowest, as the mesh is laid out)."""
    cell = jnp.floor(positions / box * jnp.asarray(grid, positions.dtype)).astype(jnp.int32)
    cell = jnp.clip(cell, 0, jnp.asarray(grid, jnp.int32) - 1)
    return neighbors.stable_argsort((cell[:, 0] * grid[1] + cell[:, 1]) * grid[2] + cell[:, 2],
                                    grid[0] * grid[1] * grid[2])


def real_space_velocity(positions, idx, box, xi, field, r_cut, c_s, c_t):
    """Real-space part over a Dense neighbour list idx (N, M); positions (N, 3) -> (N, 3), in blocks of
    neighbors.map_row_blocks' rows."""
    def block(rows, rows_idx):
        (Rx, Ry, Rz), valid = neighbors.pair_components(positions, rows_idx, box, rows)
        mask = valid & (Rx * Rx + Ry * Ry + Rz * Rz < r_cut**2)
        # harmless filler where masked, so the kernel and its gradient stay finite
        Rx = jnp.where(mask, Rx, r_cut)
        Ry = jnp.where(mask, Ry, 0.0)
        Rz = jnp.where(mask, Rz, 0.0)
        u = tensors.real_space_components(Rx, Ry, Rz, field, xi, c_s, c_t)
        return jnp.stack([jnp.sum(jnp.where(mask, c, 0.0), axis=1) for c in u], axis=-1)

    return neighbors.map_row_blocks(block, positions, idx)


def ewald_sum(positions, idx, box, xi, field, r_cut, grid, order, c_s, c_t, mesh_dtype=None):
    """sum_b sum_p (c_S S + c_T T)(x_b - x_a + p):ee for every sphere a; positions (N, 3) -> (N, 3).

    idx: Dense neighbour indices (N, M) covering every pair closer than r_cut; box (3,);
    xi splitting parameter; field (3,) unit; grid (3 ints) and order static mesh parameters;
    mesh_dtype: run the mesh part in this dtype, None: the positions'. A float32 mesh in a float64
    sum adds a relative round-off of ~4e-6 (benchmarks/spme_levers.py), so it suits tol >= 1e-4;
    it is opt-in, because it breaks round-off identities (zero mean velocity to 1e-13, bitwise equal
    vmapped and single runs) that float64 scenes otherwise keep.
    """
    wrapped = jnp.mod(positions, box)
    real = real_space_velocity(wrapped, idx, box, xi, field, r_cut, c_s, c_t)
    if mesh_dtype is None or jnp.dtype(mesh_dtype) == positions.dtype:
        recip = reciprocal_velocity(wrapped, box, xi, field, grid, order, c_s, c_t)
    else:
        cast = [jnp.asarray(a).astype(mesh_dtype) for a in (wrapped, box, xi, field)]
        recip = reciprocal_velocity(*cast, grid, order, c_s, c_t).astype(positions.dtype)
    return real + recip


def velocity(positions, idx, scene: Scene):
    """Periodic far-field velocity of every sphere, units eps a E0^2 / eta; positions (N, 3) -> (N, 3).

    idx: the scene's Dense neighbour indices (N, M), from neighbors.neighbor_fn(scene).
    Returns zeros (and computes nothing) when DEP and ICEP are both off.
    """
    if not scene.far_field:
        return jnp.zeros_like(positions)
    c_s, c_t = scene.kernel_coefficients
    return ewald_sum(positions, idx, scene.box, scene.xi, scene.field, scene.r_cut, scene.grid, scene.order,
                     c_s, c_t, jnp.float32 if scene.mesh_dtype == "float32" else None)


#: Neighbour-list skin of periodic_sums_fn: positions may move this much / 2 between calls
#: before the list is rebuilt.
SUMS_SKIN = 0.5


def periodic_sums(positions, box, tol=1e-6):
    """The two periodic sums of the paper's appendix, field along z, by SPME.

    positions (N, 3) and box (3,) in sphere radii; tol the relative RMS error of each sum.
    Returns (u_s, u_t), each (N, 3): u_s = sum_b sum_p S(x_b - x_a + p):zz and the same with T.
    A convenience wrapper of `periodic_sums_fn(box, N, tol)`, which is cached: repeated calls with
    the same box, N, tol and dtype reuse its tuned parameters, neighbour list and compiled program.
    """
    positions = jnp.asarray(positions)
    box_np = np.asarray(box, dtype=float).reshape(-1)
    if positions.ndim != 2 or positions.shape[1] != 3 or positions.shape[0] < 1:
        raise ValueError(f"positions has shape {positions.shape}: an (N, 3) array with N >= 1 is required")
    if box_np.shape != (3,):
        raise ValueError(f"box={box!r}: three finite positive box lengths are required")
    return periodic_sums_fn(tuple(box_np), positions.shape[0], float(tol), str(positions.dtype))(positions)


@functools.lru_cache(maxsize=16)
def periodic_sums_fn(box, n, tol=1e-6, dtype="float64"):
    """The fast path of `periodic_sums`: a function positions (n, 3) -> (u_s, u_t).

    box: (Lx, Ly, Lz); n: spheres; tol: relative RMS error of each sum; dtype: of the positions.
    Parameters are tuned once (host side, tuning.choose_ewald, per sum); the returned function keeps
    one neighbour list (skin SUMS_SKIN, reallocated only when it overflows) and runs list update and
    both sums in one jitted program. Cached per (box, n, tol, dtype). Its `choices` attribute holds the
    tuned tuning.EwaldChoice of each sum.
    """
    box_np = np.asarray(box, dtype=float).reshape(-1)
    if box_np.shape != (3,) or not np.all(np.isfinite(box_np)) or np.any(box_np <= 0):
        raise ValueError(f"box={box!r}: three finite positive box lengths are required")
    if not (1e-12 <= float(tol) <= 1e-1):
        raise ValueError(f"tol={tol!r}: the tolerance must lie in [1e-12, 1e-1]")
    kernels = ((1.0, 0.0), (0.0, 1.0))
    choices = [tuning.choose_ewald(int(n), tuple(box_np), float(tol), c_s, c_t, 0.0, SUMS_SKIN) for c_s, c_t in kernels]
    cutoff = max(c.r_cut for c in choices) + SUMS_SKIN
    builder = neighbors._neighbor_fn(tuple(box_np), cutoff, SUMS_SKIN, neighbors.ROW_CAPACITY_MULTIPLIER)
    box_j = jnp.asarray(box_np, dtype)
    field = jnp.asarray([0.0, 0.0, 1.0], dtype)

    @jax.jit
    def evaluate(positions, nbrs):
        wrapped = jnp.mod(positions, box_j)
        nbrs = nbrs.update(wrapped)
        sums = tuple(ewald_sum(wrapped, nbrs.idx, box_j, jnp.asarray(c.xi, dtype), field, c.r_cut, c.grid, c.order,
                               c_s, c_t) for c, (c_s, c_t) in zip(choices, kernels))
        return sums, nbrs

    state = {}

    def sums(positions):
        positions = jnp.asarray(positions, dtype)
        if positions.shape != (n, 3):
            raise ValueError(f"positions has shape {positions.shape}: this function takes ({n}, 3)")
        if not np.all(np.isfinite(np.asarray(positions))):
            raise ValueError("positions contain NaN or Inf: every coordinate must be finite")
        if "nbrs" not in state:
            state["nbrs"] = builder.allocate(jnp.mod(positions, box_j))
        out, nbrs = evaluate(positions, state["nbrs"])
        if nbrs.did_buffer_overflow:
            state["nbrs"] = builder.allocate(jnp.mod(positions, box_j))
            out, nbrs = evaluate(positions, state["nbrs"])
        state["nbrs"] = nbrs
        return out

    sums.choices = tuple(choices)  # the tuned parameters of (u_s, u_t)
    return sums


#: A posteriori mesh check: the reference mesh is this much finer per axis, at spline order 8 (its
#: own error is orders of magnitude below the tuned mesh's, so the difference measures the latter).
CHECK_REFINEMENT = 1.5
#: Rounds of measure-and-retune in retune_for: a correction measured at one cutoff or grid need not
#: hold at the next (on a lattice the real-space error jumps at its neighbour shells).
RETUNE_ROUNDS = 3
#: Measured errors below this fraction of tol leave the estimates uncorrected.
NEGLIGIBLE = 1e-3


def retune_for(positions, scene: Scene) -> Scene:
    """A posteriori check of the tuned parameters on a configuration, and a retune where it fails.

    The tuner's estimates assume a random hard-sphere suspension: its RMS velocity turns the relative
    `scene.tol` into an absolute error budget, and the error estimates integrate over a uniform
    density. Ordered or confined configurations (a slightly perturbed lattice, spheres between walls)
    move far slower, because the sums nearly cancel; on a lattice the real-space error sits in the
    neighbour shells just beyond r_cut, and coarse meshes can err more than estimated. This evaluates
    the velocities at positions (N, 3) once, once with a finer mesh and once with the largest
    real-space cutoff the box admits; where the error predicted at the measured RMS velocity, with
    the measured mesh and real-space errors, exceeds tol, it retunes with the measured values and
    checks again, up to RETUNE_ROUNDS times, and returns the first retuned scene that passes, else the
    last (also where the corrected estimates fit no parameters in the box); its predicted_error is
    the one predicted from the measured values, > tol only if none passed. A scene that passes at
    once is returned unchanged. A retuned scene may have a larger
    list cutoff: rebuild the neighbour list.
    """
    if not scene.far_field:
        return scene
    c_s, c_t = scene.kernel_coefficients
    box = tuple(float(b) for b in np.asarray(scene.box))
    x = jnp.asarray(positions, scene.real_dtype)
    assumed = tuning.assumed_velocity_rms(scene.n, box, c_s, c_t)
    mesh_factor = real_factor = 1.0
    current = scene
    for retunes in range(RETUNE_ROUNDS + 1):
        measured, mesh_measured, real_measured = _measured_errors(x, current)
        scale = min(measured, assumed)
        estimate = tuning.evaluate_choice(current.n, box, float(current.xi), current.r_cut, current.grid,
                                          current.order, c_s, c_t, velocity_rms=scale)
        # estimates carry tuning.SAFETY; compare the measured errors with the bare estimates, where
        # they matter (a difference far below tol may be round-off, against an estimate near zero)
        if mesh_measured > NEGLIGIBLE * scene.tol:
            mesh_factor = max(mesh_factor, mesh_measured * tuning.SAFETY / max(estimate.mesh_error, 1e-300))
        if real_measured is not None and real_measured > NEGLIGIBLE * scene.tol:
            real_factor = max(real_factor, real_measured * tuning.SAFETY / max(estimate.real_error, 1e-300))
        predicted = _error_at(current, measured, mesh_factor, real_factor)
        if predicted <= scene.tol or retunes == RETUNE_ROUNDS:
            return current if current is scene else current.replace(predicted_error=predicted)
        try:
            choice = tuning.choose_ewald(scene.n, box, scene.tol, c_s, c_t, scene.short_range_cutoff, scene.skin,
                                         None, scene.walls, scale, mesh_factor, real_factor)
        except ValueError:  # the corrected estimates fit no parameters in this box: keep the best so far
            return current.replace(predicted_error=predicted)
        current = scene.replace(xi=jnp.asarray(choice.xi, scene.real_dtype), r_cut=choice.r_cut, grid=choice.grid,
                                order=choice.order, predicted_error=choice.predicted_error)


def _measured_errors(x, scene: Scene):
    """(RMS velocity, mesh error, real-space error) of the scene at positions x (N, 3), the errors
    relative to that RMS: against a finer mesh (CHECK_REFINEMENT, order 8) and against the largest
    real-space cutoff the box admits (None where that is not 5 % beyond r_cut)."""
    idx = neighbors.neighbor_fn(scene).allocate(x).idx
    u = np.asarray(jit_velocity(x, idx, scene))
    measured = float(np.sqrt(np.mean(np.sum(u**2, axis=1))))

    def relative_rms(v):
        return float(np.sqrt(np.mean(np.sum((u - v) ** 2, axis=1)))) / measured

    fine_grid = tuple(tuning.fft_size(math.ceil(CHECK_REFINEMENT * k)) for k in scene.grid)
    mesh = relative_rms(np.asarray(jit_velocity(x, idx, scene.replace(grid=fine_grid, order=8))))
    box = np.asarray(scene.box)
    periodic = box[:2] if scene.walls else box
    # minimum image: the cutoff within half of every length, the list's within half of every periodic one
    largest = min(float(np.min(box)) / 2.0, float(np.min(periodic)) / 2.0 - scene.skin) * (1.0 - 1e-9)
    if largest < 1.05 * scene.r_cut:
        return measured, mesh, None
    wide = scene.replace(r_cut=largest)
    real = relative_rms(np.asarray(jit_velocity(x, neighbors.neighbor_fn(wide).allocate(x).idx, wide)))
    return measured, mesh, real


def _error_at(scene: Scene, velocity_rms: float, mesh_factor: float = 1.0, real_factor: float = 1.0) -> float:
    """The scene's predicted relative error when the far-field velocities have this RMS."""
    box = tuple(float(b) for b in np.asarray(scene.box))
    return tuning.evaluate_choice(scene.n, box, float(scene.xi), scene.r_cut, scene.grid, scene.order,
                                  *scene.kernel_coefficients, velocity_rms=velocity_rms,
                                  mesh_factor=mesh_factor, real_factor=real_factor).predicted_error


def checked_for_run(positions, scene: Scene, idx) -> tuple[Scene, str | None]:
    """The start-of-run check (dipjax.simulate): (scene, None) when the tuned parameters meet tol on
    these positions (N, 3), else (the `retune_for` scene, a one-line note saying why and what changed).

    One far-field evaluation over the run's own list idx (N, M) measures the RMS velocity; only when
    the error predicted at it exceeds tol by more than the estimates' safety factor does `retune_for`
    (its own list and two evaluations) run.
    """
    if not scene.far_field:
        return scene, None
    x = jnp.asarray(positions, scene.real_dtype)
    u = np.asarray(jit_velocity(x, idx, scene))
    measured = float(np.sqrt(np.mean(np.sum(u**2, axis=1))))
    at_measured = _error_at(scene, measured)
    # The estimates carry tuning.SAFETY (measured errors stay below them by about that): act only when
    # even the bare estimate at the measured RMS exceeds tol, not on a small random sample's spread.
    if at_measured <= tuning.SAFETY * scene.tol:
        return scene, None
    new = retune_for(x, scene)
    if new is scene:
        return scene, None
    assumed = tuning.assumed_velocity_rms(scene.n, tuple(float(b) for b in np.asarray(scene.box)),
                                          *scene.kernel_coefficients)
    return new, (f"Ewald parameters retuned for this configuration: its far-field velocities (RMS {measured:.3g}, "
                 f"{measured / assumed:.2f} of a random suspension's) would give an error of {at_measured:.1e} "
                 f"> tol {scene.tol:g}; now xi {float(new.xi):.4f}, r_cut {new.r_cut:.3f}, grid {new.grid}, "
                 f"order {new.order} (predicted {new.predicted_error:.1e})")


#: `velocity`, compiled (host calls: the run-start check, retune_for, the driver's last frame).
jit_velocity = jax.jit(velocity)
