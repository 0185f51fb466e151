"""Host driver: `simulate` runs chunks of frames (integrate.advance_frames), saves them (H5MD,
through dipjax.io), checkpoints, reports progress, rebuilds the neighbour list on overflow
(recomputing the chunk, so no pair is ever dropped) and stops with a clear error on NaN/Inf,
keeping the last good state.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time as _time

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import contact, mobility, neighbors
from dipjax.integrate import State, advance_frames, allocate, init_state, rebuild, wrap
from dipjax.scene import Scene

_velocity = jax.jit(mobility.velocity)
_max_overlap = jax.jit(contact.max_overlap)


@dataclasses.dataclass
class Trajectory:
    """Saved frames of a run: positions (T, N, 3) unwrapped, velocities (T, N, 3), steps (T,),
    times (T,), the scene, and the final state."""

    positions: np.ndarray
    velocities: np.ndarray
    steps: np.ndarray
    times: np.ndarray
    scene: Scene
    final_state: State | None = None


def check_positions(scene: Scene, positions, nbrs=None) -> np.ndarray:
    """Validate initial positions: shape (N, 3), finite, no overlap deeper than 1e-6, inside walls.

    nbrs: a neighbour list already built for these positions (else one is allocated)."""
    x = np.asarray(positions, dtype=float)
    if x.shape != (scene.n, 3):
        raise ValueError(f"positions has shape {x.shape}: the scene needs ({scene.n}, 3)")
    if not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0][0]
        raise ValueError(f"positions contain NaN or Inf (first at sphere {bad}): every coordinate must be finite")
    if scene.walls:
        lz = float(scene.box[2])
        z = x[:, 2]
        if np.any(z < 1 - 1e-6) or np.any(z > lz - 1 + 1e-6):
            raise ValueError(f"sphere centres must lie in [1, Lz - 1] = [1, {lz - 1:g}] between the walls; "
                             f"found z in [{z.min():g}, {z.max():g}]")
    if nbrs is None:
        nbrs = neighbors.neighbor_fn(scene).allocate(jnp.asarray(np.mod(x, np.asarray(scene.box))))
    depth = float(_max_overlap(jnp.asarray(x), nbrs.idx, scene))
    if depth > 1e-6:
        raise ValueError(f"initial spheres overlap by up to {depth:.3g} radii: overlaps deeper than 1e-6 are not "
                         "allowed (use dipjax.packing.pack for a hard-sphere configuration)")
    return x


class _Progress:
    """A one-line progress report with steps/s and ETA (tqdm when available and wanted)."""

    def __init__(self, total, initial, enabled):
        self.total, self.done, self.enabled = total, initial, enabled
        self.t0 = _time.perf_counter()
        self.start = initial
        self.bar = None
        if enabled:
            try:
                from tqdm.auto import tqdm
                self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, file=sys.stderr)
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
        print(f"step {self.done}/{self.total}  {rate:.1f} steps/s  ETA {eta:.0f} s", file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()

    @property
    def rate(self):
        return (self.done - self.start) / max(_time.perf_counter() - self.t0, 1e-9)


def simulate(scene: Scene, positions, steps: int, *, save_every: int = 50, key=None, out=None,
             resume: bool = False, chunk_steps: int = 1000, progress: bool = False,
             parameters: dict | None = None) -> Trajectory:
    """Run `steps` AB2 steps from `positions`, saving a frame every `save_every` steps.

    Frames are taken at steps 0, save_every, ..., steps. With `out` (a path), frames go to an H5MD
    file, flushed after every chunk, with a checkpoint `out + ".ckpt"` from which `resume=True`
    continues bit-identically. Returns a Trajectory of the frames of this call (all frames of the
    file when resuming).
    """
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps={steps!r} is not allowed: a non-negative integer number of steps is required")
    if isinstance(save_every, bool) or not isinstance(save_every, (int, np.integer)) or save_every < 1:
        raise ValueError(f"save_every={save_every!r} is not allowed: a positive integer is required")
    if steps % save_every:
        raise ValueError(f"steps={steps} is not allowed: it must be a multiple of save_every={save_every}")
    if not math.isfinite(float(scene.dt)) or float(scene.dt) <= 0:
        raise ValueError(f"scene.dt={float(scene.dt)!r} is not allowed: the time step must be positive")
    if resume and out is None:
        raise ValueError("resume=True needs out=<the run's file> to find its checkpoint")
    if out is not None:
        from dipjax import io
    nf = neighbors.neighbor_fn(scene)
    checkpoint = None if out is None else str(out) + ".ckpt"
    params = dict(parameters or {}, steps=int(steps), save_every=int(save_every))
    if resume:
        state = _load_state(checkpoint, scene, nf)
        io.truncate_to_step(out, int(state.step) - 1)  # frame `step` is written again by the next chunk
        writer = io.TrajectoryWriter(out, scene, parameters=params, mode="a")
    else:
        x = np.asarray(positions, dtype=float)
        if x.shape == (scene.n, 3) and np.all(np.isfinite(x)):
            state = init_state(scene, x, key, nf)
            check_positions(scene, x, state.nbrs)
        else:
            check_positions(scene, x)  # raises with the shape / NaN message
        writer = None if out is None else io.TrajectoryWriter(out, scene, parameters=params, mode="w")
    start = int(state.step)
    if start > steps:
        raise ValueError(f"the checkpoint is at step {start}, beyond steps={steps}")
    if start % save_every:
        raise ValueError(f"the checkpoint step {start} is not a multiple of save_every={save_every}")
    frames_pos, frames_vel, frames_step = [], [], []
    bar = _Progress(steps, start, progress)
    chunk_frames = max(1, chunk_steps // save_every)
    capacity = int(state.nbrs.max_occupancy)
    dt = float(scene.dt)
    try:
        while int(state.step) < steps:
            n_frames = min(chunk_frames, (steps - int(state.step)) // save_every)
            new, frames, overflow, bad = advance_frames(state, scene, n_frames, save_every)
            while bool(overflow):  # rebuild with more room and recompute the chunk
                capacity = int(math.ceil(capacity * 1.5)) + 1
                state = dataclasses.replace(state, nbrs=allocate(nf, wrap(state.positions, scene), capacity,
                                                                 scene.box))
                new, frames, overflow, bad = advance_frames(state, scene, n_frames, save_every)
            pos, vel, stp = (np.asarray(f) for f in frames)
            bad = int(bad)
            if bad >= 0:
                good = stp <= bad  # the frame at the start of the bad step's block is still good
                _store(writer, frames_pos, frames_vel, frames_step, pos[good], vel[good], stp[good], dt)
                raise FloatingPointError(
                    f"a NaN or Inf appeared in the positions or velocities at step {bad} (t = {bad * dt:g}); "
                    f"the last good state (step {int(state.step)}) is kept"
                    + (f" in {checkpoint}" if checkpoint else "")
                    + ". Reduce dt or check the input.")
            _store(writer, frames_pos, frames_vel, frames_step, pos, vel, stp, dt)
            # Rebuilding at every chunk boundary makes the list a pure function of the positions,
            # so a resumed run is bit-identical to an uninterrupted one.
            state = dataclasses.replace(new, nbrs=rebuild(new.nbrs, wrap(new.positions, scene), scene.box))
            if checkpoint:
                _save_state(checkpoint, state, scene, capacity)
            bar.update(n_frames * save_every)
        final_u = np.asarray(_velocity(state.positions, state.nbrs.idx, scene))
        _store(writer, frames_pos, frames_vel, frames_step, np.asarray(state.positions)[None], final_u[None],
               np.asarray([int(state.step)]), dt)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    if resume:
        data = io.read_trajectory(out)
        return Trajectory(data["positions"], data["velocities"], data["steps"], data["times"], scene, state)
    steps_arr = np.concatenate(frames_step) if frames_step else np.zeros(0, int)
    return Trajectory(np.concatenate(frames_pos), np.concatenate(frames_vel), steps_arr, steps_arr * dt, scene, state)


def _store(writer, frames_pos, frames_vel, frames_step, pos, vel, stp, dt):
    if len(stp) == 0:
        return
    frames_pos.append(pos), frames_vel.append(vel), frames_step.append(stp)
    if writer is not None:
        for p, v, s in zip(pos, vel, stp):
            writer.append(int(s), float(s) * dt, p, v)
        writer.flush()


def _save_state(path, state: State, scene: Scene, capacity: int):
    from dipjax import io

    arrays = dict(positions=np.asarray(state.positions), velocity=np.asarray(state.velocity),
                  step=np.asarray(state.step), key=np.asarray(state.key))
    io.save_checkpoint(path, arrays, dict(capacity=capacity, scene=io.scene_to_dict(scene)))


def _load_state(path, scene: Scene, nf) -> State:
    from dipjax import io

    arrays, attrs = io.load_checkpoint(path)
    saved = io.scene_from_dict(attrs["scene"])
    if jax.tree_util.tree_structure(saved) != jax.tree_util.tree_structure(scene) or not all(
            np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(saved), jax.tree_util.tree_leaves(scene))):
        raise ValueError(f"the checkpoint {path} was written for a different scene; resume with the same scene")
    positions = jnp.asarray(arrays["positions"])
    key = jnp.asarray(arrays["key"])
    nbrs = allocate(nf, wrap(positions, scene), int(attrs["capacity"]), scene.box)
    return State(positions, jnp.asarray(arrays["velocity"]), nbrs, jnp.asarray(arrays["step"], jnp.int32), key)
