"""Host driver: `simulate` runs chunks of frames (integrate.advance_frames), saves them (H5MD,
through dipjax.io), checkpoints, reports progress, rebuilds the neighbour list on overflow
(recomputing the chunk, so no pair is ever dropped), stops with a clear error on NaN/Inf or an
unstable step, and stops cleanly on SIGINT/SIGTERM, keeping the last good state.

Nothing is lost on an interrupt or a kill. Per chunk, the frames are appended to the H5MD file and
flushed *before* the checkpoint (state at the end of the chunk) atomically replaces the previous
one, so the file always holds every frame up to the checkpoint; `resume` truncates frames beyond
it, drops the results `analyze` wrote into the file (they describe fewer frames), and continues bit
for bit. A run id (uuid) stored in both the file and its checkpoint ties them
together: a new run removes the old checkpoint, and a checkpoint of another run is refused.

Pieces a batch driver reuses: `stop_on_signals` (a context manager installing SIGINT/SIGTERM
handlers; `.stop_requested()` is checked between chunks), `wait` (block on a JAX array while
still answering signals), `new_run_id`, `check_memory`, `default_checkpoint_every`,
`check_dt` and `RunInterrupted`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import signal
import sys
import threading
import time as _time
import uuid
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import contact, mobility, neighbors, tuning
from dipjax.integrate import MAX_STEP_DISPLACEMENT, State, advance_frames, init_state, rebuild, wrap
from dipjax.scene import Scene

_velocity = mobility.evaluate  # far and near field as two programs: the far one is the run-start check's
_max_overlap = jax.jit(contact.max_overlap)

#: The default checkpoint interval aims at about this much wall time between checkpoints (s).
CHECKPOINT_SECONDS = 30.0
#: Wall seconds per sphere and step used to turn CHECKPOINT_SECONDS into steps: twice the measured
#: 1.8e-5 s (1000 spheres at 55 steps/s on this project's 2-core CPU, benchmarks/results/step.json),
#: so that a loaded machine still checkpoints within about 30 s. A GPU checkpoints more often.
SECONDS_PER_SPHERE_STEP = 4e-5
#: A sphere moving this far (radii) per step at the typical velocity is what `suggested_dt` aims at.
TYPICAL_STEP_DISPLACEMENT = 0.01
#: Warn before the run when dt exceeds suggested_dt by this factor.
DT_WARNING_FACTOR = 5.0
#: Float64 resolves positions to 2.2e-16 |x|; beyond this |x| (radii) it resolves less than 1e-10.
MAX_COORDINATE = 4.0e5


class RunInterrupted(Exception):
    """Raised by `simulate` after a SIGINT/SIGTERM stopped it cleanly at a chunk boundary.

    signum: the signal; step: the last completed step (the checkpoint's); checkpoint: its path or
    None; trajectory: the frames of this call up to that step."""

    def __init__(self, signum, step, checkpoint, trajectory):
        self.signum, self.step, self.checkpoint, self.trajectory = signum, step, checkpoint, trajectory
        where = f"; every frame up to it and the checkpoint {checkpoint} are saved" if checkpoint else ""
        super().__init__(f"interrupted by {signal.Signals(signum).name} at step {step}{where}")


class UnstableRunError(FloatingPointError):
    """The time step did not resolve the motion (see integrate.MAX_STEP_DISPLACEMENT)."""


@dataclasses.dataclass
class Trajectory:
    """Saved frames of a run: positions (T, N, 3) unwrapped, velocities (T, N, 3), steps (T,),
    times (T,), the scene, the final state, and health: max_displacement (largest one-step move of a
    sphere, radii), max_overlap (deepest overlap left after any step, radii), max_sweeps (most
    contact sweeps of a step), contact_capped_chunks (chunks where contact stopped at its cap)."""

    positions: np.ndarray
    velocities: np.ndarray
    steps: np.ndarray
    times: np.ndarray
    scene: Scene
    final_state: State | None = None
    health: dict | None = None


# ----------------------------------------------------------------------------- signals
class StopFlag:
    """Set by the handlers of `stop_on_signals`; the driver polls it between chunks."""

    def __init__(self):
        self.signum: int | None = None

    def stop_requested(self) -> bool:
        return self.signum is not None


_active_flag: StopFlag | None = None


@contextlib.contextmanager
def stop_on_signals(signals=(signal.SIGINT, signal.SIGTERM)):
    """Install handlers that turn the first SIGINT/SIGTERM into a stop request (yields a StopFlag).

    A second signal exits at once (os._exit(128 + signum), no cleanup: what was flushed and
    checkpointed before stays valid). Nested uses share the outer flag; off the main thread (where
    Python cannot install handlers) the flag is never set. The previous handlers come back on exit.
    """
    global _active_flag
    if _active_flag is not None:
        yield _active_flag
        return
    flag = StopFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, _frame):
        name = signal.Signals(signum).name
        if flag.signum is not None:
            os.write(2, f"dipjax: second {name}: exiting now; the run file keeps every frame up to its "
                        "last checkpoint\n".encode())
            os._exit(128 + signum)
        flag.signum = signum
        os.write(2, f"dipjax: {name} received: stopping after the current chunk and saving a checkpoint "
                    "(send it again to exit at once)\n".encode())

    previous = {s: signal.signal(s, handler) for s in signals}
    _active_flag = flag
    try:
        yield flag
    finally:
        _active_flag = None
        for s, h in previous.items():
            signal.signal(s, h)


def wait(x, poll_s: float = 0.02):
    """Block until the JAX array x is computed, returning to Python every poll_s so that signal
    handlers run (a plain block inside XLA defers them to the end of the chunk)."""
    while not x.is_ready():
        _time.sleep(poll_s)
    return x


def new_run_id() -> str:
    """A fresh run id (uuid4 hex), stored in a run's file and in its checkpoints."""
    return uuid.uuid4().hex


# ----------------------------------------------------------------------------- checks
def check_positions(scene: Scene, positions, nbrs=None) -> np.ndarray:
    """Validate initial positions: shape (N, 3), finite, not far outside the box, no coincident
    centres, no overlap deeper than 1e-6, inside walls. Returns them as float64 with the periodic
    coordinates wrapped into the box.

    nbrs: a neighbour list already built for these positions (else one is allocated)."""
    x = _checked_coordinates(scene, positions)
    if nbrs is None:
        nbrs = neighbors.neighbor_fn(scene).allocate(jnp.asarray(np.mod(x, np.asarray(scene.box))), box=scene.box)
    _check_overlap(scene, x, nbrs)
    return x


def _checked_coordinates(scene: Scene, positions) -> np.ndarray:
    """check_positions without the overlap test (which needs a neighbour list)."""
    x = np.asarray(_as_float_array(positions, "positions"))
    if x.shape != (scene.n, 3):
        raise ValueError(f"positions has shape {x.shape}: the scene needs ({scene.n}, 3)")
    if not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0][0]
        raise ValueError(f"positions contain NaN or Inf (first at sphere {bad}): every coordinate must be finite")
    largest = float(np.max(np.abs(x)))
    if largest > MAX_COORDINATE:
        raise ValueError(f"positions reach |x| = {largest:.3g} radii, where float64 resolves only "
                         f"{np.spacing(largest):.1e} radii: give coordinates within the box "
                         f"(|x| <= {MAX_COORDINATE:.0e})")
    box = np.asarray(scene.box, dtype=float)
    periodic = np.array([True, True, not scene.walls])
    x = np.where(periodic, np.mod(x, box), x)
    if scene.walls:
        lz = float(box[2])
        z = x[:, 2]
        if np.any(z < 1 - 1e-6) or np.any(z > lz - 1 + 1e-6):
            raise ValueError(f"sphere centres must lie in [1, Lz - 1] = [1, {lz - 1:g}] between the walls; "
                             f"found z in [{z.min():g}, {z.max():g}]")
    from scipy.spatial import cKDTree

    pairs = cKDTree(np.mod(x, box), boxsize=box).query_pairs(1e-9, output_type="ndarray")
    if len(pairs):
        i, j = sorted(int(k) for k in pairs[0])
        raise ValueError(f"spheres {i} and {j} have coincident centres ({len(pairs)} such pair(s)): "
                         "centres must be at least 2 radii apart")
    return x


def _check_overlap(scene: Scene, x: np.ndarray, nbrs) -> None:
    depth = float(_max_overlap(jnp.asarray(x), nbrs.idx, scene))
    if not depth <= 1e-6:
        raise ValueError(f"initial spheres overlap by up to {depth:.3g} radii: overlaps deeper than 1e-6 are not "
                         "allowed (use dipjax.packing.pack for a hard-sphere configuration)")


def _as_float_array(value, name):
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers, not {type(value).__name__}") from None


def _check_int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        kind = "a non-negative" if minimum == 0 else "a positive"
        raise ValueError(f"{name}={value!r} is not allowed: {kind} integer is required")
    return int(value)


def suggested_dt(scene: Scene) -> float:
    """A time step moving a sphere at the suspension's velocity scale (tuning) by
    TYPICAL_STEP_DISPLACEMENT per step; inf when nothing drives the spheres."""
    if not scene.far_field:
        return math.inf
    scale = tuning._scale(scene.n / float(scene.volume), *scene.kernel_coefficients)
    return TYPICAL_STEP_DISPLACEMENT / scale


def check_dt(scene: Scene) -> None:
    """Warn when dt is clearly too large for the velocity scale, or when nothing moves the spheres."""
    if not scene.far_field:
        warnings.warn("DEP and ICEP are both off: no velocity drives the spheres, so nothing will move",
                      stacklevel=3)
        return
    dt, good = float(scene.dt), suggested_dt(scene)
    if dt > DT_WARNING_FACTOR * good:
        warnings.warn(f"dt={dt:g} moves a sphere by about {dt / good * TYPICAL_STEP_DISPLACEMENT:.2g} radii per step "
                      f"at this suspension's velocity scale; the run is likely unstable: use dt <= {good:.2g}",
                      stacklevel=3)


def memory_estimate(scene: Scene, frames_per_chunk: int = 1) -> dict[str, float]:
    """Bytes a run of the scene needs, by part (a generous model of the arrays XLA keeps live).

    Neighbour list (N, M) and the pair arrays built over it (~12 reals per slot: displacements,
    kernels, near-field coefficients); the mesh (three complex fields and their transforms); the
    spreading/interpolation stencils (order^3 weights and indices per sphere and component); the
    chunk's frames; and the initial packing (kd-tree and work arrays, ~40 reals per sphere).
    """
    n, itemsize = int(scene.n), np.dtype(scene.dtype).itemsize
    density = n / float(scene.volume)
    slots = min(n, neighbors.ROW_CAPACITY_MULTIPLIER * density * 4.0 / 3.0 * math.pi * scene.list_cutoff ** 3 + 1)
    grid = float(np.prod(scene.grid)) if scene.far_field else 0.0
    return dict(neighbour_list=n * slots * (4 + 12 * itemsize),
                mesh=grid * 3 * 2 * itemsize * 4,
                stencils=n * 3 * scene.order ** 3 * (itemsize + 4) if scene.far_field else 0.0,
                frames=frames_per_chunk * n * 6 * itemsize,
                packing=n * 40 * 8.0)


def available_memory() -> float:
    """Bytes available to this run: the device memory limit on an accelerator, else MemAvailable."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        if "bytes_limit" in stats:
            return float(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def check_memory(scene: Scene, frames_per_chunk: int = 1) -> None:
    """Refuse (ValueError) a run whose `memory_estimate` exceeds the available memory."""
    parts = memory_estimate(scene, frames_per_chunk)
    need, have = sum(parts.values()), available_memory()
    if need > have:
        biggest = max(parts, key=parts.get)
        raise ValueError(f"n={scene.n} needs about {need / 1e9:.3g} GB (mostly the {biggest.replace('_', ' ')}, "
                         f"{parts[biggest] / 1e9:.3g} GB) but {have / 1e9:.3g} GB of memory is available: "
                         "use fewer spheres")


def default_checkpoint_every(n: int, save_every: int) -> int:
    """Steps between checkpoints: about CHECKPOINT_SECONDS of work, a multiple of save_every.

    A pure function of (n, save_every), never of a timing, so that the chunk boundaries (where the
    neighbour list is rebuilt) and hence the trajectory's bits are reproducible."""
    steps = int(CHECKPOINT_SECONDS / (SECONDS_PER_SPHERE_STEP * max(int(n), 1)))
    return max(save_every, steps // save_every * save_every)


# ----------------------------------------------------------------------------- progress
class _Progress:
    """A one-line progress report with steps/s and ETA (tqdm when available and wanted)."""

    def __init__(self, total, initial, enabled, unit="step"):
        self.total, self.done, self.enabled, self.unit = total, initial, enabled, unit
        self.t0 = _time.perf_counter()
        self.start = initial
        self.bar = None
        if enabled:
            try:
                from tqdm.auto import tqdm
                self.bar = tqdm(total=total, initial=initial, unit=unit, dynamic_ncols=True, file=sys.stderr)
            except ImportError:
                self.bar = None

    def update(self, n):
        self.done += n
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(n)
            return
        rate = (self.done - self.start) / max(_time.perf_counter() - self.t0, 1e-9)
        eta = (self.total - self.done) / max(rate, 1e-9)
        print(f"{self.unit} {self.done}/{self.total}  {rate:.1f} {self.unit}s/s  ETA {eta:.0f} s", file=sys.stderr,
              flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()

    @property
    def rate(self):
        return (self.done - self.start) / max(_time.perf_counter() - self.t0, 1e-9)


# ----------------------------------------------------------------------------- simulate
def simulate(scene: Scene, positions, steps: int, *, save_every: int = 50, key=None, out=None,
             resume: bool = False, chunk_steps: int | None = None, progress: bool = False,
             parameters: dict | None = None, overwrite: bool = False, handle_signals: bool = True,
             on_chunk=None, sample_every: int | None = None, check_ewald: bool = True) -> Trajectory:
    """Run `steps` AB2 steps from `positions`, saving a frame every `save_every` steps.

    Frames are taken at steps 0, save_every, ..., steps. With `out` (a path), frames go to an H5MD
    file, flushed after every chunk of `chunk_steps` steps (default `default_checkpoint_every`,
    about 30 s of work), with a checkpoint `out + ".ckpt"` written after the frames, from which
    `resume=True` continues bit-identically (save_every, chunk_steps and `parameters` other than
    steps and command must then match the original run; steps may grow). An existing `out` is
    refused unless `overwrite=True`. With `handle_signals`, SIGINT/SIGTERM stop the run after the
    current chunk (checkpoint written) by raising RunInterrupted; one that arrives during the last
    chunk is raised again once the complete run is saved. `on_chunk(step, health, positions)`,
    if given, is called after every chunk with the step reached, that chunk's health (see
    integrate.advance_frames; host scalars) and the frames' positions (F, N, 3). Returns a Trajectory of
    the frames of this call (all frames of the file when resuming).
    `sample_every` (a divisor of save_every): also sample the stresses (analysis.InScanSampler)
    every sample_every steps inside the scan; their means over each save interval go to the file's
    /observables/in_scan (which analyze then prefers to the frames). Needs `out`.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a dipjax.Scene, not {type(scene).__name__}")
    steps = _check_int("steps", steps, 0)
    save_every = _check_int("save_every", save_every, 1)
    if chunk_steps is not None:
        chunk_steps = _check_int("chunk_steps", chunk_steps, 1)
    if steps % save_every:
        raise ValueError(f"steps={steps} is not allowed: it must be a multiple of save_every={save_every}")
    if not math.isfinite(float(scene.dt)) or float(scene.dt) <= 0:
        raise ValueError(f"scene.dt={float(scene.dt)!r} is not allowed: the time step must be positive")
    if resume and out is None:
        raise ValueError("resume=True needs out=<the run's file> to find its checkpoint")
    if parameters is not None and not isinstance(parameters, dict):
        raise ValueError(f"parameters must be a dict or None, not {type(parameters).__name__}")
    sampler = None
    if sample_every is not None:
        sample_every = _check_int("sample_every", sample_every, 1)
        if save_every % sample_every:
            raise ValueError(f"sample_every={sample_every} is not allowed: it must divide save_every={save_every}")
        if out is None:
            raise ValueError("sample_every needs out=<a file>: the in-scan samples are stored there")
        from dipjax.analysis import InScanSampler
        sampler = InScanSampler()
    from dipjax import io

    nf = neighbors.neighbor_fn(scene)
    checkpoint = None if out is None else os.fspath(out) + ".ckpt"
    params = dict(parameters or {}, steps=steps, save_every=save_every)
    if sample_every is not None:
        params["sample_every"] = sample_every
    if resume:
        if check_ewald:
            scene, nf = _ewald_of_checkpoint(checkpoint, scene, nf)
        state, run_id, chunk_steps = _resume(out, checkpoint, scene, nf, save_every, chunk_steps, params)
        check_memory(scene, max(1, chunk_steps // save_every))
        writer = io.TrajectoryWriter(out, scene, parameters=params, mode="a", run_id=run_id)
    else:
        if out is not None:
            refuse_existing(out, overwrite)
        chunk_steps = chunk_steps or default_checkpoint_every(scene.n, save_every)
        check_memory(scene, max(1, chunk_steps // save_every))
        x = _checked_coordinates(scene, positions)
        check_dt(scene)
        fresh = init_state(scene, x, key, nf)
        state = _restore(_state_arrays(fresh), scene, nf, neighbors.capacity_of(fresh.nbrs))
        if check_ewald:
            scene, nf, state = _checked_ewald(scene, x, key, nf, state)
        _check_overlap(scene, x, state.nbrs)
        writer, run_id = None, None
        if out is not None:
            if os.path.exists(checkpoint):
                os.remove(checkpoint)  # a new run never inherits an old run's checkpoint
            run_id = new_run_id()
            writer = io.TrajectoryWriter(out, scene, parameters=params, mode="w", run_id=run_id)
    meta = dict(run_id=run_id, save_every=save_every, chunk_steps=chunk_steps,
                parameters=_resume_parameters(params))
    start = int(state.step)
    if start > steps:
        raise ValueError(f"the checkpoint is at step {start}, beyond steps={steps}")
    frames_pos, frames_vel, frames_step = [], [], []
    bar = _Progress(steps, start, progress)
    chunk_frames = max(1, chunk_steps // save_every)
    capacity = neighbors.capacity_of(state.nbrs)
    dt = float(scene.dt)
    health = dict(max_displacement=0.0, max_overlap=0.0, max_sweeps=0, contact_capped_chunks=0)
    guard = stop_on_signals() if handle_signals else contextlib.nullcontext(StopFlag())
    try:
        with guard as flag:
            if checkpoint and not resume:
                _save_state(checkpoint, state, scene, capacity, meta)
            while int(state.step) < steps and not flag.stop_requested():
                n_frames = min(chunk_frames, (steps - int(state.step)) // save_every)
                new, frames, overflow, bad, chunk_health = advance_frames(state, scene, n_frames, save_every,
                                                                          sampler, sample_every or 1)
                while bool(wait(overflow)):  # rebuild with more room and recompute the chunk
                    capacity = capacity.grown(new.nbrs.error)
                    state = dataclasses.replace(state, nbrs=nf.allocate(wrap(state.positions, scene), box=scene.box,
                                                                        capacity=capacity))
                    new, frames, overflow, bad, chunk_health = advance_frames(state, scene, n_frames, save_every,
                                                                              sampler, sample_every or 1)
                pos, vel, stp = (np.asarray(f) for f in frames[:3])
                samples = {k: np.asarray(v) for k, v in frames[3].items()} if sampler is not None else None
                bad, unstable = int(bad), int(chunk_health["unstable_step"])
                _accumulate(health, chunk_health)
                if on_chunk is not None:
                    on_chunk(int(new.step), {k: np.asarray(v).item() for k, v in chunk_health.items()}, pos)
                if bad >= 0 or unstable >= 0:
                    first = min(s for s in (bad, unstable) if s >= 0)
                    good = stp <= first  # the frame at the start of the bad step's block is still good
                    _store(writer, frames_pos, frames_vel, frames_step, pos[good], vel[good], stp[good], dt)
                    raise _failure(first, bad, chunk_health, scene, int(state.step), checkpoint)
                if samples is not None:   # before the frames, whose flush then covers them
                    for i, s in enumerate(stp):
                        writer.append_samples(int(s), float(s) * dt, {k: v[i] for k, v in samples.items()},
                                              sample_every)
                _store(writer, frames_pos, frames_vel, frames_step, pos, vel, stp, dt)
                # Rebuilding at every chunk boundary makes the list a pure function of the positions,
                # so a resumed run is bit-identical to an uninterrupted one.
                state = dataclasses.replace(new, nbrs=rebuild(new.nbrs, wrap(new.positions, scene), scene.box))
                if checkpoint:  # after the frames are flushed: the file always covers the checkpoint
                    _save_state(checkpoint, state, scene, capacity, meta)
                bar.update(n_frames * save_every)
            if int(state.step) < steps:
                trajectory = _trajectory(frames_pos, frames_vel, frames_step, dt, scene, state, health)
                raise RunInterrupted(flag.signum, int(state.step), checkpoint, trajectory)
            final_u = np.asarray(_velocity(state.positions, state.nbrs.idx, scene))
            _store(writer, frames_pos, frames_vel, frames_step, np.asarray(state.positions)[None], final_u[None],
                   np.asarray([int(state.step)]), dt)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    if resume:
        data = io.read_trajectory(out)
        result = Trajectory(data["positions"], data["velocities"], data["steps"], data["times"], scene, state, health)
    else:
        result = _trajectory(frames_pos, frames_vel, frames_step, dt, scene, state, health)
    if handle_signals and _active_flag is None and flag.stop_requested():
        # The stop came during the last chunk: the run is complete and saved, and the signal goes
        # to the handlers that were there before, as if it had come just after (a loop of runs
        # under `timeout` must still stop). Nested in an outer driver, that driver sees the flag.
        signal.raise_signal(flag.signum)
    return result


def _accumulate(health: dict, chunk: dict) -> None:
    """Fold one chunk's health (integrate.advance_frames) into the run's; warn on a capped contact
    projection (an overlap above its tolerance was left, though below UNRESOLVED_OVERLAP)."""
    health["max_displacement"] = max(health["max_displacement"], float(chunk["max_displacement"]))
    health["max_overlap"] = max(health["max_overlap"], float(chunk["max_overlap"]))
    health["max_sweeps"] = max(health["max_sweeps"], int(chunk["max_sweeps"]))
    if bool(chunk["contact_capped"]):
        if not health["contact_capped_chunks"]:
            warnings.warn(f"the contact projection stopped at its sweep cap in some step (deepest overlap left "
                          f"{float(chunk['max_overlap']):.2g} radii); consider a smaller dt", stacklevel=3)
        health["contact_capped_chunks"] += 1


def _trajectory(frames_pos, frames_vel, frames_step, dt, scene, state, health) -> Trajectory:
    if not frames_step:
        empty = np.zeros((0, scene.n, 3))
        return Trajectory(empty, empty.copy(), np.zeros(0, int), np.zeros(0), scene, state, health)
    steps_arr = np.concatenate(frames_step)
    return Trajectory(np.concatenate(frames_pos), np.concatenate(frames_vel), steps_arr, steps_arr * dt, scene,
                      state, health)


def _failure(first, bad, chunk_health, scene, good_step, checkpoint) -> FloatingPointError:
    kept = f"; the last good state (step {good_step}) is kept" + (f" in {checkpoint}" if checkpoint else "")
    dt = float(scene.dt)
    if first == bad:  # a NaN/Inf (the same step is also flagged unstable: its displacement is NaN)
        return FloatingPointError(f"a NaN or Inf appeared in the positions or velocities at step {bad} "
                                  f"(t = {bad * dt:g}){kept}. Reduce dt or check the input.")
    moved, overlap = float(chunk_health["max_displacement"]), float(chunk_health["max_overlap"])
    good = suggested_dt(scene)
    return UnstableRunError(
        f"the run became unstable at step {first} (t = {first * dt:g}): a sphere moved up to {moved:.3g} radii "
        f"in one step (limit {MAX_STEP_DISPLACEMENT:g}) and overlaps of up to {overlap:.3g} radii remained after "
        f"contact{kept}. dt={dt:g} is too large: use dt <= {good:.2g}")


def refuse_existing(out, overwrite: bool, flag: str = "overwrite=True") -> None:
    """Raise FileExistsError if `out` exists (a dipjax run or any other file) and not `overwrite`."""
    from dipjax import io

    kind = io.file_kind(out)
    if kind == "missing" or overwrite:
        return
    what = "a dipjax run" if kind == "dipjax" else f"a file that is not a dipjax run ({kind})"
    raise FileExistsError(f"{os.fspath(out)} already exists and holds {what}: choose another output "
                          f"or pass {flag} to replace it")


def _resume_parameters(params: dict) -> dict:
    """The parameters that must agree between a run and its resumption (steps may grow; the
    command line is provenance)."""
    return {k: v for k, v in params.items() if k not in ("steps", "command")}


def _state_arrays(state: State) -> dict[str, np.ndarray]:
    return dict(positions=np.asarray(state.positions), velocity=np.asarray(state.velocity),
                step=np.asarray(state.step), key=np.asarray(state.key))


def _restore(arrays, scene: Scene, nf, capacity: neighbors.Capacity) -> State:
    """The State from checkpoint arrays; the list is rebuilt with `capacity`'s slots, so a fresh run
    and a resumed one start from bit-identical states."""
    positions = jnp.asarray(arrays["positions"])
    nbrs = nf.allocate(wrap(positions, scene), box=scene.box, capacity=capacity)
    return State(positions, jnp.asarray(arrays["velocity"]), nbrs, jnp.asarray(arrays["step"], jnp.int32),
                 jnp.asarray(arrays["key"]))


def _save_state(path, state: State, scene: Scene, capacity: neighbors.Capacity, meta: dict):
    from dipjax import io

    attrs = dict(capacity.to_attrs(), scene=io.scene_to_dict(scene),
                 **{k: v for k, v in meta.items() if v is not None})
    io.save_checkpoint(path, _state_arrays(state), attrs)


def _checked_ewald(scene: Scene, x, key, nf, state: State):
    """The a posteriori Ewald check at the start of a fresh run (ewald.checked_for_run): where the tuned
    parameters would miss tol on these positions, warn in one line and return the retuned scene with
    its builder and state. Its velocity program is the one the run's last frame uses (no extra compile)."""
    from dipjax import ewald

    checked, note = ewald.checked_for_run(x, scene, state.nbrs.idx)
    if note is None:
        return scene, nf, state
    warnings.warn(note, stacklevel=3)
    nf = neighbors.neighbor_fn(checked)
    fresh = init_state(checked, x, key, nf)
    return checked, nf, _restore(_state_arrays(fresh), checked, nf, neighbors.capacity_of(fresh.nbrs))


def _ewald_of_checkpoint(checkpoint, scene: Scene, nf):
    """On resume, the Ewald parameters the run's start-of-run check chose (if it retuned): the
    checkpoint's scene where it differs from `scene` only in them."""
    from dipjax import io

    if not os.path.exists(checkpoint):
        return scene, nf
    stored = io.scene_from_dict(io.load_checkpoint(checkpoint)[1].get("scene", io.scene_to_dict(scene)))
    ewald = dict(xi=stored.xi, r_cut=stored.r_cut, grid=stored.grid, order=stored.order,
                 predicted_error=stored.predicted_error)
    if io.scene_differences(stored, scene) and not io.scene_differences(stored, scene.replace(**ewald)):
        return stored, neighbors.neighbor_fn(stored)
    return scene, nf


def _resume(out, checkpoint, scene: Scene, nf, save_every, chunk_steps, params):
    """Load and check the checkpoint of `out`; truncate the file to it. Returns (state, run_id,
    chunk_steps)."""
    from dipjax import io

    if not os.path.exists(out):
        raise FileNotFoundError(f"no run file {os.fspath(out)} to resume")
    if not os.path.exists(checkpoint):
        raise FileNotFoundError(f"no checkpoint {checkpoint}: this run cannot be resumed; start it again "
                                "without resume")
    arrays, attrs = io.load_checkpoint(checkpoint)
    missing = [k for k in ("run_id", "scene", "capacity", "save_every", "chunk_steps") if k not in attrs]
    missing += [k for k in ("positions", "velocity", "step", "key") if k not in arrays]
    if missing:
        raise ValueError(f"the checkpoint {checkpoint} lacks {', '.join(missing)} (damaged, or written by another "
                         "program or dipjax version): it cannot resume this run")
    file_id = io.read_run_id(out)
    if attrs.get("run_id") is None or attrs.get("run_id") != file_id:
        raise ValueError(f"the checkpoint {checkpoint} belongs to another run than {os.fspath(out)} (run ids "
                         f"{attrs.get('run_id')} and {file_id}): it cannot resume this file")
    differing = io.scene_differences(io.scene_from_dict(attrs["scene"]), scene)
    if differing:
        raise ValueError(f"the checkpoint {checkpoint} was written for a different scene: "
                         + "; ".join(differing) + ". Resume with the run's own settings")
    if int(attrs["save_every"]) != save_every:
        raise ValueError(f"save_every={save_every} differs from the run's save_every={attrs['save_every']}: "
                         "resume with the same value (the frame spacing must stay uniform)")
    if chunk_steps is not None and chunk_steps != int(attrs["chunk_steps"]):
        raise ValueError(f"checkpoint_every={chunk_steps} differs from the run's {attrs['chunk_steps']}: resume "
                         "with the same value (the chunk boundaries fix the trajectory's bits)")
    stored = attrs.get("parameters", {})
    if "sample_every" in stored and "sample_every" not in params:
        raise ValueError(f"the run samples in the scan every {stored['sample_every']} steps: resume with "
                         "the same sample_every")
    for k, v in _resume_parameters(params).items():
        if k in stored and not np.array_equal(np.asarray(stored[k]), np.asarray(v)):
            raise ValueError(f"{k}={v!r} differs from the run's {k}={stored[k]!r}: resume with the same value")
    state = _restore(arrays, scene, nf, neighbors.Capacity.from_attrs(attrs))
    step = int(state.step)
    io.truncate_to_step(out, step - 1)  # frame `step` is written again by the next chunk
    io.drop_analysis(out)  # analyze's results describe the frames before this resume
    last = io.last_step(out)
    expected = step - save_every if step > 0 else None
    if last != expected:
        raise ValueError(f"{os.fspath(out)} holds frames up to step {last}, but its checkpoint is at step {step}: "
                         "the file lost frames and cannot be resumed")
    return state, file_id, int(attrs["chunk_steps"])


def _store(writer, frames_pos, frames_vel, frames_step, pos, vel, stp, dt):
    if len(stp) == 0:
        return
    frames_pos.append(pos), frames_vel.append(vel), frames_step.append(stp)
    if writer is not None:
        for p, v, s in zip(pos, vel, stp):
            writer.append(int(s), float(s) * dt, p, v)
        writer.flush()
