"""Sweeps: box-scaled neighbour lists, the batch tuner, batched runs (dipjax.sweep)."""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dipjax import neighbors


def _brute_force_pairs(x, box, cutoff):
    d = x[None, :, :] - x[:, None, :]
    d -= box * np.round(d / box)
    r = np.linalg.norm(d, axis=-1)
    np.fill_diagonal(r, np.inf)
    return set(zip(*(a.tolist() for a in np.nonzero(r < cutoff))))


def _listed_pairs(idx):
    n = idx.shape[0]
    return {(a, int(b)) for a in range(n) for b in idx[a] if b < n}


@pytest.mark.parametrize("boxes", [
    [[16, 16, 16], [18, 17, 21], [16.5, 24, 19]],  # >= 5 list cutoffs a side: jax-md cell list
    [[9, 9, 9], [10, 11, 9.5], [12, 9, 13]],       # small boxes: all-pairs build
])
def test_one_layout_lists_exactly_the_pairs_of_every_box(boxes):
    # One list layout (the per-axis minimum box), updated under vmap with each member's traced box,
    # must list exactly the pairs a brute-force minimum-image search finds closer than the list
    # cutoff: the comparison is of integer pair sets, so it is exact (no tolerance).
    boxes = np.asarray(boxes, float)
    layout = neighbors.layout_box(boxes)
    config = SimpleNamespace(box=layout, list_cutoff=3.1, skin=0.5)
    nf = neighbors.neighbor_fn(config, layout=layout)
    s = np.random.default_rng(1).uniform(size=(3, 150, 3))
    xs = s * boxes[:, None, :]
    capacity = max(nf.allocate(jnp.asarray(x), box=jnp.asarray(b)).max_occupancy for x, b in zip(xs, boxes))
    template = nf.allocate(jnp.asarray(xs[0]), extra_capacity=capacity, box=jnp.asarray(boxes[0]))
    lists = jax.jit(jax.vmap(lambda x, b: template.update(x, box=b, rebuild=True)))(jnp.asarray(xs),
                                                                                  jnp.asarray(boxes))
    for k in range(len(boxes)):
        assert not lists.did_buffer_overflow[k]
        assert _listed_pairs(np.asarray(lists.idx[k])) == _brute_force_pairs(xs[k], boxes[k], 3.1)
    # An affine deformation (same s, another box) leaves a list valid: no rebuild is triggered
    # (the reference is in layout coordinates u = s * layout, unchanged), and the pairs it lists
    # are the brute-force pairs of the new box within the physics cutoff (list cutoff - skin).
    member = jax.tree_util.tree_map(lambda a: a[1], lists)
    wider = boxes[1] * np.array([1.0, 1.0, 1.15])
    moved = member.update(jnp.asarray(s[1] * wider), box=jnp.asarray(wider))
    assert np.array_equal(np.asarray(moved.idx), np.asarray(member.idx))
    assert _brute_force_pairs(s[1] * wider, wider, 3.1 - 0.5) <= _listed_pairs(np.asarray(moved.idx))
