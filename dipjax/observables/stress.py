"""Particle stress (paper section III): the ICEP and hydrodynamic stresslets of eqs. (11)-(12), the
interparticle (contact) stresslet S^P = -x F^P, the particle stress Sigma = n <S> and pressures.

Units: lengths in sphere radii a, stresslets in eps E0^2 a^3, stresses and pressures in eps E0^2.
Separations R_ab = x_b - x_a. Pair sums are O(N^2) over the minimum image with |R| < cutoff <=
min(box) / 2 (each pair once), in chunks of targets (memory O(chunk N)).
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dipjax import contact, neighbors
from dipjax.observables._common import (_check_box, _check_cutoff, _check_field, _check_positions, _concrete,
                                        _default_chunk, _pair_chunk, _scan_targets, PairPart, run_pair_parts)

#: Prefactors of the paper's eqs. (11) and (12).
ICEP_PREFACTOR = 9.0 / 16.0
H_PREFACTOR = 45.0 / 32.0
#: Isolated-sphere ICEO stresslet 9 pi (ee - I/3).
ISOLATED_PREFACTOR = 9.0 * math.pi


class Stresslets(NamedTuple):
    """Per-particle stresslets (N, 3, 3), units eps E0^2 a^3."""
    icep: jax.Array
    h: jax.Array


@functools.partial(jax.jit, static_argnames=("chunk", "want"))
def _stresslets_core(positions, box, e, cutoff, chunk, want):
    dt = positions.dtype
    eye = jnp.eye(3, dtype=dt)
    ee = jnp.outer(e, e)

    def body(carry, R, valid, _):
        x, y, z = R
        r2 = x * x + y * y + z * z
        ok = valid & (r2 < cutoff**2) & (r2 > 0)
        inv = lax.rsqrt(jnp.where(ok, r2, 1.0))
        w = jnp.where(ok, inv**3, 0.0)                          # 1/R^3
        h = (x * inv, y * inv, z * inv)                         # R_hat
        c = e[0] * h[0] + e[1] * h[1] + e[2] * h[2]             # cos of the angle to the field
        wc = w * c
        v = jnp.stack([jnp.sum(wc * h[i], axis=1) for i in range(3)], axis=1)   # sum c R_hat / R^3
        vE = v[:, :, None] * e[None, None, :]
        sym = vE + jnp.swapaxes(vE, 1, 2)                       # v e + e v
        out = {}
        if "icep" in want:
            s0 = jnp.sum(w, axis=1)
            out["icep"] = ICEP_PREFACTOR * (2.0 * s0[:, None, None] * ee - 3.0 * sym)
        if "h" in want:
            c2 = c * c
            s1 = jnp.sum(w * (1.0 - 3.0 * c2), axis=1)
            w5 = w * (1.0 - 5.0 * c2)
            q = {(i, j): jnp.sum(w5 * h[i] * h[j], axis=1) for i in range(3) for j in range(i, 3)}
            q = jnp.stack([jnp.stack([q[min(i, j), max(i, j)] for j in range(3)], axis=1) for i in range(3)],
                          axis=1)
            out["h"] = H_PREFACTOR * (s1[:, None, None] * eye - 3.0 * q - 3.0 * sym)
        return carry, out

    _, out = _scan_targets(body, 0.0, positions, box, chunk)
    return out


def _stresslet_args(positions, box, field, cutoff, chunk):
    positions = _check_positions(positions)
    box = _check_box(box, positions.dtype)
    e = _check_field(field, positions.dtype)
    cutoff = _check_cutoff(cutoff, box, positions.dtype)
    return positions, box, e, cutoff, _default_chunk(positions.shape[0], chunk)


def stresslet_icep(positions, box, field, cutoff=None, *, chunk=None):
    """ICEP stresslet of each particle, paper eq. (11), leading order O(R^-3).

    S^ICEP_a = (9/16) sum_b R^-3 (A e + e A),  A = (I - 3 R_hat R_hat) . e,  R = x_b - x_a (minimum
    image, |R| < cutoff, default min(box)/2). Non-zero only in the field's row and column.
    positions (N, 3) in a; box (3,); field (3,) direction (normalised here); -> (N, 3, 3) in eps E0^2 a^3.
    """
    args = _stresslet_args(positions, box, field, cutoff, chunk)
    return _stresslets_core(*args[:4], chunk=args[4], want=("icep",))["icep"]


def stresslet_h(positions, box, field, cutoff=None, *, chunk=None):
    """Hydrodynamic-interaction stresslet of each particle, paper eq. (12), leading order O(R^-3).

    S^H_a = (45/32) sum_b R^-3 [(I - 3 R_hat R_hat) - 3 c (e R_hat + R_hat e) - 3 c^2 (I - 5 R_hat R_hat)],
    c = e . R_hat; minimum image, |R| < cutoff (default min(box)/2). Traceless for every pair.
    positions (N, 3); box (3,); field (3,) direction; -> (N, 3, 3) in eps E0^2 a^3.
    """
    args = _stresslet_args(positions, box, field, cutoff, chunk)
    return _stresslets_core(*args[:4], chunk=args[4], want=("h",))["h"]


def stresslets(positions, box, field, cutoff=None, *, chunk=None) -> Stresslets:
    """Both S^ICEP (eq. 11) and S^H (eq. 12) in one pair pass; each (N, 3, 3) in eps E0^2 a^3."""
    args = _stresslet_args(positions, box, field, cutoff, chunk)
    out = _stresslets_core(*args[:4], chunk=args[4], want=("icep", "h"))
    return Stresslets(out["icep"], out["h"])


def stresslet_pair_part(e, cutoff, dtype) -> PairPart:
    """The sums of S^ICEP and S^H over unordered pairs as a PairPart (for one fused pair pass);
    its finish gives (sum_a S^ICEP_a, sum_a S^H_a), each (3, 3)."""
    ee = jnp.outer(e, e)

    def body(acc, R, weight):
        x, y, z = R
        r2 = x * x + y * y + z * z
        ok = (weight > 0) & (r2 < cutoff**2) & (r2 > 0)
        inv = lax.rsqrt(jnp.where(ok, r2, 1.0))
        w = jnp.where(ok, weight * inv**3, 0.0)
        h = (x * inv, y * inv, z * inv)
        c = e[0] * h[0] + e[1] * h[1] + e[2] * h[2]
        c2 = c * c
        w5 = w * (1.0 - 5.0 * c2)
        terms = [jnp.sum(w), jnp.sum(w * (1.0 - 3.0 * c2))] + [jnp.sum(w * c * h[i]) for i in range(3)]
        terms += [jnp.sum(w5 * h[i] * h[j]) for i in range(3) for j in range(i, 3)]
        return acc + jnp.stack(terms)

    def finish(t):
        s0, s1, v = t[0], t[1], t[2:5]
        q = jnp.stack([jnp.stack([t[5 + _UPPER[min(i, j), max(i, j)]] for j in range(3)]) for i in range(3)])
        sym = jnp.outer(v, e) + jnp.outer(e, v)
        # Both pair stresslets are even in R (S_ab = S_ba), so each unordered pair counts twice.
        icep = 2.0 * ICEP_PREFACTOR * (2.0 * s0 * ee - 3.0 * sym)
        hyd = 2.0 * H_PREFACTOR * (s1 * jnp.eye(3, dtype=dtype) - 3.0 * q - 3.0 * sym)
        return icep, hyd

    return PairPart(jnp.zeros(11, dtype), body, finish)


@functools.partial(jax.jit, static_argnames=("chunk",))
def _stresslet_sums_core(positions, box, e, cutoff, chunk):
    return run_pair_parts((stresslet_pair_part(e, cutoff, positions.dtype),), positions, box, chunk)[0]


_UPPER = {(i, j): n for n, (i, j) in enumerate((i, j) for i in range(3) for j in range(i, 3))}


def stresslet_sums(positions, box, field, cutoff=None, *, chunk=None) -> Stresslets:
    """sum_a S^ICEP_a and sum_a S^H_a (eqs. 11-12), each (3, 3) in eps E0^2 a^3, from one pass over
    the N (N - 1) / 2 unordered pairs (the pair stresslets are even in R, so a and b receive the
    same one): half the work of summing `stresslets`, and no (N, 3, 3) array. Same arguments and
    cutoff rule as `stresslets`; chunk: pair offsets per block (default: the cache-sized budget).
    Divide by the volume for the particle stress Sigma = n <S>."""
    positions, box, e, cutoff, _ = _stresslet_args(positions, box, field, cutoff, 1)
    out = _stresslet_sums_core(positions, box, e, cutoff, chunk=_pair_chunk(positions.shape[0], chunk))
    return Stresslets(*out)


def isolated_stresslet(field):
    """Far-field ICEO stresslet of an isolated sphere, 9 pi (e e - I/3); field (3,) -> (3, 3), eps E0^2 a^3."""
    e = _check_field(field, jnp.result_type(float))
    return ISOLATED_PREFACTOR * (jnp.outer(e, e) - jnp.eye(3, dtype=e.dtype) / 3.0)


@functools.partial(jax.jit, static_argnames=("n", "listed_twice"))
def _interparticle_core(pair_vectors, pair_forces, i, j, mask, n, listed_twice):
    w = 0.5 * (pair_vectors[:, :, None] * pair_forces[:, None, :])
    w = 0.5 * (w + jnp.swapaxes(w, 1, 2))                     # half of sym(R F) to each particle
    if listed_twice:
        w = 0.5 * w
    w = jnp.where(mask[:, None, None], w, 0.0)
    bad = lambda k: (k < 0) | (k >= n)                        # noqa: E731  padding rows are dropped
    i = jnp.where(bad(i), n, i)
    j = jnp.where(bad(j), n, j)
    out = jnp.zeros((n + 1, 3, 3), w.dtype).at[i].add(w).at[j].add(w)
    return out[:n]


def interparticle_stresslet(pair_vectors, pair_forces, pair_index, n, *, mask=None, listed_twice=False):
    """Interparticle (contact) stresslet S^P = -x F^P of each particle, from pair forces.

    pair_vectors (P, 3): R_ab = x_b - x_a; pair_forces (P, 3): force on a from b (units eps E0^2 a^2);
    pair_index (P, 2) int: (a, b). Indices outside [0, n) (neighbour-list padding) and rows with
    mask False are dropped. -> (n, 3, 3) in eps E0^2 a^3.

    Convention: the pair's virial, -(x_a F_ab + x_b F_ba) = R_ab F_ab (F_ba = -F_ab), is symmetrised
    and split equally between a and b: S^P_a = (1/2) sum_b sym(R_ab F_ab). Summed over particles it is
    -sum_a x_a F_a, independent of the origin. A repulsive contact (F_ab along -R_ab) gives
    tr S^P < 0, i.e. a positive pressure. Pass each pair once, or set listed_twice=True when every pair
    appears as both (a, b) and (b, a) (full neighbour lists).
    """
    pair_vectors = jnp.asarray(pair_vectors)
    pair_forces = jnp.asarray(pair_forces, pair_vectors.dtype)
    pair_index = jnp.asarray(pair_index)
    if pair_vectors.ndim != 2 or pair_vectors.shape[-1] != 3:
        raise ValueError(f"pair_vectors must have shape (P, 3), got {pair_vectors.shape}")
    if pair_forces.shape != pair_vectors.shape:
        raise ValueError(f"pair_forces must have the shape of pair_vectors {pair_vectors.shape}, "
                         f"got {pair_forces.shape}")
    if pair_index.shape != (pair_vectors.shape[0], 2) or not jnp.issubdtype(pair_index.dtype, jnp.integer):
        raise ValueError(f"pair_index must be an integer array of shape (P, 2), got {pair_index.shape} "
                         f"{pair_index.dtype}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive int (the number of particles), got {n!r}")
    mask = jnp.ones(pair_vectors.shape[0], bool) if mask is None else jnp.asarray(mask, bool)
    if mask.shape != (pair_vectors.shape[0],):
        raise ValueError(f"mask must have shape (P,), got {mask.shape}")
    return _interparticle_core(pair_vectors, pair_forces, pair_index[:, 0], pair_index[:, 1], mask,
                               n=int(n), listed_twice=bool(listed_twice))


def contact_stresslet(positions, idx, pair_displacement, scene):
    """Contact stresslet S^P_a of each sphere from one contact projection, (N, 3, 3) in eps E0^2 a^3.

    positions (N, 3) before the projection; idx (N, M) the scene's Dense (full, symmetric) neighbour
    list; pair_displacement (N, M, 3): the displacement of a caused by its listed neighbour b, as
    returned by contact.project(..., with_displacements=True). The force on a from b is
    F_ab = contact.DRAG * displacement / dt; the virial goes through interparticle_stresslet, every
    pair being listed twice.
    """
    n, m = idx.shape
    R, valid = neighbors.pair_displacements(positions, idx, scene.box)
    force = contact.DRAG * pair_displacement / scene.dt
    pair_index = jnp.stack([jnp.repeat(jnp.arange(n), m), idx.reshape(-1)], axis=1)
    return interparticle_stresslet(R.reshape(-1, 3), force.reshape(-1, 3), pair_index, n,
                                   mask=valid.reshape(-1), listed_twice=True)


def slab_box(box):
    """The box (3,) over which pair sums leave out every pair across the walls of a slab 0 < z < Lz:
    its z length 3 Lz + Lx + Ly exceeds 2 Lz, so the minimum image never wraps z. Give the cutoff
    explicitly (the default would be min(Lx, Ly)/2): these R^-3 sums over a slab converge only like
    1/cutoff, since beyond ~Lz the pairs lie side by side across the field; slab_tail_sums adds
    what lies beyond it (docs/confinement.md)."""
    box = jnp.asarray(box)
    return box.at[2].set(3.0 * box[2] + box[0] + box[1])


#: Azimuths of the lateral average in slab_tail_sums: the pair stresslets are polynomials of degree
#: <= 4 in R_hat, which an equally spaced rule of more than 4 points averages exactly.
_TAIL_AZIMUTHS = 8
#: Rows of the (N, N) height-difference sums per block (memory O(block N)).
_TAIL_BLOCK = 256


def _tail_coefficients(e, dtype):
    """a_0, a_2, a_4 (each a (S^ICEP, S^H) pair of (3, 3)): the azimuthal mean of the pair
    stresslets at unit separation R_hat = (s cos p, s sin p, t) is a_0 + a_2 t^2 + a_4 t^4 (only
    even powers of the lateral components survive the mean, hence even powers of t)."""
    part = stresslet_pair_part(e, 2.0, dtype)     # cutoff 2: every unit vector counts
    p = 2.0 * math.pi * jnp.arange(_TAIL_AZIMUTHS, dtype=dtype) / _TAIL_AZIMUTHS
    weight = jnp.full(_TAIL_AZIMUTHS, 0.5 / _TAIL_AZIMUTHS, dtype)   # finish counts unordered pairs twice

    def mean_at(t2):
        t, s = math.sqrt(t2), math.sqrt(1.0 - t2)
        R = (s * jnp.cos(p), s * jnp.sin(p), jnp.full(_TAIL_AZIMUTHS, t, dtype))
        return jnp.stack(part.finish(part.body(part.init, R, weight)))      # (2, 3, 3)

    v0, v_half, v1 = mean_at(0.0), mean_at(0.5), mean_at(1.0)
    d1, d2 = v_half - v0, v1 - v0
    return v0, 4.0 * d1 - d2, 2.0 * d2 - 4.0 * d1


def slab_tail_sums(positions, box, field, cutoff) -> Stresslets:
    """sum_a of the pair stresslets S^ICEP, S^H (eqs. 11-12) from every sphere b (itself and its
    lateral images included) beyond |R| = cutoff in a slab 0 < z < Lz laterally periodic in x, y,
    with each b smeared uniformly over the area Lx Ly at its own height z_b (the mean field beyond
    the cutoff; exact for uncorrelated lateral positions). Added to `stresslet_sums` over
    `slab_box(box)` with the same cutoff (<= min(Lx, Ly)/2) it gives the in-slab sums without the
    1/cutoff dependence of the truncated R^-3 sum. Each (3, 3) in eps E0^2 a^3.

    Closed form: the lateral integral of R^-3 f(R_hat) over |R| > r_c at height difference dz is
    (2 pi / r0) (a_0 + a_2 t0^2 / 3 + a_4 t0^4 / 5) with r0 = max(r_c, |dz|), t0 = |dz| / r0 and
    a_k the azimuthal-mean coefficients of the pair stresslet. positions (N, 3); box (3,)."""
    positions = _check_positions(positions)
    box = _check_box(box, positions.dtype)
    e = _check_field(field, positions.dtype)
    dtype = positions.dtype
    cutoff = jnp.asarray(cutoff, dtype)
    z = positions[:, 2]
    n = z.shape[0]
    nb = -(-n // _TAIL_BLOCK)
    rows = jnp.zeros(nb * _TAIL_BLOCK, dtype).at[:n].set(z).reshape(nb, _TAIL_BLOCK)
    real = (jnp.arange(nb * _TAIL_BLOCK) < n).astype(dtype).reshape(nb, _TAIL_BLOCK)

    def block(args):
        zb, mb = args
        dz = jnp.abs(z[None, :] - zb[:, None])
        r0 = jnp.maximum(cutoff, dz)
        t2 = (dz / r0) ** 2
        inv = mb[:, None] / r0
        return jnp.stack([jnp.sum(inv), jnp.sum(inv * t2), jnp.sum(inv * t2 * t2)])

    g0, g2, g4 = jnp.sum(lax.map(block, (rows, real)), axis=0)
    a0, a2, a4 = _tail_coefficients(e, dtype)
    tail = 2.0 * math.pi / (box[0] * box[1]) * (a0 * g0 + a2 * g2 / 3.0 + a4 * g4 / 5.0)
    return Stresslets(tail[0], tail[1])


def wall_contact_forces(moved, projected, pair_displacement, scene):
    """The sphere-wall contact forces F^W_z (N,) in eps E0^2 a^2 of one contact projection.

    moved (N, 3): positions handed to contact.project; projected (N, 3) and pair_displacement
    (N, M, 3): what it returned (with_displacements=True). The walls moved sphere i by w_i = the
    z displacement not caused by its pairs: F^W_i = contact.DRAG w_i / dt (positive: pushed up by
    the wall at z = 0). Zero without walls."""
    if not scene.walls:
        return jnp.zeros(projected.shape[:1], projected.dtype)
    wall_move = (projected - moved)[:, 2] - jnp.sum(pair_displacement[..., 2], axis=1)
    return contact.DRAG * wall_move / scene.dt


def wall_contact_stress(moved, projected, pair_displacement, scene):
    """Virial of the sphere-wall contact forces of one contact projection, Sigma^W (3, 3) in eps E0^2.

    Arguments as wall_contact_forces. Each force F^W_i acts at sphere i's contact point on the wall
    (z = 0 for a push up, Lz for a push down): Sigma^W_zz = -(1/V) sum_i (z_i - z_contact) F^W_i,
    independent of the origin as the pair virial is; z_i is the projected (touching) position.
    Positive pressure -tr/3 when the walls push the spheres in. Zero (exactly) without walls."""
    dtype = projected.dtype
    if not scene.walls:
        return jnp.zeros((3, 3), dtype)
    box = scene.box
    force = wall_contact_forces(moved, projected, pair_displacement, scene)
    contact_z = jnp.where(force > 0, 0.0, box[2])
    lever = projected[:, 2] - contact_z
    zz = -jnp.sum(jnp.where(force != 0, lever * force, 0.0)) / (box[0] * box[1] * box[2])
    return jnp.zeros((3, 3), dtype).at[2, 2].set(zz)


def particle_stress(stresslets_, volume, *, field=None, include_isolated=False):
    """Particle stress Sigma^p = n <S> = sum_a S_a / V.

    stresslets_ (..., N, 3, 3) in eps E0^2 a^3; volume scalar (or broadcastable to the leading axes)
    in a^3 -> (..., 3, 3) in eps E0^2. With include_isolated=True (needs field) it adds the isolated
    ICEO stresslet of every particle, N 9 pi (ee - I/3) / V = (27/4) phi (ee - I/3); it is traceless,
    so the pressure does not change. The paper's Sigma^p leaves it out (the default).
    """
    s = jnp.asarray(stresslets_)
    if s.ndim < 3 or s.shape[-2:] != (3, 3):
        raise ValueError(f"stresslets must have shape (..., N, 3, 3), got {s.shape}")
    volume = jnp.asarray(volume, s.dtype)
    v = _concrete(volume)
    if v is not None and (not np.all(np.isfinite(v)) or np.any(v <= 0)):
        raise ValueError(f"volume must be finite and positive, got {v}")
    sigma = jnp.sum(s, axis=-3) / volume[..., None, None]
    if include_isolated:
        if field is None:
            raise ValueError("include_isolated=True needs the field direction")
        sigma = sigma + s.shape[-3] * isolated_stresslet(field).astype(s.dtype) / volume[..., None, None]
    return sigma


def particle_pressure(sigma):
    """Particle pressure Pi = -(1/3) tr Sigma; sigma (..., 3, 3) in eps E0^2 -> (...)."""
    sigma = jnp.asarray(sigma)
    if sigma.ndim < 2 or sigma.shape[-2:] != (3, 3):
        raise ValueError(f"sigma must have shape (..., 3, 3), got {sigma.shape}")
    return -jnp.trace(sigma, axis1=-2, axis2=-1) / 3.0


def pressure_shares(**sigmas):
    """Each contribution's pressure and its share of the total.

    sigmas: name=Sigma (..., 3, 3), e.g. icep=..., h=..., p=.... Returns (total Pi, {name: Pi_name},
    {name: |Pi_name| / sum |Pi_k|}); the shares show e.g. that the contact part is negligible.
    """
    if not sigmas:
        raise ValueError("give at least one stress contribution, e.g. icep=sigma_icep")
    parts = {k: particle_pressure(v) for k, v in sigmas.items()}
    total = sum(parts.values())
    norm = sum(jnp.abs(p) for p in parts.values())
    safe = jnp.where(norm > 0, norm, 1.0)
    shares = {k: jnp.where(norm > 0, jnp.abs(p) / safe, 0.0) for k, p in parts.items()}
    return total, parts, shares

