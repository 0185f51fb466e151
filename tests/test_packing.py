"""Hard-sphere packings: no overlap, uniform density, equilibrium structure, determinism, errors."""
import math

import numpy as np
import pytest
from scipy.stats import binom

from dipjax import packing
from dipjax.scene import Scene


def box_for(n, phi, lz=None):
    v = n * packing.SPHERE_VOLUME / phi
    if lz is None:
        side = v ** (1 / 3)
        return np.array([side, side, side])
    side = math.sqrt(v / lz)
    return np.array([side, side, lz])


def pair_distances(x, box, walls, r_max):
    geo = packing._Geometry(np.asarray(box, float), walls)
    p = geo.pairs(x, r_max)
    return np.linalg.norm(geo.separation(x, p[:, 0], p[:, 1]), axis=1)


def brute_min_distance(x, box, walls):
    """Independent O(N^2) minimum-image check (no KD-tree)."""
    dr = x[:, None, :] - x[None, :, :]
    per = np.array([True, True, not walls])
    dr[..., per] -= box[per] * np.round(dr[..., per] / box[per])
    r = np.sqrt((dr ** 2).sum(-1))
    r[np.diag_indices(len(x))] = np.inf
    return r.min()


@pytest.mark.parametrize("phi, walls, lz", [
    (0.001, False, None), (0.3, False, None), (0.55, False, None), (0.6, False, None),
    (0.64, False, None), (0.3, True, 8.0), (0.58, True, 10.0),
])
def test_no_overlap_and_bounds(phi, walls, lz):
    n = 600 if phi > 0.5 else 300
    box = box_for(n, phi, lz)
    x = packing.random_packing(n, box, walls=walls, seed=1)
    assert x.shape == (n, 3) and x.dtype == np.float64
    assert brute_min_distance(x, box, walls) >= 2.0 - 1e-9
    assert np.all(x >= 0.0) and np.all(x < box)
    if walls:
        assert x[:, 2].min() >= 1.0 - 1e-9 and x[:, 2].max() <= lz - 1.0 + 1e-9


def test_densest_benchmark_scene_packs():
    """The step benchmark's densest case: N = 1222 in L = 20 (phi = 0.6398)."""
    box = np.array([20.0, 20.0, 20.0])
    x = packing.random_packing(1222, box, seed=0)
    assert brute_min_distance(x, box, False) >= 2.0 - 1e-9


@pytest.mark.parametrize("phi", [0.3, 0.6])
def test_uniform_density(phi):
    """Counts in 8 slabs along each axis agree with the binomial law of uniform positions.

    Hard-sphere correlations make counts *less* variable than binomial (the structure factor
    S(0) = (1 - phi)^4 / (1 + 2 phi)^2 < 1), so the binomial 99.9 % band is conservative; with 24
    slab counts a uniform packing fails it with probability < 2.4 %, even without that reduction.
    A depleted or piled-up layer of a few per cent of the spheres would fail it.
    """
    n = 1200
    box = box_for(n, phi)
    x = packing.random_packing(n, box, seed=2)
    lo, hi = binom.ppf([0.0005, 0.9995], n, 1 / 8)
    for k in range(3):
        counts = np.bincount(np.floor(x[:, k] / box[k] * 8).astype(int), minlength=8)
        assert counts.sum() == n
        assert np.all((counts >= lo) & (counts <= hi)), (k, counts, lo, hi)


def test_uniform_density_between_walls():
    """Periodic directions are uniform; across the slab the density is flat in the middle."""
    n, lz = 1200, 16.0
    box = box_for(n, 0.3, lz)
    x = packing.random_packing(n, box, walls=True, seed=3)
    lo, hi = binom.ppf([0.0005, 0.9995], n, 1 / 8)
    for k in range(2):
        counts = np.bincount(np.floor(x[:, k] / box[k] * 8).astype(int), minlength=8)
        assert np.all((counts >= lo) & (counts <= hi)), (k, counts)
    # centres live in [1, Lz - 1]; in the middle (away from the wall layering, > 3 radii from
    # contact) the profile is flat: two halves of [4, Lz - 4] hold equal counts within 4 sigma.
    mid = x[(x[:, 2] > 4) & (x[:, 2] < lz - 4), 2]
    a = np.count_nonzero(mid < lz / 2)
    assert abs(2 * a - mid.size) <= 4 * math.sqrt(mid.size)


def test_contact_value_matches_carnahan_starling():
    """At phi = 0.3 the packing is an equilibrium hard-sphere fluid: g(2+) = (1 - phi/2)/(1 - phi)^3.

    g(r) from 4 seeds of N = 1200 in 20 bins over [2, 2.5]; ln g is fitted with a quadratic in r - 2
    and extrapolated to contact. Pairs in the fit: ~17000, so the statistical error of the fitted
    contact value is about 1.2 % (the spread of single-seed estimates is ~2.5 %, / sqrt(4)); the
    bias of the quadratic ln g fit is < 0.5 % (16-seed runs gave -0.3 %). A 5 % tolerance is ~4
    sigma, while a non-equilibrium packing fails it: the overlap quench alone piles pairs up at
    contact (g(2+) ~ 4) and random sequential addition gives a lower value.
    """
    phi, n = 0.3, 1200
    box = box_for(n, phi)
    edges = np.linspace(2.0, 2.5, 21)
    hist = np.zeros(20)
    seeds = range(4)
    for s in seeds:
        x = packing.random_packing(n, box, seed=s)
        hist += np.histogram(pair_distances(x, box, False, 2.5), edges)[0]
    rho = n / np.prod(box)
    shell = 4 / 3 * np.pi * (edges[1:] ** 3 - edges[:-1] ** 3)
    g = hist / (len(seeds) * n / 2 * rho * shell)
    centres = 0.5 * (edges[1:] + edges[:-1])
    contact = math.exp(np.polyfit(centres - 2.0, np.log(g), 2)[-1])
    cs = (1 - phi / 2) / (1 - phi) ** 3
    assert contact == pytest.approx(cs, rel=0.05), (contact, cs)


def test_deterministic_and_seed_dependent():
    box = box_for(200, 0.4)
    a = packing.random_packing(200, box, seed=5)
    b = packing.random_packing(200, box, seed=5)
    c = packing.random_packing(200, box, seed=6)
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_pack_scene():
    scene = Scene.from_phi(300, 0.3, walls=True, aspect=(1.0, 1.0, 0.5), tol=1e-2)
    x = packing.pack(scene, seed=0)
    box = np.asarray(scene.box)
    assert x.shape == (300, 3)
    assert brute_min_distance(x, box, True) >= 2.0 - 1e-9
    assert x[:, 2].min() >= 1.0 - 1e-9 and x[:, 2].max() <= box[2] - 1.0 + 1e-9
    assert np.array_equal(x, packing.random_packing(300, box, walls=True, seed=0))


@pytest.mark.parametrize("n, box, walls, match", [
    (1, (10, 10, 10), False, "n=1 .*integer >= 2"),
    (2.5, (10, 10, 10), False, "integer >= 2"),
    (True, (10, 10, 10), False, "integer >= 2"),
    (10, (10, float("nan"), 10), False, "finite positive"),
    (10, (10, -1, 10), False, "finite positive"),
    (10, (10, 10), False, "three finite positive"),
    (2, (1.5, 10, 10), False, "at least one sphere diameter"),
    (2, (10, 10, 1.9), False, "at least one sphere diameter"),
    (2, (10, 10, 2.0), True, "Lz must exceed one sphere diameter"),
    (1000, box_for(1000, 0.65), False, r"phi=0.6500, above .*random close packing\): phi <= 0.6400"),
    (1000, box_for(1000, 0.63, 5.0), True, r"between walls at Lz=5 .*phi <= 0.5440"),
])
def test_bad_requests(n, box, walls, match):
    with pytest.raises(ValueError, match=match):
        packing.random_packing(n, box, walls=walls)


def test_max_phi():
    assert packing.max_phi((10, 10, 10)) == 0.64
    assert packing.max_phi((10, 10, 11), walls=True) == pytest.approx(0.64 * (1 - 0.6 / 10))
    # round-off in a box computed from phi = 0.64 is accepted
    x = packing.random_packing(50, box_for(50, 0.64), seed=0)
    assert x.shape == (50, 3)


@pytest.mark.parametrize("seed", ["abc", -1, 1.5, True])
def test_bad_seed_is_named(seed):
    with pytest.raises(ValueError, match="seed=.* is not allowed: the packing seed must be a non-negative integer"):
        packing.random_packing(10, (10.0, 10.0, 10.0), seed=seed)
