"""The one neighbour list of a Scene, in box-scaled coordinates, and minimum-image pair displacements.

A single jax-md Dense neighbour list with cutoff `scene.list_cutoff` (the Ewald real-space cutoff
or the short-range cutoff, whichever is larger, plus the skin) serves the Ewald real-space sum,
the near field and contact. jax-md supplies the candidate pairs only; displacements are recomputed
here from the *traced* box, so they are differentiable in the box lengths and correct under vmap.

Box-scaled lists. The list is built in *layout coordinates* u = s * B, where s = x / box in
[0, 1)^3 are the fractional coordinates of a member and B is a fixed (concrete) layout box; pair
distances inside the build use the member's own box: |R| = |min_image(u_b - u_a) / B * box|.
One layout (cell grid, capacity, static shapes) therefore serves every member of a batch whose
boxes differ, and a list stays valid under an affine deformation x = box * s (the gradient issue's
d/d box). The cell grid has cells >= the cutoff in u; a pair closer than the cutoff in x is then in
neighbouring cells whenever B <= box along every axis (|du| = |dx| B / box <= |dx|), so the layout
box is the per-axis minimum of the boxes it serves (`layout_box`). For a single scene B = box, u = x:
the same list and cost as a Cartesian build. jax-md's own fractional mode (`periodic_general`,
`fractional_coordinates=True`) would do the same with one isotropic cell size cutoff / min(box),
wasting candidates in slab boxes (walls: Lz << Lx); the custom displacement keeps cells per axis.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import warnings
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from dipjax.scene import Scene

if TYPE_CHECKING:
    from jax_md import partition


@contextlib.contextmanager
def _exact_index_cast():
    """jax-md's Dense pruning scatters int64 into an int32 buffer under x64; JAX warns about the
    cast, which is exact here (indices < N). Silence only that message, only around jax-md's calls
    (no process-wide filter)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)
        yield


#: Boxes narrower than this many list cutoffs build the list without cells.
CELLS_PER_SIDE = 5


def neighbor_fn(scene: Scene, capacity_multiplier: float = 1.25, layout=None) -> partition.NeighborListFns:
    """jax-md neighbour-list functions for the scene (Dense format, periodic, skin = scene.skin).

    layout: the layout box B (3,), by default the scene's own (concrete) box; give the per-axis
    minimum of a batch's boxes (`layout_box`) to serve them all. The functions are cached per
    (layout, cutoff, skin, multiplier), so repeated runs reuse jax-md's compiled builders.

    `allocate(positions, extra_capacity=0, box=None)` and `list.update(positions, box=None,
    rebuild=False)` take Cartesian positions: with `box` (a member's, possibly traced, box (3,))
    any positions, mapped to u = mod(x / box, 1) B; without it, positions already wrapped into the
    layout box (u = x). `rebuild=True` rebuilds now, whatever the skin says.
    """
    layout = scene.box if layout is None else layout
    layout = tuple(float(b) for b in np.asarray(layout, dtype=float))
    return _neighbor_fn(layout, float(scene.list_cutoff), float(scene.skin), float(capacity_multiplier))


def layout_box(boxes) -> np.ndarray:
    """The layout box that serves every box in `boxes` (B, 3): the per-axis minimum, (3,)."""
    return np.min(np.asarray(boxes, dtype=float).reshape(-1, 3), axis=0)


def to_layout(positions, box, layout):
    """Layout coordinates u = mod(x / box, 1) * layout of Cartesian positions (N, 3)."""
    return jnp.mod(positions / box, 1.0) * jnp.asarray(layout, positions.dtype)


@functools.lru_cache(maxsize=32)
def _neighbor_fn(layout, list_cutoff, skin, capacity_multiplier):
    from jax_md import partition  # on first use: importing jax-md imports (and compiles) all of it

    layout = np.asarray(layout)
    inverse = 1.0 / layout

    def displacement(ua, ub, member_box=None, **unused):
        ds = (ua - ub) * jnp.asarray(inverse, ua.dtype)
        ds = ds - jnp.round(ds)
        return ds * (jnp.asarray(layout, ua.dtype) if member_box is None else member_box)

    # With fewer than CELLS_PER_SIDE cells a side, the 27-cell stencil covers most of the box and an
    # all-pairs build is faster (N = 1000, L = 20: 44 ms against 130 ms per rebuild).
    few_cells = bool(np.min(layout) / list_cutoff < CELLS_PER_SIDE)
    # jax-md lists pairs closer than r_cutoff + dr_threshold and rebuilds once a sphere has moved
    # dr_threshold / 2: the list radius is list_cutoff (which already holds the skin), and no pair
    # closer than list_cutoff - skin at use time can be missing.
    inner = partition.neighbor_list(displacement, layout, r_cutoff=list_cutoff - skin, dr_threshold=skin,
                                    capacity_multiplier=capacity_multiplier, format=partition.Dense,
                                    disable_cell_list=few_cells)

    def scaled(positions, box):
        if box is None:
            return positions, {}
        return to_layout(positions, box, layout), dict(member_box=box)

    def update(positions, nbrs, box=None, rebuild=False):
        u, kwargs = scaled(positions, box)
        if rebuild:  # a reference half a box away, beyond any skin: jax-md takes its rebuild branch
            b = jnp.asarray(layout, u.dtype)
            nbrs = dataclasses.replace(nbrs, reference_position=jnp.mod(u + 0.5 * b, b))
        with _exact_index_cast():
            return inner.update(u, nbrs, **kwargs)

    def allocate(positions, extra_capacity: int = 0, box=None):
        u, kwargs = scaled(positions, box)
        with _exact_index_cast():
            return dataclasses.replace(inner.allocate(u, extra_capacity, **kwargs), update_fn=update)

    return partition.NeighborListFns(allocate, update)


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
