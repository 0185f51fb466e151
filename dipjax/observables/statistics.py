"""Statistics of time series: integrated autocorrelation times (Sokal's automatic window), the
standard error of a time average with a stated reliability, block averaging (batch and
streaming), and the combination of independent replicas.

Every estimate says whether the data support it. `mean_error` follows emcee's
`autocorr.integrated_time` (Sokal 1997; Goodman & Weare 2010): tau = 1 + 2 sum_{k=1}^{M} rho(k)
with the smallest window M >= c tau(M) (c = SOKAL_C), and it calls the estimate converged only if
such a window exists, the series is at least MIN_TAUS = 50 tau long, and blocked estimates at the
largest block sizes (Flyvbjerg-Petersen) plateau at tau instead of growing past it (correlation
beyond the window). If not, the error is a lower bound and `samples_needed` says how long the
observed correlation asks for. No single-series test sees all long memory (fractional Gaussian
noise with Hurst exponent near 1 passes); replicas (combine_replicas' chi2) are the stronger check.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dipjax.observables._common import Accumulator

#: Sokal's window constant: the autocorrelation is summed up to the first lag M >= SOKAL_C tau(M).
SOKAL_C = 5.0
#: A series shorter than MIN_TAUS integrated autocorrelation times gives no trustworthy error
#: (emcee's default tol: the relative error of tau is then ~ sqrt(2 (2M + 1) / n) <~ 0.45).
MIN_TAUS = 50.0
#: Block counts at which the window estimate is checked for a plateau (see _block_plateau).
PLATEAU_BLOCKS = (32, 64, 128)
#: Fewest replicas whose spread alone gives the error of their mean (R - 1 = 3 degrees of
#: freedom: the error's own relative error ~ 1/sqrt(2 (R - 1)) = 41%); fewer use the larger of
#: the spread and the pooled single-run errors.
MIN_REPLICAS_SPREAD = 4


class SeriesEstimate(NamedTuple):
    """Time average with an error that states its reliability; every field has one sample's shape.

    mean; error: standard error of the mean, sqrt(var tau / n) (a lower bound where not converged);
    tau: integrated autocorrelation time in samples (1 + 2 sum rho; >= 1, see mean_error);
    converged: Sokal's window was found, n >= MIN_TAUS tau and the block plateau test passed;
    samples_needed: MIN_TAUS tau, the run length (samples) the observed correlation asks for;
    n: samples used.
    """
    mean: jax.Array
    error: jax.Array
    tau: jax.Array
    converged: jax.Array
    samples_needed: jax.Array
    n: int


def _autocorr_normalized(x):
    """rho(k) for k = 0..T-1 of each column of x (T, K), by FFT (the biased estimator emcee uses)."""
    t = x.shape[0]
    xc = x - jnp.mean(x, axis=0)
    size = 1 << int(math.ceil(math.log2(2 * t)))
    f = jnp.fft.rfft(xc, n=size, axis=0)
    acf = jnp.fft.irfft(f * jnp.conj(f), n=size, axis=0)[:t]
    varies = jnp.max(x, axis=0) > jnp.min(x, axis=0)               # exact: the mean's round-off is not variation
    var0 = acf[0]
    return acf / jnp.where(varies & (var0 > 0), var0, 1.0), varies & (var0 > 0)


@functools.partial(jax.jit, static_argnames=("c", "min_taus"))
def _mean_error_core(x, c, min_taus):
    t = x.shape[0]
    rho, varies = _autocorr_normalized(x)
    taus = 2.0 * jnp.cumsum(rho, axis=0) - 1.0
    short = jnp.arange(t, dtype=x.dtype)[:, None] < c * taus        # window still too short at lag M
    found = ~jnp.all(short, axis=0)
    window = jnp.where(found, jnp.argmin(short, axis=0), t - 1)
    tau = jnp.take_along_axis(taus, window[None], axis=0)[0]
    # anticorrelated series (tau < 1) are given the white-noise error: never claim better than that
    tau = jnp.where(varies, jnp.maximum(tau, 1.0), 1.0)
    var = jnp.var(x, axis=0, ddof=1)
    error = jnp.where(varies, jnp.sqrt(var * tau / t), 0.0)
    plateau = _block_plateau(x, tau, jnp.where(varies, var, 1.0))
    converged = (found & (t >= min_taus * tau) & plateau) | ~varies
    return jnp.mean(x, axis=0), error, tau, converged, jnp.ceil(min_taus * tau)


def _block_plateau(x, tau, var):
    """Flyvbjerg-Petersen check of the window estimate: at the largest block sizes b that leave M =
    PLATEAU_BLOCKS blocks, the blocked tau_b = b var(block means) / var must not exceed tau by more
    than 3 of its standard errors, sqrt(2 / (M - 1)) relative. Correlation beyond Sokal's window
    (long memory) makes tau_b keep growing with b; short memory makes it plateau at tau."""
    t = x.shape[0]
    ok = jnp.ones(x.shape[1:], bool)
    for m in PLATEAU_BLOCKS:
        if t < 2 * m:
            continue
        b = 1 << int(math.floor(math.log2(t / m)))
        blocks = t // b
        means = x[: blocks * b].reshape((blocks, b) + x.shape[1:]).mean(axis=1)
        tau_b = b * jnp.var(means, axis=0, ddof=1) / var
        ok = ok & (tau_b <= tau * (1.0 + 3.0 * math.sqrt(2.0 / (blocks - 1))))
    return ok


def autocorrelation(series):
    """Normalised autocorrelation rho(k), k = 0..T-1, of a series (T, ...) along axis 0 -> (T, ...)."""
    x = _as_series(series)
    rho, _ = _autocorr_normalized(x.reshape(x.shape[0], -1))
    return rho.reshape(x.shape)


def mean_error(series, *, c=SOKAL_C, min_taus=MIN_TAUS) -> SeriesEstimate:
    """Mean of a time series (T, ...) along axis 0 and its standard error from the integrated
    autocorrelation time (Sokal's automatic window, as emcee.autocorr.integrated_time), per element.

    tau = 1 + 2 sum_{k=1}^{M} rho(k) with M the first lag where M >= c tau(M); converged when such
    an M exists, T >= min_taus tau, and the blocked tau at the largest block sizes does not exceed
    tau beyond its noise (_block_plateau). tau is floored at 1 (anticorrelation is not credited);
    a constant series has error 0 and is converged. See SeriesEstimate.
    """
    x = _as_series(series)
    if float(c) <= 0 or float(min_taus) <= 0:
        raise ValueError(f"c and min_taus must be positive, got c={c}, min_taus={min_taus}")
    shape = x.shape[1:]
    m, e, tau, conv, need = _mean_error_core(x.reshape(x.shape[0], -1), float(c), float(min_taus))
    r = lambda a: a.reshape(shape)  # noqa: E731
    return SeriesEstimate(r(m), r(e), r(tau), r(conv), r(need), int(x.shape[0]))


def _as_series(series):
    x = jnp.asarray(series)
    if x.ndim < 1 or x.shape[0] < 2:
        raise ValueError(f"series must have shape (T, ...) with T >= 2 samples, got {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


class ReplicaEstimate(NamedTuple):
    """Mean of R independent replicas and its error; each field has one sample's shape.

    mean: the replicas' mean; error: the error used (see `source`); spread_error: std (ddof 1) of
    the replica means / sqrt(R); single_error: sqrt(sum e_i^2) / R from the single-run errors;
    chi2: sum (m_i - mean)^2 / e_i^2 / (R - 1), about 1 when the single-run errors are honest, well
    above 1 when they are too small; source: "replica spread" or "max(replica spread, single-run)";
    replicas: R.
    """
    mean: np.ndarray
    error: np.ndarray
    spread_error: np.ndarray
    single_error: np.ndarray
    chi2: np.ndarray
    source: str
    replicas: int


def combine_replicas(means, errors) -> ReplicaEstimate:
    """Combine the time averages of R >= 2 independent runs of one scene.

    means, errors (R, ...): each run's mean and single-run standard error. The error comes from the
    spread between replicas when R >= MIN_REPLICAS_SPREAD, else the larger of the spread and the
    pooled single-run error (the spread of 2-3 numbers is too noisy to stand alone).
    """
    m = np.asarray(means, float)
    e = np.asarray(errors, float)
    if m.ndim < 1 or m.shape[0] < 2 or e.shape != m.shape:
        raise ValueError(f"means and errors must have one shape (R, ...) with R >= 2 replicas, got "
                         f"{m.shape} and {e.shape}")
    r = m.shape[0]
    mean = m.mean(axis=0)
    spread = m.std(axis=0, ddof=1) / math.sqrt(r)
    single = np.sqrt(np.sum(e**2, axis=0)) / r
    with np.errstate(divide="ignore", invalid="ignore"):
        chi2 = np.sum((m - mean) ** 2 / e**2, axis=0) / (r - 1)
    if r >= MIN_REPLICAS_SPREAD:
        return ReplicaEstimate(mean, spread, spread, single, chi2, "replica spread", r)
    return ReplicaEstimate(mean, np.maximum(spread, single), spread, single, chi2,
                           "max(replica spread, single-run)", r)


# ----------------------------------------------------------------------------------------------
# block averaging (Flyvbjerg-Petersen), batch and streaming
# ----------------------------------------------------------------------------------------------
#: Block size must reach this many integrated autocorrelation times: the blocked variance of the
#: mean is then biased low by about tau / b <~ 1/8 (exact for an exponential correlation).
BLOCK_TAU_FACTOR = 8.0
#: Fewest blocks an error estimate may rest on (its own relative error is ~ 1/sqrt(2 M) = 18%).
MIN_BLOCKS = 16
#: Levels of the streaming blocker: block sizes 1, 2, 4, ... 2^(LEVELS-1).
LEVELS = 40


class BlockEstimate(NamedTuple):
    """Time average with its block-averaging error; every field has the shape of one sample.

    mean; error (standard error of the mean); block_size (samples per block used); tau (integrated
    autocorrelation time in samples, var(mean) = 2 tau var / n); converged (the block size reached
    BLOCK_TAU_FACTOR tau with at least MIN_BLOCKS blocks; if False the error is a lower bound).
    """
    mean: jax.Array
    error: jax.Array
    block_size: jax.Array
    tau: jax.Array
    converged: jax.Array


class BlockState(NamedTuple):
    """Streaming blocker state for samples of one shape; level l has blocks of 2^l samples.

    partial_sum (L, *shape), partial_count (L,), nblocks (L,), block_mean / block_m2 (L, *shape)
    (Welford running mean and sum of squared deviations of the completed block means), total
    (shape), count (). Memory O(L * shape), independent of the number of samples.
    """
    partial_sum: jax.Array
    partial_count: jax.Array
    nblocks: jax.Array
    block_mean: jax.Array
    block_m2: jax.Array
    total: jax.Array
    count: jax.Array


def _block_init(shape, dtype, levels) -> BlockState:
    z = jnp.zeros((levels,) + shape, dtype)
    zi = jnp.zeros((levels,), jnp.int64 if jax.config.jax_enable_x64 else jnp.int32)
    return BlockState(z, zi, zi, z, z, jnp.zeros(shape, dtype), jnp.zeros((), zi.dtype))


@jax.jit
def _block_update_core(state: BlockState, x):
    levels = state.partial_count.shape[0]
    size = 2 ** jnp.arange(levels, dtype=state.partial_count.dtype)
    ext = (slice(None),) + (None,) * x.ndim
    psum = state.partial_sum + x[None]
    pcnt = state.partial_count + 1
    done = pcnt == size
    bmean = psum / size[ext].astype(x.dtype)
    nb = state.nblocks + done
    delta = bmean - state.block_mean
    new_mean = state.block_mean + delta / jnp.maximum(nb, 1)[ext].astype(x.dtype)
    new_m2 = state.block_m2 + delta * (bmean - new_mean)
    d = done[ext]
    return BlockState(jnp.where(d, 0.0, psum), jnp.where(done, 0, pcnt), nb,
                      jnp.where(d, new_mean, state.block_mean), jnp.where(d, new_m2, state.block_m2),
                      state.total + x, state.count + 1)


def _block_select(mean, nblocks, var_blocks, size, tau_factor, min_blocks):
    """Pick per element the smallest level whose block size >= tau_factor * tau(level)."""
    ext = (slice(None),) + (None,) * mean.ndim
    var0 = var_blocks[0]
    err2 = var_blocks / jnp.maximum(nblocks, 1)[ext]
    safe0 = jnp.where(var0 > 0, var0, 1.0)
    tau_l = 0.5 * size[ext] * var_blocks / safe0
    enough = (nblocks >= min_blocks)[ext]
    ok = enough & (size[ext] >= tau_factor * tau_l)
    any_ok = jnp.any(ok, axis=0)
    last = jnp.max(jnp.where(nblocks >= min_blocks, jnp.arange(size.shape[0]), 0))
    lvl = jnp.where(any_ok, jnp.argmax(ok, axis=0), last)
    pick = lambda a: jnp.take_along_axis(a, lvl[None], axis=0)[0]   # noqa: E731
    err = jnp.sqrt(pick(err2))
    tau = pick(tau_l)
    const = var0 == 0
    return BlockEstimate(mean, jnp.where(const, 0.0, err), pick(jnp.broadcast_to(size[ext], err2.shape)),
                         jnp.where(const, 0.0, tau), any_ok | const)


def block_accumulator(shape=(), dtype=None, *, levels=LEVELS, tau_factor=BLOCK_TAU_FACTOR,
                      min_blocks=MIN_BLOCKS) -> Accumulator:
    """Streaming block average of samples of one shape (e.g. () for Pi, (3, 3) for Sigma).

    init() -> BlockState (memory O(levels * shape), independent of the number of samples);
    update(state, x) adds one sample of that shape; finalize(state) -> BlockEstimate, the same
    rule as block_analysis (blocks of 2^l samples for l < levels).
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    shape = tuple(int(s) for s in shape)
    levels, tau_factor, min_blocks = int(levels), float(tau_factor), int(min_blocks)
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")

    def update(state: BlockState, x) -> BlockState:
        x = jnp.asarray(x, dtype)
        if x.shape != shape:
            raise ValueError(f"sample shape {x.shape} differs from the blocker's {shape}")
        return _block_update_core(state, x)

    return Accumulator(lambda: _block_init(shape, dtype, levels), update,
                       lambda state: _block_finalize_core(state, tau_factor, min_blocks))


@functools.partial(jax.jit, static_argnames=("tau_factor", "min_blocks"))
def _block_finalize_core(state, tau_factor, min_blocks):
    dt = state.total.dtype
    nb = state.nblocks
    ext = (slice(None),) + (None,) * state.total.ndim
    var = state.block_m2 / jnp.maximum(nb - 1, 1)[ext].astype(dt)
    var = jnp.where((nb >= 2)[ext], var, 0.0)
    size = (2 ** jnp.arange(nb.shape[0])).astype(dt)
    mean = state.total / jnp.maximum(state.count, 1).astype(dt)
    return _block_select(mean, nb.astype(dt), var, size, tau_factor, min_blocks)


def block_analysis(series, *, tau_factor=BLOCK_TAU_FACTOR, min_blocks=MIN_BLOCKS) -> BlockEstimate:
    """Block-averaged mean and error of a time series (T, ...) along axis 0 (Flyvbjerg-Petersen).

    Blocks of 2^l samples; tau(l) = b var(block means) / (2 var(samples)) is the integrated
    autocorrelation time the blocks see; the block size used is the smallest b = 2^l with
    b >= tau_factor * tau(l) and at least min_blocks blocks, chosen per element. The error is
    sqrt(var(block means) / M). Same result as the streaming block_accumulator.
    """
    x = jnp.asarray(series)
    if x.ndim < 1 or x.shape[0] < 2:
        raise ValueError(f"series must have shape (T, ...) with T >= 2, got {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return _block_analysis_core(x, float(tau_factor), int(min_blocks))


@functools.partial(jax.jit, static_argnames=("tau_factor", "min_blocks"))
def _block_analysis_core(x, tau_factor, min_blocks):
    t = x.shape[0]
    levels = max(1, int(math.floor(math.log2(t))) + 1)
    nbs, vars_ = [], []
    for lvl in range(levels):
        b = 2**lvl
        m = t // b
        means = x[: m * b].reshape((m, b) + x.shape[1:]).mean(axis=1)
        v = jnp.var(means, axis=0, ddof=1) if m >= 2 else jnp.zeros(x.shape[1:], x.dtype)
        nbs.append(m)
        vars_.append(v)
    size = (2 ** jnp.arange(levels)).astype(x.dtype)
    return _block_select(jnp.mean(x, axis=0), jnp.asarray(nbs, x.dtype), jnp.stack(vars_), size,
                         tau_factor, min_blocks)


def block_average(series, **kwargs):
    """(mean, error) of a time series (T, ...) by block averaging; see block_analysis for the rule."""
    est = block_analysis(series, **kwargs)
    return est.mean, est.error

