"""Velocity of every sphere from the parts a Scene switches on (paper eq. 1, without contact).

    xdot_a = sum_b [M_DEP + M_ICEP](R_ab):ee        (+ M0 F^p_a, applied by contact.project)

* far field: periodic SPME sums (ewald.velocity), skipped when DEP and ICEP are off;
* near field: for pairs closer than 4, the exact two-sphere velocity minus its far-field part
  (nearfield.pair_correction), skipped entirely when scene.near_field is False. It is a
  short-range term: with walls it never acts across a wall.

Every pair term is odd in R_ab, so the mean velocity is zero to round-off.
"""
from __future__ import annotations

import jax.numpy as jnp

from dipjax import ewald, neighbors
from dipjax.scene import NEAR_FIELD_CUTOFF, Scene


def near_field_velocity(positions, idx, scene: Scene):
    """Sum over listed pairs closer than 4 of the two-sphere correction M_TM - M_FF; (N, 3)."""
    from dipjax import nearfield  # the tables load on first use

    R, valid = neighbors.pair_displacements(positions, idx, scene.box)
    if scene.walls:
        valid = valid & neighbors.same_side_of_walls(positions, idx, scene.box)
    r2 = jnp.sum(R * R, axis=-1)
    close = valid & (r2 < NEAR_FIELD_CUTOFF**2)
    safe = neighbors.safe_separation(R, close, jnp.asarray([NEAR_FIELD_CUTOFF + 1.0, 0.0, 0.0], R.dtype))
    corr = nearfield.pair_correction(safe, scene.field, scene.dep, scene.icep)
    return jnp.sum(jnp.where(close[..., None], corr, 0.0), axis=1)


def velocity(positions, idx, scene: Scene):
    """Dipolophoretic velocity of every sphere, units eps a E0^2 / eta; positions (N, 3) -> (N, 3).

    idx: Dense neighbour indices (N, M) from neighbors.neighbor_fn(scene).
    """
    u = jnp.zeros_like(positions)
    if scene.far_field:
        u = u + ewald.velocity(positions, idx, scene)
        if scene.near_field:
            u = u + near_field_velocity(positions, idx, scene)
    return u
