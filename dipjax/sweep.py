"""Sweeps over volume fraction and confinement as one compiled program.

    batch = sweep.batch_scene(400, boxes, tol=1e-4)          # one static Ewald layout for all boxes
    sweep.run(out_dir, sweep.plan(400, phis=[0.1, 0.3]), steps=2000)
    sweep.run(out_dir, sweep.plan(400, phis=[0.1, 0.2, 0.3]), steps=2000, resume=True)  # grows: runs 0.2 only
    sweep.summarize(out_dir)                                 # after analysis.analyze of each member

A sweep member is (phi, chi, seed) with N fixed: phi varies through the box volume, chi = 2a/Lz
through Lz (walls), with Lx = Ly holding phi. Every member shares one Scene layout (grid, spline
order, real-space cutoff, neighbour-list layout and capacity), so the batch is one jitted program
of integrate.advance_frames over its members: a lax.map on CPU, a vmap over batching.MEMBER_AXIS
on accelerators, whose step's branches stay branches (batching.member_cond) (default_member_loop;
MEMBER_LOOPS); traced per member: box, field, dt and the Ewald splitting xi,
tuned per member so that each member's predicted error is <= tol. Positions are Cartesian; the one
neighbour list works in box-scaled coordinates (neighbors: layout box = per-axis minimum box).

Files: DIR/<member>.h5, each in the layout of `dipjax run` (io.TrajectoryWriter, the member's own
Scene); DIR/sweep.json (run parameters, members, groups); per group, a checkpoint (DIR/sweep.ckpt,
then sweep.1.ckpt, ...: the group's state at the last chunk boundary, written after every member's
frames are flushed). A group is one batch with its own tuning: a sweep starts as one, and each
`run(..., resume=True)` that adds members adds one, leaving finished groups untouched. The batch
axis is sharded over the available devices (a 1-D mesh: shard_map, each device stepping its own
members); members never communicate.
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
import warnings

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
                dtype: str = "float64", skin: float = 0.5, order: int | None = None,
                mesh_dtype: str | None = None) -> BatchScene:
    """Ewald parameters that hold for every box: one grid, spline order and real-space cutoff, a
    splitting parameter xi per member; every member's predicted relative error is <= tol.

    For each candidate cutoff r_c (R_CUT_CANDIDATES between the short-range cutoff and the largest
    the smallest box admits) and spline order, each member gets the smallest xi whose real-space
    error is within half the tolerance budget (tuning.real_space_error), then the coarsest grid
    whose mesh error is within the other half (tuning's grid search); the batch grid is the
    per-axis maximum. The cheapest candidate by tuning.cost_model summed over members wins, and
    every member's error is re-evaluated (tuning.evaluate_choice, via Scene.create) before use.
    boxes (B, 3) in radii; the rest (mesh_dtype too) as for Scene.create.
    """
    from dipjax import neighbors

    boxes = np.asarray(boxes, dtype=float).reshape(-1, 3)
    if len(boxes) == 0:
        raise ValueError("the batch is empty: give at least one box")
    common = dict(tol=tol, dep=dep, icep=icep, near_field=near_field, walls=walls, dt=dt, field=field,
                  dtype=dtype, skin=skin, mesh_dtype=mesh_dtype)
    c_s, c_t = tensors.kernel_coefficients(dep, icep)
    if not (dep or icep):
        scenes = [Scene.create(n, b, **common) for b in boxes]
    else:
        r_cut, grid, p, xis = _tune_batch(n, boxes, float(tol), c_s, c_t,
                                          NEAR_FIELD_CUTOFF if near_field else CONTACT_CUTOFF, float(skin), order,
                                          bool(walls))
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


def _tune_batch(n, boxes, tol, c_s, c_t, short, skin, order, walls):
    densities = [n / float(np.prod(b)) for b in boxes]
    budgets = [tol * tuning._scale(d, c_s, c_t) / (tuning.SAFETY * math.sqrt(2.0)) for d in densities]
    # as tuning.choose_ewald: the real-space cutoff must fit in half of every box length, the list
    # cutoff max(r_cut, short) + skin in half of every periodic one (with walls z is not periodic
    # for the short-range physics)
    periodic = boxes[:, :2] if walls else boxes
    list_room = float(np.min(periodic)) / 2.0 - skin
    if list_room < short:
        raise ValueError(f"the smallest periodic box length {float(np.min(periodic)):.3g} is too small for the "
                         f"neighbour list (cutoff {short + skin:g} must be at most half of it): use more spheres "
                         "or a lower phi")
    largest = min(float(np.min(boxes)) / 2.0, list_room)
    orders = (order,) if order is not None else (4, 6, 8)
    best = None
    for r_cut in np.unique(np.linspace(min(short, largest), largest, R_CUT_CANDIDATES)):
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


def checked_batch_tol(batch: BatchScene, positions, idx, tol: float) -> tuple[float | None, str | None]:
    """The start-of-run Ewald check of dipjax.simulate (ewald.checked_for_run), for every member of a
    batch: one far-field evaluation per member on its positions (B, N, 3) and list idx (B, N, M)
    measures its RMS velocity. Where the error predicted at it exceeds tol by more than the
    estimates' safety factor in any member, returns (a tighter tolerance for batch_scene, under
    which every member meets tol at its measured RMS; a one-line note naming the members), else
    (None, None). The batch shares one grid and cutoff, so one tolerance serves all."""
    from dipjax import ewald

    if not batch.scene.far_field:
        return None, None
    ratios, flagged = [], []
    for k, s in enumerate(batch.members):
        # the batch's static fields (members differ only in predicted_error): one compilation for all
        u = np.asarray(ewald.jit_velocity(positions[k], idx[k], s.replace(predicted_error=batch.scene.predicted_error)))
        measured = float(np.sqrt(np.mean(np.sum(u**2, axis=1))))
        at_measured = ewald._error_at(s, measured)
        ratios.append(s.predicted_error / at_measured)          # the measured RMS over the assumed one
        if at_measured > tuning.SAFETY * tol:
            flagged.append(f"{k} ({at_measured:.1e})")
    if not flagged:
        return None, None
    tighter = tol * min(ratios)
    return tighter, (f"Ewald parameters retuned for the members' configurations: member(s) {', '.join(flagged)} "
                     f"would miss tol {tol:g} at their measured far-field velocities; the batch is tuned to "
                     f"{tighter:.2g} instead")


# ---------------------------------------------------------------------------------------------- batch state
def init_batch(batch: BatchScene, positions, keys=None, capacity=None):
    """A batched integrate.State for the batch: one list layout (batch.layout, one capacity, the
    largest any member needs unless given, and one cell capacity: neighbors' allocate_batch), each
    member's list built in its own box.

    positions (B, N, 3); capacity a neighbors.Capacity (or an int: the slots). Returns (state,
    neighbour functions, its neighbors.Capacity).
    """
    import jax
    import jax.numpy as jnp

    from dipjax import integrate, neighbors

    scenes = batch.members
    nf = neighbors.neighbor_fn(scenes[0], layout=batch.layout)
    xs = [jnp.asarray(np.asarray(x, float), s.real_dtype) for x, s in zip(positions, scenes)]
    lists = nf.allocate_batch([integrate.wrap(x, s) for x, s in zip(xs, scenes)], [s.box for s in scenes], capacity)
    capacity = neighbors.capacity_of(lists[0])
    nbrs = integrate.stack_lists(lists)
    x = jnp.stack(xs)
    b = x.shape[0]
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(b)]) if keys is None else jnp.asarray(keys)
    return integrate.State(x, jnp.zeros_like(x), nbrs, jnp.zeros(b, jnp.int32), keys), nf, capacity


#: Retunes the start-of-run Ewald check may make (each from the velocities on the last tuning).
EWALD_CHECK_ROUNDS = 3

#: The name of the 1-D device mesh's axis that the batch is split over.
DEVICE_AXIS = "devices"


#: How the members of a batch run inside its one program: "map" steps them one after another
#: (lax.map), "vmap" steps them together (jax.vmap over batching.MEMBER_AXIS).
MEMBER_LOOPS = ("map", "vmap")


def default_member_loop() -> str:
    """"map" on CPU, "vmap" on accelerators. On XLA:CPU a member's step already keeps the cores
    busy, and vmap only adds batched gathers and scatters and, where members' branches differ,
    both sides of a branch: measured 1.3x slower per member-step than lax.map (N = 400, phi 0.1-0.55,
    near field; benchmarks/results/sweep.json). An accelerator needs the batch axis to fill it."""
    import jax

    return "map" if jax.default_backend() == "cpu" else "vmap"


def _group_loop(group) -> str:
    """The member loop a group of sweep.json runs with (groups written before the choice existed
    ran under vmap)."""
    return group.get("member_loop", "vmap")


def _check_member_loop(loop):
    if loop not in MEMBER_LOOPS:
        raise ValueError(f"member_loop={loop!r} is not allowed: give one of {', '.join(MEMBER_LOOPS)} (or None: "
                         f"{default_member_loop()!r} on this backend)")
    return loop


@functools.lru_cache(maxsize=None)
def _programs(devices: tuple | None = None, member_axis: bool = True, loop: str = "vmap"):
    """The jitted batch programs (built on first use, so importing sweep does not import jax):
    (advance, rebuild, velocity), each over the members (leading axis B).

    loop "map": lax.map, each member its own unbatched step (its branches real branches). loop
    "vmap": the vmap names its axis batching.MEMBER_AXIS, so the step's branches (neighbour-list
    rebuild, compact-list fallbacks) stay branches, run only when some member needs them (batching);
    member_axis=False: a plain vmap, whose branches become selects that evaluate both sides every
    step (kept for benchmarks/sweep.py). With devices (a tuple of several), each device loops over
    its own members under shard_map, so that even the vmap's reduction stays on the device: no
    collective."""
    import jax
    from jax.sharding import Mesh, PartitionSpec

    from dipjax import batching, integrate, mobility

    def over_members(f, n_args):
        if loop == "map":
            def g(*args):
                return jax.lax.map(lambda a: f(*a), args)
        else:
            g = jax.vmap(f, axis_name=batching.MEMBER_AXIS if member_axis else None)
        if devices is None:
            return g
        spec = PartitionSpec(DEVICE_AXIS)
        return jax.shard_map(g, mesh=Mesh(np.asarray(devices), (DEVICE_AXIS,)), in_specs=(spec,) * n_args,
                             out_specs=spec, check_vma=False)

    @functools.partial(jax.jit, static_argnames=("n_frames", "save_every"))
    def advance(state, scene, n_frames, save_every):
        return over_members(lambda st, sc: integrate.advance_frames(st, sc, n_frames, save_every), 2)(state, scene)

    @jax.jit
    def rebuild(nbrs, positions, box):
        return over_members(lambda nb, x, b: nb.update(x, box=b, rebuild=True), 3)(nbrs, positions, box)

    velocity = jax.jit(over_members(mobility.velocity, 3))
    return advance, rebuild, velocity


def shard_devices_for(batch_size: int, devices=None) -> tuple:
    """The devices a batch of batch_size members is split over: the largest number of this
    process's devices (jax.local_devices(): with several processes, each runs its own members, see
    docs/multihost.md) that divides the batch (members never communicate, so any split is exact)."""
    import jax

    devices = list(jax.local_devices() if devices is None else devices)
    k = max(d for d in range(1, len(devices) + 1) if batch_size % d == 0)
    return tuple(devices[:k])


def shard(tree, devices=None):
    """Place a batched pytree with its leading (batch) axis split over a 1-D device mesh
    (shard_devices_for). Returns (tree, number of devices used)."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = shard_devices_for(jax.tree_util.tree_leaves(tree)[0].shape[0], devices)
    if len(devices) == 1:
        return tree, 1
    spec = NamedSharding(Mesh(np.asarray(devices), (DEVICE_AXIS,)), PartitionSpec(DEVICE_AXIS))
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, spec), tree), len(devices)


# ---------------------------------------------------------------------------------------------- run
#: The run parameters every group of a sweep shares: a sweep directory holding other values is a
#: different sweep. (steps may grow on resume; chunk_steps is each group's own.)
STATIC_PARAMETERS = ("n", "save_every", "tol", "walls", "near_field", "dep", "icep", "dt", "dtype", "mesh_dtype")


def _check_layout_ratio(ratio):
    if ratio is not None and (isinstance(ratio, bool) or not isinstance(ratio, (int, float))
                              or not math.isfinite(ratio) or ratio < 1):
        raise ValueError(f"layout_ratio={ratio!r} is not allowed: give a number >= 1 (a batch's union box volume "
                         "over its smallest member's), or None for one batch")


def layout_groups(members, ratio: float | None = None) -> list[list]:
    """Split members into batches of similar boxes (None: one batch of all). A batch's layout is its
    union box (the per-axis largest lengths, which size the mesh) and its densest member (which sizes
    the list): members are taken by volume, then by aspect Lz / Lx, and each joins the current batch
    while the union box's volume stays within `ratio` times the batch's smallest volume. A wide phi
    or chi sweep then runs faster as several batches, at one compilation each. Batches and their
    members keep the order of `members`."""
    members = list(members)
    _check_layout_ratio(ratio)
    if ratio is None or not members:
        return [members] if members else []
    boxes = [np.asarray(m.box, dtype=float) for m in members]
    volume = [float(np.prod(b)) for b in boxes]
    batches, union, smallest = [], None, None
    for i in sorted(range(len(members)), key=lambda i: (volume[i], boxes[i][2] / boxes[i][0])):
        if union is not None and float(np.prod(np.maximum(union, boxes[i]))) <= ratio * min(smallest, volume[i]):
            batches[-1].append(i)
            union, smallest = np.maximum(union, boxes[i]), min(smallest, volume[i])
        else:
            batches.append([i])
            union, smallest = boxes[i], volume[i]
    batches.sort(key=min)
    return [[members[i] for i in sorted(b)] for b in batches]


@dataclasses.dataclass
class SweepResult:
    """What `run` did. members, paths, errors: every member of the sweep in out_dir (sweep.json
    order), its file and its predicted Ewald error; ran: the names of the members this call
    advanced (the others were already at `steps`, their files untouched); final_state: the batched
    state of the last group run (None if none ran); devices: the most devices a group was split
    over; steps; member_steps: the member-steps this call ran; seconds: its wall time."""

    members: list
    paths: list
    errors: np.ndarray
    ran: list
    final_state: object
    devices: int
    steps: int
    member_steps: int
    seconds: float


def run(out_dir, members, steps: int, *, n: int, save_every: int = 50, chunk_steps: int | None = None,
        tol: float = 1e-4, walls: bool = False, near_field: bool = True, dep: bool = True, icep: bool = True,
        dt: float = 0.005, dtype: str = "float64", mesh_dtype: str | None = None, resume: bool = False,
        force: bool = False, progress: bool = False,
        shard_devices: bool = True, handle_signals: bool = True, command: str | None = None,
        layout_ratio: float | None = None, member_loop: str | None = None) -> SweepResult:
    """Run every member of `members` (from `plan`) for `steps` steps into out_dir, as batches.

    Writes out_dir/<member>.h5 (the `dipjax run` layout: each file is analysed as a single run),
    out_dir/sweep.json (parameters, members, groups; replaced atomically) and each group's batch
    checkpoint after every chunk (frames first). A group is a batch run as one program with its own
    tuning (batch_scene), list layout and checkpoint; the new members are one group, or with
    layout_ratio several (layout_groups: union boxes within that factor), each its own program.

    resume=True brings the sweep in out_dir up to `members` and `steps`, so a sweep grows by new
    members without rerunning the old ones: its STATIC_PARAMETERS must be the same (ValueError
    naming the first that differs) and `members` must list all of its members; groups already at
    `steps` are left untouched, the others continue from their checkpoints bit-identically (steps
    may grow), and the members it lacks run as one new group. Without resume an existing sweep is
    refused, unless `force` (which replaces it). A NaN/Inf or an unstable step in any member stops
    its group with an error naming the member and the step; every member's frames up to the last
    good state stay on disk and the checkpoint holds the group at the chunk before. A fresh group
    gets dipjax.simulate's start-of-run Ewald check for every member (checked_batch_tol): where a
    member's packing would miss tol, the group is retuned in one warning line and its tolerance is
    kept in sweep.json (`ewald_tol`), so that a resumed group runs with the same parameters.
    member_loop: how a group's program steps its members (MEMBER_LOOPS; None: default_member_loop());
    kept per group in sweep.json, so that a resumed group runs the same program.
    """
    from dipjax import driver

    _check_layout_ratio(layout_ratio)
    loop = _check_member_loop(default_member_loop() if member_loop is None else member_loop)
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
    config = dict(n=int(n), save_every=save_every, tol=float(tol), walls=bool(walls), near_field=bool(near_field),
                  dep=bool(dep), icep=bool(icep), dt=float(dt), dtype=dtype,
                  mesh_dtype=dtype if mesh_dtype is None else mesh_dtype)
    description = _existing_sweep(out_dir, config, names, resume, force)
    t0 = _time.perf_counter()
    if description is None:
        description = dict(config, sweep_id=driver.new_run_id(), command=command, members=[], groups=[])
    known = {e["name"] for e in description["members"]}
    new = [m for m in members if m.name not in known]
    group_of = {}
    for batch in layout_groups(new, layout_ratio):
        k = len(description["groups"])
        group_chunk = chunk_steps or driver.default_checkpoint_every(n * len(batch), save_every)
        description["groups"].append(dict(checkpoint=CHECKPOINT_FILE if k == 0 else f"sweep.{k}.ckpt",
                                          members=[m.name for m in batch], steps_done=0, fresh=True, member_loop=loop,
                                          chunk_steps=max(save_every, group_chunk // save_every * save_every)))
        group_of.update((m.name, k) for m in batch)
    description["members"] += [dict(name=m.name, phi=m.phi, chi=m.chi, seed=m.seed, box=list(m.box),
                                    file=m.name + ".h5", group=group_of[m.name], predicted_error=None) for m in new]
    done = max(g["steps_done"] for g in description["groups"])
    if done > steps:
        raise ValueError(f"steps={steps} is not allowed: members of {out_dir} have already run {done} steps "
                         "(give at least that many)")
    todo = [g for g in description["groups"] if g["steps_done"] < steps]
    for g in todo:
        if chunk_steps is not None and not g.get("fresh") and chunk_steps != g["chunk_steps"]:
            raise ValueError(f"checkpoint_every={chunk_steps} is not allowed: members of {out_dir} were run with "
                             f"checkpoint_every={g['chunk_steps']}; resume them with that value (or leave it out)")
        ran = _group_loop(g)
        if member_loop is not None and not g.get("fresh") and member_loop != ran:
            raise ValueError(f"member_loop={member_loop!r} is not allowed: members of {out_dir} were run with "
                             f"member_loop={ran!r}; resume them with that value (or leave it out)")
    entries = {e["name"]: e for e in description["members"]}
    starts = [0 if g.get("fresh") else _checkpoint_step(os.path.join(out_dir, g["checkpoint"])) for g in todo]
    bar = driver._Progress(sum(len(g["members"]) * steps for g in todo),
                           sum(len(g["members"]) * s for g, s in zip(todo, starts)), progress, unit="member-step")
    state, devices = None, 1
    try:
        for g in todo:
            group_members = [Member(entries[x]["phi"], entries[x]["chi"], entries[x]["seed"], tuple(entries[x]["box"]))
                             for x in g["members"]]
            state, errors, used = _run_group(out_dir, description, g, group_members, steps, config, bar,
                                             shard_devices, handle_signals, command)
            devices = max(devices, used)
            for x, e in zip(g["members"], errors):
                entries[x]["predicted_error"] = float(e)
            g["steps_done"] = steps
            _write_description(out_dir, description)
    finally:
        bar.close()
    everyone = description["members"]
    return SweepResult([Member(e["phi"], e["chi"], e["seed"], tuple(e["box"])) for e in everyone],
                       [os.path.join(out_dir, e["file"]) for e in everyone],
                       np.array([np.nan if e.get("predicted_error") is None else e["predicted_error"] for e in everyone]),
                       [x for g in todo for x in g["members"]], state, devices, steps, bar.done - bar.start,
                       _time.perf_counter() - t0)


def _run_group(out_dir, description, group, members, steps, config, bar, shard_devices, handle_signals, command):
    """Tune, start or resume, and run one group of a sweep (see `run`); returns (final batched
    state, the members' predicted errors, devices used). A group marked fresh (new, or whose
    first checkpoint was never written) starts from its packings."""
    from dipjax import driver, io

    n, save_every, chunk_steps = config["n"], config["save_every"], group["chunk_steps"]
    checkpoint = os.path.join(out_dir, group["checkpoint"])

    def tuned(tol):
        return batch_scene(n, [m.box for m in members], tol=tol, walls=config["walls"], near_field=config["near_field"],
                           dep=config["dep"], icep=config["icep"], dt=config["dt"], dtype=config["dtype"],
                           mesh_dtype=config["mesh_dtype"])

    batch = tuned(group.get("ewald_tol", config["tol"]))   # a resumed group: the tolerance its check chose
    paths = [os.path.join(out_dir, m.name + ".h5") for m in members]
    fresh = bool(group.get("fresh"))
    if not fresh:
        state, capacity, run_ids, sweep_id = _load_batch(checkpoint, batch, paths,
                                                         dict(save_every=save_every, chunk_steps=chunk_steps))
        for p in paths:
            io.truncate_to_step(p, int(state.step[0]) - 1)  # frame `step` is written again by the next chunk
    else:
        positions = []
        for m, s in zip(members, batch.members):
            driver.check_dt(s)
            positions.append(driver.check_positions(s, packing.pack(s, seed=m.seed)))
        state, _, capacity = init_batch(batch, positions)
        for rounds in range(EWALD_CHECK_ROUNDS + 1):
            tighter, note = checked_batch_tol(batch, state.positions, state.nbrs.idx, config["tol"])
            if tighter is None:
                break
            if rounds == EWALD_CHECK_ROUNDS:
                warnings.warn(f"{note}, but {EWALD_CHECK_ROUNDS} retunes did not reach it", stacklevel=3)
                break
            warnings.warn(note, stacklevel=3)
            group["ewald_tol"] = tighter = min(tighter, group.get("ewald_tol", config["tol"]))
            batch = tuned(tighter)
            state, _, capacity = init_batch(batch, positions)
        sweep_id, run_ids = description["sweep_id"], [driver.new_run_id() for _ in members]
        os.makedirs(out_dir, exist_ok=True)
        if os.path.exists(checkpoint):
            os.remove(checkpoint)
        _write_description(out_dir, description)  # lists the group's members before any of their frames exist
    meta = dict(run_ids=run_ids, sweep_id=sweep_id, save_every=save_every, chunk_steps=chunk_steps)
    writers = []
    try:
        for m, s, p, rid in zip(members, batch.members, paths, run_ids):
            params = dict(seed=m.seed, phi=m.phi, chi=m.chi if m.chi is not None else float("nan"), member=m.name,
                          sweep_id=sweep_id, command=command or "dipjax.sweep.run", steps=steps, save_every=save_every)
            writers.append(io.TrajectoryWriter(p, s, parameters=params, mode="w" if fresh else "a", run_id=rid))
        scene, devices = batch.scene, 1
        if shard_devices:
            (state, scene), devices = shard((state, scene))
        advance, rebuild_all, velocity_all = _programs(shard_devices_for(len(members)) if devices > 1 else None,
                                                       loop=_group_loop(group))
        if fresh:
            _save_batch(checkpoint, state, batch, capacity, meta)
            group.pop("fresh")
            _write_description(out_dir, description)  # from here on, the group resumes from its checkpoint
        state = _loop(state, scene, batch, capacity, writers, members, steps, save_every, chunk_steps, checkpoint,
                      meta, bar, handle_signals, advance, rebuild_all)
        u = np.asarray(velocity_all(state.positions, state.nbrs.idx, scene))
        x, stp = np.asarray(state.positions), np.asarray(state.step)
        for k, w in enumerate(writers):
            driver._store(w, [], [], [], x[k][None], u[k][None], stp[k:k + 1], float(batch.members[k].dt))
    finally:
        for w in writers:
            w.close()
    return state, batch.errors, devices


def _loop(state, scene, batch, capacity, writers, members, steps, save_every, chunk_steps, checkpoint, meta,
          bar, handle_signals, advance, rebuild_all):
    """The chunk loop of a group (state is batched; every member is at the same step). Returns the
    final batched state."""
    import dataclasses as dc

    from dipjax import driver

    b = len(members)
    start = int(np.asarray(state.step)[0])
    if start > steps:
        raise ValueError(f"the checkpoint is at step {start}, beyond steps={steps}")
    guard = driver.stop_on_signals() if handle_signals else contextlib.nullcontext(driver.StopFlag())
    chunk_frames = max(1, chunk_steps // save_every)
    with guard as flag:
        while int(np.asarray(state.step)[0]) < steps and not flag.stop_requested():
            now = int(np.asarray(state.step)[0])
            n_frames = min(chunk_frames, (steps - now) // save_every)
            new, frames, overflow, bad, health = advance(state, scene, n_frames, save_every)
            while bool(np.any(driver.wait(overflow))):  # more room for every member, recompute the chunk
                capacity = capacity.grown(new.nbrs.error)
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
    return state


def _like(new, old):
    """`new` with the sharding of `old` (leaf by leaf), so a reallocated list keeps the layout."""
    import jax

    return jax.tree_util.tree_map(lambda a, o: jax.device_put(a, o.sharding) if hasattr(o, "sharding") else a,
                                  new, old)


def _save_batch(path, state, batch: BatchScene, capacity, meta: dict):
    from dipjax import io

    arrays = dict(positions=np.asarray(state.positions), velocity=np.asarray(state.velocity),
                  step=np.asarray(state.step), key=np.asarray(state.key))
    attrs = dict(capacity.to_attrs(), scene=io.scene_to_dict(batch.scene), sweep_id=meta["sweep_id"],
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
    from dipjax import neighbors

    capacity = neighbors.Capacity.from_attrs(attrs)
    state, _, _ = init_batch(batch, arrays["positions"], arrays["key"], capacity)
    import dataclasses as dc

    import jax.numpy as jnp

    state = dc.replace(state, velocity=jnp.asarray(arrays["velocity"]), step=jnp.asarray(arrays["step"], jnp.int32))
    return state, capacity, run_ids, str(attrs["sweep_id"])


def _checkpoint_step(path) -> int:
    """The step a group's checkpoint is at (0 if it has none yet: _load_batch then says so)."""
    from dipjax import io

    if not os.path.exists(path):
        return 0
    return int(np.asarray(io.load_checkpoint(path)[0]["step"]).reshape(-1)[0])


def _write_description(out_dir, description):
    """out_dir/sweep.json, replaced atomically (a crash leaves the old or the new one, whole)."""
    path = os.path.join(out_dir, SWEEP_FILE)
    with open(path + ".tmp", "w") as fh:
        json.dump(description, fh, indent=1)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(path + ".tmp", path)


def _existing_sweep(out_dir, config, names, resume, force):
    """The description of the sweep already in out_dir that this call continues or grows (None:
    a new sweep). Refuses a directory of another sweep (or, without resume, of any sweep) in one
    line naming what differs."""
    path = os.path.join(out_dir, SWEEP_FILE)
    if not os.path.exists(path):
        if resume:
            raise FileNotFoundError(f"no sweep in {out_dir} to resume (no {SWEEP_FILE})")
        if os.path.isdir(out_dir) and any(f.endswith(".h5") for f in os.listdir(out_dir)):
            raise FileExistsError(f"{out_dir} already holds .h5 files but no {SWEEP_FILE}: choose another directory")
        return None
    with open(path) as fh:
        old = json.load(fh)
    old.setdefault("mesh_dtype", old.get("dtype"))  # written before sweeps had it: the mesh ran in the dtype
    config = json.loads(json.dumps(config))
    changed = [k for k in STATIC_PARAMETERS if old.get(k) != config[k]]
    missing = [e.get("name") for e in old.get("members", []) if e.get("name") not in names]
    if force and not resume:
        for g in old.get("groups", []):  # the replaced sweep's checkpoints must not be resumed by mistake
            stale = os.path.join(out_dir, g.get("checkpoint", CHECKPOINT_FILE))
            if os.path.exists(stale):
                os.remove(stale)
        return None
    if not resume:
        if changed or missing:
            raise FileExistsError(f"{out_dir} already holds a different sweep ({SWEEP_FILE}): choose another "
                                  "directory (or --force to replace it)")
        what = "this sweep" if len(old["members"]) == len(names) else "part of this sweep"
        raise FileExistsError(f"{out_dir} already holds {what} ({SWEEP_FILE}): pass --resume to run only what it "
                              "lacks (or --force to replace it)")
    if changed:
        k = changed[0]
        raise ValueError(f"{out_dir} holds a different sweep: its {k} is {old.get(k)!r}, not {config[k]!r}; resume "
                         f"or grow it with the same {k}, or choose another directory")
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise ValueError(f"{out_dir} holds a different sweep: its member {missing[0]}{more} is not in this one; list "
                         "every member it has to resume or grow it")
    if "groups" not in old:  # written before sweeps could grow: one group, its chunk length at the top level
        old["groups"] = [dict(checkpoint=CHECKPOINT_FILE, members=[e["name"] for e in old["members"]], steps_done=0,
                              chunk_steps=int(old["chunk_steps"]))]
    return old


# ---------------------------------------------------------------------------------------------- summary
#: Scalar observables reported in the summary, and the 3x3 ones whose diagonal is reported.
SUMMARY_SCALARS = ("pressure", "pressure_contact", "pressure_total", "pressure_in_slab", "pressure_wall")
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
    for q in (q for q in SUMMARY_SCALARS if not all(np.isnan(p[q]) for p in points)):   # wall ones: walls only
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
    kept = len(res.members) - len(res.ran)
    lines = [f"dipjax sweep finished: {len(res.members)} members at {res.steps} steps, {len(res.ran)} run now"
             + (f" ({kept} already done, untouched)" if kept else "") + f", {res.devices} device(s)",
             f"  wall time {seconds:.1f} s ({res.member_steps / max(seconds, 1e-9):.1f} member-steps/s "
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
