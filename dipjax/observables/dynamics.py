"""Dynamics (paper section III.A): mean-square displacement, velocity autocorrelation, the relaxation
time (first minimum of C_uu) and the crossover time (where the MSD's asymptotes meet), nearest-neighbour
distances and the mean gap, and a streaming correlator (correlator_accumulator).

Units: lengths in sphere radii a, times in eta / (eps E0^2), velocities in eps a E0^2 / eta.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dipjax.constants import CONTACT
from dipjax.observables._common import Accumulator, _check_box, _check_positions, _default_chunk, _scan_targets


def _check_frames(x, name):
    x = jnp.asarray(x)
    if x.ndim != 3 or x.shape[-1] != 3 or x.shape[0] < 2:
        raise ValueError(f"{name} must have shape (T, N, 3) with T >= 2, got {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _check_max_lag(max_lag, t):
    if max_lag is None:
        return t
    max_lag = int(max_lag)
    if not 1 <= max_lag <= t:
        raise ValueError(f"max_lag must lie in [1, T={t}], got {max_lag}")
    return max_lag


def _autocorr_sum(x):
    """sum_{t} x[t + m] x[t] for every lag m along axis 0, by FFT; x (T, ...) -> (T, ...)."""
    t = x.shape[0]
    size = 1 << int(math.ceil(math.log2(2 * t)))
    f = jnp.fft.rfft(x, n=size, axis=0)
    return jnp.fft.irfft(f * jnp.conj(f), n=size, axis=0)[:t]


@functools.partial(jax.jit, static_argnames=("max_lag",))
def _msd_core(x, max_lag):
    t = x.shape[0]
    d = x**2
    cum = jnp.concatenate([jnp.zeros((1,) + d.shape[1:], d.dtype), jnp.cumsum(d, axis=0)])
    m = jnp.arange(t)
    cnt = (t - m).astype(x.dtype)
    s1 = (cum[t - m] + (cum[t] - cum[m])) / cnt[:, None, None]
    s2 = _autocorr_sum(x) / cnt[:, None, None]
    return jnp.mean(s1 - 2.0 * s2, axis=1)[:max_lag]


def msd(unwrapped_positions_frames, dt_frame, *, max_lag=None):
    """Mean-square displacement per component, averaged over particles and all time origins.

    unwrapped_positions_frames (T, N, 3) in a (not wrapped into the box); dt_frame (time between
    frames, eta/(eps E0^2)). -> (t (L,), msd (L, 3)) with msd[:, 0/1/2] = <dx^2>, <dy^2>, <dz^2> in a^2
    and L = max_lag (default T). O(T log T) by FFT.
    """
    x = _check_frames(unwrapped_positions_frames, "unwrapped_positions_frames")
    max_lag = _check_max_lag(max_lag, x.shape[0])
    x = x - jnp.mean(x, axis=0)   # shift per particle: MSD is unchanged, round-off is smaller
    return jnp.arange(max_lag) * jnp.asarray(dt_frame, x.dtype), _msd_core(x, max_lag)


@functools.partial(jax.jit, static_argnames=("max_lag",))
def _vacf_core(u, max_lag):
    t = u.shape[0]
    cnt = (t - jnp.arange(t)).astype(u.dtype)
    c = jnp.mean(_autocorr_sum(u) / cnt[:, None, None], axis=1)[:max_lag]
    return c / c[0]


def velocity_autocorrelation(velocities_frames, dt_frame, *, max_lag=None):
    """Normalised velocity autocorrelation C_uu(t) = <u_i(t0 + t) u_i(t0)> / <u_i^2> per component i.

    velocities_frames (T, N, 3) in eps a E0^2/eta, averaged over particles and time origins (not
    centred: the suspension's mean velocity vanishes, the k = 0 mode being removed; subtract a mean
    first if yours does not). -> (t (L,), c (L, 3)), c[0] = 1.
    """
    u = _check_frames(velocities_frames, "velocities_frames")
    max_lag = _check_max_lag(max_lag, u.shape[0])
    return jnp.arange(max_lag) * jnp.asarray(dt_frame, u.dtype), _vacf_core(u, max_lag)


@functools.partial(jax.jit, static_argnames=("window",))
def _relaxation_core(t, c, nsigma, noise, window):
    n = c.shape[0]
    ker = jnp.ones(window, c.dtype)
    smooth = jnp.convolve(c, ker, mode="same") / jnp.convolve(jnp.ones_like(c), ker, mode="same")
    resid = c - smooth
    mad = 1.4826 * jnp.median(jnp.abs(resid - jnp.median(resid)))
    white = jnp.where(jnp.isnan(noise), mad * jnp.sqrt(window / max(window - 1, 1)), noise) / jnp.sqrt(window)
    tail = smooth[n - max(n // 4, 2):]
    sigma = jnp.maximum(white, jnp.std(tail))                  # noise of one smoothed value
    tol = nsigma * jnp.sqrt(2.0) * sigma                       # noise of a difference of two
    gmin = jnp.min(smooth)
    interior = (jnp.arange(n) > 0) & (jnp.arange(n) < n - 1)
    left = jnp.concatenate([smooth[:1], smooth[:-1]])
    right = jnp.concatenate([smooth[1:], smooth[-1:]])
    local = interior & (smooth <= left) & (smooth <= right)
    cand = local & (smooth <= gmin + tol)
    i = jnp.argmax(cand)
    found = jnp.any(cand) & (gmin < -tol)
    i = jnp.clip(i, 1, n - 2)
    # refine: least-squares parabola through the RAW points of the trough around i, i.e. the
    # contiguous run where the smoothed curve stays within depth of its value at i
    depth = jnp.maximum(2.0 * tol, 0.1 * jnp.abs(smooth[i]))
    idx = jnp.arange(n)
    above = smooth > smooth[i] + depth
    lo = jnp.max(jnp.where(above & (idx < i), idx, -1)) + 1
    hi = jnp.min(jnp.where(above & (idx > i), idx, n)) - 1
    lo, hi = jnp.minimum(lo, i - 1), jnp.maximum(hi, i + 1)
    w = ((idx >= lo) & (idx <= hi)).astype(c.dtype)
    x = t - t[i]
    scale = jnp.maximum(t[hi] - t[lo], jnp.finfo(c.dtype).tiny)
    xs = x / scale
    basis = jnp.stack([jnp.ones_like(xs), xs, xs**2], axis=1)
    coef = jnp.linalg.solve(basis.T @ (w[:, None] * basis), basis.T @ (w * c))
    vertex = jnp.where(coef[2] > 0, -coef[1] / (2.0 * jnp.where(coef[2] > 0, coef[2], 1.0)), 0.0) * scale
    t_min = jnp.clip(t[i] + vertex, t[lo], t[hi])
    return jnp.where(found, t_min, jnp.nan)


def relaxation_time(t, c, *, window=None, nsigma=3.0, noise=None):
    """Relaxation time: the time of the first global minimum of C_uu(t) (paper section III.A).

    Rule: (1) smooth c with a centred moving average of `window` points (default: odd, about
    len/50, at least 3). (2) Noise of one smoothed value, sigma = max(white, tail): white is the
    point noise (1.4826 MAD of c - smooth, or `noise` if given) / sqrt(window); tail is the standard
    deviation of the smoothed curve over its last quarter, where C_uu has decayed (this catches noise
    correlated between lags, which smoothing does not remove). (3) tol = nsigma sqrt(2) sigma, the
    noise of a difference of two smoothed values. (4) The answer is the FIRST local minimum of the
    smoothed curve whose value is within tol of its global minimum. (5) Its time is refined by a
    least-squares parabola through the raw points of that trough (the contiguous run where the
    smoothed curve stays within max(2 tol, 0.1 |C_min|) of the minimum). If the global minimum is
    not below -tol (a monotone decay: no undershoot that noise cannot explain) the answer is NaN.
    t (L,) uniformly spaced, c (L,) -> scalar (same units as t).
    """
    t = jnp.asarray(t, jnp.result_type(float))
    c = jnp.asarray(c, t.dtype)
    if t.ndim != 1 or c.shape != t.shape or t.shape[0] < 5:
        raise ValueError(f"t and c must be 1-D of the same length >= 5, got {t.shape} and {c.shape}")
    if window is None:
        window = max(3, (t.shape[0] // 50) | 1)
    window = int(window)
    if window < 1 or window % 2 == 0 or window > t.shape[0]:
        raise ValueError(f"window must be an odd int in [1, len(t)], got {window}")
    if float(nsigma) < 0:
        raise ValueError(f"nsigma must be >= 0, got {nsigma}")
    noise = jnp.nan if noise is None else noise
    return _relaxation_core(t, c, jnp.asarray(nsigma, c.dtype), jnp.asarray(noise, c.dtype),
                            window=window)


#: Lags of the diffusive fit of crossover_time, as fractions of the largest lag reached: long enough
#: to be diffusive, short enough that many time origins enter each lag.
CROSSOVER_FIT = (0.25, 0.5)
#: The fit must start at this many crossover times or later: for C_uu = exp(-t/tau) (t_c = 2 tau)
#: the MSD slope there is 1 - exp(-3) = 95% of its diffusive value and 99.75% at the window's end.
CROSSOVER_FIT_START = 1.5


def crossover_time(t, msd_component, mean_square_velocity, *, fit_window=None):
    """Crossover time t_c = 2 D / <u^2> of one component: where the ballistic asymptote <u^2> t^2 of
    the MSD meets its diffusive one 2 D t (the paper's "relaxation time (also known as crossover
    time)", section III.A). It equals twice the integral of the normalised C_uu: 2 tau for
    C_uu = exp(-t / tau).

    D is half the least-squares slope of the MSD over the lags of fit_window (t_lo, t_hi), in time
    units; by default lags CROSSOVER_FIT of the largest lag with a value, so the window grows with
    the run (an intercept absorbs the MSD's offset). A fixed window compares runs of different
    lengths and separates drift with the window from noise. NaN when the MSD there is not yet
    diffusive (the fit starts before CROSSOVER_FIT_START t_c: run longer, or keep more lags), when
    fewer than 3 reached lags lie in the window, or when D <= 0.
    t (L,) time; msd_component (L,) in a^2, NaN at lags not reached; mean_square_velocity scalar
    <u_i^2> (eps a E0^2 / eta)^2 -> scalar time (eta / (eps E0^2)).
    """
    t = jnp.asarray(t, jnp.result_type(float))
    m = jnp.asarray(msd_component, t.dtype)
    if t.ndim != 1 or m.shape != t.shape or t.shape[0] < 8:
        raise ValueError(f"t and msd_component must be 1-D of the same length >= 8, got {t.shape} and {m.shape}")
    if fit_window is None:
        window, relative = CROSSOVER_FIT, True
    else:
        window, relative = tuple(float(v) for v in fit_window), False
        if not (math.isfinite(window[0]) and math.isfinite(window[1]) and 0 <= window[0] < window[1]):
            raise ValueError(f"fit_window={tuple(fit_window)!r}: two times 0 <= t_lo < t_hi are required")
    return _crossover_core(t, m, jnp.asarray(mean_square_velocity, t.dtype), jnp.asarray(window, t.dtype),
                           relative=relative)


@functools.partial(jax.jit, static_argnames=("relative",))
def _crossover_core(t, m, u2, window, relative):
    """window (2,): fractions of the largest reached lag if `relative`, else times."""
    reached = jnp.isfinite(m)
    lo, hi = window[0], window[1]
    if relative:
        t_max = jnp.max(jnp.where(reached, t, -jnp.inf))
        lo, hi = lo * t_max, hi * t_max
    w = (reached & (t >= lo) & (t <= hi)).astype(t.dtype)
    count = jnp.sum(w)
    mean_t = jnp.sum(w * t) / jnp.maximum(count, 1.0)
    mean_m = jnp.sum(w * jnp.where(reached, m, 0.0)) / jnp.maximum(count, 1.0)
    dt, dm = t - mean_t, jnp.where(reached, m, 0.0) - mean_m
    slope = jnp.sum(w * dt * dm) / jnp.maximum(jnp.sum(w * dt * dt), jnp.finfo(t.dtype).tiny)
    t_c = slope / u2                                            # 2 D / <u^2>, with 2 D the slope
    ok = (count >= 3) & (slope > 0) & (u2 > 0) & (lo >= CROSSOVER_FIT_START * t_c)
    return jnp.where(ok, t_c, jnp.nan)


class CrossoverBlocks(NamedTuple):
    """crossover_time_blocks' result: value (3,) the mean over blocks, error (3,) their standard error
    (NaN with one block, or where any block is NaN), per_block (B, 3), fit_window (t_lo, t_hi)."""
    value: jax.Array
    error: jax.Array
    per_block: jax.Array
    fit_window: tuple


def crossover_time_blocks(unwrapped_positions_frames, velocities_frames, dt_frame, fit_window, *, blocks):
    """Crossover time (x, y, z) over a fixed fit_window (t_lo, t_hi) with an error bar: the frames are
    cut into `blocks` consecutive, disjoint stretches, each gives its own MSD, <u^2> and t_c, and
    the error is the standard error of the block values. Each block must hold lag t_hi; at least two
    times t_hi per block keeps half or more of its frames as time origins at every fitted lag, and
    blocks much longer than t_c are nearly independent.

    unwrapped_positions_frames, velocities_frames (T, N, 3); dt_frame the time between frames.
    A component with any NaN block (not diffusive in the window there) is NaN: averaging the other
    blocks would keep only the low values.
    """
    x = _check_frames(unwrapped_positions_frames, "unwrapped_positions_frames")
    u = _check_frames(velocities_frames, "velocities_frames")
    if u.shape != x.shape:
        raise ValueError(f"positions {x.shape} and velocities {u.shape} must have the same shape")
    if isinstance(blocks, bool) or not isinstance(blocks, int) or blocks < 1:
        raise ValueError(f"blocks={blocks!r}: a positive int is required")
    length = x.shape[0] // blocks
    lag_frames = math.ceil(float(fit_window[1]) / float(dt_frame))
    if length < lag_frames + 8:
        raise ValueError(f"{blocks} blocks of {length} frames cannot hold lag {fit_window[1]} "
                         f"({lag_frames} frames of {dt_frame}): use fewer blocks or a shorter window")
    per_block = []
    for b in range(blocks):
        xb, ub = x[b * length:(b + 1) * length], u[b * length:(b + 1) * length]
        t, m = msd(xb, dt_frame, max_lag=lag_frames + 1)
        u2 = jnp.mean(ub * ub, axis=(0, 1))
        per_block.append(jnp.stack([crossover_time(t, m[:, d], u2[d], fit_window=fit_window) for d in range(3)]))
    per_block = jnp.stack(per_block)
    value = jnp.mean(per_block, axis=0)
    error = jnp.std(per_block, axis=0, ddof=1) / math.sqrt(blocks) if blocks >= 2 else jnp.full(3, jnp.nan)
    return CrossoverBlocks(value, error, per_block, (float(fit_window[0]), float(fit_window[1])))


@functools.partial(jax.jit, static_argnames=("chunk",))
def _nearest_core(positions, box, chunk):
    def body(carry, R, valid, _):
        r2 = jnp.where(valid, R[0] * R[0] + R[1] * R[1] + R[2] * R[2], jnp.inf)
        return carry, jnp.sqrt(jnp.min(r2, axis=1))
    return _scan_targets(body, 0.0, positions, box, chunk)[1]


def nearest_neighbor_distance(positions, box, *, chunk=None):
    """min_b |R_ab| (minimum image) for each particle a; positions (N, 3), box (3,) -> (N,) in a."""
    positions = _check_positions(positions)
    box = _check_box(box, positions.dtype)
    return _nearest_core(positions, box, _default_chunk(positions.shape[0], chunk))


def mean_gap(positions, box, *, chunk=None):
    """Mean interparticle gap h = <min_b |R_ab|> - 2 (paper Fig. 4); positions (N, 3) -> scalar in a."""
    return jnp.mean(nearest_neighbor_distance(positions, box, chunk=chunk)) - CONTACT


class CorrelatorState(NamedTuple):
    """Streaming correlator over lags 0..W-1: buffer (W, N, 3) of the last W frames, head (index of
    the newest), seen (frames added), sums (W, 3), counts (W,). Memory O(W N)."""
    buffer: jax.Array
    head: jax.Array
    seen: jax.Array
    sums: jax.Array
    counts: jax.Array


CORRELATOR_KINDS = ("msd", "vacf")


def correlator_accumulator(kind, window, n, dt_frame, dtype=None) -> Accumulator:
    """Streaming time correlator over lags 0..window-1 of n particles (memory O(window n)).

    kind 'msd': frames are unwrapped positions (a), finalize gives the MSD per component (a^2);
    kind 'vacf': frames are velocities, finalize gives C_uu per component normalised to 1 at lag 0.
    dt_frame: time between frames (eta/(eps E0^2)). init() -> CorrelatorState; update(state, x (n, 3))
    adds one frame; finalize(state) -> (t (window,), values (window, 3)), NaN at lags not reached.
    """
    if kind not in CORRELATOR_KINDS:
        raise ValueError(f"kind={kind!r}: choose one of {CORRELATOR_KINDS}")
    window, n = int(window), int(n)
    if window < 2 or n < 1:
        raise ValueError(f"window must be >= 2 and n >= 1, got window={window}, n={n}")
    dt_frame = float(dt_frame)
    if not math.isfinite(dt_frame) or dt_frame <= 0:
        raise ValueError(f"dt_frame must be finite and positive, got {dt_frame}")
    dtype = jnp.result_type(float) if dtype is None else dtype

    def init() -> CorrelatorState:
        return CorrelatorState(jnp.zeros((window, n, 3), dtype), jnp.asarray(-1), jnp.asarray(0),
                               jnp.zeros((window, 3), dtype), jnp.zeros((window,), dtype))

    def update(state: CorrelatorState, x) -> CorrelatorState:
        x = jnp.asarray(x, dtype)
        if x.shape != (n, 3):
            raise ValueError(f"frame shape {x.shape} differs from the correlator's {(n, 3)}")
        return _correlator_update_core(state, x, kind)

    def finalize(state: CorrelatorState):
        cnt = state.counts[:, None]
        val = jnp.where(cnt > 0, state.sums / jnp.where(cnt > 0, cnt, 1.0), jnp.nan)
        if kind == "vacf":
            val = val / val[0]
        return jnp.arange(window) * jnp.asarray(dt_frame, dtype), val

    return Accumulator(init, update, finalize)


def correlator_lag_zero(state: CorrelatorState):
    """The unnormalised lag-0 value of a correlator per component, (3,): <u_i^2> for 'vacf' (the
    normalisation its finalize divides out), 0 for 'msd'; NaN before the first frame."""
    return jnp.where(state.counts[0] > 0, state.sums[0] / jnp.maximum(state.counts[0], 1), jnp.nan)


@functools.partial(jax.jit, static_argnames=("kind",))
def _correlator_update_core(state, x, kind):
    w = state.buffer.shape[0]
    head = (state.head + 1) % w
    buf = state.buffer.at[head].set(x)
    lags = jnp.arange(w)
    partners = buf[(head - lags) % w]                          # frame t - k for lag k
    valid = lags <= jnp.minimum(state.seen, w - 1)
    if kind == "msd":
        contrib = jnp.sum((x[None] - partners) ** 2, axis=1)
    else:
        contrib = jnp.sum(x[None] * partners, axis=1)
    contrib = jnp.where(valid[:, None], contrib, 0.0)
    return CorrelatorState(buf, head, state.seen + 1, state.sums + contrib,
                           state.counts + valid * x.shape[0])
