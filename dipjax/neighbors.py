"""The one neighbour list of a Scene, and minimum-image pair displacements over it.

A single jax-md Dense neighbour list with cutoff `scene.list_cutoff` (the Ewald real-space cutoff
or the short-range cutoff, whichever is larger, plus the skin) serves the Ewald real-space sum,
the near field and contact. jax-md supplies the candidate pairs only; displacements are recomputed
here from the *traced* box, so they are differentiable in the box lengths and correct under vmap.
"""
from __future__ import annotations

import functools
import warnings

import jax.numpy as jnp
import numpy as np
from jax_md import partition, space

from dipjax.scene import Scene

# jax-md's Dense pruning scatters int64 into an int32 buffer under x64; JAX warns about the cast,
# which is exact here (indices < N). Silence only that message.
warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)


#: Boxes narrower than this many list cutoffs build the list without cells.
CELLS_PER_SIDE = 5


def neighbor_fn(scene: Scene, capacity_multiplier: float = 1.25) -> partition.NeighborFn:
    """jax-md neighbour-list functions for the scene (Dense format, periodic, skin = scene.skin).

    The cell list is laid out for the scene's (concrete) box at construction. The functions are
    cached per (box, cutoff, skin, multiplier), so repeated runs reuse jax-md's compiled builders.
    """
    box = tuple(float(b) for b in np.asarray(scene.box, dtype=float))
    return _neighbor_fn(box, float(scene.list_cutoff), float(scene.skin), float(capacity_multiplier))


@functools.lru_cache(maxsize=32)
def _neighbor_fn(box, list_cutoff, skin, capacity_multiplier):
    box = np.asarray(box)
    displacement, _ = space.periodic(box)
    # With fewer than CELLS_PER_SIDE cells a side, the 27-cell stencil covers most of the box and an
    # all-pairs build is faster (N = 1000, L = 20: 44 ms against 130 ms per rebuild).
    few_cells = bool(np.min(box) / list_cutoff < CELLS_PER_SIDE)
    return partition.neighbor_list(displacement, box, r_cutoff=list_cutoff, dr_threshold=skin,
                                   capacity_multiplier=capacity_multiplier, format=partition.Dense,
                                   disable_cell_list=few_cells)


def minimum_image(dR, box):
    """Minimum-image separation in a rectangular periodic box; dR (..., 3), box (3,)."""
    return dR - box * jnp.round(dR / box)


def pair_displacements(positions, idx, box):
    """R_ab = x_b - x_a (minimum image) for every listed neighbour b of every a.

    positions (N, 3); idx (N, M) jax-md Dense indices (N marks an empty slot); box (3,).
    Returns R (N, M, 3) and valid (N, M) bool (a real neighbour, not a padding slot).
    """
    n = positions.shape[0]
    valid = idx < n
    neighbours = positions[jnp.minimum(idx, n - 1)]
    R = minimum_image(neighbours - positions[:, None, :], box)
    return R, valid


def pair_components(positions, idx, box):
    """Minimum-image components (Rx, Ry, Rz), each (N, M), and valid (N, M), as pair_displacements
    but component-major (vectorises on CPU)."""
    n = positions.shape[0]
    valid = idx < n
    j = jnp.minimum(idx, n - 1)
    comps = []
    for d in range(3):
        dd = positions[j, d] - positions[:, d][:, None]
        comps.append(dd - box[d] * jnp.round(dd / box[d]))
    return tuple(comps), valid


def same_side_of_walls(positions, idx, box):
    """(N, M) bool: the minimum image of the pair does not wrap through z (with walls at z=0, Lz,
    short-range physics never acts across a wall)."""
    n = positions.shape[0]
    dz = positions[jnp.minimum(idx, n - 1), 2] - positions[:, None, 2]
    return jnp.abs(dz) <= 0.5 * box[2]


def compact(idx, mask, k: int):
    """The listed neighbours where `mask` holds, packed into the first k slots of each row.

    idx (N, M) Dense indices, mask (N, M) bool, k static. Returns (idx_k (N, k) with N marking an
    empty slot, overflow bool: some row had more than k). A cumulative-sum scatter, O(N M).
    """
    n = idx.shape[0]
    position = jnp.cumsum(mask, axis=1) - 1
    target = jnp.where(mask, jnp.minimum(position, k), k)  # slot k collects the unused and the excess
    out = jnp.full((n, k + 1), n, idx.dtype)
    rows = jnp.arange(n)[:, None]
    out = out.at[rows, target].set(jnp.where(mask, idx, n), mode="drop")
    overflow = jnp.any(position[:, -1] >= k)
    return out[:, :k], overflow
