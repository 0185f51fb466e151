"""Observables of a dipolophoretic suspension (paper section III): stress, microstructure, dynamics, statistics.

Units: lengths in sphere radii a, times in eta / (eps E0^2), velocities in eps a E0^2 / eta,
stresslets in eps E0^2 a^3, stresses and pressures in eps E0^2. Separations R_ab = x_b - x_a.

Every observable is a pure function of JAX arrays. The public functions check shapes (and values,
when those are concrete) and call a jitted core, so they can be used as they are, inside `jax.jit`,
and under `jax.vmap` over frames or ensembles. Pair sums are O(N^2) and run in chunks of target
particles (`lax.scan`), so memory stays O(chunk N), never O(N^2 * 9).

Periodic images: every pair sum uses the minimum image in all three directions and keeps pairs
with |R| < cutoff <= min(box) / 2, so each pair is counted once, over a sphere of images around the
target. With walls this is the same periodic treatment the paper gives long-range hydrodynamics.

Streaming: `block_*` (time series with block-averaged error bars), `histogram_*` (g histograms) and
`correlator_*` (MSD, velocity autocorrelation) are (init, update, finalize) triples whose state is a
small fixed-size pytree: memory does not grow with the number of frames.

Public functions
    stress         stresslet_icep, stresslet_h, stresslets (both in one pass), interparticle_stresslet,
                   isolated_stresslet, particle_stress, particle_pressure, pressure_shares
    microstructure pair_distribution (sgn(x) r, z), radial_distribution, angular_distribution,
                   shannon_entropy, normalized_entropy_deviation; histogram_init/update/finalize
    dynamics       msd, velocity_autocorrelation, relaxation_time, nearest_neighbor_distance,
                   mean_gap; correlator_init/update/finalize
    statistics     block_average, block_analysis; block_init/update/finalize
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

#: Contact distance (sphere diameter) in units of a.
CONTACT = 2.0
#: Prefactors of the paper's eqs. (11) and (12).
ICEP_PREFACTOR = 9.0 / 16.0
H_PREFACTOR = 45.0 / 32.0
#: Isolated-sphere ICEO stresslet 9 pi (ee - I/3).
ISOLATED_PREFACTOR = 9.0 * math.pi
#: Pair-element budget of one chunk of targets in the O(N^2) sums (chunk * N <= this): cache-sized
#: on CPU (measured: 2^16-2^18 equally fast, 2^20 slower), large on accelerators.
PAIR_CHUNK_ELEMENTS = {"cpu": 1 << 17}
PAIR_CHUNK_ELEMENTS_ACCELERATOR = 1 << 22


# ----------------------------------------------------------------------------------------------
# validation helpers
# ----------------------------------------------------------------------------------------------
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
    b = _concrete(box)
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


# ----------------------------------------------------------------------------------------------
# pair loop
# ----------------------------------------------------------------------------------------------
def minimum_image(dr, box):
    """Minimum-image separation: dr (..., 3) in a periodic box (3,) -> (..., 3), each |component| <= L/2."""
    return dr - box * jnp.round(dr / box)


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


# ----------------------------------------------------------------------------------------------
# stress
# ----------------------------------------------------------------------------------------------
class Stresslets(NamedTuple):
    """Per-particle stresslets (N, 3, 3), units eps E0^2 a^3."""
    icep: jax.Array
    h: jax.Array


@functools.partial(jax.jit, static_argnames=("chunk", "want"))
def _stresslets_core(positions, box, e, cutoff, chunk, want):
    dt = positions.dtype
    eye = jnp.eye(3, dtype=dt)
    ee = jnp.outer(e, e)

    def body(carry, R, valid, _):
        x, y, z = R
        r2 = x * x + y * y + z * z
        ok = valid & (r2 < cutoff**2) & (r2 > 0)
        inv = lax.rsqrt(jnp.where(ok, r2, 1.0))
        w = jnp.where(ok, inv**3, 0.0)                          # 1/R^3
        h = (x * inv, y * inv, z * inv)                         # R_hat
        c = e[0] * h[0] + e[1] * h[1] + e[2] * h[2]             # cos of the angle to the field
        wc = w * c
        v = jnp.stack([jnp.sum(wc * h[i], axis=1) for i in range(3)], axis=1)   # sum c R_hat / R^3
        vE = v[:, :, None] * e[None, None, :]
        sym = vE + jnp.swapaxes(vE, 1, 2)                       # v e + e v
        out = {}
        if "icep" in want:
            s0 = jnp.sum(w, axis=1)
            out["icep"] = ICEP_PREFACTOR * (2.0 * s0[:, None, None] * ee - 3.0 * sym)
        if "h" in want:
            c2 = c * c
            s1 = jnp.sum(w * (1.0 - 3.0 * c2), axis=1)
            w5 = w * (1.0 - 5.0 * c2)
            q = {(i, j): jnp.sum(w5 * h[i] * h[j], axis=1) for i in range(3) for j in range(i, 3)}
            q = jnp.stack([jnp.stack([q[min(i, j), max(i, j)] for j in range(3)], axis=1) for i in range(3)],
                          axis=1)
            out["h"] = H_PREFACTOR * (s1[:, None, None] * eye - 3.0 * q - 3.0 * sym)
        return carry, out

    _, out = _scan_targets(body, 0.0, positions, box, chunk)
    return out


def _stresslet_args(positions, box, field, cutoff, chunk):
    positions = _check_positions(positions)
    box = _check_box(box, positions.dtype)
    e = _check_field(field, positions.dtype)
    cutoff = _check_cutoff(cutoff, box, positions.dtype)
    return positions, box, e, cutoff, _default_chunk(positions.shape[0], chunk)


def stresslet_icep(positions, box, field, cutoff=None, *, chunk=None):
    """ICEP stresslet of each particle, paper eq. (11), leading order O(R^-3).

    S^ICEP_a = (9/16) sum_b R^-3 (A e + e A),  A = (I - 3 R_hat R_hat) . e,  R = x_b - x_a (minimum
    image, |R| < cutoff, default min(box)/2). Non-zero only in the field's row and column.
    positions (N, 3) in a; box (3,); field (3,) direction (normalised here); -> (N, 3, 3) in eps E0^2 a^3.
    """
    args = _stresslet_args(positions, box, field, cutoff, chunk)
    return _stresslets_core(*args[:4], chunk=args[4], want=("icep",))["icep"]


def stresslet_h(positions, box, field, cutoff=None, *, chunk=None):
    """Hydrodynamic-interaction stresslet of each particle, paper eq. (12), leading order O(R^-3).

    S^H_a = (45/32) sum_b R^-3 [(I - 3 R_hat R_hat) - 3 c (e R_hat + R_hat e) - 3 c^2 (I - 5 R_hat R_hat)],
    c = e . R_hat; minimum image, |R| < cutoff (default min(box)/2). Traceless for every pair.
    positions (N, 3); box (3,); field (3,) direction; -> (N, 3, 3) in eps E0^2 a^3.
    """
    args = _stresslet_args(positions, box, field, cutoff, chunk)
    return _stresslets_core(*args[:4], chunk=args[4], want=("h",))["h"]


def stresslets(positions, box, field, cutoff=None, *, chunk=None) -> Stresslets:
    """Both S^ICEP (eq. 11) and S^H (eq. 12) in one pair pass; each (N, 3, 3) in eps E0^2 a^3."""
    args = _stresslet_args(positions, box, field, cutoff, chunk)
    out = _stresslets_core(*args[:4], chunk=args[4], want=("icep", "h"))
    return Stresslets(out["icep"], out["h"])


def isolated_stresslet(field):
    """Far-field ICEO stresslet of an isolated sphere, 9 pi (e e - I/3); field (3,) -> (3, 3), eps E0^2 a^3."""
    e = _check_field(field, jnp.result_type(float))
    return ISOLATED_PREFACTOR * (jnp.outer(e, e) - jnp.eye(3, dtype=e.dtype) / 3.0)


@functools.partial(jax.jit, static_argnames=("n", "listed_twice"))
def _interparticle_core(pair_vectors, pair_forces, i, j, mask, n, listed_twice):
    w = 0.5 * (pair_vectors[:, :, None] * pair_forces[:, None, :])
    w = 0.5 * (w + jnp.swapaxes(w, 1, 2))                     # half of sym(R F) to each particle
    if listed_twice:
        w = 0.5 * w
    w = jnp.where(mask[:, None, None], w, 0.0)
    bad = lambda k: (k < 0) | (k >= n)                        # noqa: E731  padding rows are dropped
    i = jnp.where(bad(i), n, i)
    j = jnp.where(bad(j), n, j)
    out = jnp.zeros((n + 1, 3, 3), w.dtype).at[i].add(w).at[j].add(w)
    return out[:n]


def interparticle_stresslet(pair_vectors, pair_forces, pair_index, n, *, mask=None, listed_twice=False):
    """Interparticle (contact) stresslet S^P = -x F^P of each particle, from pair forces.

    pair_vectors (P, 3): R_ab = x_b - x_a; pair_forces (P, 3): force on a from b (units eps E0^2 a^2);
    pair_index (P, 2) int: (a, b). Indices outside [0, n) (neighbour-list padding) and rows with
    mask False are dropped. -> (n, 3, 3) in eps E0^2 a^3.

    Convention: the pair's virial, -(x_a F_ab + x_b F_ba) = R_ab F_ab (F_ba = -F_ab), is symmetrised
    and split equally between a and b: S^P_a = (1/2) sum_b sym(R_ab F_ab). Summed over particles it is
    -sum_a x_a F_a, independent of the origin. A repulsive contact (F_ab along -R_ab) gives
    tr S^P < 0, i.e. a positive pressure. Pass each pair once, or set listed_twice=True when every pair
    appears as both (a, b) and (b, a) (full neighbour lists).
    """
    pair_vectors = jnp.asarray(pair_vectors)
    pair_forces = jnp.asarray(pair_forces, pair_vectors.dtype)
    pair_index = jnp.asarray(pair_index)
    if pair_vectors.ndim != 2 or pair_vectors.shape[-1] != 3:
        raise ValueError(f"pair_vectors must have shape (P, 3), got {pair_vectors.shape}")
    if pair_forces.shape != pair_vectors.shape:
        raise ValueError(f"pair_forces must have the shape of pair_vectors {pair_vectors.shape}, "
                         f"got {pair_forces.shape}")
    if pair_index.shape != (pair_vectors.shape[0], 2) or not jnp.issubdtype(pair_index.dtype, jnp.integer):
        raise ValueError(f"pair_index must be an integer array of shape (P, 2), got {pair_index.shape} "
                         f"{pair_index.dtype}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive int (the number of particles), got {n!r}")
    mask = jnp.ones(pair_vectors.shape[0], bool) if mask is None else jnp.asarray(mask, bool)
    if mask.shape != (pair_vectors.shape[0],):
        raise ValueError(f"mask must have shape (P,), got {mask.shape}")
    return _interparticle_core(pair_vectors, pair_forces, pair_index[:, 0], pair_index[:, 1], mask,
                               n=int(n), listed_twice=bool(listed_twice))


def particle_stress(stresslets_, volume, *, field=None, include_isolated=False):
    """Particle stress Sigma^p = n <S> = sum_a S_a / V.

    stresslets_ (..., N, 3, 3) in eps E0^2 a^3; volume scalar (or broadcastable to the leading axes)
    in a^3 -> (..., 3, 3) in eps E0^2. With include_isolated=True (needs field) it adds the isolated
    ICEO stresslet of every particle, N 9 pi (ee - I/3) / V = (27/4) phi (ee - I/3); it is traceless,
    so the pressure does not change. The paper's Sigma^p leaves it out (the default).
    """
    s = jnp.asarray(stresslets_)
    if s.ndim < 3 or s.shape[-2:] != (3, 3):
        raise ValueError(f"stresslets must have shape (..., N, 3, 3), got {s.shape}")
    volume = jnp.asarray(volume, s.dtype)
    v = _concrete(volume)
    if v is not None and (not np.all(np.isfinite(v)) or np.any(v <= 0)):
        raise ValueError(f"volume must be finite and positive, got {v}")
    sigma = jnp.sum(s, axis=-3) / volume[..., None, None]
    if include_isolated:
        if field is None:
            raise ValueError("include_isolated=True needs the field direction")
        sigma = sigma + s.shape[-3] * isolated_stresslet(field).astype(s.dtype) / volume[..., None, None]
    return sigma


def particle_pressure(sigma):
    """Particle pressure Pi = -(1/3) tr Sigma; sigma (..., 3, 3) in eps E0^2 -> (...)."""
    sigma = jnp.asarray(sigma)
    if sigma.ndim < 2 or sigma.shape[-2:] != (3, 3):
        raise ValueError(f"sigma must have shape (..., 3, 3), got {sigma.shape}")
    return -jnp.trace(sigma, axis1=-2, axis2=-1) / 3.0


def pressure_shares(**sigmas):
    """Each contribution's pressure and its share of the total.

    sigmas: name=Sigma (..., 3, 3), e.g. icep=..., h=..., p=.... Returns (total Pi, {name: Pi_name},
    {name: |Pi_name| / sum |Pi_k|}); the shares show e.g. that the contact part is negligible.
    """
    if not sigmas:
        raise ValueError("give at least one stress contribution, e.g. icep=sigma_icep")
    parts = {k: particle_pressure(v) for k, v in sigmas.items()}
    total = sum(parts.values())
    norm = sum(jnp.abs(p) for p in parts.values())
    safe = jnp.where(norm > 0, norm, 1.0)
    shares = {k: jnp.where(norm > 0, jnp.abs(p) / safe, 0.0) for k, p in parts.items()}
    return total, parts, shares


# ----------------------------------------------------------------------------------------------
# microstructure
# ----------------------------------------------------------------------------------------------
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


def histogram_init(geometry="cylindrical", bins=(40, 40), dtype=None, *, errors=False) -> Histogram:
    """Empty streaming pair histogram for `geometry` in GEOMETRIES with the given bins.

    errors=True also block-averages the per-frame histogram (memory 3 * HISTOGRAM_LEVELS * bins
    numbers, still independent of the number of frames) so that finalize gives g's error bars.
    """
    if geometry not in GEOMETRIES:
        raise ValueError(f"geometry={geometry!r}: choose one of {GEOMETRIES}")
    bins = _check_bins(bins, 1 if geometry == "radial" else 2)
    dtype = jnp.result_type(float) if dtype is None else dtype
    blocks = block_init(bins, dtype, HISTOGRAM_LEVELS) if errors else None
    return Histogram(jnp.zeros(bins, dtype), jnp.zeros((), dtype), jnp.zeros((), jnp.int32), blocks)


@functools.partial(jax.jit, static_argnames=("geometry", "r_max", "chunk"))
def _histogram_update_core(state, positions, box, geometry, r_max, chunk):
    bins = state.counts.shape
    total = int(np.prod(bins))

    def body(hist, R, valid, _):
        flat = jnp.where(valid, _bin_index(geometry, R, r_max, bins), total)
        return hist.at[flat.reshape(-1)].add(1.0), None

    hist, _ = _scan_targets(body, jnp.zeros(total + 1, state.counts.dtype), positions, box, chunk)
    n = positions.shape[0]
    volume = box[0] * box[1] * box[2]
    frame = hist[:total].reshape(bins)
    density = n * (n - 1) / volume
    blocks = None if state.blocks is None else _block_update_core(state.blocks, frame / density)
    return Histogram(state.counts + frame, state.pair_density + density, state.frames + 1, blocks)


def histogram_update(state: Histogram, positions, box, geometry="cylindrical", r_max=None, *, chunk=None):
    """Add one frame's ordered pairs (every a != b, minimum image) to the histogram.

    positions (N, 3) in a; box (3,); geometry as in histogram_init; r_max (a) <= min(box)/2, the
    range of the grid (cylindrical: s and z in [-r_max, r_max]; radial/angular: r < r_max).
    """
    positions = _check_positions(positions)
    box = _check_box(box, positions.dtype)
    if geometry not in GEOMETRIES:
        raise ValueError(f"geometry={geometry!r}: choose one of {GEOMETRIES}")
    if r_max is None:
        raise ValueError("r_max is required")
    r_max = _check_r_max(r_max, box)
    if state.counts.ndim != (1 if geometry == "radial" else 2):
        raise ValueError(f"the histogram's bins {state.counts.shape} do not fit geometry={geometry!r}")
    return _histogram_update_core(state, positions, box, geometry=geometry, r_max=r_max,
                                  chunk=_default_chunk(positions.shape[0], chunk))


def histogram_finalize(state: Histogram, geometry="cylindrical", r_max=None, exclusion=CONTACT) -> Distribution:
    """g = counts / (sum_frames N (N-1) / V * bin volume): 1 for an ideal gas.

    Bins lying entirely inside |R| < exclusion (default 2, contact) are masked: valid False, g NaN.
    Bins that straddle contact keep their full volume in the normaliser (no counts are discarded).
    With errors tracked, Distribution.error is the block-averaged standard error of g (frames are
    correlated in time; see block_analysis for the block-size rule).
    """
    if r_max is None:
        raise ValueError("r_max is required")
    bins = state.counts.shape
    edges = _edges(geometry, float(r_max), bins)
    vol, valid = _bin_volumes_and_valid(geometry, edges, float(exclusion))
    vol = jnp.asarray(vol, state.counts.dtype)
    norm = state.pair_density * vol
    g = state.counts / jnp.where(norm > 0, norm, jnp.nan)
    valid = jnp.asarray(valid)
    error = None
    if state.blocks is not None:
        error = jnp.where(valid, block_finalize(state.blocks).error / vol, jnp.nan)
    return Distribution(jnp.where(valid, g, jnp.nan), valid, tuple(jnp.asarray(x) for x in edges), error)


def _distribution(geometry, positions_frames, box, r_max, bins, exclusion, chunk, errors=False):
    pf = jnp.asarray(positions_frames)
    if pf.ndim == 2:
        pf = pf[None]
    pf = _check_positions(pf, "positions_frames", frames=True)
    box = _check_box(box, pf.dtype)
    r_max = _check_r_max(r_max, box)
    state = histogram_init(geometry, bins, errors=errors)
    chunk = _default_chunk(pf.shape[1], chunk)
    state = _histogram_frames(state, pf, box, geometry, r_max, chunk)
    return histogram_finalize(state, geometry, r_max, exclusion)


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


# ----------------------------------------------------------------------------------------------
# dynamics
# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
# statistics: block averaging (batch and streaming)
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


def block_init(shape=(), dtype=None, levels=LEVELS) -> BlockState:
    """Empty streaming blocker for samples of the given shape (e.g. () for Pi, (3, 3) for Sigma)."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    shape = tuple(int(s) for s in shape)
    levels = int(levels)
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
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


def block_update(state: BlockState, x) -> BlockState:
    """Add one sample x (shape of the state) to the streaming blocker."""
    x = jnp.asarray(x, state.total.dtype)
    if x.shape != state.total.shape:
        raise ValueError(f"sample shape {x.shape} differs from the blocker's {state.total.shape}")
    return _block_update_core(state, x)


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


def block_finalize(state: BlockState, *, tau_factor=BLOCK_TAU_FACTOR, min_blocks=MIN_BLOCKS) -> BlockEstimate:
    """Mean and error of the samples seen so far (same rule as block_analysis)."""
    return _block_finalize_core(state, float(tau_factor), int(min_blocks))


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
    sqrt(var(block means) / M). Same result as the streaming block_init/update/finalize.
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


# ----------------------------------------------------------------------------------------------
# streaming time correlators (MSD, velocity autocorrelation)
# ----------------------------------------------------------------------------------------------
class CorrelatorState(NamedTuple):
    """Streaming correlator over lags 0..W-1: buffer (W, N, 3) of the last W frames, head (index of
    the newest), seen (frames added), sums (W, 3), counts (W,). Memory O(W N)."""
    buffer: jax.Array
    head: jax.Array
    seen: jax.Array
    sums: jax.Array
    counts: jax.Array


CORRELATOR_KINDS = ("msd", "vacf")


def correlator_init(window, n, dtype=None) -> CorrelatorState:
    """Empty correlator for lags 0..window-1 of n particles."""
    window, n = int(window), int(n)
    if window < 2 or n < 1:
        raise ValueError(f"window must be >= 2 and n >= 1, got window={window}, n={n}")
    dtype = jnp.result_type(float) if dtype is None else dtype
    return CorrelatorState(jnp.zeros((window, n, 3), dtype), jnp.asarray(-1), jnp.asarray(0),
                           jnp.zeros((window, 3), dtype), jnp.zeros((window,), dtype))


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


def correlator_update(state: CorrelatorState, x, kind="msd") -> CorrelatorState:
    """Add one frame x (N, 3): unwrapped positions for kind='msd', velocities for kind='vacf'."""
    if kind not in CORRELATOR_KINDS:
        raise ValueError(f"kind={kind!r}: choose one of {CORRELATOR_KINDS}")
    x = jnp.asarray(x, state.buffer.dtype)
    if x.shape != state.buffer.shape[1:]:
        raise ValueError(f"frame shape {x.shape} differs from the correlator's {state.buffer.shape[1:]}")
    return _correlator_update_core(state, x, kind)


def correlator_finalize(state: CorrelatorState, dt_frame, kind="msd"):
    """(t (W,), values (W, 3)): the MSD in a^2, or C_uu normalised to 1 at lag 0 (as msd / vacf).

    Lags not yet reached are NaN.
    """
    if kind not in CORRELATOR_KINDS:
        raise ValueError(f"kind={kind!r}: choose one of {CORRELATOR_KINDS}")
    cnt = state.counts[:, None]
    val = jnp.where(cnt > 0, state.sums / jnp.where(cnt > 0, cnt, 1.0), jnp.nan)
    if kind == "vacf":
        val = val / val[0]
    t = jnp.arange(state.buffer.shape[0]) * jnp.asarray(dt_frame, state.buffer.dtype)
    return t, val
