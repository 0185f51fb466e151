"""Two-sphere pair functions A, B, C (DEP, ICEP) from the shipped tables, as smooth JAX functions.

V = U_b - U_a = [A cos^2 th + B sin^2 th] R_hat + C sin th cos th th_hat for two spheres at
separation R = x_b - x_a (radii 1) in a unit field e, th the angle between R and e. Velocities in
eps a E0^2 / eta. The tables come from `dipjax.twosphere` (python -m dipjax.twosphere).

Interpolation: Chebyshev series in s = log(R - 2) through the table's Chebyshev-Lobatto nodes
(spectral: the functions are analytic in s in a strip |Im s| < pi, their singularities being at
R in [-2, 2]); evaluated by Clenshaw's recurrence, so it is smooth, differentiable and works in
float32 and float64.
Outside the table [R_min, R_max] = [2.001, 8]:
  R < R_min (gap below 1e-3, inside the Debye-layer scale): the end values are held (zero slope);
  R > R_max: the far-field series to lambda^5 plus c lambda^6, with c matching the table at R_max.
"""
from __future__ import annotations

import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import tensors
# CUTOFF: pairs closer than this use the two-sphere result (paper eq. 2).
from dipjax.constants import NEAR_FIELD_CUTOFF as CUTOFF

_DATA = os.path.join(os.path.dirname(__file__), "data")
MECHANISMS = ("dep", "icep")


def _load():
    tab = np.load(os.path.join(_DATA, "twosphere_tables.npz"))
    with open(os.path.join(_DATA, "twosphere_tables.json")) as fh:
        meta = json.load(fh)
    R = tab["R"]
    s = np.log(R - 2.0)
    t = (2.0 * s - (s[0] + s[-1])) / (s[-1] - s[0])
    coef = {}
    for m in MECHANISMS:
        # interpolating Chebyshev series through the Lobatto nodes (exact at the nodes)
        coef[m] = np.stack([np.polynomial.chebyshev.chebfit(t, tab[m][:, j], len(R) - 1)
                            for j in range(3)])
    return R, coef, {m: np.array(tab[m]) for m in MECHANISMS}, meta


_R_NODES, _COEF, _VALUES, META = _load()
R_MIN = float(_R_NODES[0])
R_MAX = float(_R_NODES[-1])
_S0, _S1 = float(np.log(R_MIN - 2.0)), float(np.log(R_MAX - 2.0))


def far_field_series(lam, mechanism):
    """Far-field series of (A, B, C) to lambda^5 (lambda = 2/R); lam array -> three arrays."""
    l2, l4, l5 = lam**2, lam**4, lam**5
    if mechanism == "icep":
        return (-9 / 8 * l2 + 11 / 16 * l4 - 27 / 64 * l5, 9 / 16 * l2 - 11 / 32 * l4 + 27 / 64 * l5,
                11 / 16 * l4)
    return (-1 / 8 * l4 + 3 / 32 * l5, 1 / 16 * l4 - 3 / 64 * l5, -1 / 8 * l4 + 3 / 64 * l5)


def _check_mechanism(mechanism):
    if mechanism not in MECHANISMS:
        raise ValueError(f"mechanism={mechanism!r}: expected one of {MECHANISMS}")


def _clenshaw(c, t):
    """sum_k c[k] T_k(t) for coefficients c (K, 3) and t (...) -> (..., 3), by a lax.scan."""
    t3 = t[..., None]
    zero = jnp.zeros(t.shape + (c.shape[1],), t.dtype)

    def step(carry, ck):
        b1, b2 = carry
        return (2.0 * t3 * b1 - b2 + ck, b1), None

    (b1, b2), _ = jax.lax.scan(step, (zero, zero), c[:0:-1])
    return t3 * b1 - b2 + c[0]


def pair_functions(R, mechanism):
    """(A, B, C) at separations R (array, radii) for mechanism "dep" or "icep"; jnp arrays like R.

    Defined for every R: held at the R_MIN values below R_MIN (also for R <= 2, overlaps), far-
    field series beyond R_MAX. Differentiable in R.
    """
    _check_mechanism(mechanism)
    R = jnp.asarray(R)
    if not jnp.issubdtype(R.dtype, jnp.floating):
        R = R.astype(jnp.result_type(float))
    return _pair_functions(R, mechanism)


@functools.partial(jax.jit, static_argnames="mechanism")
def _pair_functions(R, mechanism):
    dt = R.dtype
    r_in = jnp.clip(R, R_MIN, R_MAX)
    s = jnp.log(r_in - 2.0)
    t = (2.0 * s - (_S0 + _S1)) / (_S1 - _S0)
    t = jnp.clip(t, -1.0, 1.0)
    inside = _clenshaw(jnp.asarray(_COEF[mechanism].T, dt), t)
    r_far = jnp.maximum(R, R_MAX)
    lam = 2.0 / r_far
    lam_max = 2.0 / R_MAX
    series = far_field_series(lam, mechanism)
    series_max = far_field_series(jnp.asarray(lam_max, dt), mechanism)
    out = []
    for j in range(3):
        c6 = (float(_VALUES[mechanism][-1, j]) - series_max[j]) / lam_max**6
        far = series[j] + c6 * lam**6
        out.append(jnp.where(R > R_MAX, far, inside[..., j]).astype(dt))
    return tuple(out)


def relative_velocity(Rvec, e, mechanism):
    """V = U_b - U_a of the two-sphere problem; Rvec (..., 3) = x_b - x_a, e (3,) unit -> (..., 3).

    Written without 1/sin(th): sin th cos th th_hat = cos th (cos th R_hat - e).
    """
    _check_mechanism(mechanism)
    Rvec = jnp.asarray(Rvec)
    return _relative_velocity(Rvec, jnp.asarray(e, Rvec.dtype), mechanism)


@functools.partial(jax.jit, static_argnames="mechanism")
def _relative_velocity(Rvec, e, mechanism):
    r2 = jnp.sum(Rvec * Rvec, axis=-1, keepdims=True)
    ok = r2 > 0
    r = jnp.sqrt(jnp.where(ok, r2, 1.0))
    rhat = jnp.where(ok, Rvec / r, e)
    c = jnp.sum(rhat * e, axis=-1, keepdims=True)
    A, B, C = (f[..., None] for f in _pair_functions(r[..., 0], mechanism))
    return (A * c**2 + B * (1.0 - c**2)) * rhat + C * c * (c * rhat - e)


def two_sphere_velocity(Rvec, e, mechanism):
    """Velocity U_a = -V/2 of sphere a due to sphere b at Rvec = x_b - x_a; (..., 3) -> (..., 3)."""
    return -0.5 * relative_velocity(Rvec, e, mechanism)


def _near_series(max_degree=48, rel_tol=1e-10):
    """Chebyshev series in s = log(R - 2) on [R_MIN, CUTOFF] of the summed A, B, C of each
    combination of mechanisms, re-fitted from the full table series (exact to its 1e-10 accuracy)
    and truncated where the coefficients fall below rel_tol: far fewer terms than the table's 64,
    for the hot loop of the dynamics."""
    s0, s1 = float(np.log(R_MIN - 2.0)), float(np.log(CUTOFF - 2.0))
    nodes = np.cos(np.pi * (np.arange(200) + 0.5) / 200)
    R = 2.0 + np.exp(0.5 * (nodes + 1.0) * (s1 - s0) + s0)
    values = {m: np.stack([np.asarray(f) for f in _pair_functions(jnp.asarray(R), m)], axis=1) for m in MECHANISMS}
    series = {}
    for dep, icep in ((True, False), (False, True), (True, True)):
        v = (values["dep"] if dep else 0.0) + (values["icep"] if icep else 0.0)
        c = np.stack([np.polynomial.chebyshev.chebfit(nodes, v[:, j], max_degree) for j in range(3)], axis=1)
        big = np.abs(c).max(axis=1) > rel_tol * np.abs(c).max()
        series[(dep, icep)] = c[: int(np.nonzero(big)[0].max()) + 1]
    return (s0, s1), series


with jax.ensure_compile_time_eval():  # also when first imported inside a trace
    _NEAR_RANGE, _NEAR_SERIES = _near_series()


def _near_functions(r, dep, icep):
    """Summed (A, B, C) for R_MIN <= r < CUTOFF (held at R_MIN below), an unrolled Clenshaw sum
    that XLA fuses into one elementwise kernel."""
    s0, s1 = _NEAR_RANGE
    c = _NEAR_SERIES[(dep, icep)]
    t = (2.0 * jnp.log(jnp.maximum(r, R_MIN) - 2.0) - (s0 + s1)) / (s1 - s0)
    t = jnp.clip(t, -1.0, 1.0)
    out = []
    for j in range(3):
        b1 = b2 = jnp.zeros_like(t)
        for ck in c[:0:-1, j]:
            b1, b2 = 2.0 * t * b1 - b2 + float(ck), b1
        out.append(t * b1 - b2 + float(c[0, j]))
    return out


def pair_correction_components(Rx, Ry, Rz, e, dep: bool, icep: bool):
    """Component-major pair_correction: (Rx, Ry, Rz) arrays of equal shape -> (ux, uy, uz).

    For the mobility's hot loop; entries with |R| >= CUTOFF or R = 0 give 0, with finite gradients.
    """
    c_s, c_t = tensors.kernel_coefficients(dep, icep)
    r2 = Rx * Rx + Ry * Ry + Rz * Rz
    near = (r2 < CUTOFF**2) & (r2 > 0)
    Rx, Ry, Rz = jnp.where(near, Rx, 3.0 * e[0]), jnp.where(near, Ry, 3.0 * e[1]), jnp.where(near, Rz, 3.0 * e[2])
    r2 = Rx * Rx + Ry * Ry + Rz * Rz
    inv_r = 1.0 / jnp.sqrt(r2)
    r = r2 * inv_r
    c = (Rx * e[0] + Ry * e[1] + Rz * e[2]) * inv_r  # cos(theta)
    A, B, C = _near_functions(r, dep, icep)
    radial = -0.5 * (A * c * c + B * (1.0 - c * c) + C * c * c) * inv_r  # U_a = -V/2
    along_e = 0.5 * C * c
    inv_r2 = inv_r * inv_r
    inv_r5 = inv_r2 * inv_r2 * inv_r
    Z = c * r
    alpha = c_s * (r2 - 3.0 * Z * Z) * inv_r5 - 6.0 * c_t * inv_r5 + 30.0 * c_t * Z * Z * inv_r5 * inv_r2
    beta = -12.0 * c_t * Z * inv_r5
    comps = []
    for R_d, e_d in ((Rx, e[0]), (Ry, e[1]), (Rz, e[2])):
        exact = radial * R_d + along_e * e_d
        far = alpha * R_d + beta * e_d
        comps.append(jnp.where(near, exact - far, 0.0))
    return tuple(comps)


@functools.partial(jax.jit, static_argnames=("dep", "icep"))
def pair_correction(Rvec, e, dep: bool, icep: bool):
    """(two-sphere U_a) - (far-field U_a) summed over the mechanisms on, for |Rvec| < 4; else 0.

    Rvec (..., 3) = x_b - x_a, e (3,) unit. Entries with Rvec = 0 (padding) give 0. Finite
    gradients everywhere: the far branch is evaluated at a safe separation and masked.
    """
    Rvec = jnp.asarray(Rvec)
    e = jnp.asarray(e, Rvec.dtype)
    if not (dep or icep):
        return jnp.zeros_like(Rvec)
    return jnp.stack(pair_correction_components(Rvec[..., 0], Rvec[..., 1], Rvec[..., 2], e, dep, icep), axis=-1)
