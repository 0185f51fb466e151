"""Potential-free contact projection between spheres and with walls.

The paper's excluded-volume potential U = k (2 - R)^2 / 2 with k = 3 pi eta a / dt and the
single-sphere mobility M0 = 1 / (6 pi eta a) moves each sphere of an overlapping pair by
(2 - R) / 2 along the line of centres in one step: exactly back to contact. That is the first
sweep. Dense clusters (phi ~ 0.64) need more, because resolving one contact can create another;
later sweeps are over-relaxed (factor OVER_RELAXATION: plain Jacobi needs ~60 sweeps to reach
1e-10 at phi = 0.52, over-relaxed ~10; rare jammed clusters at phi = 0.6 need ~100) and run until the
deepest overlap is below `overlap_tol` or `max_sweeps` (256) is reached. Sweeps run over a compact list of the pairs that can touch (closer
than 2 + CANDIDATE_MARGIN at the start), at most CANDIDATES per sphere: more than 12 spheres
cannot touch one sphere, so 16 leaves room; a row with more falls back to the full list.
Walls normal to z at z = 0 and z = Lz get the same treatment against the sphere surfaces
(centres kept in [1, Lz - 1]). Nothing acts across a wall: pairs whose minimum image wraps
through z are ignored when the Scene has walls.

Units: lengths a, forces eps a^2 E0^2 (eta = a = 1 in the scaled equations), stresslets
eps E0^2 a^3.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dipjax import neighbors
from dipjax.scene import Scene

#: Stokes drag 6 pi eta a: force = DRAG * displacement / dt.
DRAG = 6.0 * jnp.pi
OVER_RELAXATION = 1.5
CANDIDATES = 16
CANDIDATE_MARGIN = 0.1


def _pair_pushes(positions, idx, scene: Scene):
    """Per-slot overlap push of a away from b, (N, M, 3), and the slot separations R (N, M, 3)."""
    R, valid = neighbors.pair_displacements(positions, idx, scene.box)
    if scene.walls:
        valid = valid & neighbors.same_side_of_walls(positions, idx, scene.box)
    r2 = jnp.sum(R * R, axis=-1)
    overlapping = valid & (r2 < 4.0)
    safe_r = jnp.sqrt(jnp.where(overlapping, r2, 4.0))
    depth = jnp.where(overlapping, 2.0 - safe_r, 0.0)
    unit = R / safe_r[..., None]
    return -0.5 * depth[..., None] * unit, R


def _wall_push(positions, scene: Scene):
    if not scene.walls:
        return jnp.zeros_like(positions)
    z = positions[:, 2]
    dz = jnp.clip(z, 1.0, scene.box[2] - 1.0) - z
    return jnp.zeros_like(positions).at[:, 2].set(dz)


def max_overlap(positions, idx, scene: Scene):
    """Deepest sphere-sphere or sphere-wall overlap (lengths a), a scalar >= 0."""
    push, _ = _pair_pushes(positions, idx, scene)
    pair = 2.0 * jnp.max(jnp.linalg.norm(push, axis=-1))
    wall = jnp.max(jnp.abs(_wall_push(positions, scene)))
    return jnp.maximum(pair, wall)


def project(positions, idx, scene: Scene, *, overlap_tol=None, max_sweeps=256, with_displacements=False):
    """Move overlapping spheres back to contact (and inside the walls).

    positions (N, 3) unwrapped; idx the scene's Dense neighbour indices (N, M); overlap_tol the
    deepest overlap left (default 1e-10 in float64, 1e-5 in float32, whose positions in a box of
    ~20 resolve only ~2e-6).
    Returns the new positions (N, 3); with `with_displacements`, also the total displacement
    (N, M, 3) of each sphere a caused by each listed neighbour b (for the contact forces).
    """
    if overlap_tol is None:
        overlap_tol = 1e-10 if positions.dtype == jnp.float64 else 1e-5
    if with_displacements:  # per-slot bookkeeping on the full list (analysis only)
        return _sweeps(positions, idx, scene, overlap_tol, max_sweeps, True)
    R, valid = neighbors.pair_displacements(positions, idx, scene.box)
    near = valid & (jnp.sum(R * R, axis=-1) < (2.0 + CANDIDATE_MARGIN) ** 2)
    k = min(CANDIDATES, idx.shape[1])
    close, overflow = neighbors.compact(idx, near, k)
    return jax.lax.cond(overflow, lambda: _sweeps(positions, idx, scene, overlap_tol, max_sweeps, False),
                        lambda: _sweeps(positions, close, scene, overlap_tol, max_sweeps, False))


def _sweeps(positions, idx, scene, overlap_tol, max_sweeps, with_displacements):
    def sweep(carry):
        x, acc, _, k = carry
        push, _ = _pair_pushes(x, idx, scene)
        relax = jnp.where(k == 0, 1.0, OVER_RELAXATION).astype(x.dtype)
        push = relax * push
        x_new = x + jnp.sum(push, axis=1)
        x_new = x_new + _wall_push(x_new, scene)
        depth = 2.0 * jnp.max(jnp.linalg.norm(push, axis=-1)) / relax
        return x_new, (acc + push if with_displacements else acc), depth, k + 1

    def not_done(carry):
        _, _, depth, k = carry
        return (depth > overlap_tol) & (k < max_sweeps)

    start = positions + _wall_push(positions, scene)
    acc0 = jnp.zeros(idx.shape + (3,) if with_displacements else (), positions.dtype)
    init = (start, acc0, jnp.asarray(jnp.inf, positions.dtype), 0)
    x, acc, _, _ = jax.lax.while_loop(not_done, sweep, init)
    return (x, acc) if with_displacements else x


def interparticle_stresslet(positions, idx, pair_displacement, scene: Scene):
    """S^P_a = (1/2) sum_b R_ab F_ab, the contact-force stresslet of each sphere, (N, 3, 3).

    F_ab = 6 pi (displacement of a by b) / dt is the contact force on a from b (R_ab = x_b - x_a),
    so summing over spheres gives sum_pairs R_ab F_ab = -sum_a x_a F_a, the paper's S^P = -x F^P;
    each pair's virial is split equally between its two spheres.
    """
    R, _ = neighbors.pair_displacements(positions, idx, scene.box)
    force = DRAG * pair_displacement / scene.dt
    S = 0.5 * jnp.einsum("nmi,nmj->nij", R, force)
    return 0.5 * (S + jnp.swapaxes(S, -1, -2))
