"""The one neighbour list of a Scene, and minimum-image pair displacements over it.

A single jax-md Dense neighbour list with cutoff `scene.list_cutoff` (the Ewald real-space cutoff
or the short-range cutoff, whichever is larger, plus the skin) serves the Ewald real-space sum,
the near field and contact. jax-md supplies the candidate pairs only; displacements are recomputed
here from the *traced* box, so they are differentiable in the box lengths and correct under vmap.
"""
from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np
from jax_md import partition, space

from dipjax.scene import Scene

# jax-md's Dense pruning scatters int64 into an int32 buffer under x64; JAX warns about the cast,
# which is exact here (indices < N). Silence only that message.
warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)


def neighbor_fn(scene: Scene, capacity_multiplier: float = 1.25) -> partition.NeighborFn:
    """jax-md neighbour-list functions for the scene (Dense format, periodic, skin = scene.skin).

    The cell list is laid out for the scene's (concrete) box at construction.
    """
    box = np.asarray(scene.box, dtype=float)
    displacement, _ = space.periodic(box)
    return partition.neighbor_list(displacement, box, r_cutoff=scene.list_cutoff, dr_threshold=scene.skin,
                                   capacity_multiplier=capacity_multiplier, format=partition.Dense)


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


def same_side_of_walls(positions, idx, box):
    """(N, M) bool: the minimum image of the pair does not wrap through z (with walls at z=0, Lz,
    short-range physics never acts across a wall)."""
    n = positions.shape[0]
    dz = positions[jnp.minimum(idx, n - 1), 2] - positions[:, None, 2]
    return jnp.abs(dz) <= 0.5 * box[2]


def safe_separation(R, mask, filler):
    """Replace masked-out separations by a harmless constant so kernels and their gradients stay finite."""
    return jnp.where(mask[..., None], R, filler)
