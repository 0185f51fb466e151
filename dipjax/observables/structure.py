"""Microstructure (paper section III.B): pair distributions g(sgn(x) r, z), g(r), g(r, theta), the
Shannon entropy of g (eq. 10), and a streaming pair histogram (histogram_accumulator).

Units: lengths in sphere radii a; g is dimensionless (1 for an ideal gas). Pairs are counted over
the minimum image in all three directions, each unordered pair once (its mirror image added by
symmetry), in chunks of pair offsets (memory O(chunk N)).
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dipjax.constants import CONTACT
from dipjax.observables._common import (Accumulator, _check_bins, _check_box, _check_positions, _check_r_max,
                                        PairPart, _pair_chunk, run_pair_parts)
from dipjax.observables.statistics import BlockState, _block_update_core, block_accumulator


class Histogram(NamedTuple):
    """Streaming pair histogram: counts (bins...) of ordered pairs summed over frames, the
    ideal-gas normaliser sum_frames N (N - 1) / V (1/a^3), the number of frames, and optionally
    (errors=True) a BlockState over the per-frame counts / (N (N - 1) / V) for error bars."""
    counts: jax.Array
    pair_density: jax.Array
    frames: jax.Array
    blocks: "BlockState | None" = None


class Distribution(NamedTuple):
    """g on a grid: g (bins...) (NaN where masked), valid (bins...) bool (False: excluded volume),
    edges: one bin-edge array per axis; error (bins...): block-averaged standard error of g over
    frames when it was tracked (errors=True), else None."""
    g: jax.Array
    valid: jax.Array
    edges: tuple
    error: "jax.Array | None" = None


GEOMETRIES = ("cylindrical", "radial", "angular")


def _edges(geometry, r_max, bins):
    if geometry == "cylindrical":
        return (np.linspace(-r_max, r_max, bins[0] + 1), np.linspace(-r_max, r_max, bins[1] + 1))
    if geometry == "radial":
        return (np.linspace(0.0, r_max, bins[0] + 1),)
    return (np.linspace(0.0, r_max, bins[0] + 1), np.linspace(0.0, np.pi, bins[1] + 1))


def _bin_volumes_and_valid(geometry, edges, exclusion):
    """Volume of every bin (a^3) and whether the bin lies partly outside the excluded sphere."""
    if geometry == "cylindrical":
        s, z = edges
        f = np.sign(s) * s**2
        vol = 0.5 * np.pi * np.diff(f)[:, None] * np.diff(z)[None, :]       # half annuli
        s_far = np.maximum(np.abs(s[:-1]), np.abs(s[1:]))
        z_far = np.maximum(np.abs(z[:-1]), np.abs(z[1:]))
        far = np.sqrt(s_far[:, None] ** 2 + z_far[None, :] ** 2)
    elif geometry == "radial":
        r, = edges
        vol = 4.0 / 3.0 * np.pi * np.diff(r**3)
        far = r[1:]
    else:
        r, th = edges
        vol = 2.0 / 3.0 * np.pi * np.diff(r**3)[:, None] * (-np.diff(np.cos(th)))[None, :]
        far = np.broadcast_to(r[1:, None], vol.shape)
    return vol, far > exclusion


def _bin_index(geometry, R, r_max, bins):
    """Flat bin index of each separation R = (Rx, Ry, Rz); out-of-range pairs map to prod(bins)."""
    total = int(np.prod(bins))
    x, y, z = R
    if geometry == "cylindrical":
        rho = jnp.sqrt(x * x + y * y)
        s = jnp.where(x < 0, -rho, rho)
        i = jnp.floor((s + r_max) / (2 * r_max) * bins[0]).astype(jnp.int32)
        k = jnp.floor((z + r_max) / (2 * r_max) * bins[1]).astype(jnp.int32)
        inside = (i >= 0) & (i < bins[0]) & (k >= 0) & (k < bins[1])
        flat = i * bins[1] + k
    else:
        r = jnp.sqrt(x * x + y * y + z * z)
        i = jnp.floor(r / r_max * bins[0]).astype(jnp.int32)
        inside = i < bins[0]
        flat = i
        if geometry == "angular":
            cos = jnp.clip(z / jnp.where(r > 0, r, 1.0), -1.0, 1.0)
            k = jnp.clip(jnp.floor(jnp.arccos(cos) / jnp.pi * bins[1]).astype(jnp.int32), 0, bins[1] - 1)
            flat = i * bins[1] + k
    return jnp.where(inside, flat, total)


#: Blocking levels of a histogram's error tracker (block sizes up to 2^23 frames).
HISTOGRAM_LEVELS = 24


#: Most bins a histogram may have in all (memory (1 + 3 HISTOGRAM_LEVELS with errors) 8 bytes each).
MAX_HISTOGRAM_BINS = 1 << 20


def histogram_accumulator(geometry="cylindrical", bins=(40, 40), r_max=None, *, exclusion=CONTACT, errors=False,
                          dtype=None, chunk=None) -> Accumulator:
    """Streaming pair histogram g for `geometry` in GEOMETRIES, averaged over frames.

    bins: (n_s, n_z) cylindrical, n_r radial, (n_r, n_theta) angular, at most MAX_HISTOGRAM_BINS in
    all; r_max (a): the grid's range (cylindrical: s and z in [-r_max, r_max]; radial/angular:
    r < r_max), <= min(box)/2 of every frame's box; exclusion: bins entirely inside |R| < exclusion
    are masked. errors=True also block-averages the per-frame histogram (memory 3 HISTOGRAM_LEVELS
    bins numbers, independent of the number of frames), so that finalize gives g's error bars.

    init() -> Histogram; update(state, positions (N, 3), box (3,)) adds one frame's ordered pairs
    (every a != b, minimum image); finalize(state) -> Distribution, with g = counts / (sum_frames
    N (N-1) / V * bin volume), 1 for an ideal gas. Bins straddling contact keep their full volume in
    the normaliser (no counts are discarded). Distribution.error is the block-averaged standard
    error of g (frames are correlated in time; see block_analysis for the block-size rule).
    """
    if geometry not in GEOMETRIES:
        raise ValueError(f"geometry={geometry!r}: choose one of {GEOMETRIES}")
    bins = _check_bins(bins, 1 if geometry == "radial" else 2)
    if math.prod(bins) > MAX_HISTOGRAM_BINS:
        raise ValueError(f"bins={bins} gives {math.prod(bins)} bins: at most {MAX_HISTOGRAM_BINS} are allowed")
    if r_max is None:
        raise ValueError("r_max is required")
    r_max = _check_r_max(r_max, None)
    exclusion = float(exclusion)
    dtype = jnp.result_type(float) if dtype is None else dtype
    edges = _edges(geometry, r_max, bins)
    vol_np, valid_np = _bin_volumes_and_valid(geometry, edges, exclusion)
    blocker = block_accumulator(bins, dtype, levels=HISTOGRAM_LEVELS) if errors else None

    def init() -> Histogram:
        return Histogram(jnp.zeros(bins, dtype), jnp.zeros((), dtype), jnp.zeros((), jnp.int32),
                         blocker.init() if errors else None)

    def update(state: Histogram, positions, box) -> Histogram:
        positions = _check_positions(positions)
        box = _check_box(box, positions.dtype)
        _check_r_max(r_max, box)
        return _histogram_update_core(state, positions, box, geometry=geometry, r_max=r_max,
                                      chunk=_pair_chunk(positions.shape[0], chunk))

    def finalize(state: Histogram) -> Distribution:
        vol = jnp.asarray(vol_np, state.counts.dtype)
        norm = state.pair_density * vol
        g = state.counts / jnp.where(norm > 0, norm, jnp.nan)
        valid = jnp.asarray(valid_np)
        error = None
        if state.blocks is not None:
            error = jnp.where(valid, blocker.finalize(state.blocks).error / vol, jnp.nan)
        return Distribution(jnp.where(valid, g, jnp.nan), valid, tuple(jnp.asarray(x) for x in edges), error)

    return Accumulator(init, update, finalize)


def histogram_pair_part(geometry, r_max, bins, dtype) -> PairPart:
    """The pair histogram of one frame over unordered pairs as a PairPart (for one fused pair pass);
    its finish gives the ordered-pair counts (bins...)."""
    total = int(np.prod(bins))

    def body(hist, R, weight):
        flat = jnp.where(weight > 0, _bin_index(geometry, R, r_max, bins), total)
        return hist.at[flat.reshape(-1)].add(weight.reshape(-1))

    def finish(hist):
        # Unordered pairs only: (b, a) has R -> -R, i.e. (s, z) -> (-s, -z) cylindrical and theta ->
        # pi - theta angular, and the grids are symmetric under it, so the mirrored histogram adds it.
        half = hist[:total].reshape(bins)
        return half + (half if geometry == "radial" else half[::-1, ::-1] if geometry == "cylindrical"
                       else half[:, ::-1])

    return PairPart(jnp.zeros(total + 1, dtype), body, finish)


def add_frame_counts(state: Histogram, frame, n, box) -> Histogram:
    """state with one frame's ordered-pair counts (histogram_pair_part's finish) of n particles added."""
    density = n * (n - 1) / (box[0] * box[1] * box[2])
    blocks = None if state.blocks is None else _block_update_core(state.blocks, frame / density)
    return Histogram(state.counts + frame, state.pair_density + density, state.frames + 1, blocks)


@functools.partial(jax.jit, static_argnames=("geometry", "r_max", "chunk"))
def _histogram_update_core(state, positions, box, geometry, r_max, chunk):
    part = histogram_pair_part(geometry, r_max, state.counts.shape, state.counts.dtype)
    frame, = run_pair_parts((part,), positions, box, chunk)
    return add_frame_counts(state, frame, positions.shape[0], box)


def _distribution(geometry, positions_frames, box, r_max, bins, exclusion, chunk, errors=False):
    pf = jnp.asarray(positions_frames)
    if pf.ndim == 2:
        pf = pf[None]
    pf = _check_positions(pf, "positions_frames", frames=True)
    box = _check_box(box, pf.dtype)
    r_max = _check_r_max(r_max, box)
    acc = histogram_accumulator(geometry, bins, r_max, exclusion=exclusion, errors=errors, dtype=pf.dtype)
    state = _histogram_frames(acc.init(), pf, box, geometry, r_max, _pair_chunk(pf.shape[1], chunk))
    return acc.finalize(state)


@functools.partial(jax.jit, static_argnames=("geometry", "r_max", "chunk"))
def _histogram_frames(state, pf, box, geometry, r_max, chunk):
    def step(s, x):
        return _histogram_update_core(s, x, box, geometry, r_max, chunk), None
    return lax.scan(step, state, pf)[0]


def pair_distribution(positions_frames, box, r_max, bins=(40, 40), *, exclusion=CONTACT, chunk=None,
                      errors=False):
    """Pair distribution g(sgn(x) r, z), r^2 = x^2 + y^2, as in the paper's Fig. 5, averaged over frames.

    positions_frames (F, N, 3) or (N, 3) in a; box (3,); r_max <= min(box)/2; bins (n_s, n_z) over
    s, z in [-r_max, r_max]. Each bin [s0, s1] x [z0, z1] covers half an annulus, volume
    (pi/2) (sgn(s1) s1^2 - sgn(s0) s0^2)(z1 - z0). -> Distribution(g (n_s, n_z), valid, (s_edges, z_edges),
    error) with error (block-averaged over frames) only if errors=True.
    """
    return _distribution("cylindrical", positions_frames, box, r_max, _check_bins(bins, 2), exclusion, chunk,
                         errors)


def radial_distribution(positions_frames, box, r_max, bins=100, *, exclusion=CONTACT, chunk=None,
                        errors=False):
    """Isotropic g(r) over shells [r0, r1) of volume (4/3) pi (r1^3 - r0^3), averaged over frames.

    positions_frames (F, N, 3) or (N, 3); -> Distribution(g (bins,), valid, (r_edges,)).
    """
    return _distribution("radial", positions_frames, box, r_max, _check_bins(bins, 1), exclusion, chunk,
                         errors)


def angular_distribution(positions_frames, box, r_max, bins=(50, 36), *, exclusion=CONTACT, chunk=None,
                         errors=False):
    """g(r, theta), theta in [0, pi] the angle between R and +z (the field axis), averaged over frames.

    Bin volume (2 pi / 3)(r1^3 - r0^3)(cos theta0 - cos theta1).
    -> Distribution(g (n_r, n_theta), valid, (r_edges, theta_edges)).
    """
    return _distribution("angular", positions_frames, box, r_max, _check_bins(bins, 2), exclusion, chunk,
                         errors)


def _entropy_args(g, mask):
    g = jnp.asarray(g)
    mask = jnp.isfinite(g) if mask is None else jnp.asarray(mask, bool)
    if mask.shape != g.shape:
        raise ValueError(f"mask shape {mask.shape} differs from g's {g.shape}")
    return jnp.where(mask & jnp.isfinite(g), g, 0.0), mask


@jax.jit
def _entropy_core(g, mask):
    p = g / jnp.sum(g)
    plogp = jnp.where(p > 0, p * jnp.log2(jnp.where(p > 0, p, 1.0)), 0.0)
    s = -jnp.sum(plogp)
    m = jnp.sum(mask)
    return s, jnp.log2(m.astype(g.dtype))


def shannon_entropy(g, mask=None):
    """Shannon entropy of the pair distribution, paper eq. (10): S = -sum_i P_i log2 P_i (bits).

    P = g / sum g over the unmasked bins (mask True = used; default: the finite entries of g); empty
    bins contribute 0. g (...) any grid -> scalar. The maximum, for a uniform g, is log2 M with M the
    number of unmasked bins.
    """
    g, mask = _entropy_args(g, mask)
    return _entropy_core(g, mask)[0]


def normalized_entropy_deviation(g, mask=None):
    """1 - S / S_max with S_max = log2 M (paper Fig. 6): 0 for a uniform g, up to 1 for one occupied bin."""
    g, mask = _entropy_args(g, mask)
    s, smax = _entropy_core(g, mask)
    return 1.0 - s / smax

