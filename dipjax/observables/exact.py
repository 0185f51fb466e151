"""Particle stress from the exact two-sphere stresslets (issue 13), beside the paper's eqs. 11-12.

Per pair a-b at R = x_b - x_a (minimum image, |R| < cutoff, default min(box)/2, the same pairs as
`stress.stresslets`):
  |R| <  nearfield.CUTOFF (= 4): the exact pair stresslets of the two-sphere problem
         (nearfield.pair_stresslets: twin-multipole solutions, tabulated);
  |R| >= 4: their leading O(R^-3) far-field terms (nearfield.FAR_STRESSLET_COEFFICIENTS: the
         tensor forms of the paper's eqs. 11-12, with the coefficients the solver confirms, and
         the pressure moment eq. 12 lacks; see tests/test_stresslets.py).
Approximations, named: pairwise additivity (three-body and higher reflections are left out, as
in the paper), the R^-3 far field beyond R = 4 (relative error O(R^-2), 1/4 at R = 4, so the pair
sum jumps there by that much of one pair's value), the pair stresslets held at their R = 2.001
values for gaps below 1e-3 (Debye-layer scale), and the isolated spheres' O(1) stresslets left
out (as in the paper's Sigma^p; `stress.isolated_stresslet`).

Mechanisms: icep (the ICEO slip's own stresslet), h (hydrodynamic interactions in the ICEP
problem), dep (Maxwell-traction moment + the DEP motion's hydrodynamic stresslet). Units:
stresslets eps E0^2 a^3, stresses and pressures eps E0^2.

Cost: the far-field part is one pass of 17 pair reductions shared by the three mechanisms; the
exact correction (exact - far field) is evaluated only on the pairs closer than 4, compacted per
chunk of targets into a fixed budget (near_per_particle per target); `overflow` says when a chunk
had more near pairs than its budget (then the result misses some corrections: raise the budget).
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import nearfield
from dipjax.observables._common import (_check_box, _check_cutoff, _check_field, _check_positions,
                                        _default_chunk, _scan_targets)

#: Mechanisms of the exact stresslets, in the order of ExactStresslets.
EXACT_MECHANISMS = nearfield.STRESSLET_MECHANISMS
#: Default budget of near pairs (|R| < 4) per target in the compacted correction: random close
#: packing has about 40 centres within 4a of a sphere (n 4 pi 4^3/3 at n = 0.153).
NEAR_PER_PARTICLE = 64


class ExactStresslets(NamedTuple):
    """Per-particle pair stresslets (N, 3, 3) in eps E0^2 a^3, and the budget flag."""
    icep: jax.Array
    h: jax.Array
    dep: jax.Array
    overflow: jax.Array


class ExactStress(NamedTuple):
    """Particle stresses Sigma = sum_a S_a / V (3, 3) in eps E0^2, and the budget flag."""
    icep: jax.Array
    h: jax.Array
    dep: jax.Array
    overflow: jax.Array


def _invariants(components):
    """(f1..f6) of S = f1 c^2 nn + f2 c^2 I + f3 nn + f4 I + f5 c (en + ne) + f6 ee from the six
    components (nearfield.stresslet_tensor), for numpy constants."""
    zz_par, xx_par, zz_perp, xx_perp, yy_perp, xz_cross = components
    f4 = yy_perp
    f6 = xx_perp - yy_perp
    f3 = zz_perp - f4
    f5 = xz_cross - f6
    f2 = xx_par - f4
    f1 = zz_par - f2 - f3 - f4 - 2.0 * f5 - f6
    return f1, f2, f3, f4, f5, f6


@functools.partial(jax.jit, static_argnames=("chunk", "budget"))
def _exact_core(positions, box, e, cutoff, chunk, budget):
    dt = positions.dtype
    n = positions.shape[0]
    eye = jnp.eye(3, dtype=dt)
    ee = jnp.outer(e, e)
    near_cut2 = float(nearfield.CUTOFF) ** 2
    far_f = {m: _invariants(np.asarray(nearfield.FAR_STRESSLET_COEFFICIENTS[m]) * math.pi) for m in EXACT_MECHANISMS}

    def body(overflow, R, valid, _):
        x, y, z = R
        r2 = x * x + y * y + z * z
        ok = valid & (r2 < cutoff**2) & (r2 > 0)
        inv = jax.lax.rsqrt(jnp.where(ok, r2, 1.0))
        w = jnp.where(ok, inv**3, 0.0)                                   # R^-3
        h = (x * inv, y * inv, z * inv)
        c = e[0] * h[0] + e[1] * h[1] + e[2] * h[2]
        wc2 = w * c * c
        pairs = [(i, j) for i in range(3) for j in range(i, 3)]
        q2 = {ij: jnp.sum(wc2 * h[ij[0]] * h[ij[1]], axis=1) for ij in pairs}
        q0 = {ij: jnp.sum(w * h[ij[0]] * h[ij[1]], axis=1) for ij in pairs}
        sym = lambda q: jnp.stack([jnp.stack([q[min(i, j), max(i, j)] for j in range(3)], -1)  # noqa: E731
                                   for i in range(3)], -2)
        Q2, Q0 = sym(q2), sym(q0)
        s2, s0 = jnp.sum(wc2, axis=1), jnp.sum(w, axis=1)
        v = jnp.stack([jnp.sum(w * c * h[i], axis=1) for i in range(3)], axis=1)
        ve = v[:, :, None] * e[None, None, :]
        ve = ve + jnp.swapaxes(ve, 1, 2)
        out = {}
        for m in EXACT_MECHANISMS:
            f1, f2, f3, f4, f5, f6 = far_f[m]
            out[m] = (f1 * Q2 + f3 * Q0 + (f2 * s2 + f4 * s0)[:, None, None] * eye + f5 * ve
                      + (f6 * s0)[:, None, None] * ee)
        # exact - far field on the near pairs, compacted into `budget` slots
        near = ok & (r2 < near_cut2)
        count = jnp.sum(near)
        (flat,) = jnp.nonzero(near.ravel(), size=budget, fill_value=0)
        used = jnp.arange(budget) < count
        tgt = flat // n
        Rn = jnp.stack([x.ravel()[flat], y.ravel()[flat], z.ravel()[flat]], -1)
        Rn = jnp.where(used[:, None], Rn, 3.0 * e)                        # safe separation when unused
        rn = jnp.sqrt(jnp.sum(Rn * Rn, axis=-1))
        rhat = Rn / rn[:, None]
        for m in EXACT_MECHANISMS:
            d = nearfield.near_stresslet_components(rn, m) - nearfield.far_field_stresslet_components(rn, m)
            S = nearfield.stresslet_tensor(jnp.where(used[:, None], d, 0.0), rhat, e)
            out[m] = out[m] + jax.ops.segment_sum(S, tgt, num_segments=chunk)
        return overflow | (count > budget), out

    overflow, out = _scan_targets(body, jnp.asarray(False), positions, box, chunk)
    return ExactStresslets(out["icep"], out["h"], out["dep"], overflow)


def stresslets_exact(positions, box, field, cutoff=None, *, chunk=None, near_per_particle=NEAR_PER_PARTICLE):
    """Pair stresslets of each particle from the exact two-sphere solutions (|R| < 4) and their
    leading far-field terms (4 <= |R| < cutoff); module docstring for the approximations.

    positions (N, 3) in a; box (3,); field (3,) direction (normalised here); cutoff default
    min(box)/2 -> ExactStresslets(icep, h, dep: (N, 3, 3) in eps E0^2 a^3, overflow: bool).
    """
    positions = _check_positions(positions)
    box = _check_box(box, positions.dtype)
    e = _check_field(field, positions.dtype)
    cutoff = _check_cutoff(cutoff, box, positions.dtype)
    chunk = _default_chunk(positions.shape[0], chunk)
    if isinstance(near_per_particle, bool) or not isinstance(near_per_particle, (int, np.integer)) \
            or near_per_particle < 1:
        raise ValueError(f"near_per_particle={near_per_particle!r}: a positive int is required")
    return _exact_core(positions, box, e, cutoff, chunk=chunk, budget=int(chunk * near_per_particle))


def stress_exact(positions, box, field, cutoff=None, *, chunk=None, near_per_particle=NEAR_PER_PARTICLE):
    """Particle stresses Sigma = sum_a S_a / V of each mechanism from `stresslets_exact`:
    ExactStress(icep, h, dep: (3, 3) in eps E0^2, overflow). The paper's Sigma^p is icep + h."""
    s = stresslets_exact(positions, box, field, cutoff, chunk=chunk, near_per_particle=near_per_particle)
    volume = jnp.prod(jnp.asarray(box, s.icep.dtype))
    return ExactStress(*(jnp.sum(t, axis=0) / volume for t in (s.icep, s.h, s.dep)), s.overflow)


def pressure_exact(stress: ExactStress, *, include_dep=False):
    """Particle pressure Pi = -(1/3) tr(Sigma_icep + Sigma_h [+ Sigma_dep]) of an ExactStress (any
    leading axes) -> (...) in eps E0^2."""
    sigma = stress.icep + stress.h + (stress.dep if include_dep else 0.0)
    return -jnp.trace(sigma, axis1=-2, axis2=-1) / 3.0


def stress_comparison(positions, box, field, cutoff=None):
    """The paper's stresses (eqs. 11-12) beside the exact ones for one configuration, as floats.

    Returns {"paper": {...}, "exact": {...}, "dep": {...}, "overflow": bool}; each block holds
    Sigma_xx, Sigma_yy, Sigma_zz (the field along z assumed for the names: x, y transverse) of
    icep, h and their sum, and Pi = -tr/3 of the sum, in eps E0^2; "dep" holds the DEP stress and
    Pi_dep, with Pi_dep / Pi_exact. For the notebook's comparison and benchmarks/stresslets.py.
    """
    from dipjax.observables import stress as paper_stress
    positions = _check_positions(positions)
    box = _check_box(box, positions.dtype)
    volume = float(jnp.prod(box))
    paper = paper_stress.stresslets(positions, box, field, cutoff)
    ex = stress_exact(positions, box, field, cutoff)

    def block(icep, h):
        tot = icep + h
        d = {f"{name}_{a}{a}": float(t[i, i]) for name, t in (("icep", icep), ("h", h), ("total", tot))
             for i, a in enumerate("xyz")}
        d["Pi"] = float(-jnp.trace(tot) / 3.0)
        return d

    out = {"paper": block(jnp.sum(paper.icep, 0) / volume, jnp.sum(paper.h, 0) / volume),
           "exact": block(ex.icep, ex.h), "overflow": bool(ex.overflow)}
    pi_dep = float(-jnp.trace(ex.dep) / 3.0)
    out["dep"] = {**{f"dep_{a}{a}": float(ex.dep[i, i]) for i, a in enumerate("xyz")}, "Pi_dep": pi_dep,
                  "Pi_dep_over_Pi_exact": pi_dep / out["exact"]["Pi"] if out["exact"]["Pi"] != 0 else float("nan")}
    return out
