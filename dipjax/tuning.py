"""Ewald parameters from a tolerance: a priori error estimates and a cost model.

All estimates are root-mean-square velocity errors for uncorrelated particle positions at number
density n (Kolafa-Perram style), divided by the RMS velocity of a hard-sphere suspension with the
same kernel, so they are *relative* RMS errors, the quantity the tests check against a reference.

* Real-space truncation at r_c:  err^2 = n * int_{r > r_c} |A(r)|^2 d^3r
* Fourier truncation at the mesh Nyquist cube and B-spline aliasing inside it:
      err^2 = n / (2 pi)^3 * int |B(k)|^2 w(k) d^3k,
  w = 1 outside the cube, and inside it w = 2 sum_d sum_{j != 0} (theta_d / (theta_d + 2 pi j))^(2p),
  theta_d = k_d h_d, the aliasing of an order-p cardinal B-spline, counted once for spreading and
  once for interpolation.
* Velocity scale: U^2 = n * int_{r > 2} |K(r)|^2 d^3r with K the bare kernel.

These are host-side NumPy computations (they run once, when a Scene is built).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
from scipy.special import erfc

#: Spline orders the mesh supports.
SPLINE_ORDERS = (4, 5, 6, 7, 8)
#: Estimates are multiplied by this before they are compared with the tolerance; the tests show the
#: achieved error stays below the tolerance with this margin.
SAFETY = 1.5

#: Hard-sphere velocity scale: RMS far-field velocity of equilibrium/jammed hard-sphere packings
#: divided by the uncorrelated estimate `velocity_scale`, at these volume fractions (lowest of three
#: seeds, N = 600; benchmarks/velocity_scale.py regenerates it, tests/test_tuning.py re-measures one
#: point). Correlations suppress the long-wavelength density modes that dominate the sums, so the
#: uncorrelated scale overstates the velocity by up to ~10x near close packing; relative errors must be
#: measured against the real one.
HS_PHI = (0.01, 0.05, 0.15, 0.3, 0.45, 0.55, 0.64)
HS_FACTOR = {
    "mixed": (0.886, 0.727, 0.532, 0.310, 0.229, 0.106, 0.088),  # S and T together (ICEP, ICEP + DEP)
    "T": (0.974, 0.966, 0.935, 0.883, 0.758, 0.536, 0.538),      # T alone (DEP)
    "S": (0.899, 0.788, 0.622, 0.428, 0.317, 0.184, 0.163),      # S alone
}


def hard_sphere_factor(phi, c_s, c_t):
    """HS_FACTOR for the kernel c_S S + c_T T, interpolated in phi (held beyond the table's ends)."""
    kind = "T" if c_s == 0 else ("S" if c_t == 0 else "mixed")
    return float(np.interp(phi, HS_PHI, HS_FACTOR[kind]))
_C = 2.0 / math.sqrt(math.pi)


@dataclasses.dataclass(frozen=True)
class EwaldChoice:
    """Ewald parameters and their predicted relative RMS errors (lengths in sphere radii)."""

    xi: float
    r_cut: float
    grid: tuple[int, int, int]
    order: int
    real_error: float
    mesh_error: float
    predicted_error: float
    cost: float


def _real_kernel_sq(r, mu, xi, c_s, c_t):
    """|A(R)|^2 for e = z, R = r (sin t, 0, cos t), mu = cos t (NumPy, broadcasting)."""
    s = np.sqrt(1.0 - mu**2)
    R = np.stack(np.broadcast_arrays(r * s, 0.0 * r * s, r * mu), axis=-1)
    r2 = r**2
    Z = r * mu
    E = erfc(xi * r)
    G = _C * np.exp(-(xi**2) * r2)
    b = 3 * E / r**5 + 3 * xi * G / r**4 + 2 * xi**3 * G / r2
    bp = -15 * E / r**7 - 15 * xi * G / r**6 - 10 * xi**3 * G / r**4 - 4 * xi**5 * G / r2
    ez = np.array([0.0, 0.0, 1.0])
    a_s = R * (E / r**3 + xi * G / r2)[..., None] - R * (Z**2 * b)[..., None] + ez * (Z * 2 * xi**3 * G)[..., None]
    a_t = -2 * b[..., None] * (2 * ez * Z[..., None] + R) - 2 * (bp * Z**2)[..., None] * R
    return np.sum((c_s * a_s + c_t * a_t) ** 2, axis=-1)


def _fourier_kernel_sq(kx, ky, kz, xi, c_s, c_t):
    """|B(k)|^2 for e = z (NumPy, broadcasting; k != 0)."""
    k2 = kx**2 + ky**2 + kz**2
    x = k2 / (4 * xi**2)
    pref = 8 * np.pi * np.exp(-x) / k2
    bs = c_s * (1 + x)
    comp = [pref * kz * (-ki * kz / k2 * bs + c_t * ki * kz) for ki in (kx, ky)]
    comp_z = pref * kz * ((1 - kz**2 / k2) * bs + c_t * kz**2)
    return comp[0] ** 2 + comp[1] ** 2 + comp_z**2


_GL_MU = np.polynomial.legendre.leggauss(24)
_GL_R = np.polynomial.legendre.leggauss(96)
_GL_K = np.polynomial.legendre.leggauss(24)


def _radial_integral(f, lo, hi):
    """int_lo^hi dr int_-1^1 dmu 2 pi r^2 f(r, mu) by Gauss-Legendre."""
    x, w = _GL_R
    r = 0.5 * (hi - lo) * (x + 1) + lo
    wr = 0.5 * (hi - lo) * w
    mu, wmu = _GL_MU
    vals = f(r[:, None], mu[None, :])
    return float(2 * np.pi * np.sum(wr[:, None] * wmu[None, :] * r[:, None] ** 2 * vals))


def velocity_scale(n_density, c_s, c_t):
    """RMS velocity of hard spheres at number density n with the bare kernel c_S S + c_T T."""
    f = lambda r, mu: _real_kernel_sq(r, mu, 0.0, c_s, c_t)  # noqa: E731
    total = sum(_radial_integral(f, lo, hi) for lo, hi in ((2.0, 4.0), (4.0, 16.0), (16.0, 256.0)))
    total += 8 * np.pi / 5 * c_s**2 / 256.0  # S tail beyond 256: (8 pi / 5) / r_max
    return math.sqrt(n_density * total)


def real_space_error(xi, r_cut, n_density, c_s, c_t):
    """Absolute RMS velocity error of truncating the real-space sum at r_cut (no pair of hard spheres
    is closer than 2, so a cutoff below 2 omits nothing more than one at 2)."""
    f = lambda r, mu: _real_kernel_sq(r, mu, xi, c_s, c_t)  # noqa: E731
    lo = max(r_cut, 2.0)
    return math.sqrt(max(n_density * _radial_integral(f, lo, lo + 10.0 / xi), 0.0))


def _alias_weight(theta, order):
    """2 * sum_{j != 0} (theta / (theta + 2 pi j))^(2p), per dimension."""
    js = np.array([-3, -2, -1, 1, 2, 3], dtype=float)
    t = theta[..., None]
    return 2.0 * np.sum((t / (t + 2 * np.pi * js)) ** (2 * order), axis=-1)


def mesh_error(xi, spacing, order, n_density, c_s, c_t):
    """Absolute RMS velocity error of the mesh: Fourier truncation plus B-spline aliasing.

    spacing: grid spacings (h_x, h_y, h_z). The integrand is even in each k_d, so the positive
    octant is integrated, split at the Nyquist wave number pi / h_d.
    """
    k_far = 16.0 * xi
    x, w = _GL_K
    nodes, weights, inside = [], [], []
    for h in spacing:
        k_nyq = math.pi / h
        segs = [(0.0, k_nyq, True)]
        if k_far > k_nyq:
            segs.append((k_nyq, k_far, False))
        kk = np.concatenate([0.5 * (b - a) * (x + 1) + a for a, b, _ in segs])
        ww = np.concatenate([0.5 * (b - a) * w for a, b, _ in segs])
        ii = np.concatenate([np.full(x.shape, flag) for _, _, flag in segs])
        nodes.append(kk), weights.append(ww), inside.append(ii)
    kx, ky, kz = np.meshgrid(*nodes, indexing="ij")
    wgt = weights[0][:, None, None] * weights[1][None, :, None] * weights[2][None, None, :]
    inn = inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :]
    a = [_alias_weight(kd * h, order) for kd, h in zip(nodes, spacing)]  # 1-D per dimension
    alias = a[0][:, None, None] + a[1][None, :, None] + a[2][None, None, :]
    w_k = np.where(inn, alias, 1.0)
    b2 = _fourier_kernel_sq(kx, ky, kz, xi, c_s, c_t)
    integral = 8.0 * np.sum(wgt * b2 * w_k)
    return math.sqrt(max(n_density * integral / (2 * np.pi) ** 3, 0.0))


def fft_size(n: int) -> int:
    """Smallest integer >= n whose prime factors are 2, 3 and 5 (fast FFT sizes), at least 8."""
    m = max(int(n), 8)
    while True:
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


#: Cost model, measured on the reference 2-core CPU (float64, jit; benchmarks/calibrate_costs.py):
#: ns per pair within the list cutoff (kernel evaluation, padding included); ns per stencil row of p
#: points (weights, spreading and the three-component gather: one cache line or two, so a row costs
#: about the same at p = 6 and 8); ns per mesh point (influence function, one rfftn and three
#: irfftn). The last two are at a mesh of MESH_REFERENCE_POINTS and grow as powers of the mesh size:
#: its fields outgrow the caches (a stencil row costs 4x more on a 270^3 mesh than on a 40^3 one).
#: A refit after the cache-sized pair blocks measured 12 ns a pair (30.6 / 24.5 ns, exponents 0.19 /
#: 0.045); its choices took 1.05x (N = 1e5) and 1.03x (1e3) the time of these constants' beside them
#: (it underprices the largest meshes, which the dearer pair offsets), so these stay.
COST_PAIR_NS, COST_STENCIL_ROW_NS, COST_GRID_NS = 21.0, 37.0, 26.0
STENCIL_SIZE_EXPONENT, GRID_SIZE_EXPONENT = 0.31, 0.15
MESH_REFERENCE_POINTS = 1e5
#: The splitting parameters xi (1/length) the tuner tries.
XI_CANDIDATES = np.geomspace(0.15, 6.0, 30)


def cost_model(n, n_density, list_cutoff, grid, order):
    """Predicted time of one velocity evaluation, in ns."""
    pairs = n * n_density * 4.0 / 3.0 * math.pi * list_cutoff**3
    points = grid[0] * grid[1] * grid[2]
    size = points / MESH_REFERENCE_POINTS
    return (COST_PAIR_NS * pairs + COST_STENCIL_ROW_NS * n * order**2 * size**STENCIL_SIZE_EXPONENT
            + COST_GRID_NS * points * size**GRID_SIZE_EXPONENT)


def _smallest_r_cut(xi, budget, n_density, c_s, c_t):
    if real_space_error(xi, 2.0, n_density, c_s, c_t) <= budget:
        return 2.0  # contact distance: the real-space sum is empty (up to touching pairs)
    lo, hi = 2.0, 4.0 / xi
    while real_space_error(xi, hi, n_density, c_s, c_t) > budget:
        hi *= 1.5
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if real_space_error(xi, mid, n_density, c_s, c_t) > budget:
            lo = mid
        else:
            hi = mid
    return hi


_FFT_SIZES = sorted({fft_size(m) for m in range(8, 1025)})


def _coarsest_grid(xi, box, order, budget, n_density, c_s, c_t):
    """Smallest FFT-friendly grid (similar spacing along every axis) whose mesh error is within budget."""
    l_max = max(box)

    def grid_for(k_long):
        h = l_max / k_long
        return tuple(max(fft_size(math.ceil(L / h - 1e-9)), order) for L in box)

    def ok(k_long):
        g = grid_for(k_long)
        return mesh_error(xi, [L / k for L, k in zip(box, g)], order, n_density, c_s, c_t) <= budget

    lo, hi = 0, len(_FFT_SIZES) - 1
    if not ok(_FFT_SIZES[hi]):
        return None
    while lo < hi:
        mid = (lo + hi) // 2
        if ok(_FFT_SIZES[mid]):
            hi = mid
        else:
            lo = mid + 1
    return grid_for(_FFT_SIZES[lo])


@functools.lru_cache(maxsize=256)
def choose_ewald(n, box, tol, c_s, c_t, min_list_cutoff=0.0, skin=0.0, order=None, walls=False,
                 velocity_rms=None, mesh_factor=1.0, real_factor=1.0):
    """Cheapest (xi, r_cut, grid, order) predicted to reach relative RMS error `tol`.

    n: particles; box: (Lx, Ly, Lz) tuple; (c_s, c_t): kernel coefficients; min_list_cutoff: the
    neighbour-list cutoff that other short-range physics needs anyway (so a real-space cutoff
    below it costs nothing extra); order: fix the spline order, else it is chosen too; walls: z is
    not periodic for short-range physics, so only the Ewald real-space cutoff (not the list cutoff)
    must fit within half of Lz; velocity_rms: the RMS velocity the relative error refers to (a
    measured one, see ewald.retune_for), else the hard-sphere estimate `assumed_velocity_rms`;
    mesh_factor, real_factor: multiply the mesh and real-space estimates (measured corrections, see
    ewald.retune_for).
    """
    volume = box[0] * box[1] * box[2]
    n_density = n / volume
    scale = _scale(n_density, c_s, c_t) if velocity_rms is None else float(velocity_rms)
    budget = tol * scale / (SAFETY * math.sqrt(2.0))
    orders = (order,) if order is not None else (4, 6, 8)
    list_room = min(box[:2]) if walls else min(box)
    best = None
    for xi in XI_CANDIDATES:
        r_cut = _smallest_r_cut(xi, budget / real_factor, n_density, c_s, c_t)
        list_cut = max(r_cut, min_list_cutoff) + skin
        # minimum image: the real-space sum needs r_cut within half of every box length, the list
        # (short-range physics) its cutoff within half of every periodic length
        if 2 * r_cut > min(box) or 2 * list_cut > list_room:
            continue
        for p in orders:
            grid = _coarsest_grid(xi, box, p, budget / mesh_factor, n_density, c_s, c_t)
            if grid is None:
                continue
            cost = cost_model(n, n_density, list_cut, grid, p)
            if best is None or cost < best[0]:
                best = (cost, float(xi), r_cut, grid, p)
    if best is None:
        raise ValueError(f"no Ewald parameters reach tol={tol:g} in box {box}: the box is too small for the "
                         "real-space cutoff this tolerance needs; use a larger box or a looser tolerance")
    cost, xi, r_cut, grid, p = best
    return evaluate_choice(n, box, xi, r_cut, grid, p, c_s, c_t, cost=cost, velocity_rms=velocity_rms,
                           mesh_factor=mesh_factor, real_factor=real_factor)


def _scale(n_density, c_s, c_t):
    """Velocity scale of a hard-sphere suspension at number density n (relative errors divide by it)."""
    phi = n_density * 4.0 / 3.0 * math.pi
    return velocity_scale(n_density, c_s, c_t) * hard_sphere_factor(phi, c_s, c_t)


def assumed_velocity_rms(n, box, c_s, c_t):
    """RMS velocity (per sphere, |u|) the tuner assumes for n hard spheres in box: relative errors
    refer to it unless a measured one is given."""
    return _scale(n / (box[0] * box[1] * box[2]), c_s, c_t)


def evaluate_choice(n, box, xi, r_cut, grid, order, c_s, c_t, cost=float("nan"), velocity_rms=None,
                    mesh_factor=1.0, real_factor=1.0):
    """Predicted errors of given Ewald parameters, as an EwaldChoice (velocity_rms and the factors as
    in choose_ewald)."""
    n_density = n / (box[0] * box[1] * box[2])
    scale = _scale(n_density, c_s, c_t) if velocity_rms is None else float(velocity_rms)
    real = real_space_error(xi, r_cut, n_density, c_s, c_t) / scale * SAFETY * real_factor
    mesh = mesh_error(xi, [L / k for L, k in zip(box, grid)], order, n_density, c_s, c_t) / scale * SAFETY
    mesh *= mesh_factor
    return EwaldChoice(xi=float(xi), r_cut=float(r_cut), grid=tuple(int(g) for g in grid), order=int(order),
                       real_error=real, mesh_error=mesh, predicted_error=math.hypot(real, mesh), cost=cost)
