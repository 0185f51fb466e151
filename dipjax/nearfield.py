"""Two-sphere pair functions (DEP, ICEP velocities) and pair stresslets from the shipped tables,
as smooth JAX functions.

V = U_b - U_a = [A cos^2 th + B sin^2 th] R_hat + C sin th cos th th_hat for two spheres at
separation R = x_b - x_a (radii 1) in a unit field e, th the angle between R and e. Velocities in
eps a E0^2 / eta, stresslets in eps E0^2 a^3. The tables come from `dipjax.twosphere`
(python -m dipjax.twosphere); they are read, and the series below built, on first use (nothing
is loaded, fitted or compiled at import).

Interpolation, two segments:
  near, [R_MIN, R_MAX] = [2.001, 8]: Chebyshev series in s = log(R - 2) through the table's
    Chebyshev-Lobatto nodes (spectral: the functions are analytic in s in a strip |Im s| < pi,
    their singularities being at R in [-2, 2]);
  far, [R_MAX, R_FAR] = [8, 50]: Chebyshev series in lambda = 2/R of f / lambda^k (k the leading
    power, twosphere.FAR_POWERS), so the accuracy is relative to each function.
Both evaluated by Clenshaw's recurrence: smooth, differentiable, float32 and float64.
The mobility's hot loop (pair_correction) sums, for R < CUTOFF = 4, the two-sphere velocity minus
the far field already in the Ewald sum, as (p + q cos^2 th) R_hat + g cos th e with series of the
correction functions (p, q, g) themselves (correction_functions), re-fitted on [R_MIN, CUTOFF]: no
far-field kernel is evaluated per pair.
Outside [R_MIN, R_FAR]:
  R < R_MIN (gap below 1e-3, inside the Debye-layer scale): the end values are held (zero slope);
  R > R_FAR: velocities: the far-field series to lambda^5 plus c lambda^6, c matching the table
    at R_FAR; stresslets: the R_FAR values scaled by (R_FAR / R)^3 (their leading decay).
"""
from __future__ import annotations

import functools
import json
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import tensors
# CUTOFF: pairs closer than this use the two-sphere result (paper eq. 2).
from dipjax.constants import NEAR_FIELD_CUTOFF as CUTOFF

_DATA = os.path.join(os.path.dirname(__file__), "data")
MECHANISMS = ("dep", "icep")
#: Pair-stresslet mechanisms (see twosphere.solve): the ICEO slip's own part, the hydrodynamic
#: interaction part of the ICEP problem, and DEP (Maxwell moment + DEP motion).
STRESSLET_MECHANISMS = ("icep", "h", "dep")
#: Leading powers of lambda divided out in the far table (one home: twosphere.FAR_POWERS, copied
#: here so that nearfield does not import the offline solver; a test checks they agree).
_FAR_POWERS = {"icep": (2, 2, 4), "dep": (4, 4, 4), "stresslet": 3}


class Tables(NamedTuple):
    """The shipped tables and their interpolating Chebyshev coefficients (numpy arrays)."""
    R_near: np.ndarray           # (n,) near nodes
    R_far: np.ndarray            # (n_far,) far nodes
    values: dict                 # mechanism -> (n, 3) near-table (A, B, C)
    coef_near: dict              # mechanism / "stresslet_<m>" -> (n, k) Chebyshev coefficients in s
    coef_far: dict               # the same in lambda, of f / lambda^power
    s_range: tuple               # (s0, s1): log(R - 2) at R_MIN, R_MAX
    lam_range: tuple             # (l0, l1): lambda at R_FAR, R_MAX
    meta: dict


def _chebfit_lobatto(t, v):
    """Interpolating Chebyshev coefficients (n, k) through the n points t (Lobatto) of v (n, k)."""
    return np.stack([np.polynomial.chebyshev.chebfit(t, v[:, j], len(t) - 1) for j in range(v.shape[1])], 1)


@functools.cache
def tables() -> Tables:
    """Load the tables (on first use) and build their interpolating series."""
    tab = np.load(os.path.join(_DATA, "twosphere_tables.npz"))
    with open(os.path.join(_DATA, "twosphere_tables.json")) as fh:
        meta = json.load(fh)
    R, Rf = tab["R"], tab["far_R"]
    s = np.log(R - 2.0)
    t = (2.0 * s - (s[0] + s[-1])) / (s[-1] - s[0])
    lam = 2.0 / Rf
    l0, l1 = float(lam.min()), float(lam.max())
    tl = (2.0 * lam - (l0 + l1)) / (l1 - l0)
    coef_near, coef_far = {}, {}
    for m in MECHANISMS:
        coef_near[m] = _chebfit_lobatto(t, tab[m])
        coef_far[m] = _chebfit_lobatto(tl, tab[f"far_{m}"] / lam[:, None] ** np.array(_FAR_POWERS[m]))
    for m in STRESSLET_MECHANISMS:
        k = f"stresslet_{m}"
        coef_near[k] = _chebfit_lobatto(t, tab[k])
        coef_far[k] = _chebfit_lobatto(tl, tab[f"far_{k}"] / lam[:, None] ** _FAR_POWERS["stresslet"])
    return Tables(R, Rf, {m: np.array(tab[m]) for m in MECHANISMS}, coef_near, coef_far,
                  (float(s[0]), float(s[-1])), (l0, l1), meta)


def __getattr__(name):
    """R_MIN, R_MAX, R_FAR, META: read from the tables on first access."""
    if name == "R_MIN":
        return float(tables().R_near[0])
    if name == "R_MAX":
        return float(tables().R_near[-1])
    if name == "R_FAR":
        return float(tables().R_far.max())
    if name == "META":
        return tables().meta
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def far_field_series(lam, mechanism):
    """Far-field series of (A, B, C) to lambda^5 (lambda = 2/R); lam array -> three arrays."""
    l2, l4, l5 = lam**2, lam**4, lam**5
    if mechanism == "icep":
        return (-9 / 8 * l2 + 11 / 16 * l4 - 27 / 64 * l5, 9 / 16 * l2 - 11 / 32 * l4 + 27 / 64 * l5,
                11 / 16 * l4)
    return (-1 / 8 * l4 + 3 / 32 * l5, 1 / 16 * l4 - 3 / 64 * l5, -1 / 8 * l4 + 3 / 64 * l5)


def _check_mechanism(mechanism, allowed=MECHANISMS):
    if mechanism not in allowed:
        raise ValueError(f"mechanism={mechanism!r}: expected one of {allowed}")


def _clenshaw(c, t):
    """sum_k c[k] T_k(t) for coefficients c (K, n) and t (...) -> (..., n), by a lax.scan."""
    t3 = t[..., None]
    zero = jnp.zeros(t.shape + (c.shape[1],), t.dtype)

    def step(carry, ck):
        b1, b2 = carry
        return (2.0 * t3 * b1 - b2 + ck, b1), None

    (b1, b2), _ = jax.lax.scan(step, (zero, zero), c[:0:-1])
    return t3 * b1 - b2 + c[0]


def _segments(R, key):
    """Table interpolation of `key` at R (...): (near (..., n), far (..., n) already multiplied back
    by lambda^power, lambda (...)), both evaluated at clipped arguments (finite gradients)."""
    tab = tables()
    dt = R.dtype
    s0, s1 = tab.s_range
    l0, l1 = tab.lam_range
    r_in = jnp.clip(R, float(tab.R_near[0]), float(tab.R_near[-1]))
    t = jnp.clip((2.0 * jnp.log(r_in - 2.0) - (s0 + s1)) / (s1 - s0), -1.0, 1.0)
    near = _clenshaw(jnp.asarray(tab.coef_near[key], dt), t)
    lam = 2.0 / jnp.clip(R, 2.0 / l1, 2.0 / l0)
    tl = jnp.clip((2.0 * lam - (l0 + l1)) / (l1 - l0), -1.0, 1.0)
    powers = _FAR_POWERS["stresslet"] if key.startswith("stresslet") else np.array(_FAR_POWERS[key])
    far = _clenshaw(jnp.asarray(tab.coef_far[key], dt), tl) * lam[..., None] ** jnp.asarray(powers, dt)
    return near, far


def _floating(R):
    """R as a JAX array of a floating dtype (integers become the default float)."""
    R = jnp.asarray(R)
    return R if jnp.issubdtype(R.dtype, jnp.floating) else R.astype(jnp.result_type(float))


def pair_functions(R, mechanism):
    """(A, B, C) at separations R (array, radii) for mechanism "dep" or "icep"; jnp arrays like R.

    Defined for every R: held at the R_MIN values below R_MIN (also for R <= 2, overlaps), table
    up to R_FAR = 50, far-field series beyond. Differentiable in R.
    """
    _check_mechanism(mechanism)
    return _pair_functions(_floating(R), mechanism)


@functools.partial(jax.jit, static_argnames="mechanism")
def _pair_functions(R, mechanism):
    tab = tables()
    dt = R.dtype
    near, far = _segments(R, mechanism)
    r_max, r_far = float(tab.R_near[-1]), float(tab.R_far.max())
    lam_far = 2.0 / r_far
    lam = 2.0 / jnp.maximum(R, r_far)
    series = far_field_series(lam, mechanism)
    series_end = far_field_series(lam_far, mechanism)
    end = np.asarray(_far_values_at_end(mechanism))
    out = []
    for j in range(3):
        c6 = (float(end[j]) - series_end[j]) / lam_far**6
        beyond = series[j] + c6 * lam**6
        out.append(jnp.where(R > r_far, beyond, jnp.where(R > r_max, far[..., j], near[..., j])).astype(dt))
    return tuple(out)


@functools.cache
def _far_values_at_end(key):
    """The far-table interpolant at R_FAR (host numpy), for the continuation beyond it."""
    tab = tables()
    powers = _FAR_POWERS["stresslet"] if key.startswith("stresslet") else np.array(_FAR_POWERS[key])
    lam = float(tab.lam_range[0])
    return np.polynomial.chebyshev.chebval(-1.0, tab.coef_far[key]) * lam ** powers


def relative_velocity(Rvec, e, mechanism):
    """V = U_b - U_a of the two-sphere problem; Rvec (..., 3) = x_b - x_a, e (3,) unit -> (..., 3).

    Written without 1/sin(th): sin th cos th th_hat = cos th (cos th R_hat - e).
    """
    _check_mechanism(mechanism)
    Rvec = jnp.asarray(Rvec)
    return _relative_velocity(Rvec, jnp.asarray(e, Rvec.dtype), mechanism)


def _unit(Rvec, e):
    """|R|, R_hat (e where R = 0) and cos(th) = e.R_hat, with finite gradients at R = 0."""
    r2 = jnp.sum(Rvec * Rvec, axis=-1, keepdims=True)
    ok = r2 > 0
    r = jnp.sqrt(jnp.where(ok, r2, 1.0))
    rhat = jnp.where(ok, Rvec / r, e)
    c = jnp.sum(rhat * e, axis=-1, keepdims=True)
    return r[..., 0], rhat, c


@functools.partial(jax.jit, static_argnames="mechanism")
def _relative_velocity(Rvec, e, mechanism):
    r, rhat, c = _unit(Rvec, e)
    A, B, C = (f[..., None] for f in _pair_functions(r, mechanism))
    return (A * c**2 + B * (1.0 - c**2)) * rhat + C * c * (c * rhat - e)


def two_sphere_velocity(Rvec, e, mechanism):
    """Velocity U_a = -V/2 of sphere a due to sphere b at Rvec = x_b - x_a; (..., 3) -> (..., 3)."""
    return -0.5 * relative_velocity(Rvec, e, mechanism)


# ----------------------------------------------------------------------------------------------
# pair stresslets
# ----------------------------------------------------------------------------------------------
#: Leading far-field pair stresslets, R^3 times the six components (twosphere.STRESSLET_COMPONENTS:
#: zz_par, xx_par, zz_perp, xx_perp, yy_perp, xz_cross), in units of pi. Derived from the local field
#: e + A/(2 R^3) (A = (I - 3 nn).e, the partner's dipole field) and Faxen's law:
#:   icep = (9 pi/2) R^-3 [A e + e A - (2/3)(A.e) I]         (isolated 9 pi (EE - E^2 I/3), linearised)
#:   h    = (15 pi/2) R^-3 [(I - 3nn) - 3c(en + ne) - 3c^2 (I - 5nn)] + 9 pi (c^2 - 1/3) R^-3 I
#:          ((20 pi/3) E' of the partner's stresslet flow, minus (4 pi/3) p' I, its pressure)
#:   dep  = -pi (A.e) R^-3 I + (3 pi/10) R^-3 [A e + e A - (2/3)(A.e) I]   (Maxwell moment,
#:          -pi E^2 I + (3 pi/5)(EE - E^2 I/3), linearised; the DEP motion's part is O(R^-6))
#: The solver reproduces them with a residual O(R^-5) (tests/test_stresslets.py).
FAR_STRESSLET_COEFFICIENTS = {
    "icep": (-12.0, 6.0, -3.0, 6.0, -3.0, -4.5),
    "h": (36.0, -9.0, -18.0, 4.5, 4.5, -22.5),
    "dep": (1.2, 2.4, -1.2, -0.6, -1.2, -0.3),
}


def stresslet_invariants(components):
    """(f1, ..., f6) of S = f1 c^2 nn + f2 c^2 I + f3 nn + f4 I + f5 c (en + ne) + f6 ee from the six
    components (zz and xx with the field along R; zz, xx, yy with it normal to R; the xz cross term);
    NumPy or JAX arrays alike."""
    zz_par, xx_par, zz_perp, xx_perp, yy_perp, xz_cross = components
    f4 = yy_perp
    f6 = xx_perp - yy_perp
    f3 = zz_perp - f4
    f5 = xz_cross - f6
    f2 = xx_par - f4
    f1 = zz_par - f2 - f3 - f4 - 2.0 * f5 - f6
    return f1, f2, f3, f4, f5, f6


def stresslet_tensor(components, rhat, e):
    """The stresslet tensors (..., 3, 3) from the six components (..., 6) at R_hat (..., 3), e (3,).

    S = f1 c^2 nn + f2 c^2 I + f3 nn + f4 I + f5 c (e n + n e) + f6 e e (n = R_hat, c = e.n), with
    the f_i solved from the components (field along n, field normal to n, cross term).
    """
    f1, f2, f3, f4, f5, f6 = stresslet_invariants([components[..., k] for k in range(6)])
    c = jnp.sum(rhat * e, axis=-1)
    nn = rhat[..., :, None] * rhat[..., None, :]
    en = e[..., :, None] * rhat[..., None, :]
    eye = jnp.eye(3, dtype=rhat.dtype)
    ee = jnp.outer(e, e)
    w = lambda f: f[..., None, None]  # noqa: E731
    return (w(f1 * c * c + f3) * nn + w(f2 * c * c + f4) * eye + w(f5 * c) * (en + jnp.swapaxes(en, -1, -2))
            + w(f6) * ee)


def pair_stresslet_components(R, mechanism):
    """The six pair-stresslet components of sphere a (..., 6) at separations R (...), from the
    tables (held below R_MIN, scaled as R^-3 beyond R_FAR)."""
    _check_mechanism(mechanism, STRESSLET_MECHANISMS)
    return _pair_stresslet_components(_floating(R), mechanism)


@functools.partial(jax.jit, static_argnames="mechanism")
def _pair_stresslet_components(R, mechanism):
    tab = tables()
    key = f"stresslet_{mechanism}"
    near, far = _segments(R, key)
    r_far = float(tab.R_far.max())
    beyond = jnp.asarray(_far_values_at_end(key), R.dtype) * (r_far / jnp.maximum(R, r_far))[..., None] ** 3
    Rb = R[..., None]
    return jnp.where(Rb > r_far, beyond, jnp.where(Rb > float(tab.R_near[-1]), far, near))


def far_field_stresslet_components(R, mechanisms):
    """Leading-order (R^-3) pair-stresslet components (..., 6) at R (...), summed over `mechanisms`
    (a name or a tuple of names): FAR_STRESSLET_COEFFICIENTS."""
    coef = sum(np.asarray(FAR_STRESSLET_COEFFICIENTS[m]) for m in _check_mechanisms(mechanisms))
    R = jnp.asarray(R)
    return jnp.asarray(coef, R.dtype) * (math.pi / R**3)[..., None]


def pair_stresslets(R_vec, field, mechanism):
    """Exact pair stresslets of spheres a and b, (..., 2, 3, 3), for R_vec (..., 3) = x_b - x_a.

    mechanism: "icep" (the ICEO slip's own stresslet), "h" (hydrodynamic interactions of the ICEP
    problem) or "dep" (Maxwell moment + DEP motion); pair parts, i.e. without the isolated sphere's
    stresslet (twosphere.isolated_stresslet_components); units eps E0^2 a^3, field e (3,) a
    direction (normalised here). The two spheres' stresslets are equal (inversion through the
    pair's midpoint swaps them, leaves rank-2 tensors and, the problem being quadratic in e, the
    physics unchanged) and even in R_vec. Entries with R_vec = 0 are finite (and meaningless).
    """
    _check_mechanism(mechanism, STRESSLET_MECHANISMS)
    R_vec = jnp.asarray(R_vec)
    if not jnp.issubdtype(R_vec.dtype, jnp.floating):
        R_vec = R_vec.astype(jnp.result_type(float))
    e = jnp.asarray(field, R_vec.dtype)
    e = e / jnp.linalg.norm(e)
    return _pair_stresslets(R_vec, e, mechanism)


@functools.partial(jax.jit, static_argnames="mechanism")
def _pair_stresslets(R_vec, e, mechanism):
    r, rhat, _ = _unit(R_vec, e)
    S = stresslet_tensor(_pair_stresslet_components(r, mechanism), rhat, e)
    return jnp.stack([S, S], axis=-3)


# ----------------------------------------------------------------------------------------------
# the mobility's near-field correction
# ----------------------------------------------------------------------------------------------
#: Truncation-error budget of the mobility's near-field series, as a fraction of the scene's tol.
#: The dropped Chebyshev tail bounds the absolute error of each correction function (p, q, g), and
#: so of a pair's velocity (at most the sum of the three); a sphere sums at most about 30 pairs closer
#: than CUTOFF, against a velocity scale of about 0.1, so even errors adding up coherently stay
#: below 1 tol, and about 0.2 tol at random signs. Measured against the full series (N 1000, one
#: packing each): 22 terms instead of 35 at tol 1e-4, relative velocity errors tol / 340 rms
#: (max tol / 100) at phi 0.3 and tol / 90 rms (max tol / 32) at 0.6; 31 terms at 1e-6, tol / 710
#: and tol / 190 rms.
NEAR_SERIES_TOL_FRACTION = 1e-3
#: The tightest tail kept (the table series themselves are accurate to about 1e-10).
NEAR_SERIES_FLOOR = 1e-10


def _on_near_segment():
    """Chebyshev nodes x (200,) on [-1, 1] for s = log(R - 2) over [R_MIN, CUTOFF], the separations
    R there, the table's series variable t and ((r_min, s0, s1), the interval); host numpy."""
    tab = tables()
    r_min = float(tab.R_near[0])
    s0, s1 = float(np.log(r_min - 2.0)), float(np.log(CUTOFF - 2.0))
    nodes = np.cos(np.pi * (np.arange(200) + 0.5) / 200)
    s = 0.5 * (nodes + 1.0) * (s1 - s0) + s0
    t = (2.0 * s - sum(tab.s_range)) / (tab.s_range[1] - tab.s_range[0])  # CUTOFF < R_MAX: near table
    return nodes, 2.0 + np.exp(s), t, (r_min, s0, s1)


def correction_functions(R, A, B, C, dep: bool, icep: bool):
    """(p, q, g) of the pair correction at separations R from the summed two-sphere (A, B, C):
    U_a(two-sphere) - U_a(far field) = (p + q cos^2 th) R_hat + g cos th e (see pair_correction).

    The two-sphere part is U_a = -V/2 (module docstring); the far field is c_S S + c_T T
    (tensors.kernel_coefficients) contracted with e e, whose radial part is c_S (1 - 3 c^2) / R^2
    - 6 c_T (1 - 5 c^2) / R^4 and whose part along e is -12 c_T c / R^4."""
    c_s, c_t = tensors.kernel_coefficients(dep, icep)
    inv_r2 = 1.0 / (R * R)
    return (-0.5 * B - c_s * inv_r2 + 6.0 * c_t * inv_r2 * inv_r2,
            -0.5 * (A - B + C) + 3.0 * c_s * inv_r2 - 30.0 * c_t * inv_r2 * inv_r2,
            0.5 * C + 12.0 * c_t * inv_r2 * inv_r2)


@functools.cache
def _correction_series(tail_tol=NEAR_SERIES_FLOOR, max_degree=48):
    """Chebyshev series in s = log(R - 2) on [R_MIN, CUTOFF] of the correction functions (p, q, g)
    (correction_functions) of each combination of mechanisms, fitted at 200 nodes to the full table
    series and truncated at the fewest terms whose dropped tail sum_k max_j |c_kj| (a bound on the
    absolute error, |T_k| <= 1) is at most tail_tol: for the hot loop of the dynamics, 35 terms at
    1e-10, 22 at 1e-7. Built on first use (host numpy, no JAX)."""
    tab = tables()
    nodes, r, t, interval = _on_near_segment()
    values = {m: np.polynomial.chebyshev.chebval(t, tab.coef_near[m]) for m in MECHANISMS}
    series = {}
    for dep, icep in ((True, False), (False, True), (True, True)):
        A, B, C = (values["dep"] if dep else 0.0) + (values["icep"] if icep else 0.0)
        f = np.stack(correction_functions(r, A, B, C, dep, icep), axis=1)
        c = np.stack([np.polynomial.chebyshev.chebfit(nodes, f[:, j], max_degree) for j in range(3)], axis=1)
        tail = np.cumsum(np.abs(c).max(axis=1)[::-1])[::-1]  # tail[k] = sum over terms >= k
        keep = int(np.argmax(np.append(tail, 0.0) <= tail_tol))
        series[(dep, icep)] = c[: max(keep, 1)]
    return interval, series


def near_series_tail(tol):
    """The near-field series' tail budget (absolute, in p, q, g) for a scene tolerance tol (None: the floor)."""
    return NEAR_SERIES_FLOOR if tol is None else max(NEAR_SERIES_FLOOR, NEAR_SERIES_TOL_FRACTION * float(tol))


def _unrolled_series(c, r, r_min, s0, s1, budget):
    """[sum_k c[k, j] T_k(t(r))] for every column j of the NumPy Chebyshev coefficients c (K, J), t the
    map of log(max(r, r_min) - 2) onto [-1, 1]; unrolled with constant coefficients so XLA fuses it.

    Horner's rule on the monomial coefficients (one multiply-add per term, half of Clenshaw's work)
    where its rounding bound, 2 K eps sum_k |a_k| (Higham, Accuracy and Stability, eq. 5.3), stays
    within `budget` (the series' own truncation bound, absolute) in r's dtype: float64 at every
    tolerance the mobility uses. Otherwise (float32) Clenshaw's recurrence, which has no such
    growth. Both are tested against the reference series in each dtype.
    """
    t = jnp.clip((2.0 * jnp.log(jnp.maximum(r, r_min) - 2.0) - (s0 + s1)) / (s1 - s0), -1.0, 1.0)
    monomial = np.stack([np.polynomial.chebyshev.cheb2poly(c[:, j]) for j in range(c.shape[1])], axis=1)
    rounding = 2 * c.shape[0] * float(jnp.finfo(t.dtype).eps) * float(np.abs(monomial).sum(axis=0).max())
    out = []
    for j in range(c.shape[1]):
        if rounding <= budget:
            acc = jnp.full_like(t, float(monomial[-1, j]))
            for a in monomial[-2::-1, j]:
                acc = acc * t + float(a)
            out.append(acc)
            continue
        b1 = b2 = jnp.zeros_like(t)
        for ck in c[:0:-1, j]:
            b1, b2 = 2.0 * t * b1 - b2 + float(ck), b1
        out.append(t * b1 - b2 + float(c[0, j]))
    return out


def _correction_values(r, dep, icep, tol=None):
    """Correction functions (p, q, g) for R_MIN <= r < CUTOFF (held at R_MIN below), an unrolled series
    sum (_unrolled_series) that XLA fuses into one elementwise kernel; tol: the scene tolerance the
    series is cut for."""
    tail = near_series_tail(tol)
    (r_min, s0, s1), all_series = _correction_series(tail)
    return _unrolled_series(all_series[(dep, icep)], r, r_min, s0, s1, tail)


#: Relative truncation of the observables' near-field stresslet series (of its largest coefficient).
NEAR_STRESSLET_REL_TOL = 1e-10


@functools.cache
def _near_stresslet_series(mechanisms, max_degree=64, rel_tol=NEAR_STRESSLET_REL_TOL):
    """Chebyshev series in s = log(R - 2) on [R_MIN, CUTOFF] of the six pair-stresslet components
    summed over `mechanisms` (a tuple), re-fitted from the table series and truncated where the
    coefficients fall below rel_tol of the largest: for the observables' pair loop. Built on first
    use (host numpy)."""
    tab = tables()
    nodes, _, t, interval = _on_near_segment()
    v = sum(np.polynomial.chebyshev.chebval(t, tab.coef_near[f"stresslet_{m}"]).T for m in mechanisms)
    c = np.stack([np.polynomial.chebyshev.chebfit(nodes, v[:, j], max_degree) for j in range(6)], axis=1)
    big = np.abs(c).max(axis=1) > rel_tol * np.abs(c).max()
    return interval, c[: int(np.nonzero(big)[0].max()) + 1]


def _check_mechanisms(mechanisms):
    """A non-empty tuple of distinct STRESSLET_MECHANISMS (one string is one mechanism)."""
    mechanisms = (mechanisms,) if isinstance(mechanisms, str) else tuple(mechanisms)
    if not mechanisms or len(set(mechanisms)) != len(mechanisms) or any(m not in STRESSLET_MECHANISMS
                                                                        for m in mechanisms):
        raise ValueError(f"mechanisms={mechanisms!r}: a non-empty selection of distinct names from "
                         f"{STRESSLET_MECHANISMS}")
    return mechanisms


def near_stresslet_components(r, mechanisms):
    """Pair-stresslet components (..., 6) summed over `mechanisms` (a name or a tuple of names) for
    R_MIN <= r < CUTOFF (held at R_MIN below; r must be below CUTOFF): an unrolled series sum (_unrolled_series)
    that XLA fuses into elementwise kernels."""
    (r_min, s0, s1), c = _near_stresslet_series(_check_mechanisms(mechanisms))
    budget = NEAR_STRESSLET_REL_TOL * float(np.abs(c).max())
    return jnp.stack(_unrolled_series(c, r, r_min, s0, s1, budget), axis=-1)


def pair_correction_components(Rx, Ry, Rz, e, dep: bool, icep: bool, tol=None, valid=None):
    """Component-major pair_correction: (Rx, Ry, Rz) arrays of equal shape -> (ux, uy, uz).

    For the mobility's hot loop; entries with |R| >= CUTOFF or R = 0, or not `valid` (a bool array
    of the same shape, e.g. a list's padding), give 0, with finite gradients.
    tol: the scene's Ewald tolerance, which sets the series' length (NEAR_SERIES_TOL_FRACTION);
    None: the full-accuracy series.
    """
    r2 = Rx * Rx + Ry * Ry + Rz * Rz
    near = (r2 < CUTOFF**2) & (r2 > 0)
    if valid is not None:
        near = near & valid
    Rx, Ry, Rz = jnp.where(near, Rx, 3.0 * e[0]), jnp.where(near, Ry, 3.0 * e[1]), jnp.where(near, Rz, 3.0 * e[2])
    r2 = Rx * Rx + Ry * Ry + Rz * Rz
    inv_r = jax.lax.rsqrt(r2)
    c = (Rx * e[0] + Ry * e[1] + Rz * e[2]) * inv_r  # cos(theta)
    p, q, g = _correction_values(r2 * inv_r, dep, icep, tol)
    along_r = (p + q * c * c) * inv_r  # times R_d: (p + q c^2) R_hat
    along_e = g * c
    return tuple(jnp.where(near, along_r * R_d + along_e * e_d, 0.0) for R_d, e_d in ((Rx, e[0]), (Ry, e[1]), (Rz, e[2])))


@functools.partial(jax.jit, static_argnames=("dep", "icep"))
def pair_correction(Rvec, e, dep: bool, icep: bool):
    """(two-sphere U_a) - (far-field U_a) summed over the mechanisms on, for |Rvec| < 4; else 0.

    Rvec (..., 3) = x_b - x_a, e (3,) unit. Entries with Rvec = 0 (padding) give 0. Finite
    gradients everywhere: entries outside are evaluated at a safe separation and masked. Below R_MIN
    the correction functions (p, q, g) are held at their R_MIN values.
    """
    Rvec = jnp.asarray(Rvec)
    e = jnp.asarray(e, Rvec.dtype)
    if not (dep or icep):
        return jnp.zeros_like(Rvec)
    return jnp.stack(pair_correction_components(Rvec[..., 0], Rvec[..., 1], Rvec[..., 2], e, dep, icep), axis=-1)
