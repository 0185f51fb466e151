"""Shared pieces of the observables: input checks, the chunked O(N^2) pair loop, the Accumulator.

Units: lengths in sphere radii a. Separations R_ab = x_b - x_a, minimum image in all three
directions (neighbors.minimum_image).
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dipjax.neighbors import minimum_image

#: Pair-element budget of one chunk of targets in the O(N^2) sums (chunk * N <= this): cache-sized
#: on CPU (measured: 2^16-2^18 equally fast, 2^20 slower), large on accelerators.
PAIR_CHUNK_ELEMENTS = {"cpu": 1 << 17}
PAIR_CHUNK_ELEMENTS_ACCELERATOR = 1 << 22


class Accumulator(NamedTuple):
    """A streaming observable whose settings (bins, r_max, kind, ...) are closed over, so that its
    update and finalize can never disagree.

    init() -> state (a small fixed-size pytree); update(state, *sample) -> state (pure: usable
    under jit, vmap and lax.scan); finalize(state) -> the result.
    """
    init: Callable[[], Any]
    update: Callable[..., Any]
    finalize: Callable[[Any], Any]


def _concrete(x):
    """x as a numpy array, or None when it is traced (inside jit / vmap / grad)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _check_positions(positions, name="positions", frames=False):
    positions = jnp.asarray(positions)
    if frames:
        if positions.ndim != 3 or positions.shape[-1] != 3 or positions.shape[1] < 2:
            raise ValueError(f"{name} must have shape (frames, N, 3) with N >= 2, got {positions.shape}")
        if positions.shape[0] < 1:
            raise ValueError(f"{name} must hold at least one frame")
    elif positions.ndim != 2 or positions.shape[-1] != 3 or positions.shape[0] < 2:
        raise ValueError(f"{name} must have shape (N, 3) with N >= 2, got {positions.shape}")
    if not jnp.issubdtype(positions.dtype, jnp.floating):
        positions = positions.astype(jnp.result_type(float))
    return positions


def _check_box(box, dtype):
    box = jnp.asarray(box, dtype)
    if box.shape != (3,):
        raise ValueError(f"box must have shape (3,) (Lx, Ly, Lz), got {box.shape}")
    b = _concrete(box)
    if b is not None and (not np.all(np.isfinite(b)) or np.any(b <= 0)):
        raise ValueError(f"box lengths must be finite and positive, got {b}")
    return box


def _check_field(field, dtype):
    field = jnp.asarray(field, dtype)
    if field.shape != (3,):
        raise ValueError(f"field must be a 3-vector (the field direction), got shape {field.shape}")
    f = _concrete(field)
    if f is not None and (not np.all(np.isfinite(f)) or np.linalg.norm(f) == 0):
        raise ValueError(f"field must be a finite non-zero 3-vector, got {f}")
    return field / jnp.linalg.norm(field)


def _check_cutoff(cutoff, box, dtype):
    """Cutoff as an array; default min(box)/2. Checked against min(box)/2 when concrete."""
    if cutoff is None:
        return jnp.min(box) / 2
    cutoff = jnp.asarray(cutoff, dtype)
    if cutoff.shape != ():
        raise ValueError(f"cutoff must be a scalar, got shape {cutoff.shape}")
    c, b = _concrete(cutoff), _concrete(box)
    if c is not None:
        if not np.isfinite(c) or c <= 0:
            raise ValueError(f"cutoff must be finite and positive, got {c}")
        if b is not None and c > b.min() / 2 * (1 + 1e-12):
            raise ValueError(f"cutoff={float(c):g} exceeds min(box)/2={b.min() / 2:g}: the minimum image "
                             "would miss part of the cutoff sphere and count no pair twice")
    return cutoff


def _check_r_max(r_max, box):
    r_max = float(r_max)
    if not math.isfinite(r_max) or r_max <= 0:
        raise ValueError(f"r_max must be finite and positive, got {r_max}")
    b = None if box is None else _concrete(box)
    if b is not None and r_max > b.min() / 2 * (1 + 1e-12):
        raise ValueError(f"r_max={r_max:g} exceeds min(box)/2={b.min() / 2:g} (minimum-image limit)")
    return r_max


def _check_bins(bins, ndim, name="bins"):
    if isinstance(bins, (int, np.integer)) and not isinstance(bins, bool):
        bins = (int(bins),) * ndim
    bins = tuple(int(b) for b in bins)
    if len(bins) != ndim or min(bins) < 1:
        raise ValueError(f"{name} must be a positive int or {ndim} positive ints, got {bins}")
    return bins


def _default_chunk(n, chunk):
    if chunk is None:
        budget = PAIR_CHUNK_ELEMENTS.get(jax.default_backend(), PAIR_CHUNK_ELEMENTS_ACCELERATOR)
        return int(max(1, min(n, budget // n)))
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk must be a positive int, got {chunk}")
    return min(chunk, n)


def _pair_chunk(n, chunk):
    """Pair offsets per block of `_scan_pairs` (default: chunk * N within the cache-sized budget)."""
    if chunk is None:
        budget = PAIR_CHUNK_ELEMENTS.get(jax.default_backend(), PAIR_CHUNK_ELEMENTS_ACCELERATOR)
        return int(max(1, min(n // 2, budget // n)))
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk must be a positive int, got {chunk}")
    return max(1, min(chunk, n // 2))


def _scan_targets(body, init, positions, box, chunk):
    """Run body(carry, R, valid, target_index) over chunks of targets.

    R = (Rx, Ry, Rz), the minimum-image components of x_b - x_a, each (chunk, N) (components kept
    apart so that XLA fuses the per-pair arithmetic into the reductions). valid (chunk, N) is False
    for self pairs and padded targets. body returns (carry, y) with y of leading size chunk; the ys
    are concatenated over targets and cut to N.
    """
    n = positions.shape[0]
    m = -(-n // chunk)
    idx = jnp.arange(m * chunk)
    tpos = jnp.zeros((m * chunk, 3), positions.dtype).at[:n].set(positions)
    cols = positions.T
    src = jnp.arange(n)

    def step(carry, xs):
        tp, ti = xs
        R = tuple(minimum_image(cols[k][None, :] - tp[:, k][:, None], box[k]) for k in range(3))
        valid = (ti[:, None] != src[None, :]) & (ti[:, None] < n)
        return body(carry, R, valid, ti)

    carry, ys = lax.scan(step, init, (tpos.reshape(m, chunk, 3), idx.reshape(m, chunk)))
    ys = jax.tree_util.tree_map(lambda y: y.reshape((m * chunk,) + y.shape[2:])[:n], ys)
    return carry, ys



class PairPart(NamedTuple):
    """One sum over unordered pairs, to be run alone or fused with others in one pass
    (run_pair_parts): init (a pytree), body(carry, R, weight) -> carry (see _scan_pairs), and
    finish(carry) -> the result."""
    init: Any
    body: Callable
    finish: Callable


def run_pair_parts(parts, positions, box, chunk):
    """Run several PairParts in ONE pass over the unordered pairs (one gather and minimum image
    per pair for all of them); returns their finished results, in order."""
    def body(carry, R, weight):
        return tuple(p.body(c, R, weight) for p, c in zip(parts, carry))
    carry = _scan_pairs(body, tuple(p.init for p in parts), positions, box, chunk)
    return tuple(p.finish(c) for p, c in zip(parts, carry))


def _scan_pairs(body, init, positions, box, chunk):
    """Fold carry = body(carry, R, weight) over chunks of the N (N - 1) / 2 unordered pairs {a, b}.

    The pairs are taken by cyclic offset: every a with b = a + k mod N for k = 1..N // 2, so each
    chunk is a dense (chunk, N) block with no self pairs and no masked waste. For even N the
    offset N / 2 lists every pair twice and carries weight 1/2. R = (Rx, Ry, Rz), each (chunk, N),
    the minimum-image components of x_b - x_a; weight (chunk, N): 1, 1/2 or 0 (padded offsets).
    chunk counts offsets (memory O(chunk N)). Returns the final carry.
    """
    n = positions.shape[0]
    offsets = n // 2
    m = -(-offsets // chunk)
    k = jnp.arange(1, m * chunk + 1)
    weight = jnp.where(k > offsets, 0.0, jnp.where(2 * k == n, 0.5, 1.0)).astype(positions.dtype)
    cols = positions.T
    src = jnp.arange(n)

    def step(carry, xs):
        ks, wk = xs
        partner = (src[None, :] + ks[:, None]) % n
        R = tuple(minimum_image(cols[d][partner] - cols[d][None, :], box[d]) for d in range(3))
        return body(carry, R, jnp.broadcast_to(wk[:, None], partner.shape)), None

    carry, _ = lax.scan(step, init, (k.reshape(m, chunk), weight.reshape(m, chunk)))
    return carry
