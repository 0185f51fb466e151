"""Branches that stay branches when a batch of sweep members runs under one jax.vmap.

Under jax.vmap, a lax.cond whose predicate differs between members becomes a select: every
member evaluates both branches on every step (measured: one member 1.8x slower per step at
N = 200 with the near field, the neighbour-list rebuild and the compact-list fallbacks all paid
on every step). `member_cond` keeps the branch: under `jax.vmap(..., axis_name=MEMBER_AXIS)` (how
dipjax.sweep batches its members) the predicate is first reduced over the batch (a psum over that
axis: no collective across devices, dipjax.sweep shards with shard_map and vmaps each device's
members), so the cond sees one predicate and runs

* only the usual branch while no member needs the other one,
* both branches, each member keeping its own, when any member does,

so every member gets exactly what its unbatched run computes. Outside such a vmap (a single run,
jax.grad, a plain jax.vmap) it is lax.cond itself.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

#: The vmap axis name under which member_cond reduces its predicate over the batch.
MEMBER_AXIS = "members"


def member_cond(pred, rare_fn, usual_fn):
    """lax.cond(pred, rare_fn, usual_fn), kept a real branch over a batch of members.

    pred: scalar bool (per member under vmap); rare_fn, usual_fn: functions of no arguments
    (closures) returning the same pytree structure; usual_fn is the branch members mostly take
    (under a member vmap, the rare branch costs the whole batch one evaluation of both)."""
    try:
        needing = jax.lax.psum(jnp.asarray(pred, jnp.int32), MEMBER_AXIS)
    except NameError:  # not under a member vmap: an ordinary branch
        return jax.lax.cond(pred, rare_fn, usual_fn)

    def each_its_own():
        return jax.tree_util.tree_map(functools.partial(jnp.where, pred), rare_fn(), usual_fn())

    return jax.lax.cond(needing > 0, each_its_own, usual_fn)
