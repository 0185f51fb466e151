"""The one neighbour list of a Scene, in box-scaled coordinates, and minimum-image pair displacements.

A single Dense neighbour list (idx (N, M), N marking an empty slot, every pair listed from both
sides) with cutoff `scene.list_cutoff` (the Ewald real-space cutoff or the short-range cutoff,
whichever is larger, plus the skin) serves the Ewald real-space sum, the near field and contact.
The list supplies candidate pairs only; displacements are recomputed from the *traced* box, so they
are differentiable in the box lengths and correct under vmap.

Box-scaled lists. The list is built in *layout coordinates* u = s * B, where s = x / box in
[0, 1)^3 are the fractional coordinates of a member and B is a fixed (concrete) layout box; pair
distances inside the build use the member's own box: |R| = |min_image(u_b - u_a) / B * box|.
One layout (cell grid, capacity, static shapes) therefore serves every member of a batch whose
boxes differ, and a list stays valid under an affine deformation x = box * s (the gradient issue's
d/d box). The cell grid has cells >= the cutoff in u; a pair closer than the cutoff in x is then in
neighbouring cells whenever B <= box along every axis (|du| = |dx| B / box <= |dx|), so the layout
box is the per-axis minimum of the boxes it serves (`layout_box`). For a single scene B = box, u = x.

The build is memory-lean (linear in N): spheres are sorted by cell, each sphere's candidates are
the spheres of its 27 neighbouring cells (cells per axis >= 3, else one cell along that axis), read
from the sorted order with a fixed per-cell capacity, and rows are built in blocks of
BUILD_BLOCK_ENTRIES candidates, so no (N, 27 x capacity) array is ever held. (jax-md's Dense cell
list, used before, held several such arrays: 5.3 GB at N = 1e5.) A full cell or row sets the
overflow flag; nothing is dropped silently.

The near list. A scene with a near field (scene.near_list_cutoff, NEAR_FIELD_CUTOFF + skin) keeps,
with every build, the listed pairs closer than that cutoff packed into near_idx (N, W): the near
field and contact read it, so no step searches or packs the full rows for them. The update's
invariant holds for it as for the list (no pair closer than 4 is ever missing). Its width W is
sized from its own fullest row at allocation (a width derived from the list's would be 1.3-1.6x
wider, and the near field's cost is its slots: benchmarks/near_list.py); a full near row sets
NEAR_OVERFLOW. `Capacity` (slots, near) is what checkpoints record and reallocation grows.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import batching
from dipjax.scene import Scene

#: Overflow bits of NeighborList.error (the first two are jax-md's values).
NEIGHBOR_OVERFLOW = 1
CELL_OVERFLOW = 2
NEAR_OVERFLOW = 4

#: A sub-list's slots per slot of its list, beyond the volume share (sub_list_width): row counts
#: within the smaller sphere fluctuate more, relative to their mean, than within the list cutoff.
SUB_LIST_MARGIN = 1.3
SUB_LIST_EXTRA = 4

#: Candidate entries (rows x candidates per row) built at once: bounds the build's working memory
#: (a few arrays of this many 8-byte entries) independently of N. A program that can rebuild holds
#: it as temporaries: with 2^21 (before 2026-12-25) N = 1000's velocity-with-list-check program held
#: 33.8 MB, above glibc's largest mmap threshold (32 MB), so under malloc's defaults every call
#: mapped and faulted its temporaries afresh (12.1 ms a call against 5.2 ms with 2^18 and 14.7 MB);
#: builds take the same time (N = 1e3, 1e5) or less (0.86x at 1e4).
BUILD_BLOCK_ENTRIES = 1 << 18


def sub_list_width(capacity: int, cutoff: float, list_cutoff: float) -> int:
    """Slots (static) for the pairs closer than `cutoff` out of rows with `capacity` slots for the
    pairs closer than list_cutoff: the volume share with a margin, at most `capacity`."""
    share = (cutoff / list_cutoff) ** 3
    return min(int(capacity), math.ceil(SUB_LIST_MARGIN * capacity * share) + SUB_LIST_EXTRA)


class Capacity(NamedTuple):
    """Slots per row of a list (slots) and of its near list (near; 0 without one, None: sized from
    the occupancy at allocation). A checkpoint records it, so a resumed run rebuilds the same shapes."""
    slots: int
    near: int | None = None

    def grown(self, error=None) -> Capacity:
        """More room after an overflow: 1.5x + 1 for the rows whose bits are set in `error` (the
        list's, () or one per member of a batch, ORed; NEIGHBOR_OVERFLOW or CELL_OVERFLOW the list,
        NEAR_OVERFLOW the near list); None or no bits: both."""
        bits = 0 if error is None else int(np.bitwise_or.reduce(np.asarray(error, np.uint8).reshape(-1)))
        bits = bits or NEIGHBOR_OVERFLOW | NEAR_OVERFLOW
        slots = _grown(self.slots) if bits & (NEIGHBOR_OVERFLOW | CELL_OVERFLOW) else self.slots
        near = _grown(self.near) if bits & NEAR_OVERFLOW and self.near else self.near
        return Capacity(slots, near)

    def to_attrs(self) -> dict:
        """The checkpoint attributes (capacity, near_capacity)."""
        return dict(capacity=int(self.slots), near_capacity=-1 if self.near is None else int(self.near))

    @classmethod
    def from_attrs(cls, attrs) -> Capacity:
        """From checkpoint attributes (a checkpoint without near_capacity sizes the near list anew)."""
        given = (attrs["capacity"], attrs.get("near_capacity", -1))
        try:
            slots, near = (int(v) for v in given)
        except (TypeError, ValueError):
            slots = near = None
        if slots is None or slots != float(given[0]) or near != float(given[1]) or slots < 0 or near < -1:
            raise ValueError(f"the checkpoint's list capacity (capacity={given[0]!r}, near_capacity={given[1]!r}) is "
                             "damaged: whole numbers >= 0 are required; start the run again without resume")
        return cls(slots, None if near < 0 else near)


def _grown(slots: int) -> int:
    return int(math.ceil(slots * 1.5)) + 1


def capacity_of(nbrs) -> Capacity:
    """The Capacity of a (possibly batched) list."""
    return Capacity(int(nbrs.max_occupancy), int(nbrs.near_idx.shape[-1]))


@functools.partial(jax.tree_util.register_dataclass, data_fields=["idx", "reference_position", "error", "near_idx"],
                   meta_fields=["max_occupancy", "cell_list_capacity", "update_fn"])
@dataclasses.dataclass(frozen=True)
class NeighborList:
    """A Dense neighbour list (a pytree).

    idx (N, max_occupancy) int32, N marking an empty slot; reference_position (N, 3) the layout
    coordinates of its last build; error () uint8 overflow bits (NEIGHBOR_OVERFLOW | CELL_OVERFLOW |
    NEAR_OVERFLOW), sticky until the list is reallocated; near_idx (N, W) int32 the near list (W = 0
    without one). Static: max_occupancy, cell_list_capacity (spheres per cell; None: all-pairs
    build), update_fn.
    """
    idx: jax.Array
    reference_position: jax.Array
    error: jax.Array
    near_idx: jax.Array
    max_occupancy: int
    cell_list_capacity: int | None
    update_fn: Callable

    def update(self, positions, **kwargs) -> NeighborList:
        """See neighbor_fn: `update(positions, box=None, rebuild=False)`."""
        return self.update_fn(positions, self, **kwargs)

    @property
    def did_buffer_overflow(self):
        """() bool: a row, a near row or a cell was full at some build since allocation."""
        return self.error != 0

    @property
    def has_near_list(self) -> bool:
        """Whether the list keeps a near list (static)."""
        return self.near_idx.shape[-1] > 0


class NeighborListFns(NamedTuple):
    allocate: Callable
    update: Callable
    allocate_batch: Callable


#: Boxes narrower than this many list cutoffs build the list without cells.
CELLS_PER_SIDE = 5
#: Slots of a row (of the list and of the near list) over the fullest row at allocation. A row
#: that fills later sets the overflow bit, and the run reallocates with more room and recomputes its
#: chunk. In 3000-step runs (N = 1000, phi 0.3 and 0.5) the fullest row grew by at most 3.7 %, the
#: fullest near row by 5.7 %; with 1.1 instead of 1.25 the velocity at N = 1000, L = 20 took 0.92x
#: the time (129 slots a row against 147; an A/A pair 0.98x).
ROW_CAPACITY_MULTIPLIER = 1.1
#: Spheres a cell holds over the fullest cell at allocation: cells hold fewer spheres than rows, so
#: their counts fluctuate more; their capacity costs only the build.
CELL_CAPACITY_MULTIPLIER = 1.25


def neighbor_fn(scene: Scene, capacity_multiplier: float | None = None, layout=None,
                near_list: bool = True) -> NeighborListFns:
    """Neighbour-list functions for the scene (Dense format, periodic, skin = scene.skin).

    capacity_multiplier: the margin of rows, near rows and cells over their occupancy at allocation;
    by default ROW_CAPACITY_MULTIPLIER for rows and CELL_CAPACITY_MULTIPLIER for cells.

    near_list: keep the near list where the scene has a near field (scene.near_list_cutoff; the
    step reads it); False for lists that serve only sums over idx (analysis), which need not pay
    for it at every build.

    layout: the layout box B (3,), by default the scene's own (concrete) box; give the per-axis
    minimum of a batch's boxes (`layout_box`) to serve them all. The functions are cached per
    (layout, cutoff, skin, multipliers), so repeated runs reuse the compiled builders.

    `allocate(positions, extra_capacity=0, box=None)` (host side: sizes the list; `allocate_batch`
    sizes the lists of several members alike) and
    `list.update(positions, box=None, rebuild=False)` (jit-able) take Cartesian positions: with `box`
    (a member's, possibly traced, box (3,)) any positions, mapped to u = mod(x / box, 1) B; without
    it, positions already wrapped into the layout box (u = x). The list lists every pair closer than
    the list cutoff at its build; update rebuilds it once a sphere has moved skin / 2 (or now, with
    `rebuild=True`), so no pair closer than list_cutoff - skin is ever missing. With `capacity`
    (a Capacity, or an int: the slots), allocate gives exactly that many slots (a checkpoint's or a
    reallocation's); without, the occupancy at allocation times the multiplier, the near list's
    likewise.
    """
    layout = scene.box if layout is None else layout
    layout = tuple(float(b) for b in np.asarray(layout, dtype=float))
    near = scene.near_list_cutoff if near_list else None
    rows, cells = ((ROW_CAPACITY_MULTIPLIER, CELL_CAPACITY_MULTIPLIER) if capacity_multiplier is None
                   else (float(capacity_multiplier),) * 2)
    return _neighbor_fn(layout, float(scene.list_cutoff), float(scene.skin), rows,
                        None if near is None else float(near), cells)


def layout_box(boxes) -> np.ndarray:
    """The layout box that serves every box in `boxes` (B, 3): the per-axis minimum, (3,)."""
    return np.min(np.asarray(boxes, dtype=float).reshape(-1, 3), axis=0)


def to_layout(positions, box, layout):
    """Layout coordinates u = mod(x / box, 1) * layout of Cartesian positions (N, 3)."""
    return jnp.mod(positions / box, 1.0) * jnp.asarray(layout, positions.dtype)


def cells_per_axis(layout, list_cutoff: float) -> tuple:
    """Cell grid of a layout box: floor(B / cutoff) cells per axis, or one where that is below 3 (the
    27-cell stencil would then visit a cell twice). One cell on every axis (all pairs) when every axis
    has fewer than CELLS_PER_SIDE: there the stencil covers most of the box (N = 1000, L = 20: 44 ms
    against 130 ms per rebuild with jax-md's cells)."""
    counts = [math.floor(b / list_cutoff) for b in layout]
    if all(c < CELLS_PER_SIDE for c in counts):
        return (1, 1, 1)
    return tuple(c if c >= 3 else 1 for c in counts)


def squared_norm(v):
    """|v|^2 over a trailing axis of 3, (..., 3) -> (...), written out as an elementwise sum: XLA's CPU
    reduction over a trailing axis of 3 took most of a list build's time (benchmarks/list_build.py)."""
    return v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2]


def _displacement(ua, ub, layout, member_box):
    """Minimum-image x_a - x_b from layout coordinates, in the member's box (or the layout's)."""
    ds = (ua - ub) / jnp.asarray(layout, ua.dtype)
    ds = ds - jnp.round(ds)
    return ds * (jnp.asarray(layout, ua.dtype) if member_box is None else member_box)


def stable_argsort(keys, bound: int):
    """jnp.argsort(keys, stable=True) of integer keys (N,) in [0, bound): the permutation, int32 (N,).
    With JAX's x64 mode on, each key and its index are packed into one int64 (key * N + index) and
    those are sorted alone: XLA's CPU sort of one operand took 0.19x the time of argsort's two at
    N = 1e5 (4.2 against 21.7 ms, measured). Without x64 mode, jnp.argsort."""
    n = keys.shape[0]
    if jax.config.jax_enable_x64 and bound * max(n, 1) < 2**62:
        packed = keys.astype(jnp.int64) * n + jnp.arange(n, dtype=jnp.int64)
        return (jnp.sort(packed) % n).astype(jnp.int32)
    return jnp.argsort(keys, stable=True).astype(jnp.int32)


def _cell_ids(u, layout, cells):
    grid = jnp.asarray(cells, jnp.int32)
    c = jnp.floor(u / jnp.asarray(layout, u.dtype) * grid.astype(u.dtype)).astype(jnp.int32)
    c = jnp.clip(c, 0, grid - 1)
    return c, (c[:, 0] * cells[1] + c[:, 1]) * cells[2] + c[:, 2]


def _stencil(cells):
    """Cell offsets (S, 3) of the neighbouring cells (each distinct cell once)."""
    per_axis = [(-1, 0, 1) if c >= 3 else (0,) for c in cells]
    return np.asarray(list(itertools.product(*per_axis)), np.int32)


def _build(u, member_box, layout, cells, cutoff, cell_capacity, max_occupancy, near_cutoff=None, near_width=0):
    """Rows of the list from layout coordinates u (N, 3); returns (idx (N, M) int32, occupancy (),
    cell overflow (), near_idx (N, near_width) int32, near occupancy ()), the near list holding the
    pairs closer than near_cutoff (None: no near list, occupancy 0). max_occupancy None: count only
    (idx and near_idx are None). Blocked over rows."""
    n = u.shape[0]
    all_pairs = cell_capacity is None
    if all_pairs:
        width = n
        order = jnp.arange(n, dtype=jnp.int32)
        cell_full = jnp.asarray(False)
    else:
        coords, ids = _cell_ids(u, layout, cells)
        order = stable_argsort(ids, cells[0] * cells[1] * cells[2])
        sorted_ids = ids[order]
        every = jnp.arange(cells[0] * cells[1] * cells[2], dtype=jnp.int32)
        start = jnp.searchsorted(sorted_ids, every, side="left").astype(jnp.int32)
        count = jnp.searchsorted(sorted_ids, every, side="right").astype(jnp.int32) - start
        cell_full = jnp.max(count) > cell_capacity
        offsets = jnp.asarray(_stencil(cells))
        width = offsets.shape[0] * cell_capacity
    blocks, rows = even_blocks(n, max(1, BUILD_BLOCK_ENTRIES // max(width, 1)))
    cut2 = cutoff * cutoff

    def block(b):
        a = jnp.minimum(b * rows + jnp.arange(rows, dtype=jnp.int32), n - 1)  # padded rows repeat n - 1
        if all_pairs:
            cand = jnp.broadcast_to(order, (rows, n))
            ok = jnp.ones((rows, n), bool)
        else:
            grid = jnp.asarray(cells, jnp.int32)
            c = (coords[a][:, None, :] + offsets[None]) % grid  # (rows, S, 3)
            flat = (c[..., 0] * cells[1] + c[..., 1]) * cells[2] + c[..., 2]
            slot = jnp.arange(cell_capacity, dtype=jnp.int32)
            ok = (slot < count[flat][..., None]).reshape(rows, width)
            cand = order[jnp.minimum(start[flat][..., None] + slot, n - 1)].reshape(rows, width)
        d = _displacement(u[a][:, None, :], u[cand], layout, member_box)
        d2 = squared_norm(d)
        ok = ok & (cand != a[:, None]) & (d2 < cut2)
        occupancy = jnp.max(jnp.sum(ok, axis=1))
        none = jnp.zeros((), occupancy.dtype)
        if max_occupancy is None:
            near = none if near_cutoff is None else jnp.max(jnp.sum(ok & (d2 < near_cutoff**2), axis=1))
            return (None, None), (occupancy, near)
        idx = compact(cand.astype(jnp.int32), ok, max_occupancy, n)[0]
        if near_cutoff is None or not near_width:
            return (idx, jnp.zeros((rows, 0), jnp.int32)), (occupancy, none)
        # from the packed rows, not the candidates: M slots instead of 27 cells' (or all N) per row (a
        # row that overflowed is flagged by the list's own bit)
        dn = _displacement(u[a][:, None, :], u[jnp.minimum(idx, n - 1)], layout, member_box)
        close = (idx < n) & (squared_norm(dn) < near_cutoff**2)
        return (idx, compact(idx, close, near_width, n)[0]), (occupancy, jnp.max(jnp.sum(close, axis=1)))

    if blocks == 1:
        (idx, near_idx), (occupancy, near_occupancy) = block(0)
    else:
        (idx, near_idx), (occupancy, near_occupancy) = jax.lax.map(block, jnp.arange(blocks))
        occupancy, near_occupancy = jnp.max(occupancy), jnp.max(near_occupancy)
        if idx is not None:
            idx, near_idx = (a.reshape(blocks * rows, -1)[:n] for a in (idx, near_idx))
    return idx, occupancy, cell_full, near_idx, near_occupancy


@functools.lru_cache(maxsize=32)
def _neighbor_fn(layout, list_cutoff, skin, row_multiplier, near_cutoff=None,
                 cell_multiplier=CELL_CAPACITY_MULTIPLIER):
    cells = cells_per_axis(layout, list_cutoff)
    threshold2 = (0.5 * skin) ** 2

    def scaled(positions, box):
        return (positions, None) if box is None else (to_layout(positions, box, layout), box)

    def build(u, member_box, nbrs):
        width = nbrs.near_idx.shape[1]
        idx, occupancy, cell_full, near_idx, near_occupancy = _build(
            u, member_box, layout, cells, list_cutoff, nbrs.cell_list_capacity, nbrs.max_occupancy,
            near_cutoff if width else None, width)
        bits = (jnp.where(occupancy > nbrs.max_occupancy, NEIGHBOR_OVERFLOW, 0)
                | jnp.where(cell_full, CELL_OVERFLOW, 0)
                | jnp.where(near_occupancy > width, NEAR_OVERFLOW, 0)).astype(jnp.uint8)
        return dataclasses.replace(nbrs, idx=idx, reference_position=u, error=nbrs.error | bits, near_idx=near_idx)

    def update(positions, nbrs, box=None, rebuild=False):
        u, member_box = scaled(positions, box)
        if rebuild:
            return build(u, member_box, nbrs)
        moved = _displacement(u, nbrs.reference_position, layout, member_box)
        stale = jnp.any(squared_norm(moved) > threshold2)
        return batching.member_cond(stale, lambda: build(u, member_box, nbrs), lambda: nbrs)  # a branch in a batch too

    @functools.partial(jax.jit, static_argnums=(2,))
    def occupancies(u, member_box, cell_capacity):
        _, occupancy, _, _, near_occupancy = _build(u, member_box, layout, cells, list_cutoff, cell_capacity, None,
                                                    near_cutoff)
        return occupancy, near_occupancy

    jit_build = jax.jit(build)

    def cell_capacity_for(u, extra_capacity):
        """Spheres per cell of a build from layout coordinates u (N, 3); None: the all-pairs build."""
        if cells == (1, 1, 1):
            return None
        fullest = int(np.bincount(np.asarray(_cell_ids(u, layout, cells)[1]), minlength=1).max())
        capacity = int(fullest * cell_multiplier) + 1 + int(extra_capacity)
        return None if len(_stencil(cells)) * capacity >= u.shape[0] else capacity  # the stencil covers ~all

    def slots_for(occupancy, extra_capacity, n):
        """Slots per row for this occupancy: the multiplier's margin plus extra_capacity, at most n - 1."""
        return min(int(occupancy * row_multiplier + extra_capacity), max(n - 1, 0))

    def near_width(near_occupancy, capacity, n):
        """The near list's slots: capacity.near where given, else its occupancy's (at least 1); 0
        without one."""
        if near_cutoff is None:
            return 0
        given = None if capacity is None else capacity.near
        return min(int(given) if given is not None else int(near_occupancy * row_multiplier) + 1, max(n - 1, 0))

    def built(u, member_box, max_occupancy, cell_capacity, width):
        n = u.shape[0]
        empty = NeighborList(jnp.zeros((n, max_occupancy), jnp.int32), u, jnp.zeros((), jnp.uint8),
                             jnp.zeros((n, width), jnp.int32), max_occupancy, cell_capacity, update)
        return jit_build(u, member_box, empty)

    def allocate(positions, extra_capacity: int = 0, box=None, capacity=None):
        u, member_box = scaled(jnp.asarray(positions), box)
        n = u.shape[0]
        capacity = _as_capacity(capacity)
        cell_capacity = cell_capacity_for(u, extra_capacity)
        occupancy, near_occupancy = (int(o) for o in occupancies(u, member_box, cell_capacity))
        slots = slots_for(occupancy, extra_capacity, n)
        if capacity is not None:
            if slots < capacity.slots:  # more room than needed: the cells grow alike (as with extra_capacity)
                cell_capacity = cell_capacity_for(u, int(extra_capacity) + int(capacity.slots) - slots)
            slots = min(int(capacity.slots), max(n - 1, 0))
        return built(u, member_box, slots, cell_capacity, near_width(near_occupancy, capacity, n))

    def allocate_batch(positions, boxes, capacity=None):
        """Lists of several members, positions (B, N, 3) in boxes (B, 3), that share their static
        metadata (so they stack into one batched list): `capacity` slots each (a Capacity or an int;
        default: what the fullest member needs, times the multiplier, for the list and its near list)
        and one cell capacity, the largest any member needs, grown by the slots added beyond that
        default (as `allocate`'s extra_capacity, so a reallocation after a cell overflow gets more
        room). Two compilations for any B."""
        xs = [jnp.asarray(x) for x in positions]
        scaled_all = [scaled(x, jnp.asarray(b, x.dtype)) for x, b in zip(xs, boxes)]
        own = [cell_capacity_for(u, 0) for u, _ in scaled_all]
        common = None if None in own else max(own)
        n = scaled_all[0][0].shape[0]
        counts = [tuple(int(o) for o in occupancies(u, member_box, common)) for u, member_box in scaled_all]
        needed = slots_for(max(c[0] for c in counts), 0, n)
        capacity = _as_capacity(capacity)
        slots = needed if capacity is None else min(int(capacity.slots), max(n - 1, 0))
        if common is not None and slots > needed:
            common = common + slots - needed
            common = None if len(_stencil(cells)) * common >= n else common
        width = near_width(max(c[1] for c in counts), capacity, n)
        return [built(u, member_box, slots, common, width) for u, member_box in scaled_all]

    return NeighborListFns(allocate, update, allocate_batch)


def _as_capacity(capacity) -> Capacity | None:
    return capacity if capacity is None or isinstance(capacity, Capacity) else Capacity(int(capacity))


def minimum_image(dR, box):
    """Minimum-image separation in a rectangular periodic box; dR (..., 3), box (3,) (or one
    component dR (...) and its box length)."""
    return dR - box * jnp.round(dR / box)


def pair_displacements(positions, idx, box):
    """R_ab = x_b - x_a (minimum image) for every listed neighbour b of every a.

    positions (N, 3); idx (N, M) Dense indices (N marks an empty slot); box (3,).
    Returns R (N, M, 3) and valid (N, M) bool (a real neighbour, not a padding slot).
    """
    n = positions.shape[0]
    valid = idx < n
    neighbours = positions[jnp.minimum(idx, n - 1)]
    R = minimum_image(neighbours - positions[:, None, :], box)
    return R, valid


def pair_components(positions, idx, box, rows=None):
    """Minimum-image components (Rx, Ry, Rz), each (N, M), and valid (N, M), as pair_displacements
    but component-major (vectorises on CPU). rows: the positions (b, 3) of the rows of a block of
    idx (b, M) (map_row_blocks), by default all of them."""
    n = positions.shape[0]
    rows = positions if rows is None else rows
    valid = idx < n
    j = jnp.minimum(idx, n - 1)
    comps = tuple(minimum_image(positions[j, d] - rows[:, d][:, None], box[d]) for d in range(3))
    return comps, valid


def slot_major_components(columns, idx_t, box, walls=False):
    """pair_components of a slot-major list: components (Rx, Ry, Rz), each (M, N), and valid (M, N)
    for idx_t (M, N) = idx.T over the positions laid out as columns (3, N) = positions.T. Sums over
    a sphere's slots are then sums over the leading axis, which XLA vectorises along N, where it does
    not vectorise the row sums of (N, M) arrays: on CPU at N = 1000, phi = 0.6, a contact projection
    takes 0.64x the time of row-major sweeps and contact.max_overlap 0.54x (light work per pair;
    the near field's series, heavy per pair, gained nothing). With walls,
    valid also requires the pair not to wrap through z (same_side_of_walls)."""
    n = columns.shape[1]
    valid = idx_t < n
    j = jnp.minimum(idx_t, n - 1)
    direct = [columns[d][j] - columns[d][None, :] for d in range(3)]
    if walls:
        valid = valid & _does_not_wrap(direct[2], box[2])
    return tuple(minimum_image(dd, box[d]) for d, dd in enumerate(direct)), valid


def _does_not_wrap(dz, length):
    return jnp.abs(dz) <= 0.5 * length


def same_side_of_walls(positions, idx, box):
    """(N, M) bool: the minimum image of the pair does not wrap through z (with walls at z=0, Lz,
    short-range physics never acts across a wall)."""
    n = positions.shape[0]
    return _does_not_wrap(positions[jnp.minimum(idx, n - 1), 2] - positions[:, None, 2], box[2])


def _packed_rows(mask):
    """The rows of a bool array (R, M) packed into 32-bit words: uint32 (R, ceil(M / 32)), slot s of a
    row at bit s % 32 of word s // 32."""
    rows, m = mask.shape
    words = -(-m // 32)
    padded = jnp.pad(mask, ((0, 0), (0, words * 32 - m))).reshape(rows, words, 32)
    bit = jnp.left_shift(jnp.uint32(1), jnp.arange(32, dtype=jnp.uint32))
    return jnp.sum(jnp.where(padded, bit, jnp.uint32(0)), axis=2, dtype=jnp.uint32)  # distinct bits: an OR


def compact(idx, mask, k: int, n: int | None = None):
    """The listed neighbours where `mask` holds, packed into the first k slots of each row.

    idx (N, M) Dense indices, mask (N, M) bool, k static; n: the number of spheres (the empty-slot
    marker), by default N (give it for a block of rows). Returns (idx_k (N, k) with n marking an
    empty slot, overflow bool: some row had more than k).
    Each output slot j finds the slot of its row's (j+1)-th True and gathers it: the row is packed
    into 32-bit words, the word holding it is the number of words whose inclusive population count
    is <= j, and the bit within the word comes from a five-step binary search on population counts.
    That is O(k (M / 32 + 5)) vector work a row and one gather of k, instead of a scatter of all M
    slots (XLA's CPU scatter is serial; on accelerators a scatter is atomic). Alone it takes 0.29-0.58x
    the time of the running-count scatter it replaced on 1000 rows of M = 67-148 (k = 16, 67: contact
    candidates, near lists) and 0.44-0.46x on a list build's blocks (M = 1593-1944, k = 200); whole
    contact projections and list rebuilds took the same time within the spread, 1.02-1.03x
    (benchmarks/compact.py): other work dominates them.
    Integer work only, so also without JAX's x64 mode.
    """
    rows, m = mask.shape
    n = rows if n is None else n
    if m == 0 or k == 0:
        return jnp.full((rows, k), n, idx.dtype), jnp.any(jnp.sum(mask, axis=1) > k)
    packed = _packed_rows(mask)
    per_word = jax.lax.population_count(packed).astype(jnp.int32)
    through = jnp.cumsum(per_word, axis=1)  # over the M / 32 words of a row
    total = through[:, -1]
    slot = jnp.arange(k, dtype=jnp.int32)
    word_of = jnp.minimum(jnp.sum(through[:, :, None] <= slot, axis=1, dtype=jnp.int32), packed.shape[1] - 1)
    word = jnp.take_along_axis(packed, word_of, axis=1)
    rank = slot - jnp.take_along_axis(through - per_word, word_of, axis=1)  # among the word's set bits
    bit = jnp.zeros((rows, k), jnp.uint32)
    for half in (16, 8, 4, 2, 1):
        below = jax.lax.population_count((word >> bit) & jnp.uint32((1 << half) - 1)).astype(jnp.int32)
        above = rank >= below
        rank = jnp.where(above, rank - below, rank)
        bit = jnp.where(above, bit + jnp.uint32(half), bit)
    source = jnp.minimum(word_of * 32 + bit.astype(jnp.int32), m - 1)
    out = jnp.where(slot < total[:, None], jnp.take_along_axis(idx, source, axis=1), n)
    return out.astype(idx.dtype), jnp.any(total > k)


#: Pair-sum blocks (map_row_blocks): on CPU at most PAIR_BLOCK_SLOTS_CPU slots (rows x M) at once, on
#: accelerators PAIR_ROW_BLOCK_ACCELERATOR rows. Blocks bound the (rows, M) pair arrays (1.1 GB for the
#: real space, 0.8 GB for the near field at N = 1e5 unblocked). On CPU, blocks whose pair arrays stay in
#: the 1 MB L2 cache are also faster: 2^16 slots took 0.63x / 0.62x the real-space time of 2048-row
#: blocks (465k slots) at N = 1e4 / 1e5, M = 227 (benchmarks/blocks.py).
PAIR_BLOCK_SLOTS_CPU, PAIR_ROW_BLOCK_ACCELERATOR = 65536, 16384


def block_size(cpu: int, accelerator: int) -> int:
    """`cpu` where JAX's default backend is the CPU, else `accelerator` (read when tracing)."""
    return cpu if jax.default_backend() == "cpu" else accelerator


def even_blocks(n: int, most: int) -> tuple[int, int]:
    """(count, size): the fewest blocks of at most `most` items that hold n items, all of one size,
    as even as that allows (padding < count items, where ceil(n / most) blocks of `most` could pad
    up to most - 1: 64 % extra work at n = 1e4 with blocks of 8192)."""
    count = max(1, -(-n // max(most, 1)))
    return count, -(-n // count)


def padded_blocks(array, most: int, fill=None):
    """array (n, ...) -> (count, size, ...) in even_blocks of at most `most` rows, padded at the end
    with `fill` (by default copies of row 0), and the mask of the real rows (count, size)."""
    n = array.shape[0]
    count, size = even_blocks(n, most)
    filler = array[:1] if fill is None else jnp.asarray(fill, array.dtype)
    padded = jnp.concatenate([array, jnp.broadcast_to(filler, (count * size - n,) + array.shape[1:])])
    return padded.reshape((count, size) + array.shape[1:]), (jnp.arange(count * size) < n).reshape(count, size)


def map_row_blocks(fn, positions, idx):
    """fn(rows (b, 3), idx_rows (b, M)) -> (b, k) (or a pytree of (b, ...) arrays), over blocks of
    at most PAIR_BLOCK_SLOTS_CPU // M rows (on accelerators PAIR_ROW_BLOCK_ACCELERATOR); returns (N, k)
    (the same pytree with N rows).

    Up to one block's rows it is fn(positions, idx); beyond, a lax.map over even_blocks (the last
    padded with empty rows, whose outputs are dropped)."""
    n = idx.shape[0]
    most = block_size(max(1, PAIR_BLOCK_SLOTS_CPU // max(idx.shape[1], 1)), PAIR_ROW_BLOCK_ACCELERATOR)
    if n <= most:
        return fn(positions, idx)
    rows, _ = padded_blocks(positions, most)
    rows_idx, _ = padded_blocks(idx, most, fill=n)
    out = jax.lax.map(lambda a: fn(*a), (rows, rows_idx))
    return jax.tree_util.tree_map(lambda o: o.reshape((-1,) + o.shape[2:])[:n], out)
