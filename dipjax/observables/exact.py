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

Cost: one pass over the pairs; the chosen mechanisms are summed in the pair functions (their
components add), so the far field takes 11 pair reductions, as many as the paper's two sums. The
exact correction (exact - far field) is evaluated only on the pairs closer than 4, compacted per
block into a fixed budget (near_per_particle per target or per pair offset); `overflow` says when
a block had more near pairs than its budget (then some corrections are missing: raise the budget).
`stress_exact` (what analyze uses) visits each unordered pair once, like `stress.stresslet_sums`:
half the far-field arithmetic and half the near-field evaluations of `stresslets_exact`.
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
                                        _default_chunk, _pair_chunk, _scan_targets, PairPart, run_pair_parts)

#: Mechanisms of the exact stresslets (nearfield.STRESSLET_MECHANISMS); the paper's Sigma^p is icep + h.
EXACT_MECHANISMS = nearfield.STRESSLET_MECHANISMS
PAPER_MECHANISMS = ("icep", "h")
#: Default budget of near pairs (|R| < 4) per target, pooled over a chunk of targets in the
#: compacted correction: random close packing has about 40 centres within 4a of a sphere
#: (n 4 pi (4^3 - 2^3)/3 at n = 0.153), hard-sphere packings at phi = 0.5 have 32.
NEAR_PER_PARTICLE = 48


class ExactStresslets(NamedTuple):
    """Per-particle pair stresslets (N, 3, 3) summed over the chosen mechanisms, in eps E0^2 a^3,
    and the budget flag (True: some near pairs were left out; raise near_per_particle)."""
    stresslets: jax.Array
    overflow: jax.Array


class ExactStress(NamedTuple):
    """Particle stress Sigma = sum_a S_a / V (3, 3) in eps E0^2, and the budget flag."""
    sigma: jax.Array
    overflow: jax.Array




def _far_invariants(mechanisms):
    """(f1, ..., f6) of the summed O(R^-3) far field, per unit R^-3 (nearfield.stresslet_tensor's form)."""
    far = sum(np.asarray(nearfield.FAR_STRESSLET_COEFFICIENTS[m]) for m in mechanisms) * math.pi
    return tuple(float(f) for f in nearfield.stresslet_invariants(far))


def _pair_sums(R, w, e, f):
    """Pair stresslets S = f1 c^2 nn + f2 c^2 I + f3 nn + f4 I + f5 c (en + ne) + f6 ee of a block,
    weighted by w and reduced along its last axis, as 11 sums: w (f1 c^2 + f3) n_i n_j (6, upper
    triangle), w (f2 c^2 + f4), w f5 c n (3), w f6 (`_assemble` makes the tensor). f: six scalars
    (the far field, w = weight R^-3) or arrays like w (the near corrections, w = weight)."""
    x, y, z = R
    inv = jax.lax.rsqrt(jnp.where(w != 0, x * x + y * y + z * z, 1.0))
    h = (x * inv, y * inv, z * inv)
    c = e[0] * h[0] + e[1] * h[1] + e[2] * h[2]
    c2 = c * c
    wnn, wc = w * (f[0] * c2 + f[2]), w * f[4] * c
    return ([jnp.sum(wnn * h[i] * h[j], axis=-1) for i in range(3) for j in range(i, 3)]
            + [jnp.sum(w * (f[1] * c2 + f[3]), axis=-1)] + [jnp.sum(wc * h[i], axis=-1) for i in range(3)]
            + [jnp.sum(w * f[5], axis=-1)])


def _assemble(sums, e):
    """The (..., 3, 3) stresslet sums from the 11 `_pair_sums`."""
    upper = {(i, j): k for k, (i, j) in enumerate((i, j) for i in range(3) for j in range(i, 3))}
    nn = jnp.stack([jnp.stack([sums[upper[min(i, j), max(i, j)]] for j in range(3)], -1) for i in range(3)], -2)
    ve = jnp.stack(sums[7:10], -1)[..., :, None] * e
    return (nn + sums[6][..., None, None] * jnp.eye(3, dtype=e.dtype) + ve + jnp.swapaxes(ve, -1, -2)
            + sums[10][..., None, None] * jnp.outer(e, e))


#: Near-pair slots per batch of the series evaluation in `_near_corrections`.
_SLOT_BATCH = 1024
#: Mask bits packed per word in `_compact`.
_WORD = 32


def _compact(mask, budget):
    """Indices of the first `budget` True entries of mask (any shape; flat order), by a gather
    rather than jnp.nonzero's scatter: the mask is packed into 32-bit words, slot k finds its word
    by a binary search in the running popcount (a cumsum 32x shorter than over the entries) and its
    bit by prefix popcounts in that word (measured 2.5x cheaper than a cumsum over the entries).
    Returns (flat (budget,) int32, used (budget,) bool, count: the number of True entries)."""
    m = mask.ravel()
    words = jnp.pad(m, (0, (-m.size) % _WORD)).reshape(-1, _WORD).astype(jnp.uint32)
    code = jnp.sum(words << jnp.arange(_WORD, dtype=jnp.uint32), axis=1, dtype=jnp.uint32)
    bits = jax.lax.population_count(code).astype(jnp.int32)
    running = jnp.cumsum(bits)
    slots = jnp.arange(1, budget + 1, dtype=jnp.int32)
    word = jnp.minimum(jnp.searchsorted(running, slots, side="left", method="scan_unrolled"), bits.size - 1)
    rank = slots - (running[word] - bits[word])               # 1-based rank of the slot within its word
    c = code[word]
    below = [jax.lax.population_count(c & np.uint32((1 << (i + 1)) - 1)).astype(jnp.int32) < rank
             for i in range(_WORD)]
    flat = jnp.minimum(word * _WORD + sum(b.astype(jnp.int32) for b in below), m.size - 1)
    return flat, slots <= running[-1], running[-1]


def _near_corrections(R, near, budget, e, mechanisms):
    """(exact - far field) pair stresslets of the near pairs of a block, compacted into `budget`
    slots. Returns (Rn: 3 arrays (budget,), the slots' separations; d (budget, 6) components, 0 in
    unused slots; flat (budget,) index of each slot's pair in the block (`_compact`); used
    (budget,); the block's near count)."""
    flat, used, count = _compact(near, budget)
    Rn = tuple(jnp.where(used, c.ravel()[flat], 3.0 * ec) for c, ec in zip(R, e))  # safe when unused
    rn = jnp.sqrt(Rn[0] * Rn[0] + Rn[1] * Rn[1] + Rn[2] * Rn[2])
    # the series only on batches of slots that hold pairs: lax.cond skips the rest (the budget is
    # sized for dense packings; under vmap both branches run, as without the batches)
    batches = -(-budget // _SLOT_BATCH)
    padded = jnp.pad(rn, (0, batches * _SLOT_BATCH - budget), constant_values=3.0).reshape(batches, _SLOT_BATCH)

    def series(k, r):
        return jax.lax.cond(k * _SLOT_BATCH < count,
                            lambda r: (nearfield.near_stresslet_components(r, mechanisms)
                                       - nearfield.far_field_stresslet_components(r, mechanisms)),
                            lambda r: jnp.zeros(r.shape + (6,), r.dtype), r)

    d = jax.lax.map(lambda a: series(*a), (jnp.arange(batches), padded)).reshape(-1, 6)[:budget]
    return Rn, jnp.where(used[:, None], d, 0.0), flat, used, count


@functools.partial(jax.jit, static_argnames=("chunk", "budget", "mechanisms"))
def _exact_core(positions, box, e, cutoff, chunk, budget, mechanisms):
    n = positions.shape[0]
    f = _far_invariants(mechanisms)
    near_cut2 = float(nearfield.CUTOFF) ** 2

    def body(overflow, R, valid, _):
        x, y, z = R
        r2 = x * x + y * y + z * z
        ok = valid & (r2 < cutoff**2) & (r2 > 0)
        w = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, r2, 1.0)) ** 3, 0.0)   # R^-3
        out = _assemble(_pair_sums(R, w, e, f), e)                        # every pair: 11 reductions
        Rn, d, flat, _, count = _near_corrections(R, ok & (r2 < near_cut2), budget, e, mechanisms)
        Rn = jnp.stack(Rn, -1)
        S = nearfield.stresslet_tensor(d, Rn / jnp.linalg.norm(Rn, axis=-1, keepdims=True), e)
        out = out + jax.ops.segment_sum(S, flat // n, num_segments=chunk)
        return overflow | (count > budget), out

    overflow, out = _scan_targets(body, jnp.asarray(False), positions, box, chunk)
    return ExactStresslets(out, overflow)


def exact_pair_part(e, cutoff, dtype, mechanisms=PAPER_MECHANISMS, near_per_particle=NEAR_PER_PARTICLE) -> PairPart:
    """The exact pair stresslets summed over unordered pairs as a PairPart (for one fused pair pass,
    observables.run_pair_parts): e (3,) unit field, cutoff scalar. Its finish gives
    (sum_a S_a (3, 3) in eps E0^2 a^3, overflow). The near-pair budget of a block of k offsets is
    k * near_per_particle: run it on `relabelled` positions (totals do not depend on labels)."""
    mechanisms = nearfield._check_mechanisms(mechanisms)
    near_per_particle = _check_budget(near_per_particle)
    f = _far_invariants(mechanisms)
    near_cut2 = float(nearfield.CUTOFF) ** 2

    def body(carry, R, weight):
        sums, overflow = carry
        x, y, z = R
        budget = x.shape[0] * near_per_particle
        r2 = x * x + y * y + z * z
        ok = (weight > 0) & (r2 < cutoff**2) & (r2 > 0)
        w = jnp.where(ok, weight * jax.lax.rsqrt(jnp.where(ok, r2, 1.0)) ** 3, 0.0)
        far = _pair_sums(R, w, e, f)
        Rn, d, flat, used, count = _near_corrections(R, ok & (r2 < near_cut2), budget, e, mechanisms)
        # the near corrections reduced in the same 11-sum form (no per-pair 3 x 3 tensors)
        near = _pair_sums(Rn, jnp.where(used, weight.ravel()[flat], 0.0), e,
                          nearfield.stresslet_invariants([d[:, k] for k in range(6)]))
        sums = sums + jnp.stack([jnp.sum(a) + b for a, b in zip(far, near)])
        return sums, overflow | (count > budget)

    def finish(carry):
        sums, overflow = carry
        # each unordered pair gives both spheres the same stresslet (nearfield.pair_stresslets)
        return 2.0 * _assemble(list(sums), e), overflow

    return PairPart((jnp.zeros(11, dtype), jnp.asarray(False)), body, finish)


def relabelled(positions):
    """positions (N, 3) in a fixed pseudo-random order. The pair sums take the pairs by cyclic
    index offset; relabelled, the near pairs spread evenly over the offset blocks whatever order
    the particles come in (a lattice or cell-sorted order would put them all in the first blocks
    and overflow their budget). Totals over pairs do not depend on the labels."""
    return positions[np.random.default_rng(13).permutation(positions.shape[0])]


@functools.partial(jax.jit, static_argnames=("chunk", "near_per_particle", "mechanisms"))
def _exact_sums_core(positions, box, e, cutoff, chunk, near_per_particle, mechanisms):
    part = exact_pair_part(e, cutoff, positions.dtype, mechanisms, near_per_particle)
    total, overflow = run_pair_parts((part,), relabelled(positions), box, chunk)[0]
    return ExactStress(total / jnp.prod(box), overflow)


def stresslets_exact(positions, box, field, cutoff=None, *, mechanisms=PAPER_MECHANISMS, chunk=None,
                     near_per_particle=NEAR_PER_PARTICLE):
    """Pair stresslets of each particle, summed over `mechanisms`, from the exact two-sphere
    solutions (|R| < 4) and their leading far-field terms (4 <= |R| < cutoff); the module
    docstring names the approximations.

    positions (N, 3) in a; box (3,); field (3,) direction (normalised here); cutoff default
    min(box)/2; mechanisms: names from EXACT_MECHANISMS (default icep + h, the paper's Sigma^p)
    -> ExactStresslets(stresslets (N, 3, 3) in eps E0^2 a^3, overflow bool).
    """
    positions = _check_positions(positions)
    box = _check_box(box, positions.dtype)
    e = _check_field(field, positions.dtype)
    cutoff = _check_cutoff(cutoff, box, positions.dtype)
    chunk = _default_chunk(positions.shape[0], chunk)
    mechanisms = nearfield._check_mechanisms(mechanisms)
    return _exact_core(positions, box, e, cutoff, chunk=chunk, budget=int(chunk * _check_budget(near_per_particle)),
                       mechanisms=mechanisms)


def _check_budget(near_per_particle):
    if isinstance(near_per_particle, bool) or not isinstance(near_per_particle, (int, np.integer)) \
            or near_per_particle < 1:
        raise ValueError(f"near_per_particle={near_per_particle!r}: a positive int is required")
    return int(near_per_particle)


def stress_exact(positions, box, field, cutoff=None, *, mechanisms=PAPER_MECHANISMS, chunk=None,
                 near_per_particle=NEAR_PER_PARTICLE):
    """Particle stress Sigma = sum_a S_a / V of `stresslets_exact` (same arguments), summed directly
    with each pair visited once (`_scan_pairs`; chunk counts pair offsets, near_per_particle the
    near-pair budget per particle and offset): ExactStress(sigma (3, 3) in eps E0^2, overflow).
    Pure and jittable (the analysis frame loop calls it under jit)."""
    positions = _check_positions(positions)
    box = _check_box(box, positions.dtype)
    e = _check_field(field, positions.dtype)
    cutoff = _check_cutoff(cutoff, box, positions.dtype)
    return _exact_sums_core(positions, box, e, cutoff, chunk=_pair_chunk(positions.shape[0], chunk),
                            near_per_particle=_check_budget(near_per_particle),
                            mechanisms=nearfield._check_mechanisms(mechanisms))


def pressure_exact(stress: ExactStress):
    """Particle pressure Pi = -(1/3) tr Sigma of an ExactStress (any leading axes) -> (...) in eps E0^2."""
    return -jnp.trace(stress.sigma, axis1=-2, axis2=-1) / 3.0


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
    parts = {m: stress_exact(positions, box, field, cutoff, mechanisms=(m,)) for m in EXACT_MECHANISMS}

    def block(icep, h):
        tot = icep + h
        d = {f"{name}_{a}{a}": float(t[i, i]) for name, t in (("icep", icep), ("h", h), ("total", tot))
             for i, a in enumerate("xyz")}
        d["Pi"] = float(-jnp.trace(tot) / 3.0)
        return d

    out = {"paper": block(jnp.sum(paper.icep, 0) / volume, jnp.sum(paper.h, 0) / volume),
           "exact": block(parts["icep"].sigma, parts["h"].sigma),
           "overflow": any(bool(p.overflow) for p in parts.values())}
    dep = parts["dep"].sigma
    pi_dep = float(-jnp.trace(dep) / 3.0)
    out["dep"] = {**{f"dep_{a}{a}": float(dep[i, i]) for i, a in enumerate("xyz")}, "Pi_dep": pi_dep,
                  "Pi_dep_over_Pi_exact": pi_dep / out["exact"]["Pi"] if out["exact"]["Pi"] != 0 else float("nan")}
    return out


def pressure_by_gap(positions, box, field, edges=(0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 2.0), cutoff=None):
    """Where the exact and the paper's pressures come from: the pair contributions to Pi binned by
    the gap h = |R| - 2 (pairs with |R| < cutoff; the last bin runs to the cutoff).

    Returns {"edges": gap edges (a), "pairs": pairs per particle in each bin, "exact", "paper",
    "dep": each bin's share of Pi = -tr(sum over its pairs of S_a + S_b)/(3V), eps E0^2}; the bins
    sum to the totals of stress_exact / the paper's sums. Host numpy over all pairs (N^2 memory:
    a diagnostic for N up to a few thousand, not for the analysis loop).
    """
    from dipjax.observables.stress import ICEP_PREFACTOR
    x = np.asarray(_check_positions(positions), float)
    box = np.asarray(box, float)
    e = np.asarray(field, float) / np.linalg.norm(field)
    cutoff = float(np.min(box) / 2 if cutoff is None else cutoff)
    n = len(x)
    i, j = np.triu_indices(n, 1)
    R = x[j] - x[i]
    R = R - box * np.round(R / box)
    r = np.linalg.norm(R, axis=1)
    keep = r < cutoff
    R, r = R[keep], r[keep]
    c = (R @ e) / r
    near = r < float(nearfield.CUTOFF)

    def trace(mechanisms):
        comp = np.array(nearfield.far_field_stresslet_components(jnp.asarray(r), mechanisms))
        # padded to a power of two: a few compiled shapes however the near count varies by frame
        rn = r[near]
        padded = np.full(1 << max(int(rn.size - 1).bit_length(), 4), 3.0)
        padded[:rn.size] = rn
        comp[near] = sum(np.asarray(nearfield.pair_stresslet_components(jnp.asarray(padded), m))
                         for m in mechanisms)[:rn.size]
        f1, f2, f3, f4, f5, f6 = nearfield.stresslet_invariants(comp.T)
        return f1 * c * c + 3 * (f2 * c * c + f4) + f3 + 2 * f5 * c * c + f6   # tr S of one sphere

    # the paper's eq. 11 trace (eq. 12 is traceless): (9/16) R^-3 (2 - 6 c^2) per sphere
    paper_tr = ICEP_PREFACTOR * (2.0 - 6.0 * c * c) / r**3
    vol = float(np.prod(box))
    edges = np.asarray(edges, float)
    bins = np.digitize(r - 2.0, edges[1:])  # bin k: edges[k] <= gap < edges[k+1] (the last: < cutoff - 2)
    out = {"edges": edges.tolist() + [cutoff - 2.0],
           "pairs": (np.bincount(bins, minlength=len(edges)) * 2.0 / n).tolist()}
    for name, tr in (("exact", trace(PAPER_MECHANISMS)), ("dep", trace(("dep",))), ("paper", paper_tr)):
        # two spheres per pair, equal stresslets: Pi share = -2 tr S / (3 V)
        out[name] = (np.bincount(bins, weights=-2.0 * tr / (3.0 * vol), minlength=len(edges))).tolist()
    return out
