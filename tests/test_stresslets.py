"""Exact two-sphere stresslets (dipjax.twosphere, dipjax.nearfield.pair_stresslets) against
independent results.

Independent references, derived here by hand (not by the solver):
  - isolated sphere: ICEO stresslet 9 pi (ee - I/3) (squirmer B2 = 9/4: (4 pi/3) B2 (3ee - I));
    Maxwell moment -(1/2) int |grad_s phi|^2 nn dA with |grad_s phi| = (3/2) sin(theta).
  - far field, O(R^-3): sphere a sits in the local field E = e + A/(2 R^3), A = (I - 3nn).e (the
    partner's insulating-sphere dipole), and in the partner's stresslet flow
    u' = -(3/8 pi) x (x.S.x)/r^5, p' = -(3/4 pi) x.S.x/r^5, S = 9 pi (ee - I/3). Then
      S^ICEP = 9 pi (EE - E^2 I/3) linearised = (9 pi/2) R^-3 [Ae + eA - (2/3)(A.e) I],
      S^H    = (20 pi/3) E'(x_a) - (4 pi/3) p'(x_a) I        (Faxen + the pressure moment),
      S^DEP  = [-pi E^2 I + (3 pi/5)(EE - E^2 I/3)] linearised  (Maxwell moment),
    with a residual O(R^-5) (the next couplings: field gradient squared, Faxen's Laplacian term).
  - near field (m = 0 parts): S^H = (20 pi/3)(E' + Lap E'/10) - (4 pi/3) p' I from the partner's
    Lamb series differentiated on the axis, versus the solver's own degree-2 coefficient.
  - method of reflections to O(R^-5), every azimuthal order m = 0, 1, 2 apart (`_reflection`):
    sphere a in the partner's isolated-sphere fields, each exact in closed form (its dipole
    potential; its squirmer flow, stresslet plus potential quadrupole), with the exact single-sphere
    responses: the insulating sphere's surface potential 2 phi(x) - int_0^1 phi(t x) dt, the slip's
    own stresslet (reciprocal theorem), the Maxwell moment, and Faxen's law with the pressure moment.
    No twin expansion, no Galerkin projection, no azimuthal split: 3-D quadrature on the sphere.
    What it leaves out (the partner's response to a's fields) enters at O(R^-6).
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dipjax import nearfield as nf
from dipjax import twosphere as ts

Z = np.array([0.0, 0.0, 1.0])


def _field(th):
    return np.array([math.sin(th), 0.0, math.cos(th)])


def _tensor_from_components(comp, th):
    """Sphere a's stresslet for R along z and field (sin th, 0, cos th) from the six components:
    S(e) = cos^2 S_par + sin^2 S_perp + cos sin S_cross (bilinear in e), numpy."""
    zz_par, xx_par, zz_perp, xx_perp, yy_perp, xz = comp
    c, s = math.cos(th), math.sin(th)
    S = c * c * np.diag([xx_par, xx_par, zz_par]) + s * s * np.diag([xx_perp, yy_perp, zz_perp])
    S[0, 2] = S[2, 0] = c * s * xz
    return S


def _reference_far_field(R, th):
    """The hand-derived O(R^-3) pair stresslets (module docstring) for R along z, field at th."""
    e, n = _field(th), Z
    c = e @ n
    eye = np.eye(3)
    A = e - 3 * c * n
    sym = np.outer(A, e) + np.outer(e, A)
    icep = 4.5 * math.pi / R**3 * (sym - 2 / 3 * (A @ e) * eye)
    h = 7.5 * math.pi / R**3 * ((eye - 3 * np.outer(n, n)) - 3 * c * (np.outer(e, n) + np.outer(n, e))
                                - 3 * c * c * (eye - 5 * np.outer(n, n))) + 9 * math.pi * (c * c - 1 / 3) / R**3 * eye
    dep = -math.pi * (A @ e) / R**3 * eye + 0.3 * math.pi / R**3 * (sym - 2 / 3 * (A @ e) * eye)
    return {"icep": icep, "h": h, "dep": dep}


def _paper(R, th):
    """The paper's eqs. (11) and (12) as printed (prefactors 9/16 and 45/32), R along z."""
    e, n = _field(th), Z
    c = e @ n
    eye = np.eye(3)
    A = (eye - 3 * np.outer(n, n)) @ e
    icep = 9 / 16 / R**3 * (np.outer(A, e) + np.outer(e, A))
    h = 45 / 32 / R**3 * ((eye - 3 * np.outer(n, n)) - 3 * c * (np.outer(e, n) + np.outer(n, e))
                          - 3 * c * c * (eye - 5 * np.outer(n, n)))
    return icep, h


ANGLES = (0.0, 0.5, 1.1, math.pi / 2)


# ---------------------------------------------------------------------------------------------
# solver
# ---------------------------------------------------------------------------------------------
def test_isolated_sphere_two_readings_and_analytic_limit():
    iso = ts.isolated_stresslets()
    expect = np.array([6, -3, -3, 6, -3, 9]) * math.pi  # 9 pi (ee - I/3) for e = z, e = x, and xz
    # degree-2 Lamb coefficient and the slip integral: two formulas, one answer, to rounding
    np.testing.assert_allclose(iso["moment"], expect, rtol=1e-13)
    np.testing.assert_allclose(iso["slip"], expect, rtol=1e-13)
    # Maxwell moment: -pi I + (3 pi/5)(ee - I/3), from int sin^2 nn over the sphere by hand
    np.testing.assert_allclose(iso["maxwell"], np.array([-0.6, -1.2, -1.2, -0.6, -1.2, 0.6]) * math.pi, rtol=1e-13)
    np.testing.assert_allclose(ts.isolated_stresslet_components("icep"), expect, rtol=1e-15)


def test_pair_parts_vanish_far_apart():
    res = ts.solve(200.0)
    for m in ts.STRESSLET_MECHANISMS:
        # pair parts decay as R^-3: |S| R^3 stays O(100) (the far-field coefficients, pi * 36 at most)
        assert np.max(np.abs(res["stresslet"][m])) * 200.0**3 < 150.0


@pytest.fixture(scope="module")
def far_solves():
    return {R: ts.solve(R) for R in (10.0, 20.0, 40.0)}


@pytest.mark.parametrize("mech", ts.STRESSLET_MECHANISMS)
def test_far_field_leading_terms_and_residual_order(far_solves, mech):
    res = {}
    for R, sol in far_solves.items():
        res[R] = max(np.max(np.abs(_tensor_from_components(sol["stresslet"][mech][0], th)
                                   - _reference_far_field(R, th)[mech])) for th in ANGLES)
        lead = max(np.max(np.abs(_reference_far_field(R, th)[mech])) for th in ANGLES)
        # the residual is small relative to the leading term: O(R^-2) relative, < 0.2 at R = 10
        assert res[R] < 0.2 * lead, (R, mech, res[R], lead)
    # observed order of the residual between R = 20 and 40: at least 4 (expected 5)
    order = math.log(res[20.0] / res[40.0]) / math.log(2.0)
    assert order > 4.0, (mech, order)


def test_far_field_coefficients_in_nearfield_match_the_derivation():
    for mech in ts.STRESSLET_MECHANISMS:
        comp = np.asarray(nf.far_field_stresslet_components(jnp.asarray(7.0), mech))
        for th in ANGLES:
            np.testing.assert_allclose(_tensor_from_components(comp, th), _reference_far_field(7.0, th)[mech],
                                       atol=1e-14)


def test_paper_eqs_11_12_differ_from_the_exact_leading_terms(far_solves):
    """The finding: eq. 11 is 1/(8 pi) of the exact slip stresslet plus a spurious trace; eq. 12 is
    3/(16 pi) of the deviatoric Faxen stresslet and lacks the pressure moment, so the leading-order
    particle pressure has the opposite sign of the paper's (tests at R = 40, residual ~ 1e-3)."""
    R = 40.0
    sol = far_solves[R]
    for th in ANGLES:
        e = _field(th)
        c2 = e[2] ** 2
        icep = _tensor_from_components(sol["stresslet"]["icep"][0], th)
        h = _tensor_from_components(sol["stresslet"]["h"][0], th)
        p_icep, p_h = _paper(R, th)
        dev = lambda S: S - np.trace(S) / 3 * np.eye(3)  # noqa: E731
        scale = 36 * math.pi / R**3
        # slip stresslet: traceless exactly (tangential slip), to the rounding of the pair part
        # (the isolated 9 pi ~ 30 subtracted: ~1e-14); deviatoric part = 8 pi x eq. 11's
        assert abs(np.trace(icep)) < 1e-13
        np.testing.assert_allclose(dev(icep), 8 * math.pi * dev(p_icep), atol=5e-3 * scale)
        assert abs(np.trace(p_icep) - 9 / 8 * (1 - 3 * c2) / R**3) < 1e-15
        # hydrodynamic part: deviatoric = (16 pi/3) x eq. 12; trace 9 pi (3c^2 - 1) / R^3, eq. 12 has 0
        np.testing.assert_allclose(dev(h), 16 * math.pi / 3 * dev(p_h), atol=5e-3 * scale)
        np.testing.assert_allclose(np.trace(h), 9 * math.pi * (3 * c2 - 1) / R**3, atol=5e-3 * scale)
        assert abs(np.trace(p_h)) < 1e-15
        # total trace: exact = -8 pi x the paper's (opposite sign), where it is not zero
        if abs(3 * c2 - 1) > 0.1:
            ratio = np.trace(icep + h) / np.trace(p_icep + p_h)
            assert abs(ratio + 8 * math.pi) < 0.05 * 8 * math.pi, (th, ratio)


def _ambient_potential(x, R, e):
    """The unit field plus the partner's (centre R z) insulating-sphere dipole -(1/2) e.y/|y|^3,
    y = x - R z, at points x (..., 3): (phi (...), grad phi (..., 3))."""
    y = x - np.array([0.0, 0.0, R])
    r = np.linalg.norm(y, axis=-1, keepdims=True)
    ey = y @ e
    return -(x @ e) - 0.5 * ey / r[..., 0] ** 3, -e - 0.5 * (e / r**3 - 3 * ey[..., None] * y / r**5)


def _sphere_quadrature(n_theta=24, n_phi=48):
    """Gauss-Legendre in cos(theta) x uniform phi on the unit sphere: exact for degree < 2 n_theta,
    azimuthal order < n_phi (the integrands here are degree <= 2 K + 2 with K ~ 8 significant)."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    ph = 2 * math.pi * np.arange(n_phi) / n_phi
    X, P = np.meshgrid(x, ph, indexing="ij")
    s = np.sqrt(1 - X**2)
    n = np.stack([s * np.cos(P), s * np.sin(P), X], -1).reshape(-1, 3)
    return n, np.repeat(w, n_phi) * (2 * math.pi / n_phi)


def _hessian_of_quadrupole(M, y):
    """d_i d_j (y.M.y / |y|^5) for a traceless symmetric M (3, 3), at y (3,)."""
    r2, My = y @ y, M @ y
    q = y @ My
    return (2 * M * r2**-2.5 - 10 * (np.outer(My, y) + np.outer(y, My)) * r2**-3.5
            - 5 * q * np.eye(3) * r2**-3.5 + 35 * q * np.outer(y, y) * r2**-4.5)


#: The partner's isolated squirmer flow (slip (9/4)(e.n)(e.n n - e), B2 = 9/4): stresslet flow
#: u = -(3/8 pi) y (y.S.y)/|y|^5, S = 9 pi D, pressure p = -(3/4 pi) y.S.y/|y|^5, plus the potential
#: quadrupole grad Phi, Phi = -(B2/2) y.D.y/|y|^5; D = ee - I/3. Checked in the test below.
_PRESSURE_FACTOR = -3 / (4 * math.pi)
_QUADRUPOLE_FACTOR = -9 / 8


def _partner_flow(x, R, e):
    """The partner's isolated ICEO flow and pressure at points x (..., 3)."""
    y = x - np.array([0.0, 0.0, R])
    D = np.outer(e, e) - np.eye(3) / 3
    r2 = np.sum(y * y, -1)[..., None]
    q = np.einsum("...i,ij,...j->...", y, D, y)[..., None]
    u = (-(27 / 8) * q * r2**-2.5 * y
         + _QUADRUPOLE_FACTOR * (2 * (y @ D) * r2**-2.5 - 5 * q * y * r2**-3.5))
    return u, 9 * math.pi * _PRESSURE_FACTOR * q[..., 0] * r2[..., 0] ** -2.5


def _reflection(R, e):
    """First-reflection pair stresslets (3, 3) of sphere a (at 0) in field e, partner at R z:
    {"icep", "h", "dep"} as in twosphere.solve (isolated parts subtracted); error O(R^-6)."""
    n, w = _sphere_quadrature()
    # insulating sphere in an ambient potential sum_k phi_k (degree k): surface value
    # sum_k (2k+1)/(k+1) phi_k = 2 phi(x) - int_0^1 phi(t x) dt (since phi_k(t x) = t^k phi_k(x))
    t, wt = np.polynomial.legendre.leggauss(24)
    t, wt = 0.5 * (t + 1), 0.5 * wt
    phi, grad = _ambient_potential(n, R, e)
    phi_t, grad_t = _ambient_potential(t[:, None, None] * n[None], R, e)
    psi = 2 * phi - wt @ phi_t
    psi = psi - w @ psi / (4 * math.pi)                      # conductor: zeta = phi0 - phi
    g = 2 * grad - np.einsum("t,tpi->pi", wt * t, grad_t)    # gradient of the same solid extension
    gs = g - np.sum(g * n, -1, keepdims=True) * n
    slip = -psi[:, None] * gs
    un = n[:, :, None] * slip[:, None, :]
    icep = -2.5 * np.einsum("p,pij->ij", w, un + np.swapaxes(un, 1, 2))
    maxwell = -0.5 * np.einsum("p,pi,pj->ij", w * np.sum(gs * gs, -1), n, n)
    # Faxen's law in the partner's flow at a's centre (grad^2 u' = grad p': Lap E' = grad grad p')
    y = -np.array([0.0, 0.0, R])
    D = np.outer(e, e) - np.eye(3) / 3
    S = 9 * math.pi * D
    r2, Sy = y @ y, S @ y
    A = y @ Sy
    grad_u = (-(3 / (8 * math.pi)) * (2 * np.outer(y, Sy) + A * np.eye(3) - 5 * A * np.outer(y, y) / r2) * r2**-2.5
              + _QUADRUPOLE_FACTOR * _hessian_of_quadrupole(D, y))
    E = 0.5 * (grad_u + grad_u.T)
    h = (20 * math.pi / 3 * (E + _PRESSURE_FACTOR * _hessian_of_quadrupole(S, y) / 10)
         - 4 * math.pi / 3 * _PRESSURE_FACTOR * A * r2**-2.5 * np.eye(3))
    iso = lambda m: _tensor_from_components(ts.isolated_stresslet_components(m), math.acos(e[2]))
    return {"icep": icep - iso("icep"), "h": h, "dep": maxwell - iso("dep")}


def _azimuthal_parts(comp):
    """The six components by azimuthal order: m = 0 (zz_par, xx_par, zz_perp, (xx+yy)_perp/2),
    m = 1 (xz_cross), m = 2 (xx_perp - yy_perp)."""
    zz_par, xx_par, zz_perp, xx_perp, yy_perp, xz = comp
    return {"m=0": np.array([zz_par, xx_par, zz_perp, 0.5 * (xx_perp + yy_perp)]),
            "m=1": np.array([xz]), "m=2": np.array([xx_perp - yy_perp])}


def _reflection_components(R):
    fields = {th: _reflection(R, _field(th)) for th in (0.0, math.pi / 4, math.pi / 2)}
    return {m: np.array([fields[0.0][m][2, 2], fields[0.0][m][0, 0], fields[math.pi / 2][m][2, 2],
                         fields[math.pi / 2][m][0, 0], fields[math.pi / 2][m][1, 1],
                         2 * fields[math.pi / 4][m][0, 2]]) for m in ts.STRESSLET_MECHANISMS}


def test_reflection_partner_flow_is_the_isolated_squirmer():
    """The closed forms in `_partner_flow`: the slip on the partner's surface, incompressibility and
    Stokes' equations (central differences, h = 1e-3: error ~ h^2 ~ 1e-6 of O(1) fields)."""
    e = np.array([0.36, 0.48, 0.8])
    R = 5.0
    n, _ = _sphere_quadrature(6, 12)
    u, _ = _partner_flow(np.array([0.0, 0.0, R]) + n, R, e)
    np.testing.assert_allclose(u, -(9 / 4) * (n @ e)[:, None] * (e - (n @ e)[:, None] * n), atol=1e-14)
    x, h = np.array([0.3, -0.2, 0.4]), 1e-3
    steps = h * np.eye(3)
    dudx = [(_partner_flow(x + d, R, e)[0] - _partner_flow(x - d, R, e)[0]) / (2 * h) for d in steps]
    lap = sum(_partner_flow(x + d, R, e)[0] + _partner_flow(x - d, R, e)[0] - 2 * _partner_flow(x, R, e)[0]
              for d in steps) / h**2
    grad_p = np.array([(_partner_flow(x + d, R, e)[1] - _partner_flow(x - d, R, e)[1]) / (2 * h) for d in steps])
    assert abs(sum(dudx[k][k] for k in range(3))) < 1e-6
    np.testing.assert_allclose(lap, grad_p, atol=1e-5)
    # the quadrupole Hessian against differences of y.M.y/|y|^5
    M = np.outer(e, e) - np.eye(3) / 3
    f = lambda y: (y @ M @ y) / (y @ y) ** 2.5
    y = x - np.array([0.0, 0.0, R])
    fd = np.array([[(f(y + a + b) - f(y + a - b) - f(y - a + b) + f(y - a - b)) / (4 * h * h) for b in steps]
                   for a in steps])
    np.testing.assert_allclose(_hessian_of_quadrupole(M, y), fd, atol=1e-7)


@pytest.mark.parametrize("mech", ts.STRESSLET_MECHANISMS)
def test_method_of_reflections_to_order_R_minus_5_for_every_m(far_solves, mech):
    """The solver's m = 0, 1 and 2 parts against the first reflection, which is exact through
    O(R^-5): the residual falls as R^-6 (the partner's response to a's fields), for each azimuthal
    order apart, and it is far below the solver's own R^-5 part (so that part is checked too)."""
    res, beyond = {}, {}
    for R, sol in far_solves.items():
        exact = sol["stresslet"][mech][0]
        ref = _azimuthal_parts(_reflection_components(R)[mech])
        lead = _azimuthal_parts(np.asarray(nf.far_field_stresslet_components(jnp.asarray(R), mech)))
        ex = _azimuthal_parts(exact)
        res[R] = {m: np.abs(ex[m] - ref[m]) for m in ex}
        beyond[R] = {m: np.abs(ex[m] - lead[m]) for m in ex}   # the solver's O(R^-5) and higher
    for m in res[20.0]:
        # observed order between R = 20 and 40: expected 6 (8 for h's m = 2, whose R^-6 term
        # vanishes); an error d in an R^-5 coefficient drops it below 5.5 once d > ~0.03 |c6|
        order = np.log(res[20.0][m] / res[40.0][m]) / math.log(2.0)
        assert np.all(order > 5.5), (mech, m, order)
        # the R^-5 part is resolved: the residual is < 10% of it at R = 40 (measured 0.002-7.4%,
        # shrinking as 1/R), i.e. each R^-5 coefficient is checked to better than 10%
        assert np.all(res[40.0][m] < 0.1 * beyond[40.0][m]), (mech, m, res[40.0][m], beyond[40.0][m])


@pytest.mark.parametrize("R", [2.01, 2.05, 3.0])
def test_truncation_convergence(R):
    L = ts.truncation(R)
    coarse, fine = ts.solve(R, L), ts.solve(R, int(math.ceil(1.5 * L)))
    for m in ts.STRESSLET_MECHANISMS:
        a, b = coarse["stresslet"][m], fine["stresslet"][m]
        # the brief's target: 1e-8 relative to the mechanism's largest component at this R
        assert np.max(np.abs(a - b)) < 1e-8 * np.max(np.abs(b)), (R, m, np.max(np.abs(a - b)))


@pytest.mark.parametrize("R", [2.05, 3.0])
def test_both_spheres_have_the_same_stresslet(R):
    """Inversion through the midpoint swaps the spheres, keeps rank-2 tensors and (the problem
    being quadratic in e) the physics: S_b = S_a. The solver does not impose it: each sphere has
    its own unknowns, the mirror symmetry only appears in the solution."""
    res = ts.solve(R)
    for m in ts.STRESSLET_MECHANISMS:
        S = res["stresslet"][m]
        np.testing.assert_allclose(S[1], S[0], atol=1e-11 * np.max(np.abs(S)))


def _axis_fields(sys0, coef, R):
    """Sphere b's decaying series (centre z = R) on the axis at sphere a's centre: E'_zz = du_z/dz,
    p', d^2 p'/dz^2, from the Lamb families at theta_b = pi (r = R - z, d/dz = -d/dr)."""
    L = sys0.L
    n = np.arange(1, L + 1)
    Y = (-1.0) ** n                                   # P_n(-1)
    c_phi, c_p = coef[2 * L:3 * L], coef[3 * L:4 * L]
    alpha = (n + 1.0) / (2.0 * (2 * n - 1.0))
    # u_z = -u_r; du_z/dz = d(u_r)/dr: phi family u_r = -(n+1) r^-(n+2) Y, p family u_r = alpha r^-n Y
    dur = np.sum(c_phi * (n + 1.0) * (n + 2.0) * R ** -(n + 3.0) * Y) + np.sum(c_p * alpha * (-n) * R ** -(n + 1.0) * Y)
    p = np.sum(c_p * R ** -(n + 1.0) * Y)
    d2p = np.sum(c_p * (n + 1.0) * (n + 2.0) * R ** -(n + 3.0) * Y)
    return dur, p, d2p


@pytest.mark.parametrize("R", [2.5, 3.5])
def test_hydrodynamic_part_equals_faxen_of_the_partner_field(R):
    """S^H (solver: own degree-2 coefficient + partner pressure - slip integral) against Faxen's
    law applied to the partner's series alone: (20 pi/3)(E' + Lap E'/10) - (4 pi/3) p' I, with
    E'_xx = -E'_zz/2 and Lap E'_xx = -(1/2) d^2p'/dz^2 on the axis (axisymmetric, incompressible,
    p' harmonic). m = 0 parts: field along R (zz_par, xx_par) and the perpendicular field's
    axisymmetric part (zz_perp, (xx_perp + yy_perp)/2)."""
    L = ts.truncation(R)
    sol = ts._solution((0.0, R), L, 2 * L + 48)
    sys0 = sol["systems"][0]
    c0 = sol["coef"][0]
    h = ts._stresslets(sol, 0)["h"]
    for row, (zz, xx) in ((0, (h[0], h[1])), (1, (h[2], 0.5 * (h[3] + h[4])))):
        dur, p, d2p = _axis_fields(sys0, c0[row], R)
        fax_zz = 20 * math.pi / 3 * (dur + d2p / 10) - 4 * math.pi / 3 * p
        fax_xx = 20 * math.pi / 3 * (-dur / 2 - d2p / 20) - 4 * math.pi / 3 * p
        # both sides converge geometrically in L; 1e-9 of the component scale
        scale = max(abs(zz), abs(xx))
        assert abs(fax_zz - zz) < 1e-9 * scale and abs(fax_xx - xx) < 1e-9 * scale, (row, fax_zz, zz, fax_xx, xx)


# ---------------------------------------------------------------------------------------------
# tables and interpolation
# ---------------------------------------------------------------------------------------------
def test_far_powers_one_home():
    assert nf._FAR_POWERS == ts.FAR_POWERS


@pytest.mark.parametrize("R", [2.013, 2.37, 3.3, 5.7, 12.3, 33.0])
def test_pair_stresslets_match_fresh_solves(R):
    fresh = ts.solve(R)
    for m in ts.STRESSLET_MECHANISMS:
        got = np.asarray(nf.pair_stresslet_components(jnp.asarray(R), m))
        ref = fresh["stresslet"][m][0]
        # interpolation between nodes: 1e-8 relative to the mechanism's largest component
        assert np.max(np.abs(got - ref)) < 1e-8 * np.max(np.abs(ref)), (R, m, got - ref)


def test_pair_stresslets_tensor_symmetry_and_shape():
    rng = np.random.default_rng(3)
    R = rng.normal(size=(5, 3))
    R = R / np.linalg.norm(R, axis=1, keepdims=True) * rng.uniform(2.05, 6.0, size=(5, 1))
    e = np.array([0.2, -0.4, 0.9])
    for m in ts.STRESSLET_MECHANISMS:
        S = np.asarray(nf.pair_stresslets(jnp.asarray(R), e, m))
        assert S.shape == (5, 2, 3, 3)
        np.testing.assert_allclose(S, np.swapaxes(S, -1, -2), atol=1e-15)     # symmetric
        np.testing.assert_allclose(S[:, 0], S[:, 1], atol=0)                   # S_b = S_a
        np.testing.assert_allclose(np.asarray(nf.pair_stresslets(jnp.asarray(-R), e, m)), S, atol=1e-14)  # even
        np.testing.assert_allclose(np.asarray(nf.pair_stresslets(jnp.asarray(R), -e, m)), S, atol=1e-14)  # e -> -e
        # rotation covariance: S(Q R, Q e) = Q S(R, e) Q^T
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        SQ = np.asarray(nf.pair_stresslets(jnp.asarray(R @ Q.T), Q @ e, m))
        np.testing.assert_allclose(SQ, np.einsum("ij,npjk,lk->npil", Q, S, Q), atol=1e-12)
    # against the component frame: R along z, field in the xz plane
    comp = np.asarray(nf.pair_stresslet_components(jnp.asarray(3.0), "h"))
    for th in ANGLES:
        S = np.asarray(nf.pair_stresslets(jnp.asarray(3.0 * Z), _field(th), "h"))[0]
        np.testing.assert_allclose(S, _tensor_from_components(comp, th), atol=1e-13)


def test_pair_stresslets_gradient_matches_finite_difference():
    Rvec = jnp.array([0.5, -0.3, 2.2])
    e = jnp.array([0.3, 0.0, 1.0])
    w = jnp.array([[1.0, 0.3, -0.2], [0.3, -0.5, 0.7], [-0.2, 0.7, 0.4]])
    for m in ts.STRESSLET_MECHANISMS:
        f = lambda r: jnp.sum(nf.pair_stresslets(r, e, m)[0] * w)  # noqa: E731
        g = np.asarray(jax.grad(f)(Rvec))
        h = 1e-6
        fd = np.array([(float(f(Rvec.at[k].add(h))) - float(f(Rvec.at[k].add(-h)))) / (2 * h) for k in range(3)])
        # central differences: O(h^2) truncation, O(eps/h) ~ 1e-10 rounding on values O(10)
        np.testing.assert_allclose(g, fd, atol=1e-7 * max(1.0, np.max(np.abs(fd))))


def test_pair_stresslets_outside_the_table_and_bad_input():
    for m in ts.STRESSLET_MECHANISMS:
        lo = np.asarray(nf.pair_stresslet_components(jnp.array([0.0, 1.5, 2.0, 2.0005, nf.R_MIN]), m))
        np.testing.assert_allclose(lo, np.tile(lo[-1], (5, 1)), rtol=0, atol=0)  # held below R_MIN
        r = nf.R_FAR
        a = np.asarray(nf.pair_stresslet_components(jnp.array([r - 1e-9, r + 1e-9, 2 * r]), m))
        np.testing.assert_allclose(a[0], a[1], rtol=1e-8)                       # continuous at R_FAR
        np.testing.assert_allclose(a[2], a[1] / 8, rtol=1e-8)                   # R^-3 beyond
    with pytest.raises(ValueError, match="mechanism"):
        nf.pair_stresslets(jnp.ones(3) * 2, Z, "maxwell")


# ---------------------------------------------------------------------------------------------
# velocity tables beyond R = 8 (issue 14 item 5)
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("R", [8.7, 13.1, 24.9, 49.0])
def test_pair_functions_exact_to_R_50(R):
    fresh = ts.solve(R)
    for m in nf.MECHANISMS:
        got = np.array([float(f) for f in nf.pair_functions(jnp.asarray(R), m)])
        ref = np.array(fresh[m])
        # 1e-8 relative to each function (each decays with its own power of 1/R)
        np.testing.assert_allclose(got, ref, rtol=1e-8, atol=0)


# ---------------------------------------------------------------------------------------------
# the observable (dipjax.observables.exact)
# ---------------------------------------------------------------------------------------------
def _config(n=40, L=12.0, seed=0):
    """Random non-overlapping spheres (rejection), with some pairs near contact."""
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        p = rng.uniform(0, L, 3)
        if all(np.linalg.norm((p - q) - L * np.round((p - q) / L)) > 2.02 for q in pts):
            pts.append(p)
            if len(pts) < n and rng.uniform() < 0.5:  # a partner close to contact
                d = rng.normal(size=3)
                q = p + d / np.linalg.norm(d) * rng.uniform(2.03, 2.5)
                q = q % L
                if all(np.linalg.norm((q - o) - L * np.round((q - o) / L)) > 2.02 for o in pts):
                    pts.append(q)
    return np.array(pts[:n]), np.full(3, L)


def test_stresslets_exact_against_a_direct_pair_loop():
    from dipjax.observables import exact
    x, box = _config()
    e = np.array([0.1, 0.2, 1.0])
    n, cutoff = len(x), box[0] / 2
    a, b = np.nonzero(~np.eye(n, dtype=bool))
    R = x[b] - x[a]
    R = R - box * np.round(R / box)
    r = np.linalg.norm(R, axis=1)
    keep = r < cutoff
    a, R, r = a[keep], R[keep], r[keep]
    near = r < 4.0
    eu = jnp.asarray(e / np.linalg.norm(e))
    ref = {}
    for m in ts.STRESSLET_MECHANISMS:
        S = np.zeros((len(r), 3, 3))
        S[near] = np.asarray(nf.pair_stresslets(jnp.asarray(R[near]), e, m))[:, 0]   # table interpolation
        comp = np.asarray(nf.far_field_stresslet_components(jnp.asarray(r[~near]), m))  # hand-derived R^-3
        S[~near] = np.asarray(nf.stresslet_tensor(jnp.asarray(comp), jnp.asarray(R[~near] / r[~near, None]), eu))
        ref[m] = np.zeros((n, 3, 3))
        np.add.at(ref[m], a, S)
    # the observable's near series is a refit of the table series truncated at 1e-10 of its largest
    # coefficient: agreement to ~1e-9 of the largest value
    for mechs in (("dep",), ("icep", "h")):
        got = exact.stresslets_exact(jnp.asarray(x), jnp.asarray(box), e, mechanisms=mechs)
        assert not bool(got.overflow)
        want = sum(ref[m] for m in mechs)
        np.testing.assert_allclose(np.asarray(got.stresslets), want, atol=1e-9 * np.max(np.abs(want)))
    st = exact.stress_exact(jnp.asarray(x), jnp.asarray(box), e)      # default: icep + h
    sig = (ref["icep"] + ref["h"]).sum(0) / box.prod()
    np.testing.assert_allclose(np.asarray(st.sigma), sig, atol=1e-9 * np.max(np.abs(sig)))
    pi = float(exact.pressure_exact(st))
    assert abs(pi + np.trace(sig) / 3) < 1e-8 * abs(pi)
    with pytest.raises(ValueError, match="mechanisms"):
        exact.stresslets_exact(jnp.asarray(x), jnp.asarray(box), e, mechanisms=("icep", "icep"))


def test_stresslets_exact_overflow_flag_and_bad_input():
    from dipjax.observables import exact
    x, box = _config()
    got = exact.stresslets_exact(jnp.asarray(x), jnp.asarray(box), Z, near_per_particle=1)
    assert bool(got.overflow)  # more near pairs than one per target in some chunk: flagged
    assert bool(exact.stress_exact(jnp.asarray(x), jnp.asarray(box), Z, near_per_particle=1).overflow)
    with pytest.raises(ValueError, match="near_per_particle"):
        exact.stresslets_exact(jnp.asarray(x), jnp.asarray(box), Z, near_per_particle=0)


def test_compaction_matches_flatnonzero():
    """exact._compact (bit-packed words, popcounts) against NumPy's flatnonzero: exact integers,
    across word boundaries and a padded last word (40 x 33 entries), with fewer entries than the
    budget, more, and none."""
    from dipjax.observables import exact
    compact = jax.jit(exact._compact, static_argnums=1)
    for p in (0.05, 0.3, 0.0):
        m = np.random.default_rng(1).random((40, 33)) < p
        flat, used, count = compact(jnp.asarray(m), 100)
        assert int(count) == m.sum()
        assert np.array_equal(np.asarray(flat)[np.asarray(used)], np.flatnonzero(m)[:100])
        assert int(np.asarray(used).sum()) == min(100, m.sum())


def test_stress_exact_pair_once_sums_on_a_lattice_ordered_configuration():
    """stress_exact visits each pair once, by cyclic index offset, after a fixed relabelling. On a
    lattice listed in lattice order the near pairs crowd into few offsets: without the relabelling
    some block of 4 offsets would hold more than its budget (checked here by counting), with it
    the sum equals the per-particle stresslets summed, and nothing overflows."""
    from dipjax.observables import exact
    k = np.arange(4)
    x = 2.3 * np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3) + 0.01 * np.arange(64)[:, None] % 0.05
    box = np.full(3, 9.2)
    n, chunk, npp = 64, 4, 40

    def block_counts(order):
        y = x[order]
        off = np.arange(1, n // 2 + 1)
        R = y[(np.arange(n)[None] + off[:, None]) % n] - y[None]
        r = np.linalg.norm(R - box * np.round(R / box), axis=-1)
        return (r < 4.0).reshape(-1, chunk, n).sum(axis=(1, 2))
    assert block_counts(np.arange(n)).max() > chunk * npp            # lattice order: would overflow
    order = np.asarray(exact.relabelled(jnp.arange(n)[:, None]))[:, 0]
    assert block_counts(order).max() < chunk * npp
    xs, b = jnp.asarray(x), jnp.asarray(box)
    st = exact.stress_exact(xs, b, Z, chunk=chunk, near_per_particle=npp)
    assert not bool(st.overflow)
    want = np.asarray(exact.stresslets_exact(xs, b, Z).stresslets).sum(0) / box.prod()
    # the same pair terms summed in another order: rounding only
    np.testing.assert_allclose(np.asarray(st.sigma), want, atol=1e-12 * np.abs(want).max())


@pytest.mark.slow  # compiles the gradient of the whole pair loop: ~15 s idle, minutes when loaded
def test_pressure_exact_gradient_matches_finite_difference():
    from dipjax.observables import exact
    x, box = _config(n=12, L=9.0, seed=2)
    x = jnp.asarray(x)
    f = lambda p: exact.pressure_exact(exact.stress_exact(p, jnp.asarray(box), Z))  # noqa: E731
    g = np.asarray(jax.grad(f)(x))
    assert np.all(np.isfinite(g))
    h = 1e-6
    for a, k in ((0, 2), (3, 0)):
        fd = (float(f(x.at[a, k].add(h))) - float(f(x.at[a, k].add(-h)))) / (2 * h)
        # central differences, O(h^2) + rounding ~1e-10 relative to the pressure scale
        assert abs(g[a, k] - fd) < 1e-6 * max(1.0, abs(fd)), (a, k, g[a, k], fd)


def test_analyze_reports_the_exact_pressure_beside_the_paper():
    from dipjax import Scene, analysis, packing
    from dipjax.driver import Trajectory
    from dipjax.observables import exact
    scene = Scene.from_phi(60, 0.3, tol=1e-3, dt=0.01)
    frames = np.stack([packing.random_packing(60, np.asarray(scene.box), seed=s) for s in range(4)])
    steps = np.arange(4) * 10
    traj = Trajectory(frames, np.zeros_like(frames), steps, steps * scene.dt, scene)
    res = analysis.analyze(traj, scene, observables=("pressure", "pressure_exact", "stress_exact"), skip=0)
    per_frame = [float(exact.pressure_exact(exact.stress_exact(jnp.asarray(f), scene.box, scene.field)))
                 for f in frames]
    np.testing.assert_allclose(float(np.asarray(res["pressure_exact"]["value"])), np.mean(per_frame), rtol=1e-12)
    assert np.asarray(res["stress_exact"]["value"]).shape == (3, 3)
    assert np.isfinite(float(np.asarray(res["pressure"]["value"])))


def test_pressure_by_gap_sums_to_the_totals():
    from dipjax.observables import exact
    from dipjax.observables import stress as paper
    x, box = _config()
    d = exact.pressure_by_gap(x, box, Z)
    assert len(d["exact"]) == len(d["paper"]) == len(d["pairs"]) == len(d["edges"]) - 1
    tot = float(exact.pressure_exact(exact.stress_exact(jnp.asarray(x), jnp.asarray(box), Z)))
    dep = float(exact.pressure_exact(exact.stress_exact(jnp.asarray(x), jnp.asarray(box), Z, mechanisms=("dep",))))
    s = paper.stresslets(jnp.asarray(x), jnp.asarray(box), Z)
    pi_paper = float(-np.trace(np.asarray(s.icep + s.h).sum(0)) / 3 / box.prod())
    # host numpy on the table series against the jitted refit series: 1e-8 relative
    np.testing.assert_allclose([sum(d["exact"]), sum(d["dep"]), sum(d["paper"])], [tot, dep, pi_paper], rtol=1e-8)
