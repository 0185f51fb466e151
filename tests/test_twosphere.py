"""Validation of the two-sphere solver (dipjax.twosphere) against independent results.

References computed here, independently of the solver:
  - isolated sphere: phi = -(r + 1/(2 r^2)) cos th, ICEO slip (9/4) sin th cos th (Squires & Bazant
    2004), stresslet 9 pi (ee - I/3);
  - two insulating spheres: bispherical-coordinate series (three-term recurrences below);
  - Stokes: Stimson & Jeffery (1926) drag, Jeffrey & Onishi (1984) resistance series (their
    recurrences, eqs. 3.6-3.9, 4.6-4.11, 7.3-7.5), Batchelor (1976) mobility far field.
"""
import functools
import json
import math
import os

import numpy as np
import pytest

from dipjax import twosphere as ts


# ---------------------------------------------------------------------------------------------
# independent references
# ---------------------------------------------------------------------------------------------
def bispherical_psi(R, m, x_nodes, N=None):
    """psi = phi - phi0 on sphere b (centre z = R) at cos(theta_b) = x_nodes, from the series
    phi = sqrt(cosh mu - cos nu) sum g_n(mu) P_n^m(cos nu) with the Neumann condition at mu0."""
    mu0 = math.acosh(R / 2.0)
    c = math.sinh(mu0)
    N = N or int(40 / mu0) + 20
    n = np.arange(N + 2, dtype=float)
    e = np.exp(-(n + 0.5) * mu0)
    if m == 0:  # -z = -c sqrt2 W^1/2 sum (2n+1) e^{-(n+1/2)mu} P_n, disturbance odd in mu
        inc, dinc = -c * math.sqrt(2) * (2 * n + 1) * e, None
        bas, dbas = np.sinh((n + 0.5) * mu0), (n + 0.5) * np.cosh((n + 0.5) * mu0)
        lo, hi, first = n / (2 * n - 1), (n + 1) / (2 * n + 3), 0
    else:  # -x = -2 sqrt2 c W^1/2 sum e^{-(n+1/2)mu} P_n^1 cos(phi), disturbance even in mu
        inc = -2 * math.sqrt(2) * c * e
        bas, dbas = np.cosh((n + 0.5) * mu0), (n + 0.5) * np.sinh((n + 0.5) * mu0)
        lo, hi, first = (n - 1) / (2 * n - 1), (n + 2) / (2 * n + 3), 1
    dinc = -(n + 0.5) * inc
    idx = np.arange(first, N + 1)
    # 1/2 sinh g_n + cosh g_n' - lo_n g'_{n-1} - hi_n g'_{n+1} = 0, g = inc + B bas
    A = np.zeros((idx.size, idx.size))
    rhs = np.zeros(idx.size)
    for i, k in enumerate(idx):
        A[i, i] = 0.5 * math.sinh(mu0) * bas[k] + math.cosh(mu0) * dbas[k]
        rhs[i] = -(0.5 * math.sinh(mu0) * inc[k] + math.cosh(mu0) * dinc[k])
        if i > 0:
            A[i, i - 1] = -lo[k] * dbas[k - 1]
        rhs[i] += lo[k] * dinc[k - 1] if k - 1 >= first else 0.0
        if i + 1 < idx.size:
            A[i, i + 1] = -hi[k] * dbas[k + 1]
        rhs[i] += hi[k] * dinc[k + 1]
    B = np.linalg.solve(A, rhs)
    g = inc[idx] + B * bas[idx]
    # node -> bispherical nu on mu = mu0 (sphere b centred at z' = cosh mu0 in the midplane frame)
    zp = math.cosh(mu0) + x_nodes
    rho = np.sqrt(1 - x_nodes**2)
    nu = np.arctan2(2 * c * rho, rho**2 + zp**2 - c**2)
    cn = np.cos(nu)
    W = math.cosh(mu0) - cn
    P = np.polynomial.legendre.legvander(cn, N)
    if m == 0:
        ang = P[:, idx]
    else:
        dP = np.stack([np.polynomial.legendre.legder(np.eye(N + 1)[k]) for k in range(N + 1)])
        ang = np.sin(nu)[:, None] * np.stack([np.polynomial.legendre.legval(cn, d) for d in dP], 1)[:, idx]
    return np.sqrt(W) * (ang @ g)  # m = 0: up to a constant (frame shift), removed by the mean


def stimson_jeffery(R, N=4000):
    """Drag factor lambda (F = 6 pi lambda U) of two spheres translating along their line of centres."""
    a = math.acosh(R / 2.0)
    n = np.arange(1, N, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        br = 1 - (4 * np.sinh((n + .5) * a)**2 - (2 * n + 1)**2 * np.sinh(a)**2) / (
            2 * np.sinh((2 * n + 1) * a) + (2 * n + 1) * np.sinh(2 * a))
    br = np.where(np.isfinite(br), br, 0.0)  # terms beyond overflow are exactly 0 to rounding
    return 4 / 3 * math.sinh(a) * float(np.sum(n * (n + 1) / ((2 * n - 1) * (2 * n + 3)) * br))


C = math.comb


@functools.lru_cache(None)
def _pxa(n, p, q):
    if p == 0 and q == 0:
        return float(n == 1)
    if p < 0 or q < 0:
        return 0.0
    total = 0.0
    for s in range(1, q + 1):
        a1 = n * (2 * n + 1) * (2 * n * s - n - s + 2) / (2 * (n + 1) * (2 * s - 1) * (n + s))
        a2 = n * (2 * n - 1) / (2 * (n + 1))
        a3 = n * (4 * n * n - 1) / (2 * (n + 1) * (2 * s + 1))
        total += C(n + s, n) * (a1 * _pxa(s, q - s, p - n + 1) - a2 * _pxa(s, q - s, p - n - 1)
                                - a3 * _vxa(s, q - s - 2, p - n + 1))
    return total


@functools.lru_cache(None)
def _vxa(n, p, q):
    if p == 0 and q == 0:
        return float(n == 1)
    if p < 0 or q < 0:
        return 0.0
    return _pxa(n, p, q) - 2 * n / ((n + 1) * (2 * n + 3)) * sum(
        C(n + s, n) * _pxa(s, q - s, p - n - 1) for s in range(1, q + 1))


def _y_family(start_p):
    """JO's (P, Q, V) recurrences for Y^A (start_p = True: P_100 = 1) or Y^C (Q_100 = 1)."""
    @functools.lru_cache(None)
    def P(n, p, q):
        if p == 0 and q == 0:
            return float(n == 1 and start_p)
        if p < 0 or q < 0:
            return 0.0
        total = 0.0
        for s in range(1, q + 1):
            a1 = ((2 * n + 1) / (2 * (n + 1)) * (3 * (n + s) - (n * s + 1) * (2 * n * s - s - n + 2))
                  / (s * (n + s) * (2 * s - 1)))
            a2 = n * (2 * n - 1) / (2 * (n + 1))
            a3 = n * (4 * n * n - 1) / (2 * (n + 1) * (2 * s + 1))
            a4 = 2 * (4 * n * n - 1) / (3 * (n + 1))
            total += C(n + s, n + 1) * (a1 * P(s, q - s, p - n + 1) + a2 * P(s, q - s, p - n - 1)
                                        + a3 * V(s, q - s - 2, p - n + 1) - a4 * Q(s, q - s - 1, p - n + 1))
        return total

    @functools.lru_cache(None)
    def Q(n, p, q):
        if p == 0 and q == 0:
            return float(n == 1 and not start_p)
        if p < 0 or q < 0:
            return 0.0
        return sum(C(n + s, n + 1) * (s / (n + 1) * Q(s, q - s - 1, p - n)
                                      - 3 / (2 * n * s * (n + 1)) * P(s, q - s, p - n))
                   for s in range(1, q + 1))

    @functools.lru_cache(None)
    def V(n, p, q):
        if p == 0 and q == 0:
            return float(n == 1 and start_p)
        if p < 0 or q < 0:
            return 0.0
        return P(n, p, q) + 2 * n / ((n + 1) * (2 * n + 3)) * sum(
            C(n + s, n + 1) * P(s, q - s, p - n - 1) for s in range(1, q + 1))
    return P, Q


@functools.lru_cache(None)
def jeffrey_onishi(R, K=36):
    """Far-field series (JO 1984, equal spheres, lambda = 1) of XA, YA, YB, YC (11, 12) at R."""
    Pya, Qya = _y_family(True)
    _, Qyc = _y_family(False)
    f = {"XA": [2**k * sum(_pxa(1, k - q, q) for q in range(k + 1)) for k in range(K)],
         "YA": [2**k * sum(Pya(1, k - q, q) for q in range(k + 1)) for k in range(K)],
         "YB": [2 * 2**k * sum(Qya(1, k - q, q) for q in range(k + 1)) for k in range(K)],
         "YC": [2**k * sum(Qyc(1, k - q, q) for q in range(k + 1)) for k in range(K)]}
    x = 1.0 / (2.0 * R)

    def ev(name, parity):
        return sum(f[name][k] * x**k for k in range(K) if k % 2 == parity)
    return {"XA11": ev("XA", 0), "XA12": -ev("XA", 1), "YA11": ev("YA", 0), "YA12": -ev("YA", 1),
            "YB11": ev("YB", 1), "YB12": -ev("YB", 0), "YC11": ev("YC", 0), "YC12": ev("YC", 1)}


def far_series(R):
    l = 2.0 / R
    return {"icep": np.array([-9 / 8 * l**2 + 11 / 16 * l**4 - 27 / 64 * l**5,
                              9 / 16 * l**2 - 11 / 32 * l**4 + 27 / 64 * l**5, 11 / 16 * l**4]),
            "dep": np.array([-1 / 8 * l**4 + 3 / 32 * l**5, 1 / 16 * l**4 - 3 / 64 * l**5,
                             -1 / 8 * l**4 + 3 / 64 * l**5])}


# ---------------------------------------------------------------------------------------------
# electric problem
# ---------------------------------------------------------------------------------------------
def test_isolated_sphere_potential_slip_stresslet():
    iso = ts.isolated_sphere()
    x = iso["x"]
    s = np.sqrt(1 - x**2)
    # exact to rounding: the truncated expansion contains the exact (degree-1, -2) solution
    np.testing.assert_allclose(iso["psi"], -1.5 * x, atol=1e-13)
    # slip points from the poles to the equator: positive along theta_hat for 0 < theta < pi/2
    np.testing.assert_allclose(iso["slip_theta"], 2.25 * s * x, atol=1e-13)
    # stresslet S = -2 pi c_2 (ee - I/3) from the degree-2 pressure coefficient (far field
    # u_r = c_2 P_2 / (2 r^2) = -3/(8 pi) r.S.r / r^2); it must be 9 pi; the sphere does not move
    assert abs(-2 * math.pi * iso["p_coef"][1] - 9 * math.pi) < 1e-12
    assert abs(iso["U"]) < 1e-14


@pytest.mark.parametrize("R", [2.05, 3.0])
@pytest.mark.parametrize("m", [0, 1])
def test_electric_matches_bispherical_series(R, m):
    x, spheres = ts.surface_potential(R, m)
    psi_b = spheres[1][0]
    ref = bispherical_psi(R, m, x)
    if m == 0:
        ref = ref - 0.5 * np.sum(np.polynomial.legendre.leggauss(x.size)[1] * ref)
    # both series converge geometrically; 1e-9 of the O(1) potential is well above either
    # truncation (1e-11) and far below any modelling error worth catching
    np.testing.assert_allclose(psi_b, ref, atol=1e-9)
    # antisymmetry of the pair: psi_a(theta) = -psi_b(pi - theta) (m = 0), +psi_b(pi - theta) (m = 1)
    psi_a = spheres[0][0]
    np.testing.assert_allclose(psi_a, (-1 if m == 0 else 1) * psi_b[::-1], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Stokes problem
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("R", [2.01, 2.1, 3.0])
def test_stimson_jeffery_drag(R):
    F, _ = ts.resistance(R, 0, [[1.0], [1.0]])
    # both series are converged to < 1e-11; 1e-9 leaves room for rounding in the 400-term solve
    np.testing.assert_allclose(-F / (6 * math.pi), stimson_jeffery(R), rtol=1e-9)


@pytest.mark.parametrize("R", [4.0, 6.0])
def test_jeffrey_onishi_resistance_functions(R):
    jo = jeffrey_onishi(R)
    Fz, _ = ts.resistance(R, 0, [[1.0], [0.0]])
    Fx, Ty = ts.resistance(R, 1, [[1.0, 0.0], [0.0, 0.0]])
    Fr, Tr = ts.resistance(R, 1, [[0.0, 1.0], [0.0, 0.0]])
    # series truncated at K = 36 terms in 1/(2R): remainder ~ (2/R)^36 < 1e-10 at R = 4
    tol = 1e-9
    assert abs(-Fz[0] / (6 * math.pi) - jo["XA11"]) < tol
    assert abs(-Fz[1] / (6 * math.pi) - jo["XA12"]) < tol
    assert abs(-Fx[0] / (6 * math.pi) - jo["YA11"]) < tol
    assert abs(-Fx[1] / (6 * math.pi) - jo["YA12"]) < tol
    # torques from translating a (JO: L = 4 pi YB eps.d U with d = e_z from a to b; for the
    # partner's torque d is reversed, hence the sign of the 12 term)
    assert abs(Ty[0] / (4 * math.pi) - jo["YB11"]) < tol
    assert abs(-Ty[1] / (4 * math.pi) - jo["YB12"]) < tol
    assert abs(-Tr[0] / (8 * math.pi) - jo["YC11"]) < tol
    assert abs(-Tr[1] / (8 * math.pi) - jo["YC12"]) < tol
    # Lorentz reciprocity: F_i(Omega_j = 1) = T_j(U_i = 1)
    _, Tb = ts.resistance(R, 1, [[0.0, 0.0], [1.0, 0.0]])
    assert abs(Fr[0] - Ty[0]) < 1e-12 and abs(Fr[1] - Tb[0]) < 1e-12


def test_batchelor_mobility_far_field():
    R = 20.0
    ua = ts.mobility(R, 0, [6 * math.pi, 0.0])
    ux = ts.mobility(R, 1, [6 * math.pi, 0.0], [0.0, 0.0])
    # Batchelor (1976), equal spheres: A11 = 1 - 15/4 R^-4 + 11/2 R^-6 + O(R^-8),
    # A12 = 3/2 R^-1 - R^-3 + 75/4 R^-7 + O(R^-9), B11 = 1 - 17/16 R^-6 + O(R^-8),
    # B12 = 3/4 R^-1 + 1/2 R^-3 + O(R^-9). Tolerances: a generous multiple of the next order.
    assert abs(ua[0] - (1 - 15 / 4 / R**4 + 5.5 / R**6)) < 50 / R**8
    assert abs(ua[1] - (1.5 / R - 1 / R**3 + 18.75 / R**7)) < 100 / R**9
    assert abs(ux[0] - (1 - 17 / 16 / R**6)) < 3 / R**8
    assert abs(ux[2] - (0.75 / R + 0.5 / R**3)) < 1 / R**9


# ---------------------------------------------------------------------------------------------
# pair functions
# ---------------------------------------------------------------------------------------------
def test_bad_input():
    for R in (2.0, 1.5, float("nan")):
        with pytest.raises(ValueError):
            ts.solve(R)


def test_signs_attract_aligned_repel_side_by_side():
    for R in (2.05, 3.0):
        res = ts.solve(R)
        for mech in ts.MECHANISMS:
            A, B, _ = res[mech]
            assert A < 0 and B > 0, (R, mech, res[mech])


def test_far_field_series_and_residual_exponent():
    Rs = np.array([10.0, 14.0, 20.0, 28.0])
    res = {m: [] for m in ts.MECHANISMS}
    for R in Rs:
        out = ts.solve(R)
        for m in ts.MECHANISMS:
            res[m].append(np.array(out[m]) - far_series(R)[m])
    lam = 2 / Rs
    for m in ts.MECHANISMS:
        r = np.abs(np.array(res[m]))
        # including the lambda^5 terms, the residual is O(lambda^6): bounded by lambda^6 itself
        assert np.all(r <= lam[:, None]**6), (m, r)
        # ... and it decays at least like R^-5 (log-log slope of the largest component)
        big = r.max(axis=1)
        slope = np.polyfit(np.log(Rs), np.log(big), 1)[0]
        assert slope < -5.0, (m, slope)


def test_convergence_in_truncation_order():
    # the solver's own estimate (L -> 1.25 L) and an independent check with L -> 1.6 L
    res = ts.solve_converged(2.1)
    assert max(res["error"].values()) < 1e-8
    finer = ts.solve(2.1, int(1.6 * res["L_coarse"]))
    for m in ts.MECHANISMS:
        v, f = np.array(res[m]), np.array(finer[m])
        assert np.max(np.abs(v - f)) / np.max(np.abs(f)) < 1e-8
    res = ts.solve_converged(2.005)
    assert max(res["error"].values()) < 1e-5


def test_symmetric_pair_velocities():
    # U_b = -U_a for identical spheres (point symmetry): the solver computes both independently
    for m, forces in ((0, [1.0, -1.0]), (1, [1.0, -1.0])):
        u = ts.mobility(2.3, m, forces, None if m == 0 else [0.0, 0.0])
        if m == 0:
            assert abs(u[0] + u[1]) < 1e-12
        else:
            assert abs(u[0] + u[2]) < 1e-12 and abs(u[1] - u[3]) < 1e-12


# ---------------------------------------------------------------------------------------------
# shipped tables
# ---------------------------------------------------------------------------------------------
def _tables():
    tab = np.load(os.path.join(ts.DATA_DIR, ts.TABLE_FILE))
    with open(os.path.join(ts.DATA_DIR, ts.META_FILE)) as fh:
        meta = json.load(fh)
    return tab, meta


def test_table_metadata():
    tab, meta = _tables()
    assert meta["generator_version"] == ts.GENERATOR_VERSION
    R = tab["R"]
    # the same formula; NumPy's SIMD exp/cos may round an element differently by alignment (1 ulp seen)
    np.testing.assert_allclose(R, ts.table_nodes(meta["n_nodes"], meta["R_min"], meta["R_max"]), rtol=4.5e-16, atol=0)
    for m in ts.MECHANISMS:
        err = tab[f"{m}_error"]
        assert np.all(err[R >= 2.1] < 1e-8) and np.all(err < 1e-5)
    size = sum(os.path.getsize(os.path.join(ts.DATA_DIR, f)) for f in (ts.TABLE_FILE, ts.META_FILE))
    assert size < 1_000_000


def test_tables_match_fresh_solve():
    tab, _ = _tables()
    R = tab["R"]
    # a few nodes spread over the range; cheap ones (R > 2.05) in the fast suite
    for i in (int(np.argmin(np.abs(R - 2.06))), int(np.argmin(np.abs(R - 3.0))), len(R) - 1):
        fresh = ts.solve(R[i], int(tab["L"][i]))
        for m in ts.MECHANISMS:
            # same L, same nodes: only BLAS rounding differs
            np.testing.assert_allclose(fresh[m], tab[m][i], rtol=1e-10, atol=1e-13)


@pytest.mark.slow
def test_tables_match_fresh_solve_near_contact():
    tab, _ = _tables()
    for i in (0, 5):
        fresh = ts.solve(tab["R"][i], int(tab["L"][i]))
        for m in ts.MECHANISMS:
            np.testing.assert_allclose(fresh[m], tab[m][i], rtol=1e-9, atol=1e-12)
