"""Far-field pair tensors of dipolophoresis (paper eqs. 3-6), contracted with the field direction.

Conventions: R = x_b - x_a is the separation from the target sphere a to the source sphere b,
e is the unit field direction, Z = R.e, r = |R|. Every function is pure, works on a single
separation of shape (..., 3) and broadcasts over leading axes.

    S_ijk = d_k G_ij          (Stokes dipole, G the Oseen tensor delta/r + RR/r^3)
    T_ijk = Laplacian S_ijk = -2 d_i d_j d_k (1/r)   (potential quadrupole)

Contracted with ee:
    S_i:ee = R_i (r^2 - 3 Z^2) / r^5
    T_i:ee = -6 (2 e_i Z + R_i) / r^5 + 30 R_i Z^2 / r^7

Far-field mobilities (velocity of a due to b, units eps a E0^2 / eta):
    M_FF^DEP  = T / 12
    M_FF^ICEP = -(9/8) S - (11/24) T
"""
import jax.numpy as jnp
from jax.scipy.special import erfc

#: Coefficients (c_S, c_T) of S and T in each mechanism's far-field mobility.
DEP_COEFFS = (0.0, 1.0 / 12.0)
ICEP_COEFFS = (-9.0 / 8.0, -11.0 / 24.0)


def kernel_coefficients(dep: bool, icep: bool) -> tuple[float, float]:
    """(c_S, c_T) of the combined far-field kernel c_S S + c_T T for the mechanisms switched on."""
    c_s = (DEP_COEFFS[0] if dep else 0.0) + (ICEP_COEFFS[0] if icep else 0.0)
    c_t = (DEP_COEFFS[1] if dep else 0.0) + (ICEP_COEFFS[1] if icep else 0.0)
    return c_s, c_t


def oseen(R):
    """Oseen tensor G_ij = delta_ij / r + R_i R_j / r^3; R shape (..., 3) -> (..., 3, 3)."""
    r = jnp.linalg.norm(R, axis=-1)[..., None, None]
    return jnp.eye(3) / r + R[..., :, None] * R[..., None, :] / r**3


def stokes_dipole(R):
    """Full S_ijk (paper eq. 5); R shape (..., 3) -> (..., 3, 3, 3)."""
    r = jnp.linalg.norm(R, axis=-1)[..., None, None, None]
    d = jnp.eye(3)
    Ri = R[..., :, None, None]
    Rj = R[..., None, :, None]
    Rk = R[..., None, None, :]
    return -(d[:, :, None] * Rk - d[:, None, :] * Rj - d[None, :, :] * Ri) / r**3 - 3.0 * Ri * Rj * Rk / r**5


def potential_quadrupole(R):
    """Full T_ijk (paper eq. 6); R shape (..., 3) -> (..., 3, 3, 3)."""
    r = jnp.linalg.norm(R, axis=-1)[..., None, None, None]
    d = jnp.eye(3)
    Ri = R[..., :, None, None]
    Rj = R[..., None, :, None]
    Rk = R[..., None, None, :]
    return -6.0 * (d[:, :, None] * Rk + d[:, None, :] * Rj + d[None, :, :] * Ri) / r**5 + 30.0 * Ri * Rj * Rk / r**7


def stokes_dipole_ee(R, e):
    """S_ijk e_j e_k; R (..., 3), e (3,) unit -> (..., 3)."""
    r2 = jnp.sum(R * R, axis=-1, keepdims=True)
    Z = jnp.sum(R * e, axis=-1, keepdims=True)
    inv_r2 = 1.0 / r2
    return R * (r2 - 3.0 * Z * Z) * inv_r2 * inv_r2 * jnp.sqrt(inv_r2)


def potential_quadrupole_ee(R, e):
    """T_ijk e_j e_k; R (..., 3), e (3,) unit -> (..., 3)."""
    r2 = jnp.sum(R * R, axis=-1, keepdims=True)
    Z = jnp.sum(R * e, axis=-1, keepdims=True)
    inv_r2 = 1.0 / r2
    inv_r5 = inv_r2 * inv_r2 * jnp.sqrt(inv_r2)
    return -6.0 * (2.0 * e * Z + R) * inv_r5 + 30.0 * R * Z * Z * inv_r5 * inv_r2


def far_field_velocity(R, e, c_s, c_t):
    """Velocity of a due to b, (c_S S + c_T T):ee at separation R = x_b - x_a; -> (..., 3)."""
    return c_s * stokes_dipole_ee(R, e) + c_t * potential_quadrupole_ee(R, e)


def dep_far_field(R, e):
    """M_FF^DEP(R):ee, the DEP velocity of a due to b; R (..., 3) -> (..., 3)."""
    return far_field_velocity(R, e, *DEP_COEFFS)


def icep_far_field(R, e):
    """M_FF^ICEP(R):ee, the ICEP velocity of a due to b; R (..., 3) -> (..., 3)."""
    return far_field_velocity(R, e, *ICEP_COEFFS)


# --- Ewald split of c_S S + c_T T (Hasimoto splitting for S, Gaussian screening of 1/r for T) ---
_TWO_OVER_SQRT_PI = 1.1283791670955126  # 2 / sqrt(pi)


def real_space_ee(R, e, xi, c_s, c_t):
    """Real-space Ewald kernel (c_S A_s + c_T A_t):ee at separation R, splitting parameter xi.

    R (..., 3), e (3,) unit, xi scalar (1/length) -> (..., 3). Tends to far_field_velocity as xi -> 0
    and decays like exp(-xi^2 r^2). Not defined at R = 0 (the self term is excluded by the caller).
    With E = erfc(xi r), G = (2/sqrt(pi)) exp(-xi^2 r^2) (PHYSICS-NOTES.md):
        A_s = R [E/r^3 + xi G/r^2] - R Z^2 b + e Z (2 xi^3 G)
        A_t = -2 b (2 e Z + R) - 2 (b'/r) R Z^2
        b = 3E/r^5 + 3 xi G/r^4 + 2 xi^3 G/r^2,
        b'/r = -15E/r^7 - 15 xi G/r^6 - 10 xi^3 G/r^4 - 4 xi^5 G/r^2
    evaluated as alpha R + beta Z e with integer powers only (pow is slow on CPU).
    """
    r2 = jnp.sum(R * R, axis=-1, keepdims=True)
    inv_r2 = 1.0 / r2
    inv_r = jnp.sqrt(inv_r2)
    Z = jnp.sum(R * e, axis=-1, keepdims=True)
    E = erfc(xi * r2 * inv_r)
    G = _TWO_OVER_SQRT_PI * jnp.exp(-(xi * xi) * r2)
    xiG = xi * G
    xi3G = xi * xi * xiG
    E_r3 = E * inv_r * inv_r2
    b = (3.0 * E_r3 * inv_r2 + 3.0 * xiG * inv_r2 * inv_r2 + 2.0 * xi3G * inv_r2)
    b_prime_over_r = -(15.0 * E_r3 * inv_r2 * inv_r2 + 15.0 * xiG * inv_r2 * inv_r2 * inv_r2
                       + 10.0 * xi3G * inv_r2 * inv_r2 + 4.0 * xi * xi * xi3G * inv_r2)
    Z2 = Z * Z
    alpha = c_s * (E_r3 + xiG * inv_r2 - Z2 * b) - 2.0 * c_t * (b + b_prime_over_r * Z2)
    beta = 2.0 * c_s * xi3G - 4.0 * c_t * b
    return alpha * R + beta * Z * e


def fourier_ee(k, e, xi, c_s, c_t):
    """Fourier-space Ewald multiplier (c_S B_s + c_T B_t):ee at wave vectors k (..., 3) -> (..., 3).

    The periodic velocity is u(x_a) = sum_real A - (1/V) sum_{k != 0} B(k) Im[rho(k) exp(-i k.x_a)],
    rho(k) = sum_b exp(i k.x_b). At k = 0 this returns 0 (the mode is removed: zero mean velocity).
    """
    k2 = jnp.sum(k * k, axis=-1, keepdims=True)
    safe_k2 = jnp.where(k2 > 0, k2, 1.0)
    kz = jnp.sum(k * e, axis=-1, keepdims=True)
    x = safe_k2 / (4.0 * xi**2)
    pref = 8.0 * jnp.pi * jnp.exp(-x) / safe_k2
    b_s = kz * (e - k * kz / safe_k2) * (1.0 + x)
    b_t = k * kz**2
    return jnp.where(k2 > 0, pref * (c_s * b_s + c_t * b_t), 0.0)

