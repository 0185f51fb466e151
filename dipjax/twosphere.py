"""Exact two-sphere dipolophoresis (DEP and ICEP) by twin multipole expansions (offline solver).

Problem (units: radius a = 1, field E0 = 1, velocities eps a E0^2 / eta, forces eps a^2 E0^2).
Two identical ideally polarizable spheres, centres x_a = 0 and x_b = R z_hat, in unbounded
electrolyte under a uniform unit field e, thin Debye layers:
  electric:  Laplace outside, phi -> -e.x, insulating surfaces dphi/dn = 0; each sphere a
             conductor at phi0_i = surface mean of phi (zero net charge); zeta = phi0_i - phi.
  ICEP:      Helmholtz-Smoluchowski slip u_s = zeta grad_s phi = -(1/2) grad_s (phi - phi0)^2;
             spheres force- and torque-free.
  DEP:       F_i = -(1/2) oint |grad_s phi|^2 n dA (Maxwell stress, E.n = 0); torque-free, no slip.
The relative velocity V = U_b - U_a = [A cos^2 th + B sin^2 th] R_hat + C sin th cos th th_hat,
th the angle between R and e, th_hat = dR_hat/dth.
Stresslets (Batchelor's particle moment int [x sigma.n - (u n + n u)] dA of each sphere): six
scalar functions of R per mechanism, read off each sphere's degree-2 Lamb pressure coefficient
plus the partner's pressure at its centre (`solve`, `_hydrodynamic_moment`); the m = 2 Stokes
problem (the cos 2 phi part of the perpendicular field squared) is solved for them only.

Method: twin multipole expansions, with the re-expansion done by quadrature. Around each centre
the disturbance is a truncated sum (degrees n = 1..L) of decaying solid harmonics r^-(n+1) Y_n^m
(electric) and of Lamb's general exterior solution (pressure, potential and toroidal families,
Happel & Brenner 3.2). The azimuthal split is exact because both centres lie on the z axis:
  field parallel to R  (phi_inf = -z):  m = 0;
  field perpendicular   (phi_inf = -x):  m = 1;
  A: m = 0 slip/force from the m = 0 field; B: the m = 0 part of the m = 1 field squared (the
  m = 2 part moves nothing); C: the m = 1 cross term of the two fields.
Boundary conditions are imposed in Galerkin form: the trace of the partner's expansion on a
sphere is projected onto that sphere's scalar (electric) or vector spherical harmonics of
degree <= L by Gauss-Legendre quadrature in cos(theta) (the phi integral is analytic). This is
the classical twin multipole method (Saintillan 2008, Jeffrey & Onishi 1984) with the addition
theorems replaced by exact-to-rounding quadrature, which keeps one code path for the potential,
all three Lamb families and all rigid-body motions, and makes the Stokes solver testable on
classical resistance problems. Why not bispherical coordinates: they are best at contact, but
the slip-driven m = 1 Stokes problem has no compact bispherical form; the multipole method
converges geometrically, like exp(-1.25 L mu0) with cosh mu0 = R/2, which reaches R = 2.005 (mu0 = 0.071)
with L of a few hundred.

Truncation: L(R) = ceil(L_SCALE / mu0) + L_MIN, quadrature nodes NQ = 2 L + 48. The error
decays like exp(-1.25 mu0 L) once L mu0 > ~10; with L_SCALE = 14 the estimate (the change when L
grows by 25 %, relative to max(|A|, |B|, |C|)) is ~1e-11 at R = 2.005 (L = 211) and ~1e-14 at
R = 2.1 (L = 57). Cost ~ L^3: R = 2.001 needs L ~ 570 (10-30 s); R = 2.0001 (L ~ 1400-1800)
is out of reach of a dense solve, so the tables stop at R = 2.001.

Lubrication (gap eps = R - 2, measured on the tables, 1e-3 <= eps <= 1e-2): the electric
problem stays regular (insulating spheres: finite field in the gap, finite DEP force).
  DEP:  A ~ -0.138 eps, B ~ +0.344 eps (squeeze resistance ~ 1/eps), C -> -0.0556 (finite).
  ICEP: A ~ -5.3 eps; B decreases, slower than linearly (~ eps^0.4 near eps = 1e-3; the
        contact limit is not resolved); C grows as the gap closes, dC/d ln(1/eps) rising from
        0.45 (eps = 5e-3) to 0.58 (eps = 1e-3), C = 2.68 at eps = 1e-3. Likely reason: the
        facing surfaces carry slips of opposite sign (zeta_a - zeta_b = phi0_a - phi0_b = O(1)
        across the gap); their gap shear exerts a log(1/eps) traction that also drives motions
        lubrication resists only weakly.
Below the last tabulated point (R < 2.001) `dipjax.nearfield` holds the R = 2.001 values.
Tables: 64 nodes on [2.001, 8] (Chebyshev-Lobatto in log(R - 2)) and 16 on [8, 50] (in 2/R),
velocities and stresslets from the same solves; `python -m dipjax.twosphere` regenerates them
(439 s on the loaded 2-core machine, most of it in the ten nodes below R = 2.003).
"""
from __future__ import annotations

import json
import math
import os
import time

import numpy as np
import scipy.linalg

GENERATOR_VERSION = "2.0"
MECHANISMS = ("dep", "icep")
L_SCALE = 14.0
L_MIN = 12
DATA_DIR = os.path.join(os.path.dirname(__file__), "data")
TABLE_FILE = "twosphere_tables.npz"
META_FILE = "twosphere_tables.json"


# ----------------------------------------------------------------------------------------------
# Angular functions and Lamb's exterior families
# ----------------------------------------------------------------------------------------------
def _legendre(L, x, derivatives=1):
    """P_n(x) and its first `derivatives` x-derivatives, n = 0..L; x (N,) -> arrays (L+1, N).

    Derivatives by the recurrence d^k P_n = d^k P_{n-2} + (2n-1) d^(k-1) P_{n-1} (no division by
    sin(theta)).
    """
    P = np.zeros((derivatives + 1, L + 1, x.size))
    P[0, 0] = 1.0
    if L >= 1:
        P[0, 1] = x
        if derivatives >= 1:
            P[1, 1] = 1.0
    for n in range(2, L + 1):
        P[0, n] = ((2 * n - 1) * x * P[0, n - 1] - (n - 1) * P[0, n - 2]) / n
        for k in range(1, derivatives + 1):
            P[k, n] = P[k, n - 2] + (2 * n - 1) * P[k - 1, n - 1]
    return tuple(P)


def _degrees(m, L):
    """The L harmonic degrees of azimuthal order m: 1..L (m = 0, 1), 2..L+1 (m = 2); (L, 1)."""
    n0 = max(1, m)
    return np.arange(n0, n0 + L)[:, None]


def _angular(m, L, x, s):
    """Stripped angular functions of the degrees `_degrees(m, L)` at cos(theta) = x, sin(theta) = s.

    Returns Y, Yt = dY/dtheta, Yp = (1/sin) dY/dphi, Q: each (L, N). For m >= 1, Y = P_n^m cos(m phi)
    / sqrt((n-m+1)...(n+m)) (P_n^m = sin^m d^m P_n / dx^m, no Condon-Shortley phase) with cos(m phi)
    stripped from Y, Yt and sin(m phi) from Yp; Q = m Y / sin is the theta component of
    curl(x Y_sin-type) (cos(m phi) stripped). m = 0: Yp = Q = 0.
    """
    n = _degrees(m, L)
    if m == 0:
        P, dP = (p[1:] for p in _legendre(L, x, 1))
        z = np.zeros_like(P)
        return P, -s * dP, z, z
    if m == 1:
        P, dP = (p[1:] for p in _legendre(L, x, 1))
        nrm = 1.0 / np.sqrt(n * (n + 1.0))
        return s * dP * nrm, (n * (n + 1.0) * P - x * dP) * nrm, -dP * nrm, dP * nrm
    if m == 2:
        d2P, d3P = (p[2:] for p in _legendre(L + 1, x, 3)[2:])
        nrm = 1.0 / np.sqrt((n - 1.0) * n * (n + 1.0) * (n + 2.0))
        # Y = s^2 d2P;  dY/dtheta = -s d/dx[(1 - x^2) d2P] = s (2 x d2P - s^2 d3P)
        return s * s * d2P * nrm, s * (2 * x * d2P - s * s * d3P) * nrm, -2 * s * d2P * nrm, 2 * s * d2P * nrm
    raise ValueError(f"azimuthal order m={m!r}: 0, 1 or 2")


def _families(m, L, r, x, s):
    """Solid harmonics and Lamb's exterior families about one centre, at points (r, theta).

    Returns pot (L, N) and velocity fields phi, p, chi, each (3, L, N) as stripped spherical
    components (r, theta, phi) in the source frame. Degree n:
      pot = r^-(n+1) Y;  phi = grad pot;
      p: pressure r^-(n+1) Y, u = (2-n)/(2n(2n-1)) r^2 grad p + (n+1)/(n(2n-1)) x p;
      chi: u = curl(x r^-(n+1) Y_sin) (m = 1 only).
    """
    Y, Yt, Yp, Q = _angular(m, L, x, s)
    n = _degrees(m, L)
    logr = np.log(r)[None, :]
    rn = np.exp(-n * logr)  # r^-n
    rn1 = rn / r
    rn2 = rn1 / r
    pot = rn1 * Y
    phi = np.stack([-(n + 1) * rn2 * Y, rn2 * Yt, rn2 * Yp])
    alpha = (n + 1.0) / (2.0 * (2 * n - 1.0))
    beta = (2.0 - n) / (2.0 * n * (2 * n - 1.0))
    p = np.stack([alpha * rn * Y, beta * rn * Yt, beta * rn * Yp])
    chi = np.stack([np.zeros_like(Y), rn1 * Q, -rn1 * Yt])
    return pot, phi, p, chi


def _to_target(u, xs, ss, xt, st):
    """Rotate stripped spherical components (3, K, N) from a source frame to the target frame."""
    u_rho = u[0] * ss + u[1] * xs
    u_z = u[0] * xs - u[1] * ss
    return np.stack([u_rho * st + u_z * xt, u_rho * xt - u_z * st, u[2]])


# ----------------------------------------------------------------------------------------------
# The discretised problem for one azimuthal order
# ----------------------------------------------------------------------------------------------
def truncation(R):
    """Default truncation order L(R) for separation R > 2 (int)."""
    mu0 = math.acosh(R / 2.0)
    return int(math.ceil(L_SCALE / mu0)) + L_MIN


def _check_R(R):
    R = float(R)
    if not math.isfinite(R) or R <= 2.0:
        raise ValueError(f"R={R!r}: the centre-to-centre distance must be finite and > 2 (radii 1)")
    return R


class _System:
    """Quadrature nodes, harmonic traces and Galerkin projections for order m, centres z_c."""

    def __init__(self, m, centres, L, nq):
        self.m, self.L, self.centres = m, L, list(centres)
        self.x, self.w = np.polynomial.legendre.leggauss(nq)
        self.s = np.sqrt(1.0 - self.x**2)
        nc = len(self.centres)
        Y, Yt, Yp, Q = _angular(m, L, self.x, self.s)
        l = _degrees(m, L)
        self.test_r = Y * self.w
        self.test_g = np.stack([Yt, Yp]) * self.w / (l * (l + 1.0))
        self.test_t = np.stack([Q, -Yt]) * self.w
        # traces[t][s] = (pot, phi, p, chi) of source s on target t, target-frame components
        self.traces = [[None] * nc for _ in range(nc)]
        for t, zt in enumerate(self.centres):
            for k, zs in enumerate(self.centres):
                if t == k:
                    pot, phi, p, chi = _families(m, L, np.ones_like(self.x), self.x, self.s)
                else:
                    dz = zt + self.x - zs
                    r = np.hypot(self.s, dz)
                    xs, ss = dz / r, self.s / r
                    pot, phi, p, chi = _families(m, L, r, xs, ss)
                    phi, p, chi = (_to_target(f, xs, ss, self.x, self.s) for f in (phi, p, chi))
                self.traces[t][k] = (pot, phi, p, chi)

    def project(self, u):
        """Galerkin projection of target-frame fields u (3, K, N) -> (n_test, K)."""
        rows = [self.test_r @ u[0].T, self.test_g[0] @ u[1].T + self.test_g[1] @ u[2].T]
        if self.m >= 1:
            rows.append(self.test_t[0] @ u[1].T + self.test_t[1] @ u[2].T)
        return np.concatenate(rows, axis=0)

    def rigid(self):
        """Stripped rigid motions on a unit sphere, each (3, N): U along z (m = 0); U along x and
        Omega_y (m = 1); none (m = 2)."""
        x, s = self.x, self.s
        if self.m == 0:
            return [np.stack([x, -s, 0 * x])]
        if self.m == 2:
            return []
        return [np.stack([s, x, -np.ones_like(x)]), np.stack([0 * x, np.ones_like(x), -x])]

    # ---- electric ---------------------------------------------------------------------------
    def electric(self):
        """Solve the Neumann problem; per sphere (psi, dpsi/dtheta, psi/sin) at the nodes."""
        nc, L = len(self.centres), self.L
        M = np.zeros((nc * L, nc * L))
        rhs = np.zeros(nc * L)
        x, s = self.x, self.s
        inc_grad = np.stack([-x, s, 0 * x]) if self.m == 0 else np.stack([-s, -x, np.ones_like(x)])
        for t in range(nc):
            for k in range(nc):
                M[t * L:(t + 1) * L, k * L:(k + 1) * L] = self.test_r @ self.traces[t][k][1][0].T
            rhs[t * L:(t + 1) * L] = -self.test_r @ inc_grad[0]
        a = np.linalg.solve(M, rhs)
        out = []
        for t, zt in enumerate(self.centres):
            val = -(zt + x) if self.m == 0 else -s.copy()
            dth = inc_grad[1].copy()
            for k in range(nc):
                pot, phi = self.traces[t][k][:2]
                ak = a[k * L:(k + 1) * L]
                val = val + ak @ pot
                dth = dth + ak @ phi[1]
            if self.m == 0:
                val = val - 0.5 * np.sum(self.w * val)  # surface mean: the conductor's potential
            out.append((val, dth, val / s))
        return out, a

    # ---- Stokes -----------------------------------------------------------------------------
    def stokes_matrix(self):
        """Columns: Lamb coefficients (phi_1..L, p_1..L[, chi_1..L]) per sphere, then rigid motions."""
        nc, L = len(self.centres), self.L
        nfam = 2 if self.m == 0 else 3
        nr = len(self.rigid())
        blocks = []
        for t in range(nc):
            row = []
            for k in range(nc):
                _, phi, p, chi = self.traces[t][k]
                fams = [phi, p] if self.m == 0 else [phi, p, chi]
                row.append(self.project(np.concatenate(fams, axis=1)))
            rig = np.zeros((nfam * L, nr * nc))
            for j, g in enumerate(self.rigid()):
                rig[:, t * nr + j] = -self.project(g[:, None, :])[:, 0]
            row.append(rig)
            blocks.append(np.concatenate(row, axis=1))
        return np.concatenate(blocks, axis=0), nfam, nr

    def _index(self, nfam):
        """Column indices of the force (p_1) and torque (chi_1) coefficients of each sphere."""
        L = self.L
        force = [k * nfam * L + L for k in range(len(self.centres))]
        torque = [k * nfam * L + 2 * L for k in range(len(self.centres))] if nfam == 3 else []
        return force, torque

    def y1(self):
        """Value factor of the degree-1 angular function (P_1 = cos; P_1^1/sqrt 2 = sin/sqrt 2)."""
        return 1.0 if self.m == 0 else 1.0 / math.sqrt(2.0)

    def mobility(self, slips, forces, torques=None):
        """Rigid velocities for prescribed slip, force and torque on each sphere.

        slips: list over spheres of (3, N) stripped surface velocities, or a list of such lists
        (several right-hand sides); forces/torques: arrays (n_rhs, n_spheres) of the non-
        hydrodynamic force (z for m = 0, x for m = 1) and torque (y, m = 1) on each sphere.
        Returns (n_rhs, n_spheres * n_rigid): per sphere U (and Omega_y for m = 1).
        """
        sol, nr = self.solve_coefficients(slips, forces, torques)
        return sol[:, sol.shape[1] - nr * len(self.centres):]

    def solve_coefficients(self, slips, forces=None, torques=None):
        """Like `mobility`, but returns (solutions (n_rhs, n_columns), n_rigid): every column of
        `stokes_matrix` (Lamb coefficients of each sphere, prescribed force/torque ones included,
        then the rigid velocities). m = 2 has no rigid motion, force or torque: forces = None."""
        Mfull, nfam, nr = self.stokes_matrix()
        fcol, tcol = self._index(nfam) if self.m < 2 else ([], [])
        known = fcol + tcol
        unknown = np.setdiff1d(np.arange(Mfull.shape[1]), known)
        lu = scipy.linalg.lu_factor(Mfull[:, unknown])
        nrhs = len(slips)
        forces = np.zeros((nrhs, len(self.centres))) if forces is None else np.atleast_2d(forces)
        torques = np.zeros_like(forces) if torques is None else np.atleast_2d(torques)
        res = np.zeros((nrhs, Mfull.shape[1]))
        for i, sl in enumerate(slips):
            rhs = np.concatenate([self.project(u[:, None, :])[:, 0] for u in sl])
            if fcol:
                cf = forces[i] / (4.0 * math.pi * self.y1())
                rhs = rhs - Mfull[:, fcol] @ cf
                res[i, fcol] = cf
            if tcol:
                ct = torques[i] / (8.0 * math.pi * self.y1())
                rhs = rhs - Mfull[:, tcol] @ ct
                res[i, tcol] = ct
            res[i, unknown] = scipy.linalg.lu_solve(lu, rhs)
        return res, nr

    def resistance(self, velocities):
        """Hydrodynamic force (and torque, m = 1) on each sphere for prescribed rigid motions.

        velocities: (n_spheres, n_rigid) rigid-motion amplitudes; returns (forces, torques) with
        shapes (n_spheres,) (torques empty for m = 0).
        """
        Mfull, nfam, nr = self.stokes_matrix()
        ncoef = Mfull.shape[1] - nr * len(self.centres)
        rhs = -Mfull[:, ncoef:] @ np.asarray(velocities, float).ravel()
        c = np.linalg.solve(Mfull[:, :ncoef], rhs)
        fcol, tcol = self._index(nfam)
        forces = -4.0 * math.pi * self.y1() * c[fcol]
        torques = -8.0 * math.pi * self.y1() * c[tcol] if tcol else np.zeros(0)
        return forces, torques


# ----------------------------------------------------------------------------------------------
# Pair functions
# ----------------------------------------------------------------------------------------------
def _dep_forces(sys0, el0, el1, sphere):
    """DEP force components (A: z, B: z, C: x) on one sphere from the surface fields."""
    x, s, w = sys0.x, sys0.s, sys0.w
    _, d0, _ = el0[sphere]
    f1, d1, q1 = el1[sphere]
    fa = -math.pi * np.sum(w * d0**2 * x)
    fb = -0.5 * math.pi * np.sum(w * (d1**2 + q1**2) * x)
    fc = -math.pi * np.sum(w * d0 * d1 * s)
    return fa, fb, fc


# ----------------------------------------------------------------------------------------------
# Stresslets
# ----------------------------------------------------------------------------------------------
#: Stresslet mechanisms: the ICEO slip's own part, the hydrodynamic-interaction part of the ICEP
#: problem, and DEP (Maxwell-stress moment plus the hydrodynamic stresslet of the DEP motion).
STRESSLET_MECHANISMS = ("icep", "h", "dep")
#: The six stresslet components of sphere a that fix its stresslet for every field direction, with
#: R along z: field along R (S_zz, S_xx = S_yy), field along x (S_zz, S_xx, S_yy), and the cross
#: term: S_xz per unit cos(th) sin(th) for the field (sin th, 0, cos th).
STRESSLET_COMPONENTS = ("zz_par", "xx_par", "zz_perp", "xx_perp", "yy_perp", "xz_cross")


def isolated_stresslet_components(mechanism):
    """The six components (STRESSLET_COMPONENTS) of an isolated sphere's stresslet (6,).

    icep: 9 pi (ee - I/3); h: 0; dep: the Maxwell-stress moment of an isolated insulating sphere,
    -(1/2) int |grad_s phi|^2 n n dA with |grad_s phi| = (3/2) sin(theta): -pi I + (3 pi/5)(ee - I/3).
    """
    if mechanism == "icep":
        iso, tr = 9.0 * math.pi, 0.0
    elif mechanism == "h":
        iso, tr = 0.0, 0.0
    elif mechanism == "dep":
        iso, tr = 0.6 * math.pi, -math.pi
    else:
        raise ValueError(f"mechanism={mechanism!r}: expected one of {STRESSLET_MECHANISMS}")
    # ee - I/3 for e = z: (zz, xx) = (2/3, -1/3); for e = x: (zz, xx, yy) = (-1/3, 2/3, -1/3); xz: 1
    return np.array([2 / 3 * iso + tr, -iso / 3 + tr, -iso / 3 + tr, 2 / 3 * iso + tr, -iso / 3 + tr, iso])


def _degree2_moment(sys, coef, sphere):
    """Symmetric force moment of one sphere's own decaying Lamb series, from its degree-2 pressure
    coefficient c (pressure c r^-3 Y_2): the stresslet S = -(4 pi/3) P for pressure r.P.r / r^5,
    i.e. m = 0: (S_zz, S_xx) = (-4 pi c/3, 2 pi c/3); m = 1: S_xz = -2 pi c / sqrt(6);
    m = 2: S_xx - S_yy = -8 pi c / sqrt(24). Only p_2 carries a force dipole: the other families and
    degrees decay faster than r^-2 or are antisymmetric (rotlet)."""
    nfam = 2 if sys.m == 0 else 3
    c = coef[sphere * nfam * sys.L + sys.L + 2 - max(1, sys.m)]
    if sys.m == 0:
        return np.array([-4 * math.pi / 3 * c, 2 * math.pi / 3 * c])
    if sys.m == 1:
        return np.array([-2 * math.pi / math.sqrt(6) * c])
    return np.array([-8 * math.pi / math.sqrt(24) * c])


def _partner_pressure(sys, coef, sphere):
    """Pressure at this sphere's centre of the other sphere's decaying series (m = 0; m >= 1 vanish
    on the axis): sum_n c_n R^-(n+1) P_n(+-1)."""
    if sys.m != 0 or len(sys.centres) == 1:
        return 0.0
    other = 1 - sphere
    L = sys.L
    c = coef[other * 2 * L + L:other * 2 * L + 2 * L]
    n = np.arange(1, L + 1)
    R = abs(sys.centres[1] - sys.centres[0])
    sign = np.where(n % 2 == 1, -1.0, 1.0) if sphere == 0 else np.ones(L)  # P_n(-1) seen from a
    return float(np.sum(c * sign * R ** -(n + 1.0)))


def _hydrodynamic_moment(sys, coef, sphere):
    """Batchelor's symmetric moment of one sphere, int [x sigma.n - (u n + n u)] dA, in components
    (m = 0: zz, xx; m = 1: xz; m = 2: xx - yy). Split of the flow near the sphere into its own
    decaying series and the regular rest: the own part's moment is surface-independent and equals
    the degree-2 reading (`_degree2_moment`); the regular part's moment over the ball is
    int_ball -p dV I = -(4 pi/3) p_reg(centre) I (p harmonic: mean value), p_reg the partner's."""
    S = _degree2_moment(sys, coef, sphere)
    if sys.m == 0:
        S = S - 4 * math.pi / 3 * _partner_pressure(sys, coef, sphere)
    return S


def _slip_moment(sys, slip):
    """The slip's own stresslet -(5/2) int (u_s n + n u_s) dA of a unit sphere (reciprocal theorem
    with a rigid sphere in a straining flow; exact for a sphere in any ambient flow), components as
    in `_hydrodynamic_moment`; slip: stripped (3, N)."""
    x, s, w = sys.x, sys.s, sys.w
    ut, up = slip[1], slip[2]
    if sys.m == 0:
        return np.array([10 * math.pi * np.sum(w * ut * s * x), -5 * math.pi * np.sum(w * ut * s * x)])
    if sys.m == 1:
        return np.array([-2.5 * math.pi * np.sum(w * (ut * (x * x - s * s) - up * x))])
    return np.array([-5 * math.pi * np.sum(w * s * (ut * x - up))])


def _maxwell_moment(sys, g):
    """Moment int x f dA of the Maxwell traction f = -(1/2) g n, g = |grad_s phi|^2 (E.n = 0 on the
    surface), with g stripped of cos(m phi): m = 0: (zz, xx); m = 1: xz; m = 2: xx - yy."""
    x, s, w = sys.x, sys.s, sys.w
    if sys.m == 0:
        return np.array([-math.pi * np.sum(w * g * x * x), -0.5 * math.pi * np.sum(w * g * s * s)])
    if sys.m == 1:
        return np.array([-0.5 * math.pi * np.sum(w * g * s * x)])
    return np.array([-0.5 * math.pi * np.sum(w * g * s * s)])


def _components(par, perp0, perp2, cross):
    """(zz_par, xx_par, zz_perp, xx_perp, yy_perp, xz_cross) from the m = 0 parts (zz, xx) of the
    field-along-R and field-along-x problems, the m = 2 part (xx - yy) and the m = 1 part (xz)."""
    return np.array([par[0], par[1], perp0[0], perp0[1] + 0.5 * perp2[0], perp0[1] - 0.5 * perp2[0], cross[0]])


def _solution(centres, L, nq):
    """Electric and Stokes solutions of the DEP and ICEP problems for spheres at `centres` (one or
    two, on the z axis): the systems (m = 0, 1, 2), the surface fields, slips, DEP forces and the
    coefficient vectors (`_System.solve_coefficients`) of every right-hand side."""
    sys0, sys1, sys2 = (_System(m, centres, L, nq) for m in (0, 1, 2))
    nc = len(centres)
    el0, _ = sys0.electric()
    el1, _ = sys1.electric()
    # slips (stripped) on each sphere
    slip_a, slip_b, slip_c, slip_b2 = [], [], [], []
    for t in range(nc):
        f0, d0, _ = el0[t]
        f1, d1, q1 = el1[t]
        z = np.zeros_like(f0)
        slip_a.append(np.stack([z, -f0 * d0, z]))
        slip_b.append(np.stack([z, -0.5 * f1 * d1, z]))
        slip_c.append(np.stack([z, -(d0 * f1 + f0 * d1), f0 * q1]))
        slip_b2.append(np.stack([z, -0.5 * f1 * d1, 0.5 * f1 * q1]))  # cos(2 phi), sin(2 phi) parts
    dep = np.array([_dep_forces(sys0, el0, el1, t) for t in range(nc)])  # (nc, 3): A, B, C forces
    zero = [np.zeros((3, nq))] * nc
    none = np.zeros(nc)
    c0, nr0 = sys0.solve_coefficients([slip_a, slip_b, zero, zero], np.array([none, none, dep[:, 0], dep[:, 1]]))
    c1, nr1 = sys1.solve_coefficients([slip_c, zero], np.array([none, dep[:, 2]]))
    c2, _ = sys2.solve_coefficients([slip_b2])
    return {"systems": (sys0, sys1, sys2), "electric": (el0, el1), "coef": (c0, c1, c2),
            "slips": (slip_a, slip_b, slip_c, slip_b2), "rigid": (c0[:, -nc * nr0:], c1[:, -nc * nr1:])}


def _stresslets(sol, sphere):
    """{mechanism: the six STRESSLET_COMPONENTS of one sphere (pair parts)} from `_solution`."""
    sys0, sys1, sys2 = sol["systems"]
    c0, c1, c2 = sol["coef"]
    el0, el1 = sol["electric"]
    slip_a, slip_b, slip_c, slip_b2 = sol["slips"]
    t = sphere
    total = _components(_hydrodynamic_moment(sys0, c0[0], t), _hydrodynamic_moment(sys0, c0[1], t),
                        _hydrodynamic_moment(sys2, c2[0], t), _hydrodynamic_moment(sys1, c1[0], t))
    own = _components(_slip_moment(sys0, slip_a[t]), _slip_moment(sys0, slip_b[t]),
                      _slip_moment(sys2, slip_b2[t]), _slip_moment(sys1, slip_c[t]))
    _, d0, _ = el0[t]
    _, d1, q1 = el1[t]
    maxwell = _components(_maxwell_moment(sys0, d0 * d0), _maxwell_moment(sys0, 0.5 * (d1 * d1 + q1 * q1)),
                          _maxwell_moment(sys2, 0.5 * (d1 * d1 - q1 * q1)), _maxwell_moment(sys1, 2 * d0 * d1))
    # DEP motion: no slip, and the m = 2 part moves nothing (no force): no m = 2 hydrodynamic moment
    dep_h = _components(_hydrodynamic_moment(sys0, c0[2], t), _hydrodynamic_moment(sys0, c0[3], t),
                        np.zeros(1), _hydrodynamic_moment(sys1, c1[1], t))
    return {"icep": own - isolated_stresslet_components("icep"), "h": total - own,
            "dep": maxwell + dep_h - isolated_stresslet_components("dep")}


def solve(R, L=None, nq=None):
    """Pair functions and stresslets of DEP and ICEP at separation R (> 2) with truncation order L.

    Returns {"dep": (A, B, C), "icep": (A, B, C), "stresslet": {mechanism: (2, 6)}, "L", "nq"}:
    the stresslets of spheres a (at 0) and b (at R z) as STRESSLET_COMPONENTS, pair parts (the
    isolated sphere's `isolated_stresslet_components` subtracted), units eps E0^2 a^3.

    Stresslets (Batchelor's particle moment int [x sigma.n - (u n + n u)] dA, which enters the
    bulk stress; sigma the fluid stress, n out of the sphere):
      ICEP problem (slip-driven, force- and torque-free): its moment is split exactly into
        icep = -(5/2) int (u_s n + n u_s) dA, the slip's own stresslet (reciprocal theorem), and
        h = the rest: the hydrodynamic-interaction part, i.e. the Faxen stresslet
            (20 pi/3)(1 + Lap/10) E' - (4 pi/3) p' I of the partner's flow u', p' at the centre.
      DEP problem (rigid, torque-free spheres, Maxwell forces): dep = the hydrodynamic moment of
        the DEP motion plus the moment int x f_M dA of the Maxwell traction f_M = -(1/2)|grad_s phi|^2 n
        (the electric stress the particle surface carries; the Maxwell stress of the bulk
        electrolyte is a fluid-phase term, not part of it).
    Azimuthal split (field e = (sin th, 0, cos th), R along z): the stresslet is bilinear in e,
    S(e) = cos^2 S_par + sin^2 S_perp + cos sin S_cross; S_par (m = 0) and S_perp (m = 0 plus
    m = 2: the cos(2 phi) part of the perpendicular field squared) are diagonal, S_cross (m = 1)
    has xz only. Six scalar functions of R per mechanism (`STRESSLET_COMPONENTS`): the symmetric
    tensors bilinear in e invariant under rotations about R and reflections in planes through
    it are spanned by c^2 nn, c^2 I, nn, I, c (en + ne), ee (n = R_hat, c = e.n).
    """
    R = _check_R(R)
    L = truncation(R) if L is None else int(L)
    nq = 2 * L + 48 if nq is None else int(nq)
    sol = _solution((0.0, R), L, nq)
    u0, u1 = sol["rigid"]
    # u0 rows: (U_a, U_b); u1 rows: (U_a, Om_a, U_b, Om_b)
    icep = (u0[0, 1] - u0[0, 0], u0[1, 1] - u0[1, 0], -(u1[0, 2] - u1[0, 0]))
    dep_v = (u0[2, 1] - u0[2, 0], u0[3, 1] - u0[3, 0], -(u1[1, 2] - u1[1, 0]))
    per_sphere = [_stresslets(sol, t) for t in range(2)]
    stress = {m: np.stack([s[m] for s in per_sphere]) for m in STRESSLET_MECHANISMS}
    return {"dep": tuple(map(float, dep_v)), "icep": tuple(map(float, icep)), "stresslet": stress,
            "L": L, "nq": nq}


def isolated_stresslets(L=8, nq=64):
    """One sphere in the unit field: its stresslet components read two ways, for tests:
    {"moment": Batchelor moment from the degree-2 Lamb coefficient (`_hydrodynamic_moment`),
     "slip": the reciprocal-theorem slip integral, "maxwell": the Maxwell-traction moment}, each
    the six STRESSLET_COMPONENTS (full values, nothing subtracted)."""
    sol = _solution((0.0,), L, nq)
    sys0, sys1, sys2 = sol["systems"]
    c0, c1, c2 = sol["coef"]
    s = _stresslets(sol, 0)
    moment = _components(_hydrodynamic_moment(sys0, c0[0], 0), _hydrodynamic_moment(sys0, c0[1], 0),
                         _hydrodynamic_moment(sys2, c2[0], 0), _hydrodynamic_moment(sys1, c1[0], 0))
    return {"moment": moment, "slip": s["icep"] + isolated_stresslet_components("icep"),
            "maxwell": s["dep"] + isolated_stresslet_components("dep")}


def solve_converged(R, L=None, growth=1.25):
    """Solve at L and at growth*L; returns the finer result plus "error": the largest change of
    each mechanism's (A, B, C) relative to max(|A|, |B|, |C|) of that mechanism, and
    "stresslet_error": the same for each stresslet mechanism's six components of sphere a."""
    R = _check_R(R)
    L = truncation(R) if L is None else int(L)
    coarse = solve(R, L)
    fine = solve(R, int(math.ceil(growth * L)))
    err = {}
    for mech in MECHANISMS:
        c, f = np.array(coarse[mech]), np.array(fine[mech])
        err[mech] = float(np.max(np.abs(f - c)) / np.max(np.abs(f)))
    fine["error"] = err
    fine["stresslet_error"] = {
        m: float(np.max(np.abs(fine["stresslet"][m][0] - coarse["stresslet"][m][0]))
                 / np.max(np.abs(fine["stresslet"][m][0]))) for m in STRESSLET_MECHANISMS}
    fine["L_coarse"] = L
    return fine


def surface_potential(R, m, L=None, nq=None):
    """Electric problem alone, field along z (m = 0) or x (m = 1) for spheres at z = 0 and R.

    Returns (x, [(psi, dpsi/dtheta) for sphere a, b]): x (nq,) Gauss nodes cos(theta) of each
    sphere's own polar angle; psi = phi - phi0 (m = 1: the cos(phi) amplitude), each (nq,).
    """
    R = _check_R(R)
    L = truncation(R) if L is None else int(L)
    sys = _System(m, (0.0, R), L, 2 * L + 48 if nq is None else int(nq))
    el, _ = sys.electric()
    return sys.x, [(f, d) for f, d, _ in el]


def resistance(R, m, velocities, L=None):
    """Rigid spheres at z = 0 and R, no slip: hydrodynamic forces (and torques) for prescribed motions.

    m = 0: velocities (2, 1) = U_z of a, b -> (F_z (2,), empty); m = 1: velocities (2, 2) =
    (U_x, Omega_y) of a, b -> (F_x (2,), T_y (2,)). Units: viscosity 1, radius 1.
    """
    R = _check_R(R)
    L = truncation(R) if L is None else int(L)
    return _System(m, (0.0, R), L, 2 * L + 48).resistance(velocities)


def mobility(R, m, forces, torques=None, L=None):
    """Rigid spheres at z = 0 and R, no slip: velocities for prescribed forces (2,) (z for m = 0, x
    for m = 1) and torques (2,) (y, m = 1). Returns per sphere U (and Omega_y): (2,) or (4,)."""
    R = _check_R(R)
    L = truncation(R) if L is None else int(L)
    sys = _System(m, (0.0, R), L, 2 * L + 48)
    zero = [np.zeros((3, sys.x.size))] * 2
    tq = None if torques is None else np.atleast_2d(np.asarray(torques, float))
    return sys.mobility([zero], np.atleast_2d(np.asarray(forces, float)), tq)[0]


def isolated_sphere(L=8, nq=64):
    """One sphere in the unit field along z: surface (psi, ICEO slip u_theta) at Gauss nodes
    x = cos(theta), and the Lamb coefficients; for tests. Returns dict of arrays."""
    sys0 = _System(0, (0.0,), L, nq)
    (el,), a = sys0.electric()
    psi, dpsi, _ = el
    slip = np.stack([0 * psi, -psi * dpsi, 0 * psi])
    Mfull, nfam, nr = sys0.stokes_matrix()
    fcol, _ = sys0._index(nfam)
    unknown = np.setdiff1d(np.arange(Mfull.shape[1]), fcol)
    sol = np.linalg.solve(Mfull[:, unknown], sys0.project(slip[:, None, :])[:, 0])
    coef = np.zeros(Mfull.shape[1])
    coef[unknown] = sol
    return {"x": sys0.x, "psi": psi, "dpsi": dpsi, "slip_theta": slip[1], "potential_coef": a,
            "phi_coef": coef[:L], "p_coef": coef[L:2 * L], "U": coef[-1]}


# ----------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------
R_MIN_TABLE = 2.001
R_MAX_TABLE = 8.0
N_TABLE = 64
#: Far segment [R_MAX_TABLE, R_FAR_TABLE], Chebyshev-Lobatto in lambda = 2/R: the functions are
#: analytic in lambda for |lambda| < 1 (contact), so 16 nodes on [0.04, 0.25] interpolate to rounding.
R_FAR_TABLE = 50.0
N_FAR_TABLE = 16
#: Leading powers of lambda of (A, B, C) and of the pair stresslets, divided out in the far table
#: so that its interpolation is accurate relative to each function, not to its largest value.
FAR_POWERS = {"icep": (2, 2, 4), "dep": (4, 4, 4), "stresslet": 3}


def table_nodes(n=N_TABLE, r_min=R_MIN_TABLE, r_max=R_MAX_TABLE):
    """Chebyshev (second kind, endpoints included) nodes in s = log(R - 2), ascending R."""
    s0, s1 = math.log(r_min - 2.0), math.log(r_max - 2.0)
    k = np.arange(n)
    s = 0.5 * (s0 + s1) - 0.5 * (s1 - s0) * np.cos(math.pi * k / (n - 1))
    return 2.0 + np.exp(s)


def far_table_nodes(n=N_FAR_TABLE, r_min=R_MAX_TABLE, r_max=R_FAR_TABLE):
    """Chebyshev-Lobatto nodes in lambda = 2/R on [2/r_max, 2/r_min], ascending R."""
    l0, l1 = 2.0 / r_max, 2.0 / r_min
    k = np.arange(n)
    lam = 0.5 * (l0 + l1) + 0.5 * (l1 - l0) * np.cos(math.pi * k / (n - 1))
    return 2.0 / lam


def _solve_nodes(R, label, verbose, t0):
    n = len(R)
    vals = {m: np.zeros((n, 3)) for m in MECHANISMS}
    err = {m: np.zeros(n) for m in MECHANISMS}
    stress = {m: np.zeros((n, 6)) for m in STRESSLET_MECHANISMS}
    stress_err = {m: np.zeros(n) for m in STRESSLET_MECHANISMS}
    Ls = np.zeros(n, int)
    for i, r in enumerate(R):
        res = solve_converged(r)
        Ls[i] = res["L"]
        for m in MECHANISMS:
            vals[m][i] = res[m]
            err[m][i] = res["error"][m]
        for m in STRESSLET_MECHANISMS:
            stress[m][i] = res["stresslet"][m][0]
            stress_err[m][i] = res["stresslet_error"][m]
        if verbose:
            print(f"{label} R={r:.6f} L={res['L']} err dep={err['dep'][i]:.1e} icep={err['icep'][i]:.1e} "
                  f"stresslets={max(stress_err[m][i] for m in STRESSLET_MECHANISMS):.1e} "
                  f"({time.time() - t0:.0f} s)", flush=True)
    out = {"R": R, "L": Ls}
    for m in MECHANISMS:
        out[m], out[f"{m}_error"] = vals[m], err[m]
    for m in STRESSLET_MECHANISMS:
        out[f"stresslet_{m}"], out[f"stresslet_{m}_error"] = stress[m], stress_err[m]
    return out


def generate_tables(path=DATA_DIR, n=N_TABLE, r_min=R_MIN_TABLE, r_max=R_MAX_TABLE, n_far=N_FAR_TABLE,
                    r_far=R_FAR_TABLE, verbose=True):
    """Solve at the near and far table nodes, write the .npz table and the JSON metadata; returns
    the metadata. Arrays: near segment under their names (R, icep, dep, stresslet_<mech>, errors,
    L), far segment with the prefix far_."""
    t0 = time.time()
    near = _solve_nodes(table_nodes(n, r_min, r_max), "near", verbose, t0)
    far = _solve_nodes(far_table_nodes(n_far, r_max, r_far), "far", verbose, t0)
    arrays = dict(near)
    arrays.update({f"far_{k}": v for k, v in far.items()})
    os.makedirs(path, exist_ok=True)
    np.savez(os.path.join(path, TABLE_FILE), **arrays)
    R = near["R"]
    errs = lambda seg, names, sel=slice(None): {m: float(seg[f"{m}_error"][sel].max()) for m in names}  # noqa: E731
    stress_names = [f"stresslet_{m}" for m in STRESSLET_MECHANISMS]
    meta = {
        "generator": "dipjax.twosphere", "generator_version": GENERATOR_VERSION,
        "method": "twin multipole expansions (Lamb), Galerkin re-expansion by Gauss-Legendre",
        "nodes": "near: Chebyshev-Lobatto in s = log(R - 2); far: Chebyshev-Lobatto in lambda = 2/R",
        "n_nodes": n, "R_min": r_min, "R_max": r_max, "n_far_nodes": n_far, "R_far": r_far,
        "truncation": f"L = ceil({L_SCALE} / acosh(R/2)) + {L_MIN}, nq = 2L + 48; error estimate = change "
                      "from L to ceil(1.25 L), relative to the largest |value| of the mechanism at that R",
        "L_range": [int(min(near["L"].min(), far["L"].min())), int(max(near["L"].max(), far["L"].max()))],
        "max_error": errs(near, MECHANISMS), "max_error_R_ge_2.1": errs(near, MECHANISMS, R >= 2.1),
        "max_error_far": errs(far, MECHANISMS),
        "max_stresslet_error": errs(near, stress_names), "max_stresslet_error_R_ge_2.1": errs(near, stress_names, R >= 2.1),
        "max_stresslet_error_far": errs(far, stress_names),
        "columns": "A, B, C of V = U_b - U_a; stresslet_<icep|h|dep>: pair parts of sphere a, "
                   "components " + ", ".join(STRESSLET_COMPONENTS) + " (twosphere.solve)",
        "below_R_min": "values at R_min held (dipjax.nearfield)",
        "above_R_far": "velocities: far-field series to lambda^5 plus c lambda^6 matched at R_far; "
                       "stresslets: leading R^-3 term scaled to match at R_far (dipjax.nearfield)",
        "seconds": round(time.time() - t0, 1),
    }
    with open(os.path.join(path, META_FILE), "w") as fh:
        json.dump(meta, fh, indent=1)
    return meta


def main():
    """Regenerate the shipped tables (deterministic): python -m dipjax.twosphere."""
    meta = generate_tables()
    print(json.dumps(meta, indent=1))


if __name__ == "__main__":
    main()
