"""The memory-lean neighbour-list build (dipjax.neighbors): exact pair sets, blocking, overflow flags."""
import collections
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pair_sets import brute_force_pairs, listed_pairs

from dipjax import neighbors


def _builder(box, cutoff, multiplier=1.25, near=None):
    config = SimpleNamespace(box=np.asarray(box, float), list_cutoff=cutoff, skin=0.5, near_list_cutoff=near)
    return neighbors.neighbor_fn(config, capacity_multiplier=multiplier)


@pytest.mark.parametrize("box, n, cells", [
    ((20.0, 20.0, 20.0), 400, (5, 5, 5)),  # 27-cell stencil
    ((30.0, 25.0, 8.0), 300, (9, 8, 1)),   # slab: one cell across z
    ((10.0, 10.0, 10.0), 100, (1, 1, 1)),  # small box: all pairs
])
def test_pairs_equal_brute_force_at_allocation_and_rebuild(box, n, cells):
    # Integer pair sets, compared exactly: every pair closer than the cutoff, each from both sides,
    # nothing else, and in the near list every pair closer than its cutoff; after moving every
    # sphere past the skin the update must rebuild both to the new sets.
    box = np.asarray(box)
    cutoff = 3.6 if cells == (5, 5, 5) else 3.1
    near = 2.2
    assert neighbors.cells_per_axis(tuple(box), cutoff) == cells
    nf = _builder(box, cutoff, near=near)
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(n, 3)) * box
    nbrs = nf.allocate(jnp.asarray(x))
    assert nbrs.has_near_list and nbrs.near_idx.shape[1] < nbrs.max_occupancy
    assert not nbrs.did_buffer_overflow
    assert listed_pairs(np.asarray(nbrs.idx)) == brute_force_pairs(x, box, cutoff)
    assert listed_pairs(np.asarray(nbrs.near_idx)) == brute_force_pairs(x, box, near)
    moved = np.mod(x + rng.normal(scale=0.4, size=x.shape), box)
    nbrs = jax.jit(lambda p, nb: nb.update(p))(jnp.asarray(moved), nbrs)
    assert not nbrs.did_buffer_overflow
    assert listed_pairs(np.asarray(nbrs.idx)) == brute_force_pairs(moved, box, cutoff)
    assert listed_pairs(np.asarray(nbrs.near_idx)) == brute_force_pairs(moved, box, near)
    assert not _builder(box, cutoff).allocate(jnp.asarray(x)).has_near_list  # none asked for: none kept


def test_blocked_build_equals_one_block(monkeypatch):
    # The row blocks bound memory only: the same idx, slot for slot, whatever the block size
    # (here 3 even blocks of 134 rows, 2 padded).
    box, cutoff = (20.0, 20.0, 20.0), 3.6
    u = jnp.asarray(np.random.default_rng(2).uniform(size=(400, 3)) * np.asarray(box))
    args = (u, None, box, (5, 5, 5), cutoff, 12, 40, 2.2, 12)
    whole, occupancy, _, near, near_occupancy = neighbors._build(*args)
    monkeypatch.setattr(neighbors, "BUILD_BLOCK_ENTRIES", 27 * 12 * 150)  # at most 150 rows a block
    blocked, occupancy_blocked, _, near_blocked, near_occupancy_blocked = neighbors._build(*args)
    assert int(occupancy_blocked) == int(occupancy) and int(near_occupancy_blocked) == int(near_occupancy) > 0
    np.testing.assert_array_equal(np.asarray(blocked), np.asarray(whole))
    np.testing.assert_array_equal(np.asarray(near_blocked), np.asarray(near))


def test_full_rows_and_full_cells_are_flagged():
    box = np.asarray((20.0, 20.0, 20.0))
    nf = _builder(box, 3.6, multiplier=1.0)
    x = np.random.default_rng(3).uniform(size=(400, 3)) * box
    nbrs = nf.allocate(jnp.asarray(x))
    rebuild = jax.jit(lambda p, nb: nb.update(p, rebuild=True))
    # A cluster of 30 spheres in a 3^3 cube: those spheres have more neighbours than the rows hold.
    squeezed = x.copy()
    squeezed[:30] = 10.0 + 3.0 * np.random.default_rng(4).uniform(size=(30, 3))
    dense = rebuild(jnp.asarray(squeezed), nbrs)
    assert int(dense.error) & neighbors.NEIGHBOR_OVERFLOW and dense.did_buffer_overflow
    # Every sphere into one cell: the cell capacity is exceeded.
    crowded = rebuild(jnp.asarray(np.mod(x, 3.0)), nbrs)
    assert int(crowded.error) & neighbors.CELL_OVERFLOW
    # The flag is sticky: a later build of a harmless configuration keeps it until reallocation.
    assert rebuild(jnp.asarray(x), crowded).did_buffer_overflow
    assert not rebuild(jnp.asarray(x), nbrs).did_buffer_overflow


def test_full_near_rows_are_flagged_and_capacity_fixes_both_widths():
    # A near row fuller than the near list's width sets NEAR_OVERFLOW alone (the list's rows have
    # room): 20 spheres in a cube of side 1.2, all within 2.2 of each other (brute-force counts).
    # A Capacity (what a checkpoint records) fixes both widths whatever the positions, and growing
    # it after the overflow widens only the near list.
    box = np.asarray((20.0, 20.0, 20.0))
    nf = _builder(box, 3.6, near=2.2)
    x = np.random.default_rng(3).uniform(size=(400, 3)) * box
    x[:20] = 10.0 + 1.2 * np.random.default_rng(5).uniform(size=(20, 3))

    def fullest(cut):
        return max(collections.Counter(a for a, _ in brute_force_pairs(x, box, cut)).values())

    capacity = neighbors.Capacity(fullest(3.6) + 2, fullest(2.2) - 3)
    tight = nf.allocate(jnp.asarray(x), capacity=capacity)
    assert neighbors.capacity_of(tight) == capacity
    assert int(tight.error) == neighbors.NEAR_OVERFLOW and tight.did_buffer_overflow
    grown = capacity.grown(tight.error)
    assert grown.slots == capacity.slots and grown.near > fullest(2.2)
    assert neighbors.Capacity.from_attrs(grown.to_attrs()) == grown
    assert not nf.allocate(jnp.asarray(x), capacity=grown).did_buffer_overflow
    assert neighbors.Capacity(7, 3).grown(neighbors.CELL_OVERFLOW) == neighbors.Capacity(12, 3)
    assert neighbors.Capacity.from_attrs(dict(capacity=9)) == neighbors.Capacity(9, None)  # an older checkpoint
    for damaged in (dict(capacity=9, near_capacity="abc"), dict(capacity=-3), dict(capacity=9.5), dict(capacity=None)):
        with pytest.raises(ValueError, match="is damaged: whole numbers >= 0 are required"):
            neighbors.Capacity.from_attrs(damaged)
    # Allocation without a capacity sizes both from the occupancy, with room.
    roomy = nf.allocate(jnp.asarray(x))
    assert not roomy.did_buffer_overflow and roomy.near_idx.shape[1] > fullest(2.2)
    assert listed_pairs(np.asarray(roomy.near_idx)) == brute_force_pairs(x, box, 2.2)


def test_pair_sums_in_row_blocks_equal_one_block(monkeypatch):
    # Row blocks bound the (rows, M) pair arrays only: real-space Ewald and near-field sums agree with
    # the one-block sums to round-off (the same terms; 1e-13 relative, float64).
    from dipjax import Scene, ewald, mobility, packing

    scene = Scene.create(100, (11.0, 11.0, 11.0), tol=1e-3)
    x = jnp.asarray(packing.pack(scene, seed=0))
    idx = neighbors.neighbor_fn(scene).allocate(x).idx
    c_s, c_t = scene.kernel_coefficients

    def sums():  # a fresh jit each time: the block size is read at tracing
        real = jax.jit(lambda: ewald.real_space_velocity(x, idx, scene.box, scene.xi, scene.field, scene.r_cut,
                                                         c_s, c_t))()
        return np.asarray(real), np.asarray(jax.jit(lambda: mobility.near_field_velocity(x, idx, scene))())

    whole = sums()
    # 100 rows -> 3 blocks of 34, 2 padded (on CPU blocks are counted in slots: 40 rows of the list)
    monkeypatch.setattr(neighbors, "PAIR_BLOCK_SLOTS_CPU", 40 * idx.shape[1])
    monkeypatch.setattr(neighbors, "PAIR_ROW_BLOCK_ACCELERATOR", 40)
    for blocked, one in zip(sums(), whole):
        np.testing.assert_allclose(blocked, one, rtol=0, atol=1e-13 * np.max(np.abs(one)))


def test_stable_argsort_is_numpys_stable_argsort_with_and_without_x64():
    """neighbors.stable_argsort (one packed int64 sort with x64 mode, jnp.argsort without) against
    NumPy's stable argsort, exactly: many ties (so the packing must keep the index order), keys up to
    the bound, one key, jitted, and with JAX's x64 mode switched off."""
    rng = np.random.default_rng(2)
    for n, bound in ((1, 1), (257, 5), (1000, 162**3), (4096, 2)):
        keys = rng.integers(0, bound, n).astype(np.int32)
        keys[-1] = bound - 1
        want = np.argsort(keys, kind="stable")
        got = jax.jit(neighbors.stable_argsort, static_argnums=1)(jnp.asarray(keys), bound)
        assert got.dtype == jnp.int32 and np.array_equal(np.asarray(got), want), (n, bound)
        with jax.enable_x64(False):
            got32 = jax.jit(neighbors.stable_argsort, static_argnums=1)(jnp.asarray(keys), bound)
            assert got32.dtype == jnp.int32 and np.array_equal(np.asarray(got32), want), (n, bound)


def test_squared_norm_is_the_sum_of_squares_over_the_last_axis():
    """neighbors.squared_norm (written out for XLA's CPU) against NumPy's sum of squares, to round-off
    (the order of three additions), on batched shapes, jitted and with float32."""
    rng = np.random.default_rng(11)
    for shape in ((7, 3), (4, 5, 3), (3,)):
        v = rng.normal(size=shape) * 10.0
        got = jax.jit(neighbors.squared_norm)(jnp.asarray(v))
        assert got.shape == shape[:-1]
        np.testing.assert_allclose(np.asarray(got), np.sum(v * v, axis=-1), rtol=4e-16, atol=0)
    v32 = jnp.asarray(rng.normal(size=(9, 3)), jnp.float32)
    assert neighbors.squared_norm(v32).dtype == jnp.float32


def test_slot_major_components_are_the_transposed_pair_displacements():
    """neighbors.slot_major_components (columns (3, N), idx.T (M, N)) gives, exactly, the transpose of
    pair_displacements' minimum images and validity (the same arithmetic, another layout); with
    walls, valid also drops exactly the pairs whose minimum image wraps through z (same_side_of_walls),
    and a pair straddling the periodic z boundary is among them."""
    rng = np.random.default_rng(3)
    n, m = 30, 9
    box = jnp.asarray([7.0, 8.0, 6.0])
    x = rng.random((n, 3)) * np.asarray(box)
    x[0, 2], x[1, 2] = 0.3, 5.8  # 0.5 apart through z's periodic boundary
    idx = rng.integers(0, n + 1, size=(n, m)).astype(np.int32)  # n: empty slots
    idx[0, 0] = 1
    x, idx = jnp.asarray(x), jnp.asarray(idx)
    R, valid = neighbors.pair_displacements(x, idx, box)
    for walls in (False, True):
        comps, got_valid = neighbors.slot_major_components(x.T, idx.T, box, walls)
        for d in range(3):
            assert np.array_equal(np.asarray(comps[d]), np.asarray(R[..., d]).T)
        want = valid & neighbors.same_side_of_walls(x, idx, box) if walls else valid
        assert np.array_equal(np.asarray(got_valid), np.asarray(want).T)
        assert bool(got_valid[0, 0]) is (not walls)


def test_even_blocks_are_the_fewest_and_pad_less_than_one_item_each():
    """neighbors.even_blocks(n, most): ceil(n / most) blocks (the fewest of at most `most`), all
    holding the n items, with padding below the block count (so at n = 1e4 and 8192 a block, two
    blocks of 5000, not 16384 slots)."""
    for n in (1, 7, 100, 573, 8191, 8192, 8193, 10_000, 100_000, 1_000_000):
        for most in (1, 3, 100, 8192, 16384):
            count, size = neighbors.even_blocks(n, most)
            assert count == -(-n // most) and size <= most, (n, most)
            assert 0 <= count * size - n < count, (n, most)
    assert neighbors.even_blocks(10_000, 8192) == (2, 5000)


def _compact_reference(idx, mask, k, n):
    """neighbors.compact row by row in NumPy: the masked entries of each row, in order, first k kept."""
    want = np.full((idx.shape[0], k), n, np.int32)
    for r in range(idx.shape[0]):
        kept = idx[r][mask[r]][:k]
        want[r, :len(kept)] = kept
    return want, bool((mask.sum(axis=1) > k).any())


@pytest.mark.parametrize("width", [12, 40])  # 40: wider than one 32-bit word
@pytest.mark.parametrize("k", [3, 7, 12])
def test_compact_keeps_masked_neighbours_in_order(k, width):
    """neighbors.compact against a NumPy row-by-row selection: the masked entries of each row, in
    their order, in the first k slots, the empty marker n after them, and the overflow flag exactly
    when some row has more than k (then its first k are kept). A block of rows (n != rows) too."""
    rng = np.random.default_rng(k)
    rows, n = 40, 57
    idx = rng.integers(0, n, size=(rows, width)).astype(np.int32)
    idx[rng.random((rows, width)) < 0.2] = n  # empty slots
    mask = (rng.random((rows, width)) < 0.45) & (idx < n)
    got, overflow = jax.jit(lambda i, m: neighbors.compact(i, m, k, n))(jnp.asarray(idx), jnp.asarray(mask))
    want, want_overflow = _compact_reference(idx, mask, k, n)
    assert np.array_equal(np.asarray(got), want)
    assert bool(overflow) == want_overflow


def test_compact_at_word_boundaries_densities_and_under_vmap():
    """compact's word search and in-word binary search, exactly against NumPy: row widths around
    the 32-bit word boundaries (and none), densities from empty to full (every bit of a word set:
    the search's last step), k none, below and above the width, jitted and under vmap."""
    rng = np.random.default_rng(5)
    n = 1000
    run = jax.jit(neighbors.compact, static_argnums=(2, 3))
    for width in (0, 1, 31, 32, 33, 65, 130):
        idx = rng.integers(0, n, size=(36, width)).astype(np.int32)
        density = np.repeat([0.0, 0.3, 0.9, 1.0], 9)[:, None]  # nine rows of each
        mask = rng.random((36, width)) < density
        for k in sorted({0, max(width // 2, 1), width + 3}):
            got, overflow = run(jnp.asarray(idx), jnp.asarray(mask), k, n)
            want, want_overflow = _compact_reference(idx, mask, k, n)
            assert got.shape == (36, k) and got.dtype == jnp.int32
            assert np.array_equal(np.asarray(got), want), (width, k)
            assert bool(overflow) == want_overflow, (width, k)
    idx = rng.integers(0, n, size=(3, 7, 40)).astype(np.int32)
    mask = rng.random((3, 7, 40)) < 0.5
    got, overflow = jax.vmap(lambda i, m: neighbors.compact(i, m, 25, n))(jnp.asarray(idx), jnp.asarray(mask))
    for b in range(3):
        want, want_overflow = _compact_reference(idx[b], mask[b], 25, n)
        assert np.array_equal(np.asarray(got[b]), want) and bool(overflow[b]) == want_overflow


def test_a_small_velocity_program_keeps_its_temporaries_under_mallocs_mmap_ceiling():
    # A jitted velocity with its list check holds the list build's working memory as temporaries (the
    # rebuild is a branch). At N = 1000, L = 20 (all-pairs build) that was 33.8 MB with 2^21-entry build
    # blocks: above glibc's largest adaptive mmap threshold, so under malloc's defaults every call mapped
    # and faulted them afresh (2.3x the time). XLA's buffer assignment, not timing, decides it.
    from dipjax import Scene, ewald, hostmemory, packing

    scene = Scene.create(1000, (20.0, 20.0, 20.0), tol=1e-4)
    x = jnp.asarray(packing.pack(scene, seed=0))
    nbrs = neighbors.neighbor_fn(scene).allocate(x)

    def velocity(x, nbrs):
        nbrs = nbrs.update(x)
        return ewald.velocity(x, nbrs.idx, scene), nbrs

    temporaries = jax.jit(velocity).lower(x, nbrs).compile().memory_analysis().temp_size_in_bytes
    assert temporaries < hostmemory.GLIBC_MMAP_THRESHOLD_MAX, temporaries
