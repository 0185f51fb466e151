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
import jax
import jax.numpy as jnp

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

# W. J. Cody's rational approximations, with the coefficients of Cephes' ndtr.c:
# erfc(x) = exp(-x^2) P(x) / Q(x) for x >= 1, and 1 - x T(x^2) / U(x^2) below (highest power first).
_ERFC_P = (2.46196981473530512524e-10, 5.64189564831068821977e-1, 7.46321056442269912687e0, 4.86371970985681366614e1,
           1.96520832956077098242e2, 5.26445194995477358631e2, 9.34528527171957607540e2, 1.02755188689515710272e3,
           5.57535335369399327526e2)
_ERFC_Q = (1.0, 1.32281951154744992508e1, 8.67072140885989742329e1, 3.54937778887819891062e2, 9.75708501743205489753e2,
           1.82390916687909736289e3, 2.24633760818710981792e3, 1.65666309194161350182e3, 5.57535340817727675546e2)
_ERF_T = (9.60497373987051638749e0, 9.00260197203842689217e1, 2.23200534594684319226e3, 7.00332514112805075473e3,
          5.55923013010394962768e4)
_ERF_U = (1.0, 3.35617141647503099647e1, 5.21357949780152679795e2, 4.59432382970980127987e3, 2.26290000613890934246e4,
          4.92673942608635921086e4)


def _polynomial(coefficients, x):
    """sum_j c_j x^(n - j) by Horner's rule (coefficients highest power first)."""
    y = coefficients[0]
    for c in coefficients[1:]:
        y = y * x + c
    return y


@jax.custom_jvp
def erfc_and_gaussian(x):
    """(erfc(x), exp(-x^2)) for x >= 0 (any shape), sharing the exponential that both need.

    Relative error of erfc <= 5e-16 for x < 8 in float64 (absolute < 1e-43 beyond, where erfc <
    1.2e-29); the derivative is the exact -2 exp(-x^2) / sqrt(pi). In the real-space kernel it takes
    0.65x the time of jax.scipy.special.erfc plus an exp, whose f64 expansion evaluates three rational
    branches and its own exponential (tests/test_tensors.py). The branch below 1 is evaluated only
    when some x of the array is below 1 (a lax.cond; under vmap both run, as before): in the real
    space x = xi r, below 1 only for pairs closer than 1/xi, which hard spheres (r >= 2) at xi >= 0.5
    never are; the real space then takes 0.88x the time (N = 1000, xi 0.69; 0.89x at 1e4, xi 0.47).
    """
    x2 = x * x
    gaussian = jnp.exp(-x2)
    above_one = gaussian * _polynomial(_ERFC_P, x) / _polynomial(_ERFC_Q, x)

    def with_below_one(above_one):
        below_one = 1.0 - x * _polynomial(_ERF_T, x2) / _polynomial(_ERF_U, x2)
        return jnp.where(x < 1.0, below_one, above_one)

    return jax.lax.cond(jnp.any(x < 1.0), with_below_one, lambda above_one: above_one, above_one), gaussian


@erfc_and_gaussian.defjvp
def _erfc_and_gaussian_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    value, gaussian = erfc_and_gaussian(x)
    return (value, gaussian), (-_TWO_OVER_SQRT_PI * gaussian * dx, -2.0 * x * gaussian * dx)


def real_space_components(Rx, Ry, Rz, e, xi, c_s, c_t):
    """Real-space Ewald kernel (c_S A_s + c_T A_t):ee on separate components (any equal shapes).

    Rx, Ry, Rz arrays, e (3,) unit, xi scalar (1/length) -> (ux, uy, uz). With E = erfc(xi r),
    G = (2/sqrt(pi)) exp(-xi^2 r^2), Z = R.e (PHYSICS-NOTES.md):
        A_s = R [E/r^3 + xi G/r^2] - R Z^2 b + e Z (2 xi^3 G)
        A_t = -2 b (2 e Z + R) - 2 (b'/r) R Z^2
        b = 3E/r^5 + 3 xi G/r^4 + 2 xi^3 G/r^2,
        b'/r = -15E/r^7 - 15 xi G/r^6 - 10 xi^3 G/r^4 - 4 xi^5 G/r^2
    evaluated as alpha R + beta e with integer powers only. Component-major arrays vectorise on
    CPU (a trailing axis of 3 does not). Tends to the bare kernel as xi -> 0; undefined at R = 0.
    """
    r2 = Rx * Rx + Ry * Ry + Rz * Rz
    inv_r2 = 1.0 / r2
    inv_r = jnp.sqrt(inv_r2)
    Z = Rx * e[0] + Ry * e[1] + Rz * e[2]
    E, gaussian = erfc_and_gaussian(xi * r2 * inv_r)
    G = _TWO_OVER_SQRT_PI * gaussian
    xiG = xi * G
    xi3G = xi * xi * xiG
    E_r3 = E * inv_r * inv_r2
    b = 3.0 * E_r3 * inv_r2 + 3.0 * xiG * inv_r2 * inv_r2 + 2.0 * xi3G * inv_r2
    b_prime_over_r = -(15.0 * E_r3 * inv_r2 * inv_r2 + 15.0 * xiG * inv_r2 * inv_r2 * inv_r2
                       + 10.0 * xi3G * inv_r2 * inv_r2 + 4.0 * xi * xi * xi3G * inv_r2)
    Z2 = Z * Z
    alpha = c_s * (E_r3 + xiG * inv_r2 - Z2 * b) - 2.0 * c_t * (b + b_prime_over_r * Z2)
    beta = (2.0 * c_s * xi3G - 4.0 * c_t * b) * Z
    return alpha * Rx + beta * e[0], alpha * Ry + beta * e[1], alpha * Rz + beta * e[2]


def real_space_ee(R, e, xi, c_s, c_t):
    """real_space_components on a stacked separation R (..., 3) -> (..., 3)."""
    return jnp.stack(real_space_components(R[..., 0], R[..., 1], R[..., 2], e, xi, c_s, c_t), axis=-1)


def fourier_components(kx, ky, kz, e, xi, c_s, c_t):
    """Fourier-space Ewald multiplier (c_S B_s + c_T B_t):ee on separate components (broadcasting).

        B_s = 8 pi (k.e) (e - k (k.e)/k^2) (1 + k^2/(4 xi^2)) exp(-k^2/(4 xi^2)) / k^2
        B_t = 8 pi k (k.e)^2 exp(-k^2/(4 xi^2)) / k^2
    The periodic velocity is u(x_a) = sum_real A - (1/V) sum_{k != 0} B(k) Im[rho(k) exp(-i k.x_a)],
    rho(k) = sum_b exp(i k.x_b). At k = 0 it returns 0 (the mode is removed: zero mean velocity).
    The Gaussian is evaluated as a product of three 1-D exponentials (separable in k).
    """
    along_k, along_e = fourier_parts(kx, ky, kz, e, xi, c_s, c_t)
    return along_k * kx + along_e * e[0], along_k * ky + along_e * e[1], along_k * kz + along_e * e[2]


def fourier_parts(kx, ky, kz, e, xi, c_s, c_t):
    """fourier_components as B(k) = along_k k + along_e e: the two scalar multipliers (broadcasting)."""
    k2 = kx * kx + ky * ky + kz * kz
    nonzero = k2 > 0
    inv_k2 = 1.0 / jnp.where(nonzero, k2, 1.0)
    q = -0.25 / (xi * xi)
    gauss = jnp.exp(q * kx * kx) * jnp.exp(q * ky * ky) * jnp.exp(q * kz * kz)
    kz_e = kx * e[0] + ky * e[1] + kz * e[2]
    pref = jnp.where(nonzero, 8.0 * jnp.pi * gauss * inv_k2, 0.0)
    s_part = c_s * kz_e * (1.0 - q * k2)  # (1 + k^2 / (4 xi^2)) = 1 - q k^2
    t_part = c_t * kz_e * kz_e
    return (t_part - s_part * kz_e * inv_k2) * pref, s_part * pref


def fourier_ee(k, e, xi, c_s, c_t):
    """fourier_components on stacked wave vectors k (..., 3) -> (..., 3)."""
    return jnp.stack(fourier_components(k[..., 0], k[..., 1], k[..., 2], e, xi, c_s, c_t), axis=-1)
