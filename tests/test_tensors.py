"""Pair tensors against autodiff of their definitions and the exact values of the issue."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipjax  # noqa: F401
from dipjax import tensors

E_Z = jnp.array([0.0, 0.0, 1.0])
RNG = np.random.default_rng(1)
POINTS = jnp.asarray(RNG.normal(size=(6, 3)) * 2.0)


@pytest.mark.parametrize("i", range(6))
def test_stokes_dipole_is_gradient_of_oseen(i):
    R = POINTS[i]
    dG = jax.jacfwd(tensors.oseen)(R)  # dG_ij / dR_k, shape (3, 3, 3)
    # Round-off only: both are closed forms of the same derivative.
    np.testing.assert_allclose(tensors.stokes_dipole(R), dG, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("i", range(6))
def test_quadrupole_is_laplacian_of_dipole_and_third_derivative(i):
    R = POINTS[i]
    hess = jax.jacfwd(jax.jacfwd(tensors.stokes_dipole))(R)  # (3,3,3,3,3)
    lap = jnp.trace(hess, axis1=-2, axis2=-1)
    np.testing.assert_allclose(tensors.potential_quadrupole(R), lap, rtol=1e-11, atol=1e-12)
    inv_r = lambda x: 1.0 / jnp.linalg.norm(x)  # noqa: E731
    d3 = jax.jacfwd(jax.jacfwd(jax.grad(inv_r)))(R)
    np.testing.assert_allclose(tensors.potential_quadrupole(R), -2.0 * d3, rtol=1e-11, atol=1e-12)


def test_contracted_forms_match_full_tensors_and_are_odd():
    e = jnp.array([0.3, -0.4, np.sqrt(0.75)])
    S = tensors.stokes_dipole(POINTS)
    T = tensors.potential_quadrupole(POINTS)
    np.testing.assert_allclose(tensors.stokes_dipole_ee(POINTS, e), jnp.einsum("nijk,j,k->ni", S, e, e), rtol=1e-12)
    np.testing.assert_allclose(tensors.potential_quadrupole_ee(POINTS, e), jnp.einsum("nijk,j,k->ni", T, e, e),
                               rtol=1e-12)
    for f in (tensors.stokes_dipole_ee, tensors.potential_quadrupole_ee):
        np.testing.assert_allclose(f(-POINTS, e), -f(POINTS, e), rtol=1e-14)


def test_exact_values_and_signs():
    # The values (7 significant figures given): aligned pairs attract, side by side repel.
    U = tensors.icep_far_field(jnp.array([0.0, 0.0, 3.0]), E_Z)
    np.testing.assert_allclose(U, [0, 0, 0.1820988], atol=5e-8)
    U = tensors.dep_far_field(jnp.array([0.0, 0.0, 3.0]), E_Z)
    np.testing.assert_allclose(U, [0, 0, 0.0123457], atol=5e-8)
    U = tensors.icep_far_field(jnp.array([3.0, 0.0, 0.0]), E_Z)
    np.testing.assert_allclose(U, [-0.0910494, 0, 0], atol=5e-8)
    U = tensors.dep_far_field(jnp.array([3.0, 0.0, 0.0]), E_Z)
    np.testing.assert_allclose(U, [-0.0061728, 0, 0], atol=5e-8)


def test_real_space_kernel_limits():
    """The screened kernel tends to the bare kernel as xi -> 0 and vanishes far beyond 1/xi."""
    e = jnp.array([0.0, 0.6, 0.8])
    bare = tensors.far_field_velocity(POINTS, e, -1.125, -0.375)
    np.testing.assert_allclose(tensors.real_space_ee(POINTS, e, 1e-7, -1.125, -0.375), bare, rtol=1e-10)
    far = tensors.real_space_ee(POINTS * 50, e, 1.0, -1.125, -0.375)
    assert float(jnp.max(jnp.abs(far))) < 1e-100  # exp(-(xi r)^2) with xi r > 50


def test_kernel_coefficients():
    assert tensors.kernel_coefficients(True, True) == (-9 / 8, -11 / 24 + 1 / 12)
    assert tensors.kernel_coefficients(True, False) == (0.0, 1 / 12)
    assert tensors.kernel_coefficients(False, False) == (0.0, 0.0)


def test_erfc_and_gaussian_against_scipy_in_both_precisions():
    """tensors.erfc_and_gaussian against scipy's erfc and NumPy's exp on x in [0, 12] (both sides of
    the rational branches' seam at 1, and beyond 8 where erfc < 1.2e-29 underflows into nothing the
    kernel can see). Bounds: Cody's approximations are good to ~1e-16, measured 5.4e-16 in float64
    (jax.scipy's own erfc: 2.1e-15), 8.5e-7 in float32 while erfc > 1e-8 (jax.scipy's: 6.8e-7);
    each bound leaves 2-4x for another libm's exp."""
    from scipy.special import erfc

    x = np.linspace(0.0, 12.0, 120_001)
    value, gaussian = (np.asarray(a) for a in tensors.erfc_and_gaussian(jnp.asarray(x)))
    reference = erfc(x)
    kept = x < 8.0
    assert np.max(np.abs(value[kept] - reference[kept]) / reference[kept]) < 2e-15
    assert np.max(np.abs(value[~kept] - reference[~kept])) < 1e-40
    np.testing.assert_allclose(gaussian, np.exp(-x * x), rtol=1e-15, atol=0)
    # the branch below 1 runs only for arrays that reach below 1: without (x >= 1 only), and with one
    # such x among many above, the same values
    above = (x >= 1.0) & kept
    np.testing.assert_array_equal(np.asarray(tensors.erfc_and_gaussian(jnp.asarray(x[above]))[0]), value[above])
    one_below = np.r_[x[above][:500], 0.25, x[above][500:1000]]
    np.testing.assert_array_equal(np.asarray(tensors.erfc_and_gaussian(jnp.asarray(one_below))[0]),
                                  np.r_[value[above][:500], value[x == 0.25], value[above][500:1000]])
    single = jnp.asarray(x[x < 3.9], jnp.float32)
    value32 = np.asarray(tensors.erfc_and_gaussian(single)[0], np.float64)
    reference32 = erfc(np.asarray(single, np.float64))
    assert tensors.erfc_and_gaussian(single)[0].dtype == jnp.float32
    assert np.max(np.abs(value32 - reference32) / reference32) < 3e-6


def test_erfc_and_gaussian_derivatives_are_exact():
    """Its derivatives are the analytic -2 exp(-x^2)/sqrt(pi) and -2x exp(-x^2), forward and reverse
    (the custom rule; differentiating the rational function itself would be off by 2e-15), and the
    second derivative matches finite differences of the first (check_grads, order 2)."""
    from jax.test_util import check_grads

    x = jnp.linspace(0.05, 7.0, 300)
    d_value = jax.vmap(jax.grad(lambda t: tensors.erfc_and_gaussian(t)[0]))(x)
    d_gaussian = jax.vmap(jax.grad(lambda t: tensors.erfc_and_gaussian(t)[1]))(x)
    exact = np.exp(-np.asarray(x) ** 2)
    np.testing.assert_allclose(d_value, -2.0 / np.sqrt(np.pi) * exact, rtol=1e-15, atol=0)
    np.testing.assert_allclose(d_gaussian, -2.0 * np.asarray(x) * exact, rtol=1e-15, atol=0)
    check_grads(lambda t: tensors.erfc_and_gaussian(t)[0], (x,), order=2, modes=("fwd", "rev"))
