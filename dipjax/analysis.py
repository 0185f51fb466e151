"""`analyze`: the paper's observables of a run (or of independent replicas), with honest error bars.

Frames are read in chunks (from a Trajectory in memory or an H5MD file) and each chunk runs as one
jitted lax.scan (_analyze_chunk): no per-frame host round trip, one neighbour list updated in the
scan, pair sums over unordered pairs (the stresslets are even in R, g is mirrored). Runs made
with in-scan sampling (`simulate(sample_every=k)`, `dipjax run --sample-every k`) hold the
stresses sampled every k steps, averaged over each save interval (/observables/in_scan); analyze
uses those where present (results say which in "samples"). Time-series observables
(stresses, pressures, mean gap) keep one small sample per frame and get their error from the
integrated autocorrelation time (observables.mean_error: Sokal's automatic window, as
emcee.autocorr.integrated_time). Each says whether it is converged: the window was found and the
run spans at least MIN_TAUS = 50 correlation times. Where it is not, the error is a lower bound and
the result says how many frames / steps the observed correlation asks for. g and the time
correlators stream in fixed memory (observables' accumulators).

Results go to the run's H5MD file as /observables/<name>/{value, error, step, time}; every group
and dataset carries `units` and a one-line `description`, time series also `tau` (frames),
`tau_time`, `converged`, `frames_needed` and `steps_needed`.

Pressures (eps E0^2). The paper's particle stress is Sigma^p = n<S^ICEP> + n<S^H> (its section III
decomposition), so `pressure` is its Pi = -tr(Sigma^ICEP + Sigma^H)/3. The contact-force
(constraint) stress Sigma^P = -n<x F^P> of the contact projection is reported apart, as
`pressure_contact` = -tr(Sigma^P)/3, and `pressure_total` = pressure + pressure_contact. The paper
states that the contact part is negligible; dipjax measures it instead of assuming it (issue 8).

The contact stresslet S^P of a frame is that of the contact projection following an Euler
predictor step x + dt u from the frame's saved positions and velocities: the contact forces the
simulation applied at that step, up to the AB2-versus-Euler difference of the predictor.

Symmetry diagnostic: with the field along z and Lx = Ly, x and y are equivalent, so the xx - yy
difference of each normal stress must vanish on average. Its mean, error and significance
(|mean| / error) are reported per stress; a significant one (> SYMMETRY_SIGMAS) warns that the run
is shorter than its error bars claim.

Replicas: analyze([run1, run2, ...]) analyzes each run (into its own file) and combines them
(observables.combine_replicas): the error comes from the spread between replicas (with >= 4
replicas), checked against the single-run errors (chi2 ~ 1 if they are honest).
"""
from __future__ import annotations

import functools
import math
import os
import warnings
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import contact, neighbors, observables as obs
from dipjax.scene import Scene

STRESS_UNITS = "eps E0^2"
TIME_UNITS = "eta/(eps E0^2)"


class Observable(NamedTuple):
    """One row of the registry: the per-frame quantities it needs (FRAME_QUANTITIES keys, or the
    streaming 'g', 'msd', 'vacf'), its units and a one-line description; `series` (time-series
    observables only) maps the frame's quantities to the sample whose mean is reported."""
    needs: frozenset
    units: str
    description: str
    series: Callable[[dict], Any] | None = None
    walls_only: bool = False   # part of the default set only for scenes with walls


def _trace_pressure(*sigmas):
    return lambda q: -sum(np.trace(q[s]) for s in sigmas) / 3.0


#: name -> Observable. Add a row (and, if needed, a FRAME_QUANTITIES entry) to add an observable.
REGISTRY: dict[str, Observable] = {
    "pressure": Observable(frozenset({"stress"}), STRESS_UNITS,
                           "the paper's particle pressure Pi = -tr(Sigma^ICEP + Sigma^H)/3 (contact part excluded)",
                           _trace_pressure("icep", "h")),
    "pressure_contact": Observable(frozenset({"contact"}), STRESS_UNITS,
                                   "contact-force (constraint) pressure -tr(Sigma^P)/3, Sigma^P = -n<x F^P>",
                                   _trace_pressure("p")),
    "pressure_total": Observable(frozenset({"stress", "contact"}), STRESS_UNITS,
                                 "pressure + pressure_contact = -tr(Sigma^ICEP + Sigma^H + Sigma^P)/3",
                                 _trace_pressure("icep", "h", "p")),
    "pressure_in_slab": Observable(frozenset({"stress_slab"}), STRESS_UNITS,
                                   "Pi = -tr(Sigma^ICEP + Sigma^H)/3 over the pairs inside the slab (none across a "
                                   "wall; minimum image in x, y) to min(Lx, Ly)/2, plus the mean-field tail beyond "
                                   "(observables.slab_tail_sums): cutoff-independent; pressure if no walls",
                                   _trace_pressure("icep_slab", "h_slab"), walls_only=True),
    "pressure_wall": Observable(frozenset({"wall"}), STRESS_UNITS,
                                "sphere-wall contact pressure -Sigma^W_zz/3, Sigma^W_zz = -(1/V) sum_i (z_i - z_wall) "
                                "F^W_i of the contact projection (forces at their wall contact points); 0 without walls",
                                _trace_pressure("w"), walls_only=True),
    "stress_icep": Observable(frozenset({"stress"}), STRESS_UNITS,
                              "ICEP particle stress Sigma^ICEP = n<S^ICEP> (paper eq. 11), 3x3", lambda q: q["icep"]),
    "stress_h": Observable(frozenset({"stress"}), STRESS_UNITS,
                           "hydrodynamic-interaction particle stress Sigma^H = n<S^H> (paper eq. 12), 3x3",
                           lambda q: q["h"]),
    "stress_p": Observable(frozenset({"contact"}), STRESS_UNITS,
                           "contact-force particle stress Sigma^P = -n<x F^P> of the contact projection, 3x3",
                           lambda q: q["p"]),
    "stress_exact": Observable(frozenset({"stress_exact"}), STRESS_UNITS,
                               "particle stress n<S^ICEP + S^H> from the exact two-sphere stresslets (R < 4; "
                               "corrected R^-3 far field beyond), 3x3; NaN if the near-pair budget overflowed",
                               lambda q: np.where(q["exact_overflow"], np.nan, q["exact"])),
    "pressure_exact": Observable(frozenset({"stress_exact"}), STRESS_UNITS,
                                 "Pi = -tr(Sigma^ICEP + Sigma^H)/3 from the exact two-sphere stresslets "
                                 "(observables.exact); NaN if the near-pair budget overflowed",
                                 lambda q: np.where(q["exact_overflow"], np.nan, -np.trace(q["exact"]) / 3.0)),
    "mean_gap": Observable(frozenset({"gap"}), "a", "mean interparticle gap <min_b |R_ab|> - 2 (paper Fig. 4)",
                           lambda q: q["gap"]),
    "pair_distribution": Observable(frozenset({"g"}), "1",
                                    "pair distribution g(sgn(x) r, z) on the (s, z) grid, NaN inside contact"),
    "entropy": Observable(frozenset({"g"}), "1", "normalised entropy deviation 1 - S/S_max of g (paper eq. 10)"),
    "msd": Observable(frozenset({"msd"}), "a^2", "mean-square displacement per component (x, y, z) against lag"),
    "vacf": Observable(frozenset({"vacf"}), "1", "velocity autocorrelation C_uu per component, 1 at lag 0"),
    "relaxation_time": Observable(frozenset({"vacf"}), TIME_UNITS,
                                  "time of the first global minimum of C_uu, (x, z) components"),
    "crossover_time": Observable(frozenset({"msd", "vacf"}), TIME_UNITS,
                                 "time where the MSD's ballistic and diffusive asymptotes meet, 2D/<u^2>, (x, y, z) "
                                 "components; NaN where the lags kept do not reach the diffusive regime"),
}
OBSERVABLES = tuple(REGISTRY)


def default_observables(scene: Scene) -> tuple:
    """The observables analyze reports by default for `scene`: every one, less those about walls
    when it has none (there pressure_in_slab would repeat pressure and pressure_wall be 0)."""
    return tuple(name for name, o in REGISTRY.items() if scene.walls or not o.walls_only)
DEFAULT_SKIP = 100  # steps discarded as transient (the paper drops the first 100)
#: |xx - yy| / error above this is reported as a broken x-y symmetry (3 sigma: 0.3% false alarms
#: per stress for a Gaussian error).
SYMMETRY_SIGMAS = 3.0
#: The summary warns when the replicas scatter more than their single-run errors allow: chi2 with
#: R - 1 degrees of freedom beyond this tail probability (Bonferroni over the tensor components).
REPLICA_CONSISTENCY_P = 1e-3
#: Frames of MSD / C_uu kept by default: the correlator costs O(window N) memory and time per frame.
DEFAULT_MAX_LAG = 1000
_STRESSES = ("stress_icep", "stress_h", "stress_p")


# ---------------------------------------------------------------------------------------- reading
def check_run_file(path) -> None:
    """Raise one-line errors for a path that is not a readable dipjax run (missing, not HDF5,
    corrupted, held open for writing elsewhere, or HDF5 without a trajectory)."""
    import h5py

    from dipjax import io

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no such run file: {path}")
    if os.path.isdir(path):
        raise ValueError(f"{path} is a directory: give the run's .h5 file")
    if not h5py.is_hdf5(path):
        raise ValueError(f"{path} is not an HDF5 file (a dipjax run is an H5MD file written by `dipjax run`)")
    try:
        with io.open_h5(path) as f:
            for name in ("particles/all/position/value", "particles/all/position/step",
                         "particles/all/velocity/value", "parameters/scene"):
                if name not in f:
                    raise ValueError(f"{path} is not a dipjax run: it has no /{name}")
            n_pos, n_vel = f["particles/all/position/value"].shape[0], f["particles/all/velocity/value"].shape[0]
            n_step = f["particles/all/position/step"].shape[0]
            if not n_pos == n_vel == n_step:
                raise ValueError(f"{path} is damaged: {n_pos} position, {n_vel} velocity and {n_step} step "
                                 "entries (they must match)")
    except OSError as exc:
        raise ValueError(f"{path} cannot be read as HDF5 (corrupted?): {str(exc).splitlines()[0]}") from None


def read_scene(path) -> Scene:
    """The Scene stored in a dipjax run file (checked with check_run_file)."""
    import h5py

    from dipjax import io

    check_run_file(path)
    try:
        with h5py.File(os.fspath(path), "r") as f:
            return io.scene_from_dict(io._read_attrs(f["parameters/scene"], python_scalars=False))
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{os.fspath(path)}: its stored scene cannot be read ({exc})") from None


def _frames(source, chunk):
    """Yield (positions, velocities, steps) chunks, from a Trajectory or a path."""
    if hasattr(source, "positions"):
        for i in range(0, len(source.steps), chunk):
            yield source.positions[i:i + chunk], source.velocities[i:i + chunk], source.steps[i:i + chunk]
        return
    import h5py
    with h5py.File(source, "r") as f:
        g = f["particles/all"]
        n = g["position/value"].shape[0]
        for i in range(0, n, chunk):
            yield g["position/value"][i:i + chunk], g["velocity/value"][i:i + chunk], g["position/step"][i:i + chunk]


def _steps(source):
    if hasattr(source, "steps"):
        return np.asarray(source.steps)
    import h5py
    with h5py.File(source, "r") as f:
        return f["particles/all/position/step"][()]


# ------------------------------------------------------------------------------- frame quantities
def _stress_quantities(scene, volume, x, u, idx):
    s = obs.stresslet_sums(x, scene.box, scene.field)
    return {"icep": s.icep / volume, "h": s.h / volume}


def _slab_stress_quantities(scene, volume, x, u, idx):
    """With walls: the stresslet sums over the pairs in the slab (none across a wall) within
    slab_cutoff, plus the mean-field tail beyond it (obs.slab_tail_sums), so the sums do not depend
    on the cutoff; without walls, the sums of "stress"."""
    if not scene.walls:
        q = _stress_quantities(scene, volume, x, u, idx)
        return {"icep_slab": q["icep"], "h_slab": q["h"]}
    box = obs.slab_box(scene.box)
    cutoff = slab_cutoff(scene.box)
    s = obs.stresslet_sums(jnp.mod(x, box), box, scene.field, cutoff)
    t = obs.slab_tail_sums(x, scene.box, scene.field, cutoff)
    return {"icep_slab": (s.icep + t.icep) / volume, "h_slab": (s.h + t.h) / volume}


def slab_cutoff(box):
    """The cutoff of the explicit in-slab pair sum: min(Lx, Ly)/2, the largest the lateral minimum
    image allows (the mean-field tail beyond it is the smaller, the larger the cutoff)."""
    return jnp.minimum(box[0], box[1]) / 2


def _contact_quantities(scene, volume, x, u, idx):
    """Sigma^P of the sphere-sphere contacts and Sigma^W of the sphere-wall ones, from one projection."""
    moved = x + scene.dt * u
    projected, disp, _ = contact.project(moved, idx, scene, with_displacements=True)
    return {"p": obs.particle_stress(obs.contact_stresslet(x, idx, disp, scene), volume),
            "w": obs.wall_contact_stress(moved, projected, disp, scene)}


def _gap_quantities(scene, volume, x, u, idx):
    return {"gap": obs.mean_gap(jnp.mod(x, scene.box), scene.box)}


def _exact_stress_quantities(scene, volume, x, u, idx):
    from dipjax.observables import exact

    st = exact.stress_exact(x, scene.box, scene.field)
    return {"exact": st.sigma, "exact_overflow": st.overflow}


#: per-frame quantity -> f(scene, volume, x (N, 3), u (N, 3), neighbour idx or None) -> {key: array},
#: pure and traceable (analyze scans it over chunks of frames)
#: ("wall" shares "contact"'s projection: one function computes both once)
FRAME_QUANTITIES = {"stress": _stress_quantities, "stress_slab": _slab_stress_quantities,
                    "contact": _contact_quantities, "wall": _contact_quantities, "gap": _gap_quantities,
                    "stress_exact": _exact_stress_quantities}


def frame_quantities(scene: Scene, needs, x, u, idx=None) -> dict:
    """The per-frame quantities `needs` (FRAME_QUANTITIES keys) of one frame: positions x and
    velocities u (N, 3); idx the scene's Dense neighbour list (needed for LIST_NEEDS). Traceable."""
    volume = scene.volume
    q, done = {}, set()
    for k, fn in FRAME_QUANTITIES.items():
        if k in needs and fn not in done:
            q.update(fn(scene, volume, x, u, idx))
            done.add(fn)
    return q


#: the per-frame quantities that need the scene's neighbour list (the contact projection)
LIST_NEEDS = frozenset({"contact", "wall"})
#: per-frame quantity -> the keys of it that the in-scan sampler stores
IN_SCAN_KEYS = {"stress": ("icep", "h"), "contact": ("p",)}


def read_in_scan(path, skip: int = 0):
    """The in-scan samples of a run file (integrate.advance_frames' `sample`, stored by the driver),
    from the save intervals starting at steps >= skip: {"values": {key: (T, ...)}, "count": (T,)
    samples per interval, "step": (T,), "sample_every": int}, or None if the file has none."""
    import h5py

    from dipjax import io
    with h5py.File(os.fspath(path), "r") as f:
        if io.IN_SCAN_GROUP not in f or "count" not in f[io.IN_SCAN_GROUP]:
            return None
        g = f[io.IN_SCAN_GROUP]
        step = g["count/step"][()]
        keep = step >= skip
        if not keep.any():
            return None
        values = {k: g[k]["value"][()][keep] for k in g if k != "count"}
        return dict(values=values, count=g["count/value"][()][keep], step=step[keep],
                    sample_every=int(g.attrs["sample_every"]))


class InScanSampler(NamedTuple):
    """The stresslet sums sampled inside the time-step scan (integrate.advance_frames' `sample`):
    Sigma^ICEP, Sigma^H ("stress") and the contact stress Sigma^P ("contact"), the same per-frame
    quantities analyze computes from saved frames. Hashable, so one compilation serves every run."""
    needs: frozenset = frozenset({"stress", "contact"})

    def __call__(self, scene, x, u, idx):
        q = frame_quantities(scene, self.needs, x, u, idx)
        return {key: q[key] for need in self.needs for key in IN_SCAN_KEYS[need]}


class _Streams(NamedTuple):
    """Static settings of the streaming observables of one analysis (hashable: a jit key)."""
    g: tuple | None            # (bins, r_max) of the cylindrical pair histogram
    correlators: tuple         # ((kind, window), ...) of MSD / C_uu
    n: int
    dt_frame: float

    def build(self):
        acc = {}
        if self.g is not None:
            acc["g"] = obs.histogram_accumulator("cylindrical", self.g[0], self.g[1])
        for kind, window in self.correlators:
            acc[kind] = obs.correlator_accumulator(kind, window, self.n, self.dt_frame)
        return acc


@functools.partial(jax.jit, static_argnames=("needs", "streams"))
def _analyze_chunk(carry, pos, vel, use, correlate, scene, needs, streams):
    """One chunk of frames under lax.scan: per-frame quantities (stacked) and the streaming states.

    carry = (neighbour list or None, {stream: state}); pos, vel (C, N, 3); use (C,): a real frame
    (padding and dropped frames are False); correlate (C,): feed the time correlators. Returns
    (carry, {key: (C, ...)}, overflow of the neighbour list in any used frame)."""
    acc = streams.build()

    def frame(c, xs):
        nbrs, states = c
        x, u, ok, corr = xs
        overflow = jnp.asarray(False)
        idx = None
        if nbrs is not None:
            nbrs = nbrs.update(jnp.mod(x, scene.box))
            overflow = ok & nbrs.did_buffer_overflow
            idx = nbrs.idx
        fused = "stress" in needs and "g" in acc
        q = frame_quantities(scene, needs - {"stress"} if fused else needs, x, u, idx)
        new = dict(states)
        if fused:   # stresslet sums and g in one pass over the pairs
            wrapped = jnp.mod(x, scene.box)
            e = scene.field / jnp.linalg.norm(scene.field)
            parts = (obs.stress.stresslet_pair_part(e, jnp.min(scene.box) / 2, x.dtype),
                     obs.structure.histogram_pair_part("cylindrical", streams.g[1], streams.g[0], x.dtype))
            (icep, hyd), counts = obs.run_pair_parts(parts, wrapped, scene.box, obs.pair_chunk(scene.n, None))
            q["icep"], q["h"] = icep / scene.volume, hyd / scene.volume
            g = obs.structure.add_frame_counts(states["g"], counts, scene.n, scene.box)
            new["g"] = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), g, states["g"])
        elif "g" in acc:
            g = acc["g"].update(states["g"], jnp.mod(x, scene.box), scene.box)
            new["g"] = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), g, states["g"])
        for kind in ("msd", "vacf"):
            if kind in acc:
                cs = acc[kind].update(states[kind], u if kind == "vacf" else x)
                new[kind] = jax.tree_util.tree_map(lambda a, b: jnp.where(ok & corr, a, b), cs, states[kind])
        return (nbrs, new), (q, overflow)

    carry, (q, overflow) = jax.lax.scan(frame, carry, (pos, vel, use, correlate))
    return carry, q, jnp.any(overflow)


def _scan_frames(trajectory, scene, needs, streams, skip, chunk, skip_bad_frames):
    """Run _analyze_chunk over the frames at steps >= skip, `chunk` frames per call (the last one
    padded, so that one compilation serves the run). Returns (stacked quantities of the used
    frames, final stream states, frames used, bad frames dropped)."""
    acc = streams.build()
    states = {k: a.init() for k, a in acc.items()}
    nf = neighbors.neighbor_fn(scene, near_list=False) if needs & LIST_NEEDS else None
    nbrs = None
    out, bad_frames, first_bad, seen = [], 0, None, 0
    for pos, vel, stp in _frames(trajectory, chunk):
        stp = np.asarray(stp)
        keep = stp >= skip
        pos, vel, stp = np.asarray(pos)[keep], np.asarray(vel)[keep], stp[keep]
        if len(stp) == 0:
            continue
        finite = np.all(np.isfinite(pos), axis=(1, 2)) & np.all(np.isfinite(vel), axis=(1, 2))
        if not finite.all():
            i = int(np.argmin(finite))
            if not skip_bad_frames:
                raise ValueError(f"frame at step {int(stp[i])} (frame {seen + i + 1} after skip) holds non-finite "
                                 "positions or velocities (the run went unstable there); pass "
                                 "--skip-bad-frames (skip_bad_frames=True) to drop such frames")
            bad_frames += int(np.sum(~finite))
            first_bad = int(stp[i]) if first_bad is None else first_bad
        seen += len(stp)
        correlate = finite & (stp < first_bad) if first_bad is not None else finite
        c = len(stp)
        pad = chunk - c
        x = np.where(finite[:, None, None], pos, 0.0)
        u = np.where(finite[:, None, None], vel, 0.0)
        if pad:
            x = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)])   # a real frame: no NaN in masked work
            u = np.concatenate([u, np.repeat(u[-1:], pad, axis=0)])
        use = np.concatenate([finite, np.zeros(pad, bool)])
        correlate = np.concatenate([correlate, np.zeros(pad, bool)])
        if nf is not None and nbrs is None:
            wrapped = jnp.mod(jnp.asarray(x[int(np.argmax(use))]), scene.box)
            nbrs = nf.allocate(wrapped)
        while True:
            new_carry, q, overflow = _analyze_chunk((nbrs, states), jnp.asarray(x), jnp.asarray(u), jnp.asarray(use),
                                                    jnp.asarray(correlate), scene, needs, streams)
            if not bool(overflow):
                break
            # a frame denser than the list was sized for: more room, and the chunk again
            nbrs = nf.allocate(wrapped, box=scene.box, capacity=neighbors.capacity_of(nbrs).grown(new_carry[0].error))
        nbrs, states = new_carry
        q = {k: np.asarray(v)[:c][finite] for k, v in q.items()}
        out.append(q)
    stacked = {k: np.concatenate([q[k] for q in out]) for k in out[0]} if out else {}
    return stacked, states, seen - bad_frames, bad_frames


# ---------------------------------------------------------------------------------------- analyze
def analyze(trajectory, scene: Scene | None = None, observables=None, *, skip: int = DEFAULT_SKIP,
            out=None, r_max: float | None = None, bins=(40, 40), max_lag: int | None = DEFAULT_MAX_LAG,
            chunk: int = 64, skip_bad_frames: bool = False, in_scan: bool = True):
    """Observables of a run with error bars, written to `out` (default: the run's file, if a path).

    trajectory: a dipjax Trajectory, the path of a dipjax H5MD file, or a list of paths of
    independent replicas of one scene (then see `combine`); scene: the run's Scene (read from the
    file when omitted); observables: names from OBSERVABLES (default: default_observables(scene)); skip: steps discarded as transient;
    r_max (default min(box)/2) and bins: the g grid (at most observables.MAX_HISTOGRAM_BINS bins);
    max_lag: frames of MSD/C_uu (default DEFAULT_MAX_LAG; None: all); skip_bad_frames: drop frames
    with non-finite positions or velocities (time correlators then stop at the first one) instead
    of refusing the run; in_scan: take the stresses and pressures from the file's in-scan samples
    (`dipjax run --sample-every`, read_in_scan) where it has them, else from the saved frames.

    Returns {name: {"value", "error", "step", "time", "units", "description", ...}}; time series
    also carry "tau" (frames, per element), "tau_time", "converged" (all elements), "frames_needed"
    and "steps_needed"; stresses with x-y symmetry carry "xx_minus_yy" (mean, error, significance).
    """
    if isinstance(trajectory, (list, tuple)):
        return combine(trajectory, observables, skip=skip, out=out, r_max=r_max, bins=bins, max_lag=max_lag,
                       chunk=chunk, skip_bad_frames=skip_bad_frames, in_scan=in_scan)
    unknown = [o for o in (observables or ()) if o not in REGISTRY]
    if unknown:
        raise ValueError(f"unknown observables {unknown}: choose from {OBSERVABLES}")
    if isinstance(skip, bool) or not isinstance(skip, (int, np.integer)) or skip < 0:
        raise ValueError(f"skip={skip!r} is not allowed: a non-negative number of steps is required")
    is_path = not hasattr(trajectory, "positions")
    if is_path:
        check_run_file(trajectory)
    if scene is None:
        scene = read_scene(trajectory) if is_path else trajectory.scene
    observables = default_observables(scene) if observables is None else tuple(observables)
    steps_all = _steps(trajectory)
    if len(steps_all) == 0:
        raise ValueError("the run holds no frames (it stopped before its first save): nothing to analyze")
    used = steps_all[steps_all >= skip]
    if len(used) < 2:
        raise ValueError(f"only {len(used)} frame(s) at or after step {skip}: at least 2 are needed "
                         f"(the run has steps {steps_all.min()}..{steps_all.max()}); lower skip")
    needs = set().union(*(REGISTRY[o].needs for o in observables))
    dt = float(scene.dt)
    save_every = int(used[1] - used[0])
    dt_frame = save_every * dt
    box = scene.box
    r_max = float(min(np.asarray(box)) / 2) if r_max is None else float(r_max)
    window = len(used) if max_lag is None else max(2, min(int(max_lag), len(used)))
    streams = _Streams(g=(tuple(int(b) for b in bins), r_max) if "g" in needs else None,
                       correlators=tuple((k, window) for k in ("msd", "vacf") if k in needs), n=scene.n,
                       dt_frame=dt_frame)
    if "g" in needs:
        obs.histogram_accumulator("cylindrical", tuple(bins), r_max)    # bad bins / r_max: one clear line
        obs.structure._check_r_max(r_max, np.asarray(box))
    frame_needs = frozenset(needs) & frozenset(FRAME_QUANTITIES)
    scanned = read_in_scan(trajectory, skip) if (in_scan and is_path) else None
    from_scan = frozenset(k for k in frame_needs if scanned is not None and k in IN_SCAN_KEYS
                          and all(key in scanned["values"] for key in IN_SCAN_KEYS[k]))
    if (frame_needs - from_scan) or streams.g is not None or streams.correlators:
        # a short run's one chunk is its own length: no padded frames computed for nothing
        q, states, good, bad_frames = _scan_frames(trajectory, scene, frame_needs - from_scan, streams, skip,
                                                   max(1, min(int(chunk), len(used))), skip_bad_frames)
    else:    # every requested series was sampled in the scan: the frames are not needed
        q, states, good, bad_frames = {}, {}, len(used), 0
    if good < 2:
        raise ValueError(f"only {good} finite frame(s) after skip: at least 2 are needed")
    acc = streams.build()
    series_names = [o for o in observables if REGISTRY[o].series is not None]
    samples, sources = {}, {}
    for o in series_names:
        if REGISTRY[o].needs <= from_scan:
            values = scanned["values"]
            sources[o] = (f"in-scan samples every {scanned['sample_every']} steps, as means over each save interval "
                          f"({int(np.median(scanned['count']))} samples each)")
        else:
            values = q
            sources[o] = "saved frames"
        count = len(next(iter(values.values())))
        samples[o] = np.stack([np.asarray(REGISTRY[o].series({k: v[i] for k, v in values.items()}))
                               for i in range(count)])
    diffs = {o: samples[o][:, 0, 0] - samples[o][:, 1, 1] for o in _STRESSES if o in series_names}
    last_step = int(used[-1])
    meta = dict(step=last_step, time=last_step * dt)
    results = {}
    symmetric = _xy_symmetric(scene)
    for o in series_names:
        est = obs.mean_error(samples[o])
        results[o] = _series_result(est, save_every, dt_frame, meta)
        results[o]["samples"], results[o]["series_length"] = sources[o], len(samples[o])
        if o in diffs and symmetric:
            d = obs.mean_error(diffs[o])
            sig = float(abs(d.mean) / d.error) if float(d.error) > 0 else (0.0 if float(d.mean) == 0 else math.inf)
            results[o]["xx_minus_yy"] = dict(value=float(d.mean), error=float(d.error), significance=sig,
                                              converged=bool(d.converged))
            if sig > SYMMETRY_SIGMAS:
                warnings.warn(f"{o}: xx - yy = {float(d.mean):.3g} +- {float(d.error):.2g} is {sig:.1f} sigma from 0 "
                              "although x and y are equivalent: the error bars are too small (run longer, or "
                              "combine replicas)", stacklevel=2)
    if "g" in states:
        dist = acc["g"].finalize(states["g"])
        g, mask = np.asarray(dist.g), np.asarray(dist.valid)
        if "pair_distribution" in observables:
            results["pair_distribution"] = dict(value=g, error=None, **meta, edges=[np.asarray(e) for e in dist.edges])
        if "entropy" in observables:
            results["entropy"] = dict(
                value=np.asarray(obs.normalized_entropy_deviation(jnp.asarray(g), jnp.asarray(mask))), error=None,
                **meta, shannon=np.asarray(obs.shannon_entropy(jnp.asarray(g), jnp.asarray(mask))))
    if "msd" in states:
        t, m = acc["msd"].finalize(states["msd"])
        if "msd" in observables:
            results["msd"] = dict(value=np.asarray(m), error=None, step=None, time=np.asarray(t))
        if "crossover_time" in observables:
            u2 = obs.correlator_lag_zero(states["vacf"])
            t_c = [float(obs.crossover_time(t, m[:, d], u2[d])) for d in range(3)]
            results["crossover_time"] = dict(value=np.asarray(t_c), error=None, **meta, components=("x", "y", "z"))
    if "vacf" in states:
        t, c = (np.asarray(a) for a in acc["vacf"].finalize(states["vacf"]))
        if "vacf" in observables:
            results["vacf"] = dict(value=c, error=None, step=None, time=t)
        if "relaxation_time" in observables:
            ok = np.isfinite(c[:, 0])
            tau = [float(obs.relaxation_time(jnp.asarray(t[ok]), jnp.asarray(c[ok, d]))) if ok.sum() >= 5 else math.nan
                   for d in (0, 2)]
            results["relaxation_time"] = dict(value=np.asarray(tau), error=None, **meta, components=("x", "z"))
    for name, r in results.items():
        r["units"], r["description"] = REGISTRY[name].units, REGISTRY[name].description
        r["frames"], r["bad_frames"] = good, bad_frames
    target = out if out is not None else (trajectory if is_path else None)
    if target is not None:
        write_results(target, scene, results)
    return results


def _xy_symmetric(scene) -> bool:
    """Field along z and Lx = Ly: x and y are equivalent directions."""
    e = np.asarray(scene.field, float)
    e = e / np.linalg.norm(e)
    b = np.asarray(scene.box, float)
    return bool(np.allclose(e, [0.0, 0.0, 1.0], atol=1e-12) and abs(b[0] - b[1]) <= 1e-12 * b[0])


def _series_result(est, save_every, dt_frame, meta):
    tau = np.asarray(est.tau)
    need = np.asarray(est.samples_needed)
    return dict(value=np.asarray(est.mean), error=np.asarray(est.error), **meta, tau=tau, tau_time=tau * dt_frame,
                converged=bool(np.all(est.converged)), frames_needed=int(np.max(need)),
                steps_needed=int(np.max(need)) * save_every)


# --------------------------------------------------------------------------------------- replicas
def combine(paths, observables=None, *, out=None, **kwargs):
    """Analyze independent replicas of one scene (each into its own file) and combine them.

    paths: >= 2 run files whose Scenes are identical (else a ValueError naming the field). Time
    series get observables.combine_replicas: "value" and "error" (from the replica spread with >= 4
    replicas), "spread_error", "single_error", "chi2" (~1 when the single-run errors are honest),
    "error_source", "runs_converged" (every replica converged), "converged" (the error is supported:
    from the replica spread, or every replica converged); arrays (g, MSD, C_uu, relaxation times)
    are averaged, with the spread error where there are >= 2 finite values. Written to `out` if
    given. kwargs: as for analyze.
    """
    from dipjax import io

    paths = [os.fspath(p) for p in paths]
    if len(paths) < 2:
        raise ValueError(f"combining replicas needs at least 2 run files, got {len(paths)}")
    if len(set(map(os.path.realpath, paths))) != len(paths):
        raise ValueError("the same run file is given twice: replicas must be independent runs")
    scenes = [read_scene(p) for p in paths]
    for p, s in zip(paths[1:], scenes[1:]):
        diff = io.scene_differences(scenes[0], s)
        if diff:
            raise ValueError(f"{p} is not a replica of {paths[0]}: its scene differs ({'; '.join(diff)})")
    runs = [analyze(p, s, observables, **kwargs) for p, s in zip(paths, scenes)]
    results = {}
    for name in runs[0]:
        rs = [r[name] for r in runs]
        base = {k: v for k, v in rs[0].items()
                if k in ("units", "description", "edges", "components", "time", "step", "samples")}
        if REGISTRY[name].series is not None:
            est = obs.combine_replicas([r["value"] for r in rs], [r["error"] for r in rs])
            results[name] = dict(base, value=est.mean, error=est.error, spread_error=est.spread_error,
                                 single_error=est.single_error, chi2=est.chi2, error_source=est.source,
                                 replicas=est.replicas, runs_converged=all(r["converged"] for r in rs),
                                 # the spread of >= MIN_REPLICAS_SPREAD independent means needs no tau
                                 converged=est.source == "replica spread" or all(r["converged"] for r in rs),
                                 tau=np.max([r["tau"] for r in rs], axis=0),
                                 steps_needed=max(r["steps_needed"] for r in rs))
            if "xx_minus_yy" in rs[0]:
                d = obs.combine_replicas([[r["xx_minus_yy"]["value"]] for r in rs],
                                         [[r["xx_minus_yy"]["error"]] for r in rs])
                err = float(d.error[0])
                results[name]["xx_minus_yy"] = dict(value=float(d.mean[0]), error=err,
                                                    significance=abs(float(d.mean[0])) / err if err > 0 else 0.0)
        else:
            vals = np.stack([np.asarray(r["value"], float) for r in rs])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(vals, axis=0)
                count = np.sum(np.isfinite(vals), axis=0)
                spread = np.where(count >= 2, np.nanstd(vals, axis=0, ddof=1) / np.sqrt(np.maximum(count, 1)), np.nan)
            results[name] = dict(base, value=mean, error=spread, error_source="replica spread", replicas=len(rs))
    if out is not None:
        write_results(out, scenes[0], results)
    return results


# ---------------------------------------------------------------------------------------- writing
def write_results(path, scene: Scene, results: dict) -> None:
    """Write results to /observables/<name>/{value, error, step, time} of an H5MD file, with `units`
    and `description` on every group and dataset, and the error bookkeeping as group attributes."""
    import h5py

    from dipjax import io
    mode = "a" if os.path.exists(path) else "w"
    with io.TrajectoryWriter(path, scene, mode=mode) as w:
        for name, r in results.items():
            w.write_observable(name, r["value"], error=r.get("error"), step=r.get("step"), time=r.get("time"))
            if name == "pair_distribution":
                for axis, edges in zip(("s", "z"), r["edges"]):
                    w.write_observable(f"pair_distribution_{axis}_edges", edges)
    with h5py.File(path, "a") as f:
        for name, r in results.items():
            g = f["observables"][name]
            _describe(g, r["units"], r["description"], TIME_UNITS)
            for key in ("tau", "tau_time", "converged", "frames_needed", "steps_needed", "frames", "bad_frames",
                    "samples", "series_length",
                        "spread_error", "single_error", "chi2", "error_source", "replicas", "runs_converged"):
                if r.get(key) is not None:
                    g.attrs[key] = np.asarray(r[key]) if not isinstance(r[key], str) else r[key]
            if "tau" in r:
                g.attrs["tau_units"] = "frames"
            for key, v in r.get("xx_minus_yy", {}).items():
                g.attrs[f"xx_minus_yy_{key}"] = v
            if name == "pair_distribution":
                for axis in ("s", "z"):
                    _describe(f["observables"][f"pair_distribution_{axis}_edges"], "a",
                              f"bin edges of g along {axis}", TIME_UNITS)


def _describe(group, units, description, time_units):
    group.attrs["units"], group.attrs["description"] = units, description
    for key in group:
        ds = group[key]
        if key == "value":
            ds.attrs["units"], ds.attrs["description"] = units, description
        elif key == "error":
            ds.attrs["units"], ds.attrs["description"] = units, "standard error of value (1 sigma)"
        elif key == "step":
            ds.attrs["units"], ds.attrs["description"] = "1", "last time step used"
        elif key == "time":
            ds.attrs["units"], ds.attrs["description"] = time_units, "simulation time of the last step used, or the lags"


# ---------------------------------------------------------------------------------------- summary
def format_summary(results: dict, header: str) -> str:
    """The printed summary of analyze's (or combine's) results: one line per observable, errors that
    the data cannot support marked as lower bounds with the run length they ask for, the replica
    error source, and broken x-y symmetry."""
    lines = [header]
    short, broken, scattered = [], [], []
    for name, r in results.items():
        v = np.asarray(r["value"])
        e = None if r.get("error") is None else np.asarray(r["error"])
        lower = r.get("converged") is False
        mark = " (lower bound)" if lower else ""
        if v.ndim == 0 and e is not None:
            text = f"{float(v):.5g} +- {float(e):.2g}{mark}"
        elif v.ndim == 0:
            text = f"{float(v):.5g}"
        elif v.shape == (3, 3) and e is not None:
            text = "diag " + "  ".join(f"{a} {v[i, i]:.4g} +- {e[i, i]:.2g}" for i, a in enumerate(("xx", "yy", "zz")))
            text += mark
        elif "components" in r and v.ndim == 1 and len(r["components"]) == v.size:
            text = "  ".join(f"{a} {x:.4g}" for a, x in zip(r["components"], v.tolist()))
        else:
            text = f"array {v.shape}"
        if r.get("units") and r["units"] != "1":
            text += f"  [{r['units']}]"
        if "tau" in r and "replicas" not in r:
            text += f"  tau {float(np.max(r['tau'])):.3g} frames"
        sym = r.get("xx_minus_yy")
        if sym is not None:
            text += f"  xx-yy {sym['value']:.2g} +- {sym['error']:.2g} ({sym['significance']:.1f} sigma)"
            if sym["significance"] > SYMMETRY_SIGMAS:
                broken.append(name)
        if "replicas" in r and "chi2" in r:
            chi2 = np.asarray(r["chi2"])
            text += f"  chi2/dof {float(np.nanmax(chi2)):.2g}"
            if _replicas_inconsistent(chi2, int(r["replicas"])):
                scattered.append(name)
        lines.append(f"  {name:17s} {text}")
        if lower:
            short.append((name, r["steps_needed"]))
    sources = {r["error_source"] for r in results.values() if "error_source" in r and "chi2" in r}
    if sources:
        reps = next(r["replicas"] for r in results.values() if "replicas" in r)
        lines.append(f"  errors: {', '.join(sorted(sources))} of {reps} replicas; chi2/dof compares the replica "
                     "spread with the single-run errors (about 1 when those are honest)")
    elif any("tau" in r for r in results.values()):
        lines.append("  errors: 1 sigma from the integrated autocorrelation time (Sokal window, as emcee)")
    used = sorted({r["samples"] for r in results.values() if "samples" in r})
    if used:
        lines.append(f"  time series from: {'; '.join(used)}")
    if short:
        worst = max(s for _, s in short)
        lines.append(f"  unconverged ({', '.join(n for n, _ in short)}): the run is shorter than "
                     f"{obs.MIN_TAUS:g} correlation times, so those errors are lower bounds; the observed "
                     f"correlation asks for at least {worst} steps after the transient")
    if broken:
        lines.append(f"  warning: x-y symmetry broken beyond {SYMMETRY_SIGMAS:g} sigma in {', '.join(broken)}: "
                     "the error bars are too small (run longer, or combine replicas)")
    if scattered:
        lines.append(f"  warning: the replicas scatter more than their single-run errors allow in {', '.join(scattered)} "
                     f"(chi2 tail probability < {REPLICA_CONSISTENCY_P:g}): each run is correlated beyond its "
                     "estimated tau, so single-run errors are too small; the errors above come from the spread")
    return "\n".join(lines)


def _replicas_inconsistent(chi2_per_dof, replicas: int) -> bool:
    """Whether R replicas scatter beyond their single-run errors: some component's chi2 (R - 1 degrees
    of freedom) has a tail probability below REPLICA_CONSISTENCY_P / (number of components)."""
    from scipy.stats import chi2

    values = np.asarray(chi2_per_dof, float).reshape(-1)
    values = values[np.isfinite(values)]
    if replicas < 2 or values.size == 0:
        return False
    dof = replicas - 1
    return bool(np.min(chi2.sf(values * dof, dof)) < REPLICA_CONSISTENCY_P / values.size)
