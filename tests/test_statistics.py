"""observables.statistics: integrated autocorrelation times and the reliability of an error bar.

Reference: emcee's definition (autocorr.integrated_time): rho from the FFT of the mean-subtracted
series, tau(M) = 2 cumsum(rho)[M] - 1, window = first M with M >= c tau(M)."""
import jax
import numpy as np
import pytest
from scipy.signal import lfilter

from dipjax import observables as ob


def ar1(rng, n, rho, count):
    """count stationary unit-variance AR(1) series of length n, (n, count)."""
    e = rng.normal(size=(n + 2000, count)) * np.sqrt(1 - rho**2)
    return lfilter([1], [1, -rho], e, axis=0)[2000:]


def fgn(rng, n, hurst, count):
    """Fractional Gaussian noise (exact, circulant embedding), rho(k) ~ H(2H-1) k^(2H-2): long memory."""
    k = np.arange(n + 1)
    g = 0.5 * ((k + 1.0) ** (2 * hurst) - 2 * k ** (2 * hurst) + np.abs(k - 1.0) ** (2 * hurst))
    c = np.concatenate([g, g[-2:0:-1]])
    lam = np.fft.fft(c).real
    z = rng.normal(size=(count, len(c))) + 1j * rng.normal(size=(count, len(c)))
    return np.fft.fft(np.sqrt(np.maximum(lam, 0) / len(c)) * z, axis=1).real[:, :n].T


def emcee_tau(x, c=5.0):
    """emcee's integrated_time for one 1-D series, written out with a direct O(T^2) autocorrelation."""
    x = x - x.mean()
    t = len(x)
    acf = np.array([np.dot(x[: t - k], x[k:]) for k in range(t)])
    taus = 2 * np.cumsum(acf / acf[0]) - 1
    for m in range(t):
        if m >= c * taus[m]:
            return taus[m], True
    return taus[-1], False


def test_tau_matches_emcee_definition():
    rng = np.random.default_rng(0)
    x = ar1(rng, 3000, 0.8, 3)
    est = ob.mean_error(x)
    for j in range(3):
        tau, found = emcee_tau(x[:, j])
        assert found
        # same arithmetic up to FFT round-off
        np.testing.assert_allclose(float(est.tau[j]), tau, rtol=1e-10)
        np.testing.assert_allclose(float(est.error[j]), np.sqrt(np.var(x[:, j], ddof=1) * tau / 3000), rtol=1e-10)


def test_ar1_error_is_the_exact_error_of_the_mean():
    rng = np.random.default_rng(1)
    n, rho, count = 1 << 14, 0.9, 64
    x = ar1(rng, n, rho, count)
    k = np.arange(1, n)
    var_mean = (n + 2 * np.sum((n - k) * rho**k)) / n**2          # exact, unit-variance AR(1)
    est = ob.mean_error(x)
    assert np.all(est.converged) and est.n == n                    # n / tau = 862 >> MIN_TAUS
    # tau = (1 + rho) / (1 - rho) = 19; Sokal's window M ~ 5 tau truncates exp(-M / 9.5) ~ 5e-5 of it
    assert np.all(np.abs(np.asarray(est.tau) / 19.0 - 1) < 0.5)
    # each error's relative noise is sqrt(2 (2M + 1) / n) / 2 ~ 8%: 0.65..1.35 is > 4 sigma
    ratio = np.asarray(est.error) / np.sqrt(var_mean)
    assert np.all((ratio > 0.65) & (ratio < 1.35))
    # averaged over 64 series the noise is 2% (on error^2: 4%): within 10% of exact
    assert abs(np.mean(ratio**2) - 1) < 0.1
    # and the 1-sigma intervals cover the true mean 0 in 68 +- 6% (binomial) of series
    cover = np.mean(np.abs(np.asarray(est.mean)) < np.asarray(est.error))
    assert 0.5 < cover < 0.86
    # the naive error of uncorrelated samples would be sqrt(19) ~ 4.4 times too small
    assert np.all(np.asarray(est.error) > 3 * np.std(x, axis=0) / np.sqrt(n))


def test_long_memory_is_flagged_unconverged():
    rng = np.random.default_rng(2)
    # a random walk (infinite memory): its tau keeps growing with the window, never converged
    walk = np.cumsum(rng.normal(size=(1 << 14, 8)), axis=0)
    est = ob.mean_error(walk)
    assert not np.any(est.converged)
    assert np.all(np.asarray(est.samples_needed) > walk.shape[0])   # asks for a longer run
    # fractional Gaussian noise, H = 0.75 (rho ~ k^-0.5, tau infinite): Sokal's window is found and
    # n > 50 tau, but blocked estimates keep growing past tau: the plateau test flags most series
    # (measured 70% of 128 at this length; none of 256 AR(1) series was flagged)
    x = fgn(rng, 1 << 14, 0.75, 32)
    est = ob.mean_error(x)
    assert np.mean(est.converged) < 0.5
    # for AR(1) of the same length the same test passes
    assert np.all(ob.mean_error(ar1(rng, 1 << 14, 0.98, 32)).converged)


def test_short_and_constant_series():
    rng = np.random.default_rng(3)
    white = rng.normal(size=(30, 2))
    est = ob.mean_error(white)
    # 30 samples < MIN_TAUS * tau (tau >= 1): the error is reported but flagged as a lower bound
    assert not np.any(est.converged) and np.all(np.asarray(est.samples_needed) >= 50)
    const = ob.mean_error(np.ones((100, 3, 3)))
    assert const.error.shape == (3, 3) and np.all(const.error == 0) and np.all(const.converged)
    with pytest.raises(ValueError, match="T >= 2"):
        ob.mean_error(np.ones(1))
    # autocorrelation: rho(0) = 1, and the same shape as the series
    rho = ob.autocorrelation(white)
    assert rho.shape == white.shape and np.allclose(rho[0], 1.0)


def test_mean_error_jits():
    rng = np.random.default_rng(4)
    x = ar1(rng, 500, 0.5, 2)
    a = ob.mean_error(x)
    b = jax.jit(lambda s: ob.mean_error(s).error)(x)
    np.testing.assert_allclose(a.error, b, rtol=1e-12)


def test_combine_replicas():
    rng = np.random.default_rng(5)
    r, sigma = 40, 0.1
    means = rng.normal(size=(r, 4)) * sigma
    honest = ob.combine_replicas(means, np.full((r, 4), sigma))
    assert honest.source == "replica spread" and honest.replicas == r
    # chi2/dof with 39 dof: 1 +- 0.23; the spread error sigma / sqrt(40) within its 11% noise (x3)
    assert np.all(np.abs(honest.chi2 - 1) < 0.7)
    assert np.all(np.abs(honest.error / (sigma / np.sqrt(r)) - 1) < 0.35)
    np.testing.assert_allclose(honest.single_error, sigma / np.sqrt(r))
    # single-run errors 10x too small: chi2 ~ 100 says so, the spread error does not change
    small = ob.combine_replicas(means, np.full((r, 4), sigma / 10))
    assert np.all(small.chi2 > 30)
    np.testing.assert_allclose(small.error, honest.error)
    # two replicas: the spread alone (1 dof) is not trusted; the larger of it and the pooled error
    two = ob.combine_replicas(means[:2], np.full((2, 4), sigma))
    assert two.source.startswith("max") and np.all(two.error >= two.single_error)
    with pytest.raises(ValueError, match="R >= 2"):
        ob.combine_replicas(means[:1], means[:1])
