"""Time integration: state pytree, AB2 step, lax.scan rollouts, neighbour-list upkeep (pure).

One step (paper section II): velocities from mobility.velocity, second-order Adams-Bashforth
(explicit Euler on the first step), then contact.project moves overlapping spheres back to
contact. `rollout` is a pure, vmappable scan; `advance_frames` is the jitted chunk that the host
driver (dipjax.driver) runs between saves.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from dipjax import batching, contact, mobility, neighbors
from dipjax.constants import CONTACT
from dipjax.scene import NEAR_FIELD_CUTOFF, Scene


#: A step that moves a sphere farther than this (radii) is not resolved in time: the run is unstable
#: (normal runs move spheres by ~1e-3 per step; the neighbour-list skin is 0.5).
MAX_STEP_DISPLACEMENT = 0.2
#: An overlap deeper than this (radii) left after a step's contact projection means the projection
#: could not separate the spheres (it converges to 1e-10 in float64, 1e-5 in float32).
UNRESOLVED_OVERLAP = 1e-3


@dataclasses.dataclass(frozen=True)
class State:
    """Simulation state: positions (N, 3) unwrapped; velocity (N, 3) of the previous step (for AB2);
    nbrs the neighbour list (neighbors.NeighborList); step (int scalar); key a PRNG key (carried for stochastic
    extensions; the dipolophoretic dynamics are deterministic)."""

    positions: jax.Array
    velocity: jax.Array
    nbrs: Any
    step: jax.Array
    key: jax.Array


jax.tree_util.register_dataclass(State, data_fields=["positions", "velocity", "nbrs", "step", "key"], meta_fields=[])


def wrap(positions, scene: Scene):
    """Positions folded into the box [0, L) (z is already inside the walls when there are walls)."""
    return jnp.mod(positions, scene.box)


def init_state(scene: Scene, positions, key=None, neighbor_fn=None, capacity=None) -> State:
    """A fresh state at step 0 (host side: allocates the neighbour list; capacity: a neighbors.Capacity,
    or an int (the slots), for exactly that many slots)."""
    positions = jnp.asarray(positions, scene.real_dtype)
    nf = neighbor_fn or neighbors.neighbor_fn(scene)
    nbrs = nf.allocate(wrap(positions, scene), box=scene.box, capacity=capacity)
    key = jax.random.PRNGKey(0) if key is None else key
    return State(positions, jnp.zeros_like(positions), nbrs, jnp.asarray(0, jnp.int32), key)


def init_batch(scene: Scene, positions_batch, keys=None) -> State:
    """A batched State (leading axis B) for jax.vmap(rollout): one neighbour-list layout shared by
    all members (same capacity and static metadata), each with its own pairs.

    positions_batch (B, N, 3); keys optional (B, 2) PRNG keys.
    """
    nf = neighbors.neighbor_fn(scene)
    wrapped = [wrap(jnp.asarray(x, scene.real_dtype), scene) for x in positions_batch]
    nbrs = stack_lists(nf.allocate_batch(wrapped, [scene.box] * len(wrapped)))
    positions = jnp.stack([jnp.asarray(x, scene.real_dtype) for x in positions_batch])
    b = positions.shape[0]
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(b)]) if keys is None else jnp.asarray(keys)
    return State(positions, jnp.zeros_like(positions), nbrs, jnp.zeros(b, jnp.int32), keys)


def stack_lists(lists):
    """One batched neighbour list (leading axis B) from lists that share their static metadata
    (neighbor_fn's allocate_batch)."""
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *lists)


@jax.jit
def rebuild(nbrs, wrapped, box):
    """Rebuild the list from `wrapped` positions now, keeping its capacity (jitted once per layout):
    the list becomes a pure function of the positions, whatever its history. (The reference is
    moved half a box away, beyond any skin, so the update takes its rebuild branch.)"""
    return nbrs.update(wrapped, box=box, rebuild=True)


class StepFlags(NamedTuple):
    """What went wrong during a run, if anything (all scalars; batched under vmap).

    overflow: the neighbour list overflowed on some step (results invalid: reallocate, rerun);
    contact_capped: some contact projection stopped at its sweep cap with an overlap left;
    max_sweeps: the most contact sweeps any step used; first_nonfinite_step: the first step whose
    update produced a NaN/Inf (-1 if none).
    """

    overflow: jax.Array
    contact_capped: jax.Array
    max_sweeps: jax.Array
    first_nonfinite_step: jax.Array

    @property
    def ok(self):
        """True where nothing went wrong."""
        return ~self.overflow & ~self.contact_capped & (self.first_nonfinite_step < 0)


def no_flags() -> StepFlags:
    return StepFlags(jnp.asarray(False), jnp.asarray(False), jnp.asarray(0, jnp.int32), jnp.asarray(-1, jnp.int32))


def _update_flags(flags: StepFlags, old: State, new: State, u, info: contact.ContactInfo) -> StepFlags:
    finite = jnp.all(jnp.isfinite(new.positions)) & jnp.all(jnp.isfinite(u))
    return StepFlags(flags.overflow | (new.nbrs.did_buffer_overflow != 0), flags.contact_capped | ~info.converged,
                     jnp.maximum(flags.max_sweeps, info.sweeps),
                     jnp.where((flags.first_nonfinite_step < 0) & ~finite, old.step, flags.first_nonfinite_step))


def step(state: State, scene: Scene, *, autodiff: str = "reverse"):
    """One AB2 step with contact projection. Returns (new state, velocity at the old positions,
    contact.ContactInfo). autodiff: "reverse" (jax.grad) or "forward" (jax.jvp), see contact.project."""
    nbrs = state.nbrs.update(state.positions, box=scene.box)  # box-scaled: see neighbors
    u, pairs = mobility.velocity_and_near_pairs(state.positions, nbrs.idx, scene, mobility.near_list(nbrs))
    increment = jnp.where(state.step == 0, u, 1.5 * u - 0.5 * state.velocity)
    moved = state.positions + scene.dt * increment
    x, info = contact.project(moved, nbrs.idx, scene, autodiff=autodiff,
                              **contact_candidates(pairs, moved - state.positions))
    return State(x, u, nbrs, state.step + 1, state.key), u, info


def contact_candidates(pairs, move):
    """contact.project's candidates from the near field's pairs (mobility.NearPairs or None) before a
    move (N, 3), as keyword arguments: candidates, the near list (a pair touching, closer than 2 +
    CANDIDATE_MARGIN, after the move was closer than 4 before it unless a sphere moved (4 - 2 -
    margin) / 2 or more, so the pairs suffice when none did and none was left out of them), and
    touching, the pairs closer than contact.TOUCH_REACH before it (enough while no sphere moved
    contact.CANDIDATE_MOVE). {} without a near field."""
    if pairs is None:
        return {}
    largest = jnp.max(neighbors.squared_norm(move))
    reach = 0.5 * (NEAR_FIELD_CUTOFF - CONTACT - contact.CANDIDATE_MARGIN)
    out = dict(candidates=(pairs.idx, pairs.complete & (largest < reach**2)))
    if pairs.touching is not None:
        out["touching"] = (pairs.touching, pairs.all_touching & (largest < contact.CANDIDATE_MOVE**2))
    return out


def deepest_overlap(state: State, move, scene: Scene):
    """contact.max_overlap of a state after a step whose largest move of a sphere was `move` (radii),
    read from the near list where that holds every pair that can overlap, else from the whole list.
    A pair closer than 2 after the step was closer than 2 + skin + 2 move at the list's build (every
    sphere was within skin / 2 of it before the step), so the near list (4 + skin) holds it while
    move < (NEAR_FIELD_CUTOFF - CONTACT) / 2 and the list has not overflowed. The same value, at 0.33x
    the time at N = 1000, phi 0.3 (0.13 against 0.41 ms a step; 0.49x at phi 0.6)."""
    nbrs = state.nbrs

    def whole():
        return contact.max_overlap(state.positions, nbrs.idx, scene)

    if not nbrs.has_near_list:
        return whole()
    holds = (nbrs.error == 0) & (move < 0.5 * (NEAR_FIELD_CUTOFF - CONTACT))
    return batching.member_cond(~holds, whole, lambda: contact.max_overlap(state.positions, nbrs.near_idx, scene))


def rollout(state: State, scene: Scene, n_steps: int, *, autodiff: str = "reverse", checkpoint: bool = True):
    """Advance n_steps (static) under lax.scan; pure, vmappable over states and scenes, and
    differentiable in the positions and the scene's traced fields (box, field, dt).

    Returns (final state, StepFlags). With `checkpoint` each step is a jax.checkpoint: reverse-mode
    differentiation of n steps keeps only the n states and recomputes each step's intermediates
    in the backward pass (memory O(n x state), ~1 extra forward); no cost when not differentiated.
    The dynamics is chaotic: gradients through many Lyapunov times grow exponentially and are
    not estimators of anything (see dipjax.gradients).
    """
    one = functools.partial(step, scene=scene, autodiff=autodiff)
    if checkpoint:
        one = jax.checkpoint(one)

    def body(carry, _):
        s, flags = carry
        new, u, info = one(s)
        return (new, _update_flags(flags, s, new, u, info)), None

    return jax.lax.scan(body, (state, no_flags()), None, length=n_steps)[0]


@functools.partial(jax.jit, static_argnames=("n_frames", "save_every", "sample", "sample_every"))
def advance_frames(state: State, scene: Scene, n_frames: int, save_every: int, sample=None, sample_every: int = 1):
    """Run n_frames * save_every steps.

    Returns (final state, frames, overflow, first_bad_step, health). frames = (positions,
    velocities, steps), each frame taken at the start of its block of save_every steps, the
    velocity being the one evaluated there; overflow is True if the neighbour list overflowed on
    any step; first_bad_step is the first step whose update produced a NaN/Inf (-1 if none).
    health = dict(max_displacement (largest move of a sphere in one step, radii), max_overlap
    (deepest overlap left after a step's contact projection, radii), unstable_step (the first step
    moving a sphere by more than MAX_STEP_DISPLACEMENT or leaving an overlap deeper than
    UNRESOLVED_OVERLAP, -1 if none), contact_capped (some step's contact projection stopped at its
    sweep cap with an overlap left), max_sweeps (the most contact sweeps a step used)).

    In-scan sampling: with `sample` (a hashable, pure sample(scene, x, u, idx) -> {key: array},
    e.g. analysis.InScanSampler), it is evaluated every `sample_every` steps (which must divide
    save_every) at the step's positions, their velocity and neighbour list, and frames gains a
    4th entry: {key: (n_frames, ...) means over each frame's save interval, "count": (n_frames,)}.
    Memory: the samples of one save interval (small arrays), whatever the run length.
    """
    def one_step(carry, _):
        s, flags, health = carry
        new, u, info = step(s, scene)
        flags = _update_flags(flags, s, new, u, info)
        move = jnp.sqrt(jnp.max(neighbors.squared_norm(new.positions - s.positions)))
        overlap = deepest_overlap(new, move, scene)
        unstable = (health["unstable_step"] < 0) & ((move > MAX_STEP_DISPLACEMENT) | (overlap > UNRESOLVED_OVERLAP))
        health = dict(max_displacement=jnp.maximum(health["max_displacement"], move),
                      max_overlap=jnp.maximum(health["max_overlap"], overlap),
                      unstable_step=jnp.where(unstable, s.step, health["unstable_step"]),
                      contact_capped=flags.contact_capped, max_sweeps=flags.max_sweeps)
        return (new, flags, health), u

    def frame(carry, _):
        s0 = carry[0]
        carry, u0 = one_step(carry, None)
        carry, _ = jax.lax.scan(one_step, carry, None, length=save_every - 1)
        return carry, (s0.positions, u0, s0.step)

    def sampled_step(carry, _):
        s = carry[0]
        carry, u = one_step(carry, None)
        return carry, (u, sample(scene, s.positions, u, carry[0].nbrs.idx))

    def sampled_group(carry, _):   # a sampled step, then sample_every - 1 plain ones
        s = carry[0]
        carry, (u, q) = sampled_step(carry, None)
        carry, _ = jax.lax.scan(one_step, carry, None, length=sample_every - 1)
        return carry, (s.positions, u, s.step, q)

    def sampled_frame(carry, _):
        carry, (x, u, stp, q) = jax.lax.scan(sampled_group, carry, None, length=save_every // sample_every)
        means = jax.tree_util.tree_map(lambda a: jnp.mean(a, axis=0), q)
        return carry, (x[0], u[0], stp[0], dict(means, count=jnp.asarray(save_every // sample_every, jnp.int32)))

    if sample is not None:
        if sample_every < 1 or save_every % sample_every:
            raise ValueError(f"sample_every={sample_every} is not allowed: it must be a positive divisor of "
                             f"save_every={save_every}")
        frame = sampled_frame

    zero = jnp.zeros((), state.positions.dtype)
    flags = no_flags()
    health = dict(max_displacement=zero, max_overlap=zero, unstable_step=jnp.asarray(-1, jnp.int32),
                  contact_capped=flags.contact_capped, max_sweeps=flags.max_sweeps)
    (final, flags, health), frames = jax.lax.scan(frame, (state, flags, health), None, length=n_frames)
    return final, frames, flags.overflow, flags.first_nonfinite_step, health
