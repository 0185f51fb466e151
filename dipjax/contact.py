"""Potential-free contact projection between spheres and with walls.

The paper's excluded-volume potential U = k (2 - R)^2 / 2 with k = 3 pi eta a / dt and the
single-sphere mobility M0 = 1 / (6 pi eta a) moves each sphere of an overlapping pair by
(2 - R) / 2 along the line of centres in one step: exactly back to contact. That is the first
sweep. Dense clusters (phi ~ 0.64) need more, because resolving one contact can create another;
later sweeps are over-relaxed (factor OVER_RELAXATION: plain Jacobi needs ~60 sweeps to reach
1e-10 at phi = 0.52, over-relaxed ~10; rare jammed clusters at phi = 0.6 need ~100) and run until the
deepest overlap is below `overlap_tol` or `max_sweeps` (256) is reached; the sweep count and a
`converged` flag come back with the positions (ContactInfo), so a projection stopped by its cap is
never silent. Sweeps run over a compact list of the pairs that can touch (closer
than 2 + CANDIDATE_MARGIN at the start), at most CANDIDATES per sphere: more than 12 spheres
cannot touch one sphere, so 16 leaves room; a row with more falls back to the full list.
Walls normal to z at z = 0 and z = Lz get the same treatment against the sphere surfaces
(centres kept in [1, Lz - 1]). Nothing acts across a wall: pairs whose minimum image wraps
through z are ignored when the Scene has walls.

Differentiation. The projection is a piecewise smooth map of the positions and the box (the
pieces change where a pair starts or stops touching). Its derivative is that of the algorithm as
run: the composition of the K sweeps actually taken. The sweeps run in a lax.while_loop, which
has forward-mode (jvp) rules but no reverse rule, so `autodiff="reverse"` (the default) wraps the
loop in a jax.custom_vjp: the primal is the same while_loop (no extra cost when nothing is
differentiated); the differentiated forward also records the K iterates (a (max_sweeps, N, 3)
buffer), and the backward pass runs the K single-sweep VJPs in reverse in a second while_loop. That
is the exact gradient of what the forward did, at a cost of ~2K sweeps instead of the max_sweeps
a bounded scan would always pay (typical steps need 1-3 sweeps, dense ones ~10, the cap is 256).
Implicit differentiation of the converged state is not available: every non-overlapping
configuration is a fixed point of a sweep, so the fixed-point equation says nothing about how the
result depends on the input. A custom_vjp admits no forward mode, so `autodiff="forward"` runs the
bare while_loop for jax.jvp (dipjax.gradients.lyapunov); the two give the same values.
Non-touching and padding pairs are evaluated at a safe separation (double jnp.where), so their
gradients are zero, not NaN.

Units: lengths a, forces eps a^2 E0^2 (eta = a = 1 in the scaled equations), stresslets
eps E0^2 a^3.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dipjax import neighbors
from dipjax.scene import Scene

#: Stokes drag 6 pi eta a: force = DRAG * displacement / dt.
DRAG = 6.0 * jnp.pi
OVER_RELAXATION = 1.5
CANDIDATES = 16
CANDIDATE_MARGIN = 0.1
AUTODIFF_MODES = ("reverse", "forward")


class ContactInfo(NamedTuple):
    """What one projection did: sweeps (int32 scalar) taken; converged (bool scalar) False when it
    stopped at max_sweeps with an overlap deeper than the tolerance still present."""

    sweeps: jax.Array
    converged: jax.Array


def _pair_pushes(positions, idx, box, walls: bool):
    """Per-slot overlap push of a away from b, (N, M, 3), and the overlap depth 2 - R (N, M)."""
    R, valid = neighbors.pair_displacements(positions, idx, box)
    if walls:
        valid = valid & neighbors.same_side_of_walls(positions, idx, box)
    r2 = jnp.sum(R * R, axis=-1)
    overlapping = valid & (r2 < 4.0)
    safe_r = jnp.sqrt(jnp.where(overlapping, r2, 4.0))  # no sqrt(0) gradient for empty slots
    depth = jnp.where(overlapping, 2.0 - safe_r, 0.0)
    unit = R / safe_r[..., None]
    return -0.5 * depth[..., None] * unit, depth


def _wall_push(positions, box, walls: bool):
    if not walls:
        return jnp.zeros_like(positions)
    z = positions[:, 2]
    dz = jnp.clip(z, 1.0, box[2] - 1.0) - z
    return jnp.zeros_like(positions).at[:, 2].set(dz)


def max_overlap(positions, idx, scene: Scene):
    """Deepest sphere-sphere or sphere-wall overlap (lengths a), a scalar >= 0."""
    _, depth = _pair_pushes(positions, idx, scene.box, scene.walls)
    wall = jnp.max(jnp.abs(_wall_push(positions, scene.box, scene.walls)))
    return jnp.maximum(jnp.max(depth, initial=0.0), wall)


def project(positions, idx, scene: Scene, *, overlap_tol=None, max_sweeps=256, with_displacements=False,
            autodiff="reverse"):
    """Move overlapping spheres back to contact (and inside the walls).

    positions (N, 3) unwrapped; idx the scene's Dense neighbour indices (N, M), M may be 0;
    overlap_tol the deepest overlap left (default 1e-10 in float64, 1e-5 in float32, whose
    positions in a box of ~20 resolve only ~2e-6); autodiff "reverse" (jax.grad/vjp) or "forward"
    (jax.jvp), see the module notes.
    Returns (new positions (N, 3), ContactInfo); with `with_displacements`, (positions, the total
    displacement (N, M, 3) of each sphere a caused by each listed neighbour b (for the contact
    forces), ContactInfo).
    """
    if autodiff not in AUTODIFF_MODES:
        raise ValueError(f"autodiff={autodiff!r} is not allowed: choose one of {AUTODIFF_MODES}")
    if overlap_tol is None:
        overlap_tol = 1e-10 if positions.dtype == jnp.float64 else 1e-5
    run = functools.partial(_sweeps_reverse if autodiff == "reverse" else _sweeps,
                            walls=scene.walls, tol=float(overlap_tol), max_sweeps=int(max_sweeps))
    start = positions + _wall_push(positions, scene.box, scene.walls)
    if with_displacements or idx.shape[1] == 0:  # full list (analysis; or no pairs at all)
        x, acc, sweeps, converged = run(start, scene.box, idx, with_displacements=with_displacements)
    else:
        R, valid = neighbors.pair_displacements(positions, idx, scene.box)
        near = valid & (jnp.sum(R * R, axis=-1) < (2.0 + CANDIDATE_MARGIN) ** 2)
        close, overflow = neighbors.compact(idx, near, min(CANDIDATES, idx.shape[1]))
        x, acc, sweeps, converged = jax.lax.cond(
            overflow, lambda: run(start, scene.box, idx, with_displacements=False),
            lambda: run(start, scene.box, close, with_displacements=False))
    info = ContactInfo(sweeps, converged)
    return (x, acc, info) if with_displacements else (x, info)


def _sweep(x, box, idx, walls, relax):
    """One (relaxed) Jacobi sweep: (new positions, per-slot pushes (N, M, 3), deepest overlap)."""
    push, depth = _pair_pushes(x, idx, box, walls)
    push = relax * push
    x_new = x + jnp.sum(push, axis=1)
    return x_new + _wall_push(x_new, box, walls), push, jnp.max(depth, initial=0.0)


def _relax(k, dtype):
    return jnp.where(k == 0, 1.0, OVER_RELAXATION).astype(dtype)


def _loop(start, box, idx, walls, tol, max_sweeps, with_displacements, record):
    """Sweeps until the deepest overlap is <= tol or max_sweeps; with `record`, also the buffer of
    the iterate entering each sweep, (max_sweeps, N, 3)."""
    def body(carry):
        x, acc, _, k, buf = carry
        if record:
            buf = buf.at[k].set(x)
        x_new, push, depth = _sweep(x, box, idx, walls, _relax(k, x.dtype))
        return x_new, (acc + push if with_displacements else acc), depth, k + 1, buf

    def not_done(carry):
        _, _, depth, k, _ = carry
        return (depth > tol) & (k < max_sweeps)

    acc0 = jnp.zeros(idx.shape + (3,) if with_displacements else (), start.dtype)
    buf0 = jnp.zeros((max_sweeps,) + start.shape, start.dtype) if record else jnp.zeros((), start.dtype)
    init = (start, acc0, jnp.asarray(jnp.inf, start.dtype), jnp.asarray(0, jnp.int32), buf0)
    x, acc, depth, k, buf = jax.lax.while_loop(not_done, body, init)
    return x, acc, k, depth <= tol, buf


def _sweeps(start, box, idx, *, walls, tol, max_sweeps, with_displacements):
    x, acc, k, converged, _ = _loop(start, box, idx, walls, tol, max_sweeps, with_displacements, False)
    return x, acc, k, converged


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def _sweeps_vjp(start, box, idx, walls, tol, max_sweeps, with_displacements):
    return _sweeps(start, box, idx, walls=walls, tol=tol, max_sweeps=max_sweeps,
                   with_displacements=with_displacements)


def _sweeps_fwd(start, box, idx, walls, tol, max_sweeps, with_displacements):
    x, acc, k, converged, buf = _loop(start, box, idx, walls, tol, max_sweeps, with_displacements, True)
    return (x, acc, k, converged), (buf, k, box, idx)


def _sweeps_bwd(walls, tol, max_sweeps, with_displacements, residuals, cotangents):
    buf, k_taken, box, idx = residuals
    ct_x, ct_acc = cotangents[0], cotangents[1]

    def body(carry):
        k, ct, ct_box = carry
        k = k - 1

        def one(x, b):
            x_new, push, _ = _sweep(x, b, idx, walls, _relax(k, x.dtype))
            return x_new, push

        _, vjp = jax.vjp(one, buf[k], box)
        # every sweep's pushes add into the displacement output, so each receives its cotangent
        ct_x_k, ct_box_k = vjp((ct, ct_acc if with_displacements else jnp.zeros(idx.shape + (3,), ct.dtype)))
        return k, ct_x_k, ct_box + ct_box_k

    _, ct_start, ct_box = jax.lax.while_loop(lambda c: c[0] > 0, body, (k_taken, ct_x, jnp.zeros_like(box)))
    return ct_start, ct_box, None


_sweeps_vjp.defvjp(_sweeps_fwd, _sweeps_bwd)


def _sweeps_reverse(start, box, idx, *, walls, tol, max_sweeps, with_displacements):
    return _sweeps_vjp(start, box, idx, walls, tol, max_sweeps, with_displacements)
