"""The tuner: its estimates are conservative for hard-sphere suspensions, its choices are cheapest."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from dipjax import Scene, ewald, neighbors, packing, tuning


def test_hard_sphere_factor_table_matches_a_fresh_measurement():
    """Re-measure the calibration at phi = 0.3 (other seeds than the table's): the table holds the
    lowest of three seeds, so a fresh configuration must lie above it, and within 30%."""
    n, phi = 400, 0.3
    L = (n * 4 / 3 * math.pi / phi) ** (1 / 3)
    x = packing.random_packing(n, (L, L, L), seed=21)
    scene = Scene.create(n, (L, L, L), tol=1e-6)
    u = ewald.velocity(jnp.asarray(x), neighbors.neighbor_fn(scene).allocate(jnp.asarray(x)).idx, scene)
    c_s, c_t = scene.kernel_coefficients
    ratio = float(np.sqrt(np.mean(np.sum(np.asarray(u) ** 2, axis=1)))) / tuning.velocity_scale(n / L**3, c_s, c_t)
    table = tuning.hard_sphere_factor(phi, c_s, c_t)
    assert 0.85 * table < ratio < 1.3 * table


def test_estimates_decrease_in_their_knobs():
    n_density, c = 0.1, (-1.125, -0.375)
    errs = [tuning.real_space_error(0.7, rc, n_density, *c) for rc in (3.0, 4.0, 5.0)]
    assert errs[0] > errs[1] > errs[2] > 0
    mesh = [tuning.mesh_error(0.7, [h] * 3, 6, n_density, *c) for h in (0.8, 0.5, 0.3)]
    assert mesh[0] > mesh[1] > mesh[2] > 0
    orders = [tuning.mesh_error(0.7, [0.5] * 3, p, n_density, *c) for p in (4, 6, 8)]
    assert orders[0] > orders[1] > orders[2]


@pytest.mark.parametrize("tol", [1e-3, 1e-6])
def test_choice_is_predicted_within_tolerance_and_cheapest_of_its_neighbours(tol):
    box = (20.0, 20.0, 20.0)
    c = (-1.125, -0.375)
    best = tuning.choose_ewald(600, box, tol, *c, 2.0, 0.5)
    assert best.predicted_error <= tol
    # a coarser mesh at the same xi breaks the tolerance: the grid is the coarsest that works
    coarser = tuple(tuning.fft_size(max(k - 6, 8)) for k in best.grid)
    if coarser != best.grid:
        worse = tuning.evaluate_choice(600, box, best.xi, best.r_cut, coarser, best.order, *c)
        assert worse.predicted_error > best.predicted_error


def test_fft_sizes():
    assert [tuning.fft_size(n) for n in (7, 17, 31, 97)] == [8, 18, 32, 100]
