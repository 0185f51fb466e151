"""Sweeps over volume fraction and confinement as one compiled, vmapped program.

    batch = sweep.batch_scene(400, boxes, tol=1e-4)          # one static Ewald layout for all boxes
    sweep.run(out_dir, sweep.plan(400, phis=[0.1, 0.3]), steps=2000)
    sweep.summarize(out_dir)                                 # after analysis.analyze of each member

A sweep member is (phi, chi, seed) with N fixed: phi varies through the box volume, chi = 2a/Lz
through Lz (walls), with Lx = Ly holding phi. Every member shares one Scene layout (grid, spline
order, real-space cutoff, neighbour-list layout and capacity), so the batch is one jit(vmap(...))
of integrate.advance_frames; traced per member: box, field, dt and the Ewald splitting xi, tuned
per member so that each member's predicted error is <= tol. Positions are Cartesian; the one
neighbour list works in box-scaled coordinates (neighbors: layout box = per-axis minimum box).

Files: DIR/<member>.h5, each in the layout of `dipjax run` (io.TrajectoryWriter, the member's own
Scene), DIR/sweep.json (members and run parameters), DIR/sweep.ckpt (the whole batch's state at
the last chunk boundary, written after every member's frames are flushed). The batch axis is
sharded over the available devices (a 1-D mesh, NamedSharding); members never communicate.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import json
import math
import os
import sys
import time as _time

import numpy as np

from dipjax import packing, tensors, tuning
from dipjax.scene import CONTACT_CUTOFF, NEAR_FIELD_CUTOFF, PHI_MAX, SPHERE_VOLUME, Scene

SWEEP_FILE = "sweep.json"
CHECKPOINT_FILE = "sweep.ckpt"
SUMMARY_FILE = "summary.csv"
POINTS_FILE = "summary_points.csv"
#: Real-space cutoffs the batch tuner tries between the short-range cutoff and the largest the
#: smallest box allows.
R_CUT_CANDIDATES = 6


# ---------------------------------------------------------------------------------------------- members
@dataclasses.dataclass(frozen=True)
class Member:
    """One sweep member: volume fraction phi, confinement chi = 2a/Lz (None: periodic), packing
    seed, and its box (Lx, Ly, Lz) in radii."""

    phi: float
    chi: float | None
    seed: int
    box: tuple

    @property
    def name(self) -> str:
        return f"phi{self.phi:g}" + ("" if self.chi is None else f"_chi{self.chi:g}") + f"_seed{self.seed}"


def member_box(n: int, phi: float, chi: float | None = None) -> np.ndarray:
    """Box of n spheres at volume fraction phi: a cube, or with chi, Lz = 2/chi and Lx = Ly."""
    volume = n * SPHERE_VOLUME / phi
    if chi is None:
        return np.full(3, volume ** (1.0 / 3.0))
    lz = 2.0 / chi
    lxy = math.sqrt(volume / lz)
    return np.array([lxy, lxy, lz])


def plan(n: int, phis, *, chis=None, seeds: int = 1, walls: bool = False, first_seed: int = 0) -> list[Member]:
    """The members of a sweep: every phi (x every chi with walls) x seeds first_seed, ...,
    first_seed + seeds - 1 (the packings' seeds).

    Raises ValueError (one line) on an empty list, duplicates, chi without walls, a phi outside
    (0, PHI_MAX] or one that random packing cannot reach in its box.
    """
    phis = [float(p) for p in (phis or [])]
    if not phis:
        raise ValueError("the list of volume fractions is empty: give at least one phi")
    if chis is not None and not walls:
        raise ValueError("chi (confinement) is only meaningful with walls: add walls=True / --walls")
    chis = [float(c) for c in chis] if chis is not None else [None]  # walls without chi: a cubic box
    if not chis:
        raise ValueError("the list of confinements chi is empty: give at least one chi")
    if isinstance(seeds, bool) or not isinstance(seeds, (int, np.integer)) or seeds < 1:
        raise ValueError(f"seeds={seeds!r} is not allowed: the number of replicas must be a positive integer")
    for name, values in (("phi", phis), ("chi", [c for c in chis if c is not None])):
        dup = sorted({v for v in values if values.count(v) > 1})
        if dup:
            raise ValueError(f"{name} {dup[0]:g} is given twice: every sweep member must be distinct")
    out = []
    for phi in phis:
        if not math.isfinite(phi) or not 0 < phi <= PHI_MAX:
            raise ValueError(f"phi={phi:g} is not allowed: the volume fraction must lie in (0, {PHI_MAX:.4f}]")
        for chi in chis:
            if chi is not None and not (math.isfinite(chi) and 0 < chi < 1):
                raise ValueError(f"chi={chi:g} is not allowed: the confinement 2a/Lz must lie in (0, 1)")
            box = member_box(n, phi, chi)
            limit = packing.max_phi(box, walls)
            if phi > limit:
                raise ValueError(f"phi={phi:g}" + ("" if chi is None else f" at chi={chi:g}") +
                                 f" cannot be packed: random packing reaches phi <= {limit:.4f} here")
            out.extend(Member(phi, chi, first_seed + s, tuple(float(b) for b in box)) for s in range(int(seeds)))
    return out


# ---------------------------------------------------------------------------------------------- tuner
@dataclasses.dataclass(frozen=True)
class BatchScene:
    """A batch's Scenes. scene: the batched Scene (traced leaves with leading axis B; static fields
    shared; predicted_error the largest member's); members: each member's own Scene (same static
    layout, its own predicted_error); errors (B,) the members' predicted relative errors; layout:
    the neighbour-list layout box (3,)."""

    scene: Scene
    members: tuple
    errors: np.ndarray
    layout: np.ndarray


def stack_scenes(scenes) -> Scene:
    """One batched Scene (leading axis B on box, field, dt, xi) from Scenes with equal static fields
    (predicted_error excepted: the batch keeps the largest)."""
    import jax
    import jax.numpy as jnp

    worst = max(s.predicted_error for s in scenes)
    scenes = [s.replace(predicted_error=worst) for s in scenes]
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *scenes)


def batch_scene(n: int, boxes, *, tol: float = 1e-4, walls: bool = False, near_field: bool = True,
                dep: bool = True, icep: bool = True, dt: float = 0.005, field=(0.0, 0.0, 1.0),
                dtype: str = "float64", skin: float = 0.5, order: int | None = None) -> BatchScene:
    """Ewald parameters that hold for every box: one grid, spline order and real-space cutoff, a
    splitting parameter xi per member; every member's predicted relative error is <= tol.

    For each candidate cutoff r_c (R_CUT_CANDIDATES between the short-range cutoff and the largest
    the smallest box admits) and spline order, each member gets the smallest xi whose real-space
    error is within half the tolerance budget (tuning.real_space_error), then the coarsest grid
    whose mesh error is within the other half (tuning's grid search); the batch grid is the
    per-axis maximum. The cheapest candidate by tuning.cost_model summed over members wins, and
    every member's error is re-evaluated (tuning.evaluate_choice, via Scene.create) before use.
    boxes (B, 3) in radii; the rest as for Scene.create.
    """
    from dipjax import neighbors

    boxes = np.asarray(boxes, dtype=float).reshape(-1, 3)
    if len(boxes) == 0:
        raise ValueError("the batch is empty: give at least one box")
    common = dict(tol=tol, dep=dep, icep=icep, near_field=near_field, walls=walls, dt=dt, field=field,
                  dtype=dtype, skin=skin)
    c_s, c_t = tensors.kernel_coefficients(dep, icep)
    if not (dep or icep):
        scenes = [Scene.create(n, b, **common) for b in boxes]
    else:
        r_cut, grid, p, xis = _tune_batch(n, boxes, float(tol), c_s, c_t,
                                          NEAR_FIELD_CUTOFF if near_field else CONTACT_CUTOFF, float(skin), order)
        scenes = [Scene.create(n, b, xi=xi, r_cut=r_cut, grid=grid, order=p, **common) for b, xi in zip(boxes, xis)]
    errors = np.array([s.predicted_error for s in scenes])
    return BatchScene(stack_scenes(scenes), tuple(scenes), errors, neighbors.layout_box(boxes))


def _smallest_xi(r_cut, budget, density, c_s, c_t):
    """Smallest xi whose real-space truncation error at r_cut is within budget (bisection in log xi)."""
    lo, hi = math.log(0.02), math.log(8.0)
    if tuning.real_space_error(math.exp(hi), r_cut, density, c_s, c_t) > budget:
        return None
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if tuning.real_space_error(math.exp(mid), r_cut, density, c_s, c_t) > budget:
            lo = mid
        else:
            hi = mid
    return math.exp(hi)


def _tune_batch(n, boxes, tol, c_s, c_t, short, skin, order):
    densities = [n / float(np.prod(b)) for b in boxes]
    budgets = [tol * tuning._scale(d, c_s, c_t) / (tuning.SAFETY * math.sqrt(2.0)) for d in densities]
    largest = float(np.min(boxes)) / 2.0 - skin  # the list cutoff must fit in half the smallest box
    if largest < short:
        raise ValueError(f"the smallest box length {float(np.min(boxes)):.3g} is too small for the neighbour list "
                         f"(cutoff {short + skin:g} must be at most half of it): use more spheres or a lower phi")
    orders = (order,) if order is not None else (4, 6, 8)
    best = None
    for r_cut in np.linspace(short, largest, R_CUT_CANDIDATES):
        xis = [_smallest_xi(r_cut, bud, d, c_s, c_t) for bud, d in zip(budgets, densities)]
        if any(x is None for x in xis):
            continue
        for p in orders:
            grids = [tuning._coarsest_grid(x, tuple(b), p, bud, d, c_s, c_t)
                     for x, b, bud, d in zip(xis, boxes, budgets, densities)]
            if any(g is None for g in grids):
                continue
            grid = tuple(int(k) for k in np.max(np.asarray(grids), axis=0))
            cost = sum(tuning.cost_model(n, d, max(r_cut, short) + skin, grid, p) for d in densities)
            if best is None or cost < best[0]:
                best = (cost, float(r_cut), grid, p, xis)
    if best is None:
        raise ValueError(f"no common Ewald parameters reach tol={tol:g} in every box of the batch: the smallest "
                         "box is too small for the cutoff this tolerance needs; use more spheres or a looser tol")
    return best[1:]


# ---------------------------------------------------------------------------------------------- batch state
def init_batch(batch: BatchScene, positions, keys=None, capacity: int | None = None):
    """A batched integrate.State for the batch: one list layout (batch.layout, one capacity, the
    largest any member needs unless given), each member's list built in its own box.

    positions (B, N, 3). Returns (state, neighbour functions, capacity).
    """
    import jax
    import jax.numpy as jnp

    from dipjax import integrate, neighbors

    scenes = batch.members
    nf = neighbors.neighbor_fn(scenes[0], layout=batch.layout)
    xs = [jnp.asarray(np.asarray(x, float), s.real_dtype) for x, s in zip(positions, scenes)]
    if capacity is None:
        capacity = max(int(nf.allocate(x, box=s.box).max_occupancy) for x, s in zip(xs, scenes))
    lists = [integrate.allocate(nf, integrate.wrap(x, s), capacity, s.box) for x, s in zip(xs, scenes)]
    nbrs = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *lists)
    x = jnp.stack(xs)
    b = x.shape[0]
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(b)]) if keys is None else jnp.asarray(keys)
    return integrate.State(x, jnp.zeros_like(x), nbrs, jnp.zeros(b, jnp.int32), keys), nf, capacity


@functools.lru_cache(maxsize=None)
def _programs():
    """The jitted batch programs (built on first use, so importing sweep does not import jax)."""
    import jax

    from dipjax import integrate, mobility

    @functools.partial(jax.jit, static_argnames=("n_frames", "save_every"))
    def advance(state, scene, n_frames, save_every):
        return jax.vmap(lambda st, sc: integrate.advance_frames(st, sc, n_frames, save_every))(state, scene)

    @jax.jit
    def rebuild(nbrs, positions, box):
        return jax.vmap(lambda nb, x, b: nb.update(x, box=b, rebuild=True))(nbrs, positions, box)

    velocity = jax.jit(jax.vmap(mobility.velocity))
    return advance, rebuild, velocity


def shard(tree, devices=None):
    """Place a batched pytree with its leading (batch) axis split over a 1-D device mesh.

    Uses the largest number of this process's devices (jax.local_devices(): with several processes,
    each runs its own members, see docs/multihost.md) that divides the batch size (members never
    communicate, so any split is exact). Returns (tree, number of devices used)."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(jax.local_devices() if devices is None else devices)
    b = jax.tree_util.tree_leaves(tree)[0].shape[0]
    k = max(d for d in range(1, len(devices) + 1) if b % d == 0)
    if k == 1:
        return tree, 1
    mesh = Mesh(np.asarray(devices[:k]), ("members",))
    spec = NamedSharding(mesh, PartitionSpec("members"))
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, spec), tree), k


# ---------------------------------------------------------------------------------------------- run
@dataclasses.dataclass
class SweepResult:
    """What `run` did: the members, their files, their predicted Ewald errors, the final batched
    state, the number of devices the batch was split over, and the wall time (s)."""

    members: list
    paths: list
    errors: np.ndarray
    final_state: object
    devices: int
    seconds: float


def run(out_dir, members, steps: int, *, n: int, save_every: int = 50, chunk_steps: int | None = None,
        tol: float = 1e-4, walls: bool = False, near_field: bool = True, dep: bool = True, icep: bool = True,
        dt: float = 0.005, dtype: str = "float64", resume: bool = False, force: bool = False, progress: bool = False,
        shard_devices: bool = True, handle_signals: bool = True, command: str | None = None) -> SweepResult:
    """Run every member of `members` (from `plan`) for `steps` steps as one batch, into out_dir.

    Writes out_dir/<member>.h5 (the `dipjax run` layout: each file is analysed as a single run),
    out_dir/sweep.json and the batch checkpoint out_dir/sweep.ckpt after every chunk (frames first).
    `resume=True` continues a sweep from its checkpoint bit-identically (same members and
    parameters; steps may grow); an existing sweep in out_dir is refused unless `force`. A NaN/Inf or an unstable step in any member stops the batch with an
    error naming the member and the step; every member's frames up to the last good state stay on
    disk and the checkpoint holds the batch at the chunk before.
    """
    from dipjax import driver, io

    steps = driver._check_int("steps", steps, 0)
    save_every = driver._check_int("save_every", save_every, 1)
    if steps % save_every:
        raise ValueError(f"steps={steps} is not allowed: it must be a multiple of save_every={save_every}")
    members = list(members)
    if not members:
        raise ValueError("the sweep has no members")
    names = [m.name for m in members]
    if len(set(names)) != len(names):
        raise ValueError(f"member {next(x for x in names if names.count(x) > 1)} appears twice")
    out_dir = os.fspath(out_dir)
    chunk_steps = chunk_steps or driver.default_checkpoint_every(n * len(members), save_every)
    chunk_steps = max(save_every, chunk_steps // save_every * save_every)
    config = dict(n=int(n), save_every=save_every, chunk_steps=chunk_steps, tol=float(tol), walls=bool(walls),
                  near_field=bool(near_field), dep=bool(dep), icep=bool(icep), dt=float(dt), dtype=dtype)
    description = dict(config, members=[dict(name=m.name, phi=m.phi, chi=m.chi, seed=m.seed, box=list(m.box),
                                             file=m.name + ".h5") for m in members])
    sweep_json, checkpoint = os.path.join(out_dir, SWEEP_FILE), os.path.join(out_dir, CHECKPOINT_FILE)
    if not force or resume:
        _check_directory(out_dir, description, resume)
    t0 = _time.perf_counter()
    batch = batch_scene(n, [m.box for m in members], tol=tol, walls=walls, near_field=near_field, dep=dep,
                        icep=icep, dt=dt, dtype=dtype)
    paths = [os.path.join(out_dir, m.name + ".h5") for m in members]
    advance, rebuild_all, velocity_all = _programs()
    if resume:
        state, capacity, run_ids, sweep_id = _load_batch(checkpoint, batch, paths, config)
        for p in paths:
            io.truncate_to_step(p, int(state.step[0]) - 1)  # frame `step` is written again by the next chunk
    else:
        positions = []
        for m, s in zip(members, batch.members):
            driver.check_dt(s)
            positions.append(driver.check_positions(s, packing.pack(s, seed=m.seed)))
        state, _, capacity = init_batch(batch, positions)
        sweep_id, run_ids = driver.new_run_id(), [driver.new_run_id() for _ in members]
        os.makedirs(out_dir, exist_ok=True)
        if os.path.exists(checkpoint):
            os.remove(checkpoint)
        with open(sweep_json, "w") as fh:
            json.dump(dict(description, sweep_id=sweep_id, command=command), fh, indent=1)
    writers = []
    meta = dict(run_ids=run_ids, sweep_id=sweep_id, **{k: config[k] for k in ("save_every", "chunk_steps")})
    try:
        for m, s, p, rid in zip(members, batch.members, paths, run_ids):
            params = dict(seed=m.seed, phi=m.phi, chi=m.chi if m.chi is not None else float("nan"), member=m.name,
                          sweep_id=sweep_id, command=command or "dipjax.sweep.run", steps=steps, save_every=save_every)
            writers.append(io.TrajectoryWriter(p, s, parameters=params, mode="a" if resume else "w", run_id=rid))
        scene, devices = batch.scene, 1
        if shard_devices:
            (state, scene), devices = shard((state, scene))
        if not resume:
            _save_batch(checkpoint, state, batch, capacity, meta)
        state = _loop(state, scene, batch, capacity, writers, members, steps, save_every, chunk_steps, checkpoint,
                      meta, progress, handle_signals, advance, rebuild_all)
        u = np.asarray(velocity_all(state.positions, state.nbrs.idx, scene))
        x, stp = np.asarray(state.positions), np.asarray(state.step)
        for k, w in enumerate(writers):
            driver._store(w, [], [], [], x[k][None], u[k][None], stp[k:k + 1], float(batch.members[k].dt))
    finally:
        for w in writers:
            w.close()
    return SweepResult(members, paths, batch.errors, state, devices, _time.perf_counter() - t0)


def _loop(state, scene, batch, capacity, writers, members, steps, save_every, chunk_steps, checkpoint, meta,
          progress, handle_signals, advance, rebuild_all):
    """The chunk loop of `run` (state is batched; every member is at the same step). Returns the
    final batched state."""
    import dataclasses as dc

    from dipjax import driver

    b = len(members)
    start = int(np.asarray(state.step)[0])
    if start > steps:
        raise ValueError(f"the checkpoint is at step {start}, beyond steps={steps}")
    bar = driver._Progress(b * steps, b * start, progress, unit="member-step")
    guard = driver.stop_on_signals() if handle_signals else contextlib.nullcontext(driver.StopFlag())
    chunk_frames = max(1, chunk_steps // save_every)
    try:
        with guard as flag:
            while int(np.asarray(state.step)[0]) < steps and not flag.stop_requested():
                now = int(np.asarray(state.step)[0])
                n_frames = min(chunk_frames, (steps - now) // save_every)
                new, frames, overflow, bad, health = advance(state, scene, n_frames, save_every)
                while bool(np.any(driver.wait(overflow))):  # more room for every member, recompute the chunk
                    capacity = int(math.ceil(capacity * 1.5)) + 1
                    fresh, _, _ = init_batch(batch, np.asarray(state.positions), np.asarray(state.key), capacity)
                    state = dc.replace(state, nbrs=_like(fresh.nbrs, state.nbrs))
                    new, frames, overflow, bad, health = advance(state, scene, n_frames, save_every)
                pos, vel, stp = (np.asarray(f) for f in frames)
                bad, unstable = np.asarray(bad), np.asarray(health["unstable_step"])
                failed = [k for k in range(b) if bad[k] >= 0 or unstable[k] >= 0]
                for k, w in enumerate(writers):
                    first = min((s for s in (bad[k], unstable[k]) if s >= 0), default=steps + 1)
                    good = stp[k] <= first  # the frame at the start of the bad step's block is still good
                    driver._store(w, [], [], [], pos[k][good], vel[k][good], stp[k][good], float(batch.members[k].dt))
                if failed:
                    k = failed[0]
                    first = min(int(s) for s in (bad[k], unstable[k]) if s >= 0)
                    member_health = {key: np.asarray(v)[k] for key, v in health.items()}
                    err = driver._failure(first, int(bad[k]), member_health, batch.members[k], now, checkpoint)
                    others = "" if len(failed) == 1 else f" (also failing: {', '.join(members[j].name for j in failed[1:])})"
                    raise type(err)(f"sweep member {members[k].name} (number {k}): {err}{others}")
                state = dc.replace(new, nbrs=rebuild_all(new.nbrs, new.positions, scene.box))
                _save_batch(checkpoint, state, batch, capacity, meta)
                bar.update(b * n_frames * save_every)
            if int(np.asarray(state.step)[0]) < steps:
                raise driver.RunInterrupted(flag.signum, int(np.asarray(state.step)[0]), checkpoint, None)
    finally:
        bar.close()
    return state


def _like(new, old):
    """`new` with the sharding of `old` (leaf by leaf), so a reallocated list keeps the layout."""
    import jax

    return jax.tree_util.tree_map(lambda a, o: jax.device_put(a, o.sharding) if hasattr(o, "sharding") else a,
                                  new, old)


def _save_batch(path, state, batch: BatchScene, capacity: int, meta: dict):
    from dipjax import io

    arrays = dict(positions=np.asarray(state.positions), velocity=np.asarray(state.velocity),
                  step=np.asarray(state.step), key=np.asarray(state.key))
    attrs = dict(capacity=capacity, scene=io.scene_to_dict(batch.scene), sweep_id=meta["sweep_id"],
                 run_ids=",".join(meta["run_ids"]), save_every=meta["save_every"], chunk_steps=meta["chunk_steps"])
    io.save_checkpoint(path, arrays, attrs)


def _load_batch(path, batch: BatchScene, paths, config):
    from dipjax import io

    if not os.path.exists(path):
        raise FileNotFoundError(f"no checkpoint {path}: this sweep cannot be resumed; start it again without resume")
    arrays, attrs = io.load_checkpoint(path)
    saved = io.scene_from_dict(attrs["scene"])
    diff = io.scene_differences(saved, batch.scene)
    if diff:
        raise ValueError(f"the checkpoint {path} was written for other members or parameters ({diff[0]}); "
                         "resume with the same sweep")
    for key in ("save_every", "chunk_steps"):
        if int(attrs[key]) != config[key]:
            raise ValueError(f"the sweep was run with {key}={int(attrs[key])}, not {config[key]}: resume with the same value")
    run_ids = str(attrs["run_ids"]).split(",")
    for p, rid in zip(paths, run_ids):
        if not os.path.exists(p):
            raise FileNotFoundError(f"no member file {p} to resume")
        if io.read_run_id(p) != rid:
            raise ValueError(f"{p} belongs to another run than the checkpoint {path}")
    state, _, _ = init_batch(batch, arrays["positions"], arrays["key"], int(attrs["capacity"]))
    import dataclasses as dc

    import jax.numpy as jnp

    state = dc.replace(state, velocity=jnp.asarray(arrays["velocity"]), step=jnp.asarray(arrays["step"], jnp.int32))
    return state, int(attrs["capacity"]), run_ids, str(attrs["sweep_id"])


def _check_directory(out_dir, description, resume):
    """Refuse an existing directory of another sweep (or, without resume, of any sweep)."""
    path = os.path.join(out_dir, SWEEP_FILE)
    if not os.path.exists(path):
        if resume:
            raise FileNotFoundError(f"no sweep in {out_dir} to resume (no {SWEEP_FILE})")
        if os.path.isdir(out_dir) and any(f.endswith(".h5") for f in os.listdir(out_dir)):
            raise FileExistsError(f"{out_dir} already holds .h5 files but no {SWEEP_FILE}: choose another directory")
        return
    with open(path) as fh:
        old = json.load(fh)
    same = {k: old.get(k) for k in description} == json.loads(json.dumps(description))
    if not resume:
        what = "this sweep" if same else "a different sweep"
        raise FileExistsError(f"{out_dir} already holds {what} ({SWEEP_FILE}): "
                              + ("pass --resume to continue it" if same else "choose another directory"))
    if not same:
        changed = sorted(k for k in description if old.get(k) != json.loads(json.dumps(description[k])))
        raise ValueError(f"{out_dir} holds a different sweep (differs in {', '.join(changed)}): resume with the "
                         "same members and parameters, or choose another directory")


# ---------------------------------------------------------------------------------------------- summary
#: Scalar observables reported in the summary, and the 3x3 ones whose diagonal is reported.
SUMMARY_SCALARS = ("pressure", "pressure_contact", "pressure_total")
SUMMARY_TENSORS = ("stress_icep", "stress_h", "stress_p")


def member_row(observables: dict) -> dict:
    """name -> value and name_error for the summary's quantities from a member's /observables
    (io.read_observables); missing ones are NaN."""
    row = {}
    for name in SUMMARY_SCALARS:
        r = observables.get(name) or {}
        row[name] = _scalar(r.get("value"))
        row[name + "_error"] = _scalar(r.get("error"))
    for name in SUMMARY_TENSORS:
        r = observables.get(name) or {}
        for i, axis in enumerate("xyz"):
            for key, suffix in (("value", ""), ("error", "_error")):
                v = r.get(key)
                row[f"{name}_{axis}{axis}{suffix}"] = float(np.asarray(v)[i, i]) if v is not None else float("nan")
    return row


def _scalar(v):
    return float(np.asarray(v).reshape(-1)[0]) if v is not None else float("nan")


def summarize(out_dir, *, analyze_members: bool = False, plot: bool = True, **analyze_kwargs) -> list[dict]:
    """Gather every member's observables into out_dir/summary.csv (one row per member: phi, chi,
    seed, n, steps, then each pressure and the diagonal normal stresses, with name_error) and
    out_dir/summary_points.csv (replicas combined per (phi, chi): observables.combine_replicas,
    whose error is the larger of the replica spread / sqrt(K) and the pooled block errors for K < 4
    replicas, the spread alone beyond; one replica keeps its block error). Plots summary.png.

    A member whose file is missing, unreadable or not analysed gets a row of NaN and a `status`
    saying why, so the summary survives a crashed member. With analyze_members, each member is
    first analysed (analysis.analyze(path, **analyze_kwargs)). Returns the member rows.
    """
    from dipjax import io

    out_dir = os.fspath(out_dir)
    path = os.path.join(out_dir, SWEEP_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{out_dir} is not a sweep directory (no {SWEEP_FILE})")
    with open(path) as fh:
        description = json.load(fh)
    rows = []
    if analyze_members and analyze_kwargs.get("observables") is None:
        analyze_kwargs.pop("observables", None)
    for m in description["members"]:
        file = os.path.join(out_dir, m["file"])
        row = dict(member=m["name"], phi=m["phi"], chi=m["chi"] if m["chi"] is not None else float("nan"),
                   seed=m["seed"], n=description["n"], steps=0, status="ok")
        try:
            if analyze_members:
                from dipjax import analysis

                analysis.analyze(file, **analyze_kwargs)
            row["steps"] = int(io.read_trajectory(file)["steps"][-1])
            observables = io.read_observables(file)
            if not observables:
                row["status"] = "not analysed"
            row.update(member_row(observables))
        except (OSError, ValueError, KeyError, IndexError) as exc:
            row["status"] = f"failed: {exc}".replace("\n", " ")
            row.update(member_row({}))
        rows.append(row)
    _write_csv(os.path.join(out_dir, SUMMARY_FILE), rows)
    points = combine_points(rows)
    _write_csv(os.path.join(out_dir, POINTS_FILE), points)
    if plot:
        plot_summary(points, os.path.join(out_dir, "summary.png"), walls=bool(description.get("walls")))
    return rows


def quantities(rows) -> list[str]:
    """The value columns of summary rows (each has a name_error partner)."""
    return [k for k in rows[0] if k + "_error" in rows[0]]


def combine_points(rows) -> list[dict]:
    """Rows of the same (phi, chi) combined over seeds (see `summarize`); replicas = K used."""
    from dipjax.observables import combine_replicas

    groups: dict = {}
    for r in rows:
        groups.setdefault((r["phi"], None if math.isnan(r["chi"]) else r["chi"]), []).append(r)
    out = []
    for (phi, chi), rs in groups.items():
        rs = [r for r in rs if r["status"] == "ok"]
        point = dict(phi=phi, chi=float("nan") if chi is None else chi, n=rows[0]["n"], replicas=len(rs))
        for q in quantities(rows):
            if len(rs) >= 2:
                est = combine_replicas([[r[q]] for r in rs], [[r[q + "_error"]] for r in rs])
                point[q], point[q + "_error"] = float(est.mean[0]), float(est.error[0])
            elif rs:
                point[q], point[q + "_error"] = rs[0][q], rs[0][q + "_error"]
            else:
                point[q], point[q + "_error"] = float("nan"), float("nan")
        out.append(point)
    return out


def _write_csv(path, rows):
    if not rows:
        return
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def plot_summary(points, path, walls: bool = False):
    """Pressures and normal stresses against phi (or chi with walls and several chi), error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chis = {p["chi"] for p in points if not math.isnan(p["chi"])}
    against = "chi" if walls and len(chis) > 1 and len({p["phi"] for p in points}) == 1 else "phi"
    points = sorted(points, key=lambda p: p[against])
    x = [p[against] for p in points]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for q in SUMMARY_SCALARS:
        axes[0].errorbar(x, [p[q] for p in points], yerr=[p[q + "_error"] for p in points], marker="o", capsize=3,
                         label=q)
    for q in SUMMARY_TENSORS:
        for axis in "xz":
            key = f"{q}_{axis}{axis}"
            axes[1].errorbar(x, [p[key] for p in points], yerr=[p[key + "_error"] for p in points], marker="o",
                             capsize=3, label=key)
    for ax, title in zip(axes, ("particle pressures", "normal stresses")):
        ax.set_xlabel(against)
        ax.set_ylabel("stress / (eps E0^2)")
        ax.set_title(title)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_result(res: SweepResult, seconds: float, out_dir) -> str:
    """The lines `dipjax sweep` prints when it finishes."""
    steps = int(np.asarray(res.final_state.step)[0])
    lines = [f"dipjax sweep finished: {len(res.members)} members, {steps} steps each, "
             f"{res.devices} device(s)",
             f"  wall time {seconds:.1f} s ({len(res.members) * steps / max(seconds, 1e-9):.1f} member-steps/s "
             "incl. compilation)"]
    lines += [f"  {m.name:28s} box {np.round(m.box, 3).tolist()}  predicted Ewald error {e:.2e}"
              for m, e in zip(res.members, res.errors)]
    lines.append(f"  written to {os.fspath(out_dir)}/ ({SWEEP_FILE}, one .h5 per member)")
    return "\n".join(lines)


def format_summary(rows, out_dir) -> str:
    """The lines `dipjax analyze DIR` prints: one per member, pressure with its error and status."""
    lines = [f"dipjax analyze {os.fspath(out_dir)}: {len(rows)} members; written to {SUMMARY_FILE}, "
             f"{POINTS_FILE} and summary.png"]
    for r in rows:
        lines.append(f"  {r['member']:28s} pressure {r['pressure']:.5g} +- {r['pressure_error']:.2g}  ({r['status']})")
    return "\n".join(lines)


def is_sweep_directory(path) -> bool:
    """Whether path is a directory written by `run` (holds sweep.json)."""
    return os.path.isdir(path) and os.path.exists(os.path.join(path, SWEEP_FILE))


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `dipjax sweep` or dipjax.sweep.run")
