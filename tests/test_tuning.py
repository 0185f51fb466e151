"""The tuner: its estimates are conservative for hard-sphere suspensions, its choices are cheapest."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

import benchmark_scripts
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


def test_cost_calibration_recovers_its_constants_and_is_the_tuners_model():
    """calibrate_costs.fit on times made from known constants returns them (exact power laws, so to
    round-off: 1e-9), and its model of a candidate's total is tuning.cost_model with the constants
    in use (one form in both places; 1e-12 relative, round-off of a few products)."""
    bench = benchmark_scripts.load("calibrate_costs")
    known = dict(pair_ns=18.0, stencil_row_ns=41.0, stencil_size_exponent=0.27, grid_ns=31.0, grid_size_exponent=0.2)
    rows = []
    for n in (1000, 10000):
        for k in (32, 60, 125):
            for p in (6, 8):
                size = k**3 / tuning.MESH_REFERENCE_POINTS
                pairs = 77.0 * n * (1 + k / 100)
                rows += [dict(part="real", n=n, grid=[k] * 3, order=p, pairs=pairs, median_seconds=1e-9 * known["pair_ns"] * pairs),
                         dict(part="stencil", n=n, grid=[k] * 3, order=p, median_seconds=1e-9 * known["stencil_row_ns"]
                              * n * p**2 * size ** known["stencil_size_exponent"]),
                         dict(part="mesh", n=n, grid=[k] * 3, order=p, median_seconds=1e-9 * known["grid_ns"]
                              * k**3 * size ** known["grid_size_exponent"])]
    fitted = bench.fit(rows)
    for key, value in known.items():
        assert fitted[key] == pytest.approx(value, rel=1e-9), key
    in_use = dict(pair_ns=tuning.COST_PAIR_NS, stencil_row_ns=tuning.COST_STENCIL_ROW_NS,
                  stencil_size_exponent=tuning.STENCIL_SIZE_EXPONENT, grid_ns=tuning.COST_GRID_NS,
                  grid_size_exponent=tuning.GRID_SIZE_EXPONENT)
    n, density, list_cutoff, grid, p = 5000, 0.07, 6.3, (72, 72, 80), 6
    pairs = n * density * 4.0 / 3.0 * math.pi * list_cutoff**3
    total = dict(n=n, order=p, pairs=pairs, points=math.prod(grid))
    assert bench.model_seconds(total, in_use) == pytest.approx(
        1e-9 * tuning.cost_model(n, density, list_cutoff, grid, p), rel=1e-12)
