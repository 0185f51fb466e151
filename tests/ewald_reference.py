"""Independent float64 NumPy Ewald sums for the tests: explicit structure-factor Fourier sums over
wave vectors (no mesh) plus a real-space sum over all images, and brute-force image sums.

Written from the Ewald formula in PHYSICS-NOTES.md, sharing no code with dipjax.ewald:
    u(x_a) = sum_{b, p, r < r_c} A(x_b - x_a + p) - (1/V) sum_{0 < |k| < k_max} B(k) Im[rho(k) e^{-i k.x_a}]
"""
import math

import numpy as np
from scipy.special import erfc

C = 2.0 / math.sqrt(math.pi)


def real_kernel(R, e, xi, c_s, c_t):
    r2 = np.sum(R * R, axis=-1, keepdims=True)
    r = np.sqrt(r2)
    Z = np.sum(R * e, axis=-1, keepdims=True)
    E = erfc(xi * r)
    G = np.exp(-(xi**2) * r2)
    b = 3 * E / r**5 + 3 * C * xi * G / r**4 + 2 * C * xi**3 * G / r2
    bp = -15 * E / r**7 - 15 * C * xi * G / r**6 - 10 * C * xi**3 * G / r**4 - 4 * C * xi**5 * G / r2
    a_s = R * (E / r**3 + C * xi * G / r2) - R * Z**2 * b + e * Z * (2 * C * xi**3 * G)
    a_t = -2 * b * (2 * e * Z + R) - 2 * bp * R * Z**2
    return c_s * a_s + c_t * a_t


def bare_kernel(R, e, c_s, c_t):
    r2 = np.sum(R * R, axis=-1, keepdims=True)
    Z = np.sum(R * e, axis=-1, keepdims=True)
    s = R * (r2 - 3 * Z**2) / r2**2.5
    t = -6 * (2 * e * Z + R) / r2**2.5 + 30 * R * Z**2 / r2**3.5
    return c_s * s + c_t * t


def _images(box, reach):
    n = [int(math.ceil(reach / L)) for L in box]
    grid = np.stack(np.meshgrid(*[np.arange(-m, m + 1) for m in n], indexing="ij"), -1).reshape(-1, 3)
    return grid * np.asarray(box)


def ewald_reference(x, box, e=(0.0, 0.0, 1.0), c_s=1.0, c_t=0.0, xi=None, s=6.5):
    """Structure-factor Ewald sum; s sets both truncations: r_c = s / xi, k_max = 2 s xi."""
    x = np.asarray(x, float)
    box = np.asarray(box, float)
    e = np.asarray(e, float)
    e = e / np.linalg.norm(e)
    V = float(np.prod(box))
    if xi is None:
        xi = math.sqrt(math.pi) * (x.shape[0] / V**2) ** (1.0 / 6.0)
    r_c, k_max = s / xi, 2 * s * xi
    u = np.zeros_like(x)
    images = _images(box, r_c)
    for a in range(x.shape[0]):
        R = (x - x[a])[:, None, :] + images[None, :, :]
        R = R.reshape(-1, 3)
        r = np.linalg.norm(R, axis=1)
        keep = (r > 1e-12) & (r < r_c)
        u[a] += real_kernel(R[keep], e, xi, c_s, c_t).sum(axis=0)
    nk = [int(math.floor(k_max * L / (2 * math.pi))) for L in box]
    ms = np.stack(np.meshgrid(*[np.arange(-m, m + 1) for m in nk], indexing="ij"), -1).reshape(-1, 3)
    k = 2 * math.pi * ms / box
    k2 = np.sum(k * k, axis=1)
    k = k[(k2 > 0) & (k2 < k_max**2)]
    for chunk in np.array_split(k, max(1, k.shape[0] // 2000)):
        kk2 = np.sum(chunk**2, axis=1, keepdims=True)
        kz = chunk @ e
        x_ = kk2 / (4 * xi**2)
        pref = 8 * math.pi * np.exp(-x_) / kk2
        B = pref * (c_s * kz[:, None] * (e - chunk * kz[:, None] / kk2) * (1 + x_) + c_t * chunk * kz[:, None] ** 2)
        phase = x @ chunk.T  # (N, K)
        rho = np.exp(1j * phase).sum(axis=0)  # (K,)
        im = np.imag(rho[None, :] * np.exp(-1j * phase))  # (N, K)
        u -= im @ B / V
    return u


def brute_force_images(x, box, e=(0.0, 0.0, 1.0), c_s=0.0, c_t=1.0, radius=10.0):
    """Direct sum over whole periodic cells within a sphere of `radius` cell-lengths (cube boxes)."""
    x = np.asarray(x, float)
    box = np.asarray(box, float)
    e = np.asarray(e, float)
    m = int(radius)
    cells = np.stack(np.meshgrid(*[np.arange(-m, m + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    cells = cells[np.sum(cells**2, axis=1) <= radius**2] * box
    u = np.zeros_like(x)
    for a in range(x.shape[0]):
        R = ((x - x[a])[:, None, :] + cells[None, :, :]).reshape(-1, 3)
        r = np.linalg.norm(R, axis=1)
        u[a] = bare_kernel(R[r > 1e-12], e, c_s, c_t).sum(axis=0)
    return u


# ---------- ordered and unusual configurations ----------
def perturbed_fcc(cells=6, length=20.0, displacement=0.05, seed=0):
    """fcc lattice of 4 cells^3 spheres in a cube of side length, each moved by N(0, displacement^2)
    per coordinate."""
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    grid = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = ((grid[:, None, :] + basis[None]) * (length / cells)).reshape(-1, 3)
    x = x + displacement * np.random.default_rng(seed).normal(size=x.shape)
    return np.mod(x, length), (length,) * 3, False


def walls_box(chi, n=200, phi=0.1, seed=1):
    """n spheres at volume fraction phi between walls at z = 0 and 2 / chi (periodic in x, y)."""
    lz = 2.0 / chi
    lx = math.sqrt(n * 4 / 3 * math.pi / phi / lz)
    box = (lx, lx, lz)
    from dipjax import packing  # configurations only; the sums above share nothing with dipjax

    return packing.random_packing(n, box, walls=True, seed=seed), box, True


def periodic_box(box, phi, seed=1):
    """A random hard-sphere packing at volume fraction phi in a periodic box."""
    n = int(round(phi * np.prod(box) / (4 / 3 * math.pi)))
    from dipjax import packing

    return packing.random_packing(n, box, seed=seed), tuple(box), False


#: Ordered and unusual configurations for the accuracy contract: name -> () -> (x, box, walls).
UNUSUAL_CASES = {
    "fcc_perturbed": lambda: perturbed_fcc(),
    "walls_chi0.25": lambda: walls_box(0.25),
    "walls_chi0.5": lambda: walls_box(0.5),
    "dilute_phi0.01": lambda: periodic_box((40.0, 40.0, 40.0), 0.01),
    "aspect4": lambda: periodic_box((12.0, 12.0, 48.0), 0.3),
}
