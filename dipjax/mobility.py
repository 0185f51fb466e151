"""Velocity of every sphere from the parts a Scene switches on (paper eq. 1, without contact).

    xdot_a = sum_b [M_DEP + M_ICEP](R_ab):ee        (+ M0 F^p_a, applied by contact.project)

* far field: periodic SPME sums (ewald.velocity), skipped when DEP and ICEP are off;
* near field: for pairs closer than 4, the exact two-sphere velocity minus its far-field part
  (nearfield.pair_correction), skipped entirely when scene.near_field is False. It is a
  short-range term: with walls it never acts across a wall. Its pairs come from the near list kept
  with the neighbour list (integrate.step) or, given only the list, from a search of its rows.
  Over the near list it also hands on the pairs closer than contact.TOUCH_REACH, the step's contact
  candidates (NearPairs.touching).

Every pair term is odd in R_ab, so the mean velocity is zero to round-off.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dipjax import batching, contact, ewald, nearfield, neighbors
from dipjax.scene import NEAR_FIELD_CUTOFF, Scene


class NearPairs(NamedTuple):
    """Pairs that hold every listed pair closer than NEAR_FIELD_CUTOFF at the positions of a velocity
    evaluation (and maybe farther ones): idx (N, W) Dense indices (N marks an empty slot), complete
    () bool: False when some row had more such pairs than W (then idx misses some, and only the full
    list is safe). Built per evaluation (`_near_field`) or kept with the neighbour list (`near_list`).
    An evaluation over the near list also keeps touching (N, contact.candidate_width(M)): the pairs
    of idx closer than contact.TOUCH_REACH, in idx's order (the contact candidates of the step, taken
    from the separations the near field computes anyway), and all_touching () bool: none was left out
    (idx complete and no row had more); None elsewhere."""
    idx: jax.Array
    complete: jax.Array
    touching: jax.Array | None = None
    all_touching: jax.Array | None = None


def near_list(nbrs) -> NearPairs | None:
    """The near list kept with a neighbour list (neighbors.NeighborList), None where it keeps none.
    Complete while the list has not overflowed."""
    return NearPairs(nbrs.near_idx, nbrs.error == 0) if nbrs.has_near_list else None


def near_field_velocity(positions, idx, scene: Scene):
    """Sum over listed pairs closer than 4 of the two-sphere correction M_TM - M_FF; (N, 3)."""
    return _near_field(positions, idx, scene)[0]


def _near_field(positions, idx, scene: Scene, near: NearPairs | None = None):
    """near_field_velocity (N, 3) and its NearPairs.

    With `near` (the near list, whose rows hold every pair closer than 4 unless the list overflowed)
    the pairs are read from it. Without, the pairs closer than 4 are first packed into a compact list
    (about (4 / list cutoff)^3 of the slots), so the tabulated functions are evaluated only where
    they act; a row with more such pairs than the compact width falls back to the full list (a
    branch, batching.member_cond), so none is dropped. Evaluated in blocks of
    neighbors.map_row_blocks' rows.
    """
    if near is not None:
        width = contact.candidate_width(idx.shape[1])
        u, touching, overflow = neighbors.map_row_blocks(
            lambda rows, rows_idx: _summed_and_touching(positions, rows, rows_idx, scene, width), positions, near.idx)
        # incomplete only when the list overflowed: then every pair sum is flagged invalid
        return u, NearPairs(near.idx, near.complete, touching, near.complete & ~jnp.any(overflow))
    u, compact, overflow = neighbors.map_row_blocks(
        lambda rows, rows_idx: _near_field_rows(positions, rows, rows_idx, scene), positions, idx)
    return u, NearPairs(compact, ~jnp.any(overflow))


def _components(positions, rows, idx, scene: Scene):
    """Pair separations (X, Y, Z) (b, M) of the spheres at rows (b, 3) from their listed neighbours
    idx (b, M), and valid (b, M); with walls the direct z separation (z is not periodic for
    short-range physics)."""
    n = positions.shape[0]
    (X, Y, Z), valid = neighbors.pair_components(positions, idx, scene.box, rows)
    if scene.walls:
        Z = positions[jnp.minimum(idx, n - 1), 2] - rows[:, None, 2]
    return (X, Y, Z), valid


def _summed(positions, rows, idx, scene: Scene):
    """Near-field velocity (b, 3) of the spheres at rows (b, 3) from the pairs of idx (b, M) closer
    than 4."""
    return _velocity_of_pairs(_components(positions, rows, idx, scene), scene)


def _velocity_of_pairs(components, scene: Scene):
    """The near-field velocity (b, 3) from pair separations ((X, Y, Z), valid), each (b, M)."""
    (X, Y, Z), valid = components
    u = nearfield.pair_correction_components(X, Y, Z, scene.field, scene.dep, scene.icep, scene.tol, valid)
    return jnp.stack([jnp.sum(c, axis=1) for c in u], axis=-1)


def _summed_and_touching(positions, rows, idx, scene: Scene, width: int):
    """_summed, and from the same separations the pairs of idx (b, M) closer than contact.TOUCH_REACH
    packed into `width` slots (b, width), with the overflow flag (b,) (the same in every row)."""
    (X, Y, Z), valid = components = _components(positions, rows, idx, scene)
    close = valid & (X * X + Y * Y + Z * Z < contact.TOUCH_REACH**2)
    touching, overflow = neighbors.compact(idx, close, width, positions.shape[0])
    return _velocity_of_pairs(components, scene), touching, jnp.broadcast_to(overflow, (idx.shape[0],))


def _near_field_rows(positions, rows, idx, scene: Scene):
    """_near_field of the spheres at rows (b, 3), whose listed neighbours are idx (b, M): (u (b, 3),
    compact (b, W), overflow (b,) the same flag in every row)."""
    n = positions.shape[0]
    (Rx, Ry, Rz), valid = _components(positions, rows, idx, scene)
    close = valid & (Rx * Rx + Ry * Ry + Rz * Rz < NEAR_FIELD_CUTOFF**2)
    width = neighbors.sub_list_width(idx.shape[1], NEAR_FIELD_CUTOFF, scene.list_cutoff)
    if width >= idx.shape[1]:
        return _summed(positions, rows, idx, scene), jnp.where(close, idx, n), jnp.zeros(idx.shape[0], bool)
    compact, overflow = neighbors.compact(idx, close, width, n)
    u = batching.member_cond(overflow, lambda: _summed(positions, rows, idx, scene),
                             lambda: _summed(positions, rows, compact, scene))
    return u, compact, jnp.broadcast_to(overflow, (idx.shape[0],))


def velocity(positions, idx, scene: Scene):
    """Dipolophoretic velocity of every sphere, units eps a E0^2 / eta; positions (N, 3) -> (N, 3).

    idx: Dense neighbour indices (N, M) from neighbors.neighbor_fn(scene).
    """
    return velocity_and_near_pairs(positions, idx, scene)[0]


def velocity_and_near_pairs(positions, idx, scene: Scene, near: NearPairs | None = None):
    """`velocity` (N, 3) and the NearPairs its near field read (None without a near field), which
    contact.project can take as its candidates (integrate.step). near: the near list
    (`near_list(nbrs)`), read instead of searching idx for the pairs closer than 4."""
    return _combined(positions, idx, scene, ewald.velocity, functools.partial(_near_field, near=near))


def _combined(positions, idx, scene: Scene, far, near):
    """The far field, plus the near-field correction where the scene has it (zero without a far
    field); (u, NearPairs or None)."""
    u = jnp.zeros_like(positions)
    pairs = None
    if scene.far_field:
        u = u + far(positions, idx, scene)
        if scene.near_field:
            u_near, pairs = near(positions, idx, scene)
            u = u + u_near
    return u, pairs


_near_field_jit = jax.jit(_near_field)


def evaluate(positions, idx, scene: Scene):
    """`velocity` on the host as two compiled programs, the far field (ewald's, which the driver's
    start-of-run check compiles anyway) and the near field; (N, 3)."""
    return _combined(positions, idx, scene, ewald.jit_velocity, _near_field_jit)[0]
