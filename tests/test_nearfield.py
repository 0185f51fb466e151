"""Tests of the interpolated two-sphere pair functions (dipjax.nearfield)."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipjax  # noqa: F401  (enables float64)
from dipjax import nearfield as nf
from dipjax import tensors, twosphere

E = np.array([0.0, 0.0, 1.0])


def _direction(th):
    return np.array([math.sin(th), 0.0, math.cos(th)])


def _abc_from_velocity(vel, R):
    """(A, B, C) from a velocity-of-a function vel(Rvec, e), using V = -2 U_a."""
    V0 = -2 * np.asarray(vel(R * E, E))
    V90 = -2 * np.asarray(vel(R * _direction(math.pi / 2), E))
    th = math.pi / 4
    rhat = _direction(th)
    th_hat = np.array([math.cos(th), 0.0, -math.sin(th)])  # dR_hat/dth, away from e
    V45 = -2 * np.asarray(vel(R * rhat, E))
    return V0 @ E, V90 @ _direction(math.pi / 2), (V45 @ th_hat) / (math.sin(th) * math.cos(th)), V45, rhat, th_hat


@pytest.mark.parametrize("R", [3.0, 4.0, 7.5])
def test_far_field_tensors_are_the_lambda2_lambda4_series(R):
    l = 2 / R
    series = {"icep": (-9 / 8 * l**2 + 11 / 16 * l**4, 9 / 16 * l**2 - 11 / 32 * l**4, 11 / 16 * l**4),
              "dep": (-1 / 8 * l**4, 1 / 16 * l**4, -1 / 8 * l**4)}
    for mech, vel in (("icep", tensors.icep_far_field), ("dep", tensors.dep_far_field)):
        A, B, C, V45, rhat, th_hat = _abc_from_velocity(vel, R)
        # exact algebra: only rounding separates the tensors from the series
        np.testing.assert_allclose((A, B, C), series[mech], rtol=1e-13, atol=1e-16)
        # the A, B, C form holds at any angle (here 45 degrees, no component off the plane)
        np.testing.assert_allclose(V45, 0.5 * (A + B) * rhat + 0.5 * C * th_hat, atol=1e-15)


def test_two_sphere_velocity_reproduces_pair_functions():
    for mech in nf.MECHANISMS:
        for R in (2.05, 3.3):
            A, B, C, V45, rhat, th_hat = _abc_from_velocity(
                lambda r, e: nf.two_sphere_velocity(jnp.asarray(r), jnp.asarray(e), mech), R)
            ref = [float(f) for f in nf.pair_functions(jnp.array(R), mech)]
            np.testing.assert_allclose((A, B, C), ref, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(V45, 0.5 * (A + B) * rhat + 0.5 * C * th_hat, atol=1e-14)


def test_signs_and_pair_symmetry():
    for mech in nf.MECHANISMS:
        ua = nf.two_sphere_velocity(jnp.array([0.0, 0.0, 2.5]), jnp.array(E), mech)
        assert ua[2] > 0  # aligned pair: a moves towards b (attraction)
        ua = nf.two_sphere_velocity(jnp.array([2.5, 0.0, 0.0]), jnp.array(E), mech)
        assert ua[0] < 0  # side by side: a moves away from b (repulsion)
        R = jnp.array([0.7, -1.1, 1.9])
        np.testing.assert_allclose(nf.two_sphere_velocity(-R, jnp.array(E), mech),
                                   -nf.two_sphere_velocity(R, jnp.array(E), mech), atol=1e-15)


def _mid_nodes():
    R = nf.tables().R_near
    s = np.log(R - 2.0)
    mid = 2.0 + np.exp(0.5 * (s[1:] + s[:-1]))
    return mid


@pytest.mark.parametrize("target", [2.01, 2.05, 2.3, 3.1, 3.9, 6.0])
def test_interpolation_matches_fresh_solves_between_nodes(target):
    mid = _mid_nodes()
    R = float(mid[np.argmin(np.abs(mid - target))])
    fresh = twosphere.solve(R)
    for mech in nf.MECHANISMS:
        got = np.array([float(f) for f in nf.pair_functions(jnp.array(R), mech)])
        ref = np.array(fresh[mech])
        # issue 14's target, 1e-8 relative to each function (measured <= 7.4e-10 from R = 2.005 on)
        np.testing.assert_allclose(got, ref, rtol=1e-8, atol=0, err_msg=f"R = {R}, {mech}")


@pytest.mark.slow
def test_interpolation_near_contact_between_nodes():
    mid = _mid_nodes()
    for R in mid[:4]:
        fresh = twosphere.solve(float(R))
        for mech in nf.MECHANISMS:
            got = np.array([float(f) for f in nf.pair_functions(jnp.array(R), mech)])
            ref = np.array(fresh[mech])
            # 1e-8 of each function: the first node gaps above R_MIN = 2.001 measure <= 6.9e-9
            np.testing.assert_allclose(got, ref, rtol=1e-8, atol=0, err_msg=f"R = {R}, {mech}")


def test_exact_at_nodes_and_documented_extrapolation():
    tab = nf.tables()
    for mech in nf.MECHANISMS:
        vals = np.stack([np.asarray(f) for f in nf.pair_functions(jnp.asarray(tab.R_near), mech)], 1)
        np.testing.assert_allclose(vals, tab.values[mech], rtol=1e-10, atol=1e-14)
        end = vals[0]
        below = np.stack([np.asarray(f) for f in nf.pair_functions(jnp.array([0.0, 1.0, 2.0, 2.0005]), mech)], 1)
        np.testing.assert_allclose(below, np.tile(end, (4, 1)), rtol=0, atol=0)
        # continuous at R_MAX (near and far segments) and at R_FAR (far segment and series)
        for r in (nf.R_MAX, nf.R_FAR):
            lo = np.array([float(f) for f in nf.pair_functions(jnp.array(r - 1e-9), mech)])
            hi = np.array([float(f) for f in nf.pair_functions(jnp.array(r + 1e-9), mech)])
            np.testing.assert_allclose(lo, hi, rtol=1e-8)
        # beyond R_FAR: the far-field series to lambda^5 plus a matched lambda^6 term
        far = np.array([float(f) for f in nf.pair_functions(jnp.array(80.0), mech)])
        series = np.array([float(f) for f in nf.far_field_series(2 / 80.0, mech)])
        assert np.max(np.abs(far - series)) < (2 / 80.0)**6


def test_import_loads_nothing():
    """Tables are read and series built on first use, not at import (issue 14 item 6)."""
    import subprocess
    import sys
    code = ("import dipjax.nearfield as nf, sys; "
            "assert nf.tables.cache_info().currsize == 0; "
            "assert nf._correction_series.cache_info().currsize == 0; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtypes_shapes_and_gradients(dtype):
    R = jnp.linspace(1.5, 9.0, 12, dtype=dtype).reshape(3, 4)
    for mech in nf.MECHANISMS:
        out = nf.pair_functions(R, mech)
        assert all(o.shape == (3, 4) and o.dtype == dtype for o in out)
        assert all(bool(jnp.all(jnp.isfinite(o))) for o in out)
    Rvec = jnp.array([[0.3, 0.4, 2.2], [0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [1.0, 1.0, -2.0]], dtype)
    e = jnp.array(E, dtype)
    f = jax.jit(lambda r: jnp.sum(nf.pair_correction(r, e, True, True) ** 2))
    g = jax.grad(f)(Rvec)
    assert g.dtype == dtype and bool(jnp.all(jnp.isfinite(g)))
    u = nf.two_sphere_velocity(Rvec[0], e, "icep")
    assert u.dtype == dtype


def test_gradient_matches_finite_difference():
    Rvec = jnp.array([0.4, -0.3, 2.3])
    e = jnp.array(E)
    for mech in nf.MECHANISMS:
        J = jax.jacfwd(lambda r: nf.two_sphere_velocity(r, e, mech))(Rvec)
        h = 1e-6
        fd = np.stack([(np.asarray(nf.two_sphere_velocity(Rvec.at[k].add(h), e, mech))
                        - np.asarray(nf.two_sphere_velocity(Rvec.at[k].add(-h), e, mech))) / (2 * h)
                       for k in range(3)], 1)
        # central differences: O(h^2) truncation and O(eps/h) rounding, both below 1e-8
        np.testing.assert_allclose(J, fd, atol=1e-8)


def test_pair_correction_definition_and_cutoff():
    e = jnp.array(E)
    R = jnp.array([[0.0, 0.0, 2.4], [1.0, 2.0, 2.5], [0.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    got = nf.pair_correction(R, e, True, True)
    expect = sum(nf.two_sphere_velocity(R[:2], e, m) for m in nf.MECHANISMS) \
        - tensors.dep_far_field(R[:2], e) - tensors.icep_far_field(R[:2], e)
    np.testing.assert_allclose(got[:2], expect, atol=1e-15)
    assert bool(jnp.all(got[2:] == 0))
    only = nf.pair_correction(R[:1], e, True, False)
    np.testing.assert_allclose(only, nf.two_sphere_velocity(R[:1], e, "dep") - tensors.dep_far_field(R[:1], e),
                               atol=1e-15)
    assert bool(jnp.all(nf.pair_correction(R, e, False, False) == 0))


@pytest.mark.parametrize("tol", [None, 1e-4])
def test_correction_functions_reproduce_two_sphere_minus_far_field(tol):
    """The hot loop's correction, (p + q cos^2) R_hat + g cos e from the fitted series of (p, q, g),
    against the two-sphere velocity (the table series) minus the far-field tensors, at 3000 random
    separations in [R_MIN, 4) and directions, rtol 0. Its error is at most |dp| + |dq| + |dg|, each
    bounded by the series' dropped tail (near_series_tail(tol)), plus the 200-node refit of the table
    series (measured 2.4e-11): the bound 3 tail + 1e-10."""
    rng = np.random.default_rng(7)
    d = rng.normal(size=(3000, 3))
    R = jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(nf.R_MIN, 3.9999, (3000, 1)))
    e = jnp.array(E)
    far = {"dep": tensors.dep_far_field(R, e), "icep": tensors.icep_far_field(R, e)}
    bound = 3 * nf.near_series_tail(tol) + 1e-10
    for dep, icep in ((True, False), (False, True), (True, True)):
        on = [m for m, o in zip(nf.MECHANISMS, (dep, icep)) if o]
        expect = sum(nf.two_sphere_velocity(R, e, m) - far[m] for m in on)
        got = jnp.stack(nf.pair_correction_components(R[:, 0], R[:, 1], R[:, 2], e, dep, icep, tol), -1)
        err = float(jnp.max(jnp.abs(got - expect)))
        assert err <= bound, (dep, icep, err, bound)
    # below R_MIN the correction functions are held: the R_MIN values along the actual direction
    rhat = jnp.asarray(d[:5] / np.linalg.norm(d[:5], axis=1, keepdims=True))
    p, q, g = (np.asarray(f) for f in nf._correction_values(jnp.full(5, nf.R_MIN), True, True, tol))
    c = np.asarray(rhat @ e)[:, None]
    held = (p[:, None] + q[:, None] * c**2) * np.asarray(rhat) + g[:, None] * c * E
    np.testing.assert_allclose(nf.pair_correction_components(*(2.0005 * rhat).T, e, True, True, tol), held.T,
                               rtol=1e-12, atol=1e-15)


def test_total_velocity_continuous_at_cutoff_to_far_field_accuracy():
    # far field + correction just inside R = 4 vs far field alone just outside: the jump is the
    # far field's truncation error, O(lambda^5) = O(1/32) of its lambda^5 coefficient
    e = jnp.array(E)
    for th in (0.0, 0.6, math.pi / 2):
        d = jnp.array(_direction(th))
        inside = nf.pair_correction(d * (4 - 1e-9), e, True, True)
        jump = float(jnp.linalg.norm(inside))
        l5 = (27 / 64 + 3 / 32) * 0.5**5  # largest lambda^5 coefficients (ICEP + DEP) at lambda = 1/2
        assert jump < 1.5 * l5, (th, jump)
        assert float(jnp.linalg.norm(nf.pair_correction(d * (4 + 1e-9), e, True, True))) == 0.0


def test_bad_mechanism():
    with pytest.raises(ValueError):
        nf.pair_functions(jnp.array([3.0]), "ep")
    with pytest.raises(ValueError):
        nf.two_sphere_velocity(jnp.array([0.0, 0.0, 3.0]), jnp.array(E), "DEP")


@pytest.mark.parametrize("tol", [1e-4, 1e-6, None])
def test_unrolled_series_against_the_reference_sum(tol):
    """The hot loop's series (Horner on monomial coefficients where its rounding bound allows, else
    Clenshaw) against NumPy's float64 Chebyshev sum of the same coefficients at 4001 separations.
    float64 must stay within the series' own truncation budget (measured 1e-16 to 2e-14 against
    budgets of 1e-7 to 1e-10). float32 is limited by its map t = log(r - 2) (rounding of 1e-7 in t,
    times the slope near contact: 1.8e-5 measured in q, 1.6e-5 in g; 3.2e-5 in C for the A, B, C
    series before); 1e-4 is 5x that."""
    r = np.linspace(nf.R_MIN, 3.999, 4001)
    tail = nf.near_series_tail(tol)
    (r_min, s0, s1), series = nf._correction_series(tail)
    for dep, icep in ((True, False), (False, True), (True, True)):
        t = np.clip((2 * np.log(np.maximum(r, r_min) - 2) - (s0 + s1)) / (s1 - s0), -1, 1)
        reference = np.polynomial.chebyshev.chebval(t, series[(dep, icep)])
        for dtype, bound in ((jnp.float64, tail), (jnp.float32, 1e-4)):
            got = np.array(jnp.stack(nf._correction_values(jnp.asarray(r, dtype), dep, icep, tol)))
            assert got.dtype == dtype
            assert np.abs(got - reference).max() <= bound, (dep, icep, dtype)
    # the observables' stresslet series: Horner for icep alone, Clenshaw for the sums (bound exceeded)
    for mechanisms in (("icep",), ("icep", "h", "dep")):
        (r_min, s0, s1), c = nf._near_stresslet_series(mechanisms)
        t = np.clip((2 * np.log(np.maximum(r, r_min) - 2) - (s0 + s1)) / (s1 - s0), -1, 1)
        got = np.array(nf.near_stresslet_components(jnp.asarray(r), mechanisms))
        budget = nf.NEAR_STRESSLET_REL_TOL * np.abs(c).max()
        assert np.abs(got - np.polynomial.chebyshev.chebval(t, c).T).max() <= budget, mechanisms


@pytest.mark.parametrize("tol", [1e-4, 1e-6])
def test_near_series_cut_for_the_scene_tolerance(tol):
    """The mobility's near field, with the series cut for the scene's tol, against the full-accuracy
    series on a dense packing (phi 0.6: the most near pairs per sphere). The worst case (about 30
    pairs adding coherently at the tail bound, velocity scale 0.1) is 0.3 tol; the test holds the
    maximum per-sphere error to that bound and its rms to tol / 10, and checks the series is shorter."""
    from dipjax import ewald, mobility, neighbors, packing
    scene = dipjax.Scene.from_phi(300, 0.6, tol=tol, dt=0.005)
    x = jnp.asarray(packing.pack(scene, seed=3))
    idx = neighbors.neighbor_fn(scene).allocate(x).idx
    cut = mobility.near_field_velocity(x, idx, scene)
    full_scene = dataclasses.replace(scene, tol=1e-12)  # the tail floor: the full series
    full = mobility.near_field_velocity(x, idx, full_scene)
    scale = float(jnp.sqrt(jnp.mean(jnp.sum(ewald.jit_velocity(x, idx, scene) ** 2, -1))))
    err = jnp.linalg.norm(cut - full, axis=-1) / scale
    assert 0 < float(jnp.max(err)) <= 0.3 * tol
    assert float(jnp.sqrt(jnp.mean(err ** 2))) <= tol / 10
    terms = {t: nf._correction_series(nf.near_series_tail(t))[1][(True, True)].shape[0] for t in (None, tol)}
    assert terms[tol] < terms[None]
