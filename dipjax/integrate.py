"""Time integration: state pytree, AB2 step, lax.scan rollouts, neighbour-list upkeep (pure).

One step (paper section II): velocities from mobility.velocity, second-order Adams-Bashforth
(explicit Euler on the first step), then contact.project moves overlapping spheres back to
contact. `rollout` is a pure, vmappable scan; `advance_frames` is the jitted chunk that the host
driver (dipjax.driver) runs between saves.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp

from dipjax import contact, mobility, neighbors
from dipjax.scene import Scene


@dataclasses.dataclass(frozen=True)
class State:
    """Simulation state: positions (N, 3) unwrapped; velocity (N, 3) of the previous step (for AB2);
    nbrs the jax-md neighbour list; step (int scalar); key a PRNG key (carried for stochastic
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


def init_state(scene: Scene, positions, key=None, neighbor_fn=None, capacity: int | None = None) -> State:
    """A fresh state at step 0 (host side: allocates the neighbour list)."""
    positions = jnp.asarray(positions, scene.real_dtype)
    nf = neighbor_fn or neighbors.neighbor_fn(scene)
    nbrs = allocate(nf, wrap(positions, scene), capacity, scene.box)
    key = jax.random.PRNGKey(0) if key is None else key
    return State(positions, jnp.zeros_like(positions), nbrs, jnp.asarray(0, jnp.int32), key)


def allocate(nf, wrapped, capacity: int | None = None, box=None):
    """Allocate a Dense neighbour list; with `capacity` (and the box), exactly that many slots per
    sphere, rebuilt from the positions (so its content is a pure function of them)."""
    nbrs = nf.allocate(wrapped, box=box)
    if capacity is None:
        return nbrs
    if nbrs.max_occupancy < capacity:
        nbrs = nf.allocate(wrapped, extra_capacity=capacity - nbrs.max_occupancy, box=box)
    if nbrs.max_occupancy != capacity:
        nbrs = dataclasses.replace(nbrs, idx=nbrs.idx[:, :capacity], max_occupancy=capacity)
    return rebuild(nbrs, wrapped, jnp.asarray(box, wrapped.dtype))


def init_batch(scene: Scene, positions_batch, keys=None) -> State:
    """A batched State (leading axis B) for jax.vmap(rollout): one neighbour-list layout shared by
    all members (same capacity and static metadata), each with its own pairs.

    positions_batch (B, N, 3); keys optional (B, 2) PRNG keys.
    """
    nf = neighbors.neighbor_fn(scene)
    wrapped = [wrap(jnp.asarray(x, scene.real_dtype), scene) for x in positions_batch]
    capacity = max(int(nf.allocate(w).max_occupancy) for w in wrapped)
    lists = [allocate(nf, w, capacity, scene.box) for w in wrapped]
    template = lists[0]
    nbrs = dataclasses.replace(template, idx=jnp.stack([nb.idx for nb in lists]),
                               reference_position=jnp.stack([nb.reference_position for nb in lists]),
                               error=jax.tree_util.tree_map(lambda *e: jnp.stack(e), *[nb.error for nb in lists]))
    positions = jnp.stack([jnp.asarray(x, scene.real_dtype) for x in positions_batch])
    b = positions.shape[0]
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(b)]) if keys is None else jnp.asarray(keys)
    return State(positions, jnp.zeros_like(positions), nbrs, jnp.zeros(b, jnp.int32), keys)


@jax.jit
def rebuild(nbrs, wrapped, box):
    """Rebuild the list from `wrapped` positions now, keeping its capacity (jitted once per layout):
    the list becomes a pure function of the positions, whatever its history. (The reference is
    moved half a box away, beyond any skin, so jax-md's update takes its rebuild branch.)"""
    return nbrs.update(wrapped, box=box, rebuild=True)


def step(state: State, scene: Scene):
    """One AB2 step with contact projection. Returns (new state, velocity at the old positions)."""
    nbrs = state.nbrs.update(state.positions, box=scene.box)  # box-scaled: see neighbors
    u = mobility.velocity(state.positions, nbrs.idx, scene)
    increment = jnp.where(state.step == 0, u, 1.5 * u - 0.5 * state.velocity)
    moved = state.positions + scene.dt * increment
    x = contact.project(moved, nbrs.idx, scene)
    return State(x, u, nbrs, state.step + 1, state.key), u


def rollout(state: State, scene: Scene, n_steps: int) -> State:
    """Advance n_steps (static) under lax.scan; pure and vmappable over states and scenes."""
    def body(s, _):
        return step(s, scene)[0], None
    return jax.lax.scan(body, state, None, length=n_steps)[0]


@functools.partial(jax.jit, static_argnames=("n_frames", "save_every"))
def advance_frames(state: State, scene: Scene, n_frames: int, save_every: int):
    """Run n_frames * save_every steps. Returns (final state, frames, overflow, first_bad_step).

    frames = (positions, velocities, steps), each frame taken at the start of its block of
    save_every steps, the velocity being the one evaluated there; overflow is True if the
    neighbour list overflowed on any step; first_bad_step is the first step whose update produced a
    NaN/Inf (-1 if none).
    """
    def one_step(carry, _):
        s, overflow, bad = carry
        new, u = step(s, scene)
        finite = jnp.all(jnp.isfinite(new.positions)) & jnp.all(jnp.isfinite(u))
        bad = jnp.where((bad < 0) & ~finite, s.step, bad)
        return (new, overflow | (new.nbrs.did_buffer_overflow != 0), bad), u

    def frame(carry, _):
        s0 = carry[0]
        carry, u0 = one_step(carry, None)
        carry, _ = jax.lax.scan(one_step, carry, None, length=save_every - 1)
        return carry, (s0.positions, u0, s0.step)

    init = (state, jnp.asarray(False), jnp.asarray(-1, jnp.int32))
    (final, overflow, bad), frames = jax.lax.scan(frame, init, None, length=n_frames)
    return final, frames, overflow, bad
