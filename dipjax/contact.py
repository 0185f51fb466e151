"""Potential-free contact projection between spheres and with walls.

The paper's excluded-volume potential U = k (2 - R)^2 / 2 with k = 3 pi eta a / dt and the
single-sphere mobility M0 = 1 / (6 pi eta a) moves each sphere of an overlapping pair by
(2 - R) / 2 along the line of centres in one step: exactly back to contact. That is the first
sweep. Dense clusters (phi ~ 0.64) need more, because resolving one contact can create another.
The sweeps are an accelerated projected-gradient (FISTA) iteration on the overlaps: each sweep
extrapolates y = x + beta m along the momentum m (the pair-caused part of the last move) and pushes
every pair overlapping at y apart along its line of centres by step * depth, the step 2 / (c_a + c_b)
(c: the sphere's overlaps at y) being the safe 1/L step of the linearised problem (Gershgorin bound
of its Hessian, see `_pair_steps`; 1 for an isolated pair, which the first sweep, with beta = 0, puts
exactly at contact). beta follows FISTA's t-sequence with adaptive restart (momentum dropped when
the overlap function sum depth^2 grows). Pushes only separate, so the result is feasible, not the
minimal-displacement projection: on a dense test case (phi = 0.63) its squared displacement is
1.21x the minimum from SciPy's SLSQP (tests/test_contact.py). Measured sweeps to 1e-10 along a
phi = 0.64 run (N = 120, near field): 40-180, where the previous over-relaxed Jacobi sweeps stopped
at their cap of 256 with 1e-8 left in every step; projected Jacobi on the dual QP (minimal
displacement, KKT to 1e-10) took 300-970 even with FISTA. The sweeps run until the deepest overlap
is below `overlap_tol` or `max_sweeps` (MAX_SWEEPS) is reached; the sweep count and a `converged`
flag come back with the positions (ContactInfo), so a projection stopped by its cap is never
silent. Sweeps run over a compact list of the pairs that can touch (closer
than 2 + CANDIDATE_MARGIN at the start), at most CANDIDATES per sphere: more than 12 spheres
cannot touch one sphere, so 16 leaves room; a row with more falls back to the full list. In a
step the list comes ready from the velocity evaluation before the move (`touching`: its near-field
pairs closer than TOUCH_REACH, which covers moves below CANDIDATE_MOVE), so that no selection
reads the pairs again: at N = 1000 a projection took 0.74x / 0.62x the time at phi 0.6 / 0.3, the
velocity the same (paired medians, benchmarks/near_field_cost.py's frames). The
per-pair displacements (`with_displacements`, the contact forces) come from the same sweeps, placed
back at the slots of the full list. Inside, the sweeps hold the positions as columns (3, N) and the
list slot-major, (K, N) = idx.T, so that their sums over a sphere's slots vectorise
(neighbors.slot_major_components: 0.64x the time of (N, K) sweeps at phi = 0.6).
Walls normal to z at z = 0 and z = Lz get the same treatment against the sphere surfaces
(centres kept in [1, Lz - 1]). Nothing acts across a wall: pairs whose minimum image wraps
through z are ignored when the Scene has walls.

Differentiation. The projection is a piecewise smooth map of the positions and the box (the
pieces change where a pair starts or stops touching). Its derivative is that of the algorithm as
run: the composition of the K sweeps actually taken. The sweeps run in a lax.while_loop, which
has forward-mode (jvp) rules but no reverse rule, so `autodiff="reverse"` (the default) wraps the
loop in a jax.custom_vjp: the primal is the same while_loop (no extra cost when nothing is
differentiated); the differentiated forward also records the K states entering each sweep
(positions and momentum, two (max_sweeps, 3, N) buffers, plus the per-slot momentum
(max_sweeps, 3, M, N) with `with_displacements`) and their beta, and the backward pass runs the K
single-sweep VJPs in reverse in a second while_loop (beta, the steps' overlap counts and the restart
decisions are piecewise constant). That is the exact gradient of what the forward did, at a cost
of ~2K sweeps instead of the max_sweeps a bounded scan would always pay (typical steps need 1-3
sweeps, dense ones 40-180).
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

from dipjax import batching, neighbors
from dipjax.scene import Scene

#: Stokes drag 6 pi eta a: force = DRAG * displacement / dt.
DRAG = 6.0 * jnp.pi
CANDIDATES = 16
CANDIDATE_MARGIN = 0.1
#: Candidates taken before a step (closer than TOUCH_REACH there, mobility.NearPairs.touching) hold
#: every pair that can touch after it while no sphere moved CANDIDATE_MOVE or more in it.
CANDIDATE_MOVE = 0.05
TOUCH_REACH = 2.0 + CANDIDATE_MARGIN + 2.0 * CANDIDATE_MOVE
AUTODIFF_MODES = ("reverse", "forward")
#: Default sweep cap: dense runs (phi = 0.64) take up to ~200 sweeps (module notes); the reverse-mode
#: buffers are max_sweeps long.
MAX_SWEEPS = 1024


class ContactInfo(NamedTuple):
    """What one projection did: sweeps (int32 scalar) taken; converged (bool scalar) False when it
    stopped at max_sweeps with an overlap deeper than the tolerance still present."""

    sweeps: jax.Array
    converged: jax.Array


def _pair_pushes(columns, idx_t, box, walls: bool):
    """Per-slot overlap push of a away from b as components (three (M, N) arrays) and the overlap
    depth 2 - R (M, N), for positions as columns (3, N) and the list slot-major, idx_t (M, N)
    (neighbors.slot_major_components: a sweep's sums over slots then vectorise)."""
    (Rx, Ry, Rz), valid = neighbors.slot_major_components(columns, idx_t, box, walls)
    r2 = Rx * Rx + Ry * Ry + Rz * Rz
    overlapping = valid & (r2 < 4.0)
    safe_r = jnp.sqrt(jnp.where(overlapping, r2, 4.0))  # no sqrt(0) gradient for empty slots
    depth = jnp.where(overlapping, 2.0 - safe_r, 0.0)
    along = -0.5 * depth / safe_r
    return (along * Rx, along * Ry, along * Rz), depth


def _wall_push(columns, box, walls: bool):
    """The move (3, N) that puts the centres (columns (3, N)) inside the walls."""
    if not walls:
        return jnp.zeros_like(columns)
    z = columns[2]
    return jnp.zeros_like(columns).at[2].set(jnp.clip(z, 1.0, box[2] - 1.0) - z)


def candidate_width(list_width: int) -> int:
    """Slots a row of the candidate lists has for a list of list_width slots: CANDIDATES, at most the
    list's (the selection's and mobility.NearPairs.touching's, which must agree)."""
    return min(CANDIDATES, list_width)


def max_overlap(positions, idx, scene: Scene):
    """Deepest sphere-sphere or sphere-wall overlap (lengths a), a scalar >= 0."""
    columns = positions.T
    _, depth = _pair_pushes(columns, idx.T, scene.box, scene.walls)
    wall = jnp.max(jnp.abs(_wall_push(columns, scene.box, scene.walls)))
    return jnp.maximum(jnp.max(depth, initial=0.0), wall)


def project(positions, idx, scene: Scene, *, overlap_tol=None, max_sweeps=MAX_SWEEPS, with_displacements=False,
            autodiff="reverse", candidates=None, touching=None):
    """Move overlapping spheres back to contact (and inside the walls).

    positions (N, 3) unwrapped; idx the scene's Dense neighbour indices (N, M), M may be 0;
    overlap_tol the deepest overlap left (default 1e-10 in float64, 1e-5 in float32, whose
    positions in a box of ~20 resolve only ~2e-6); autodiff "reverse" (jax.grad/vjp) or "forward"
    (jax.jvp), see the module notes.
    candidates: (sub (N, K), usable () bool), a narrower Dense list that holds every listed pair
    that can touch whenever `usable` (integrate.step: the near field's pairs closer than 4 before
    the move, usable when no sphere moved 0.95 and none was left out); the candidate selection
    then reads K slots instead of M. Not with `with_displacements` (its slots are those of idx).
    touching: (close (N, candidate_width(M)), usable () bool), with `candidates`: the candidates
    themselves, already selected (in the order of idx), used without a selection whenever `usable`
    (integrate.step: the near field's pairs closer than TOUCH_REACH before the move, usable when no
    sphere moved CANDIDATE_MOVE and none was left out); else the selection from `candidates` runs.
    Returns (new positions (N, 3), ContactInfo); with `with_displacements`, (positions, the total
    displacement (N, M, 3) of each sphere a caused by each listed neighbour b (for the contact
    forces), ContactInfo).
    """
    if autodiff not in AUTODIFF_MODES:
        raise ValueError(f"autodiff={autodiff!r} is not allowed: choose one of {AUTODIFF_MODES}")
    if touching is not None and candidates is None:
        raise ValueError("touching needs candidates: they are its fallback")
    if candidates is not None and with_displacements:
        raise ValueError("candidates and with_displacements cannot be combined: the displacements are "
                         "placed at the slots of idx")
    if overlap_tol is None:
        overlap_tol = 1e-10 if positions.dtype == jnp.float64 else 1e-5
    run = functools.partial(_sweeps_reverse if autodiff == "reverse" else _sweeps,
                            walls=scene.walls, tol=float(overlap_tol), max_sweeps=int(max_sweeps))
    columns = positions.T
    start = columns + _wall_push(columns, scene.box, scene.walls)

    def on(list_idx):
        """The sweeps over list_idx (N, K), as positions (N, 3), displacements (N, K, 3) or a dummy."""
        x, acc, sweeps, converged = run(start, scene.box, list_idx.T, with_displacements=with_displacements)
        return x.T, (acc.transpose(2, 1, 0) if with_displacements else acc), sweeps, converged

    full = functools.partial(on, idx)
    if idx.shape[1] == 0:  # no pairs at all
        x, acc, sweeps, converged = full()
    else:
        width = candidate_width(idx.shape[1])

        def select(source):
            (Rx, Ry, Rz), valid = neighbors.pair_components(positions, source, scene.box)
            near = valid & (Rx * Rx + Ry * Ry + Rz * Rz < (2.0 + CANDIDATE_MARGIN) ** 2)
            return (near,) + neighbors.compact(source, near, width)

        if candidates is None:
            near, close, overflow = select(idx)
        else:
            sub, usable = candidates

            def selected():
                return batching.member_cond(~usable, lambda: select(idx)[1:], lambda: select(sub)[1:])

            if touching is None:
                close, overflow = selected()
            else:
                ready, ready_usable = touching
                close, overflow = batching.member_cond(~ready_usable, selected,
                                                       lambda: (ready, jnp.zeros((), bool)))

        def on_candidates():
            x, acc, sweeps, converged = on(close)
            if with_displacements:  # back to the slots of idx
                slots = jnp.broadcast_to(jnp.arange(idx.shape[1], dtype=idx.dtype), idx.shape)
                acc = _to_slots(acc, neighbors.compact(slots, near, width, idx.shape[1])[0], idx.shape[1])
            return x, acc, sweeps, converged

        x, acc, sweeps, converged = batching.member_cond(overflow, full, on_candidates)
    info = ContactInfo(sweeps, converged)
    return (x, acc, info) if with_displacements else (x, info)


def _to_slots(values, slot, m):
    """Per-candidate values (N, k, 3) placed at their slots (N, k; m marks none) of an (N, m, 3) array
    (zeros elsewhere)."""
    n, k = slot.shape
    flat = (jnp.arange(n, dtype=slot.dtype)[:, None] * (m + 1) + slot).reshape(-1)
    out = jnp.zeros((n * (m + 1), values.shape[-1]), values.dtype).at[flat].set(values.reshape(n * k, -1))
    return out.reshape(n, m + 1, -1)[:, :m]


def _sweep(state, box, idx_t, walls, beta, with_displacements):
    """One accelerated sweep from state (x, m, s): extrapolate y = x + beta m, push every overlapping
    pair at y apart by the step of `_pair_steps`. Returns (new state, the
    overlap function sum depth^2 at y, the deepest overlap at y). x and m (3, N) are positions as
    columns; m is the pair-caused part of the last move (the momentum; wall clips carry none); s
    (3, M, N) the same per slot of idx_t (M, N) (only with `with_displacements`, else a dummy
    scalar), so that the per-slot displacements sum to the moves."""
    x, m, s = state
    y = x + beta * m
    y = y + _wall_push(y, box, walls)
    push, depth = _pair_pushes(y, idx_t, box, walls)
    step = _pair_steps(depth, idx_t)
    push = tuple(step * p for p in push)
    total = jnp.stack([jnp.sum(p, axis=0) for p in push])
    x_new = y + total
    x_new = x_new + _wall_push(x_new, box, walls)
    s_new = beta * s + jnp.stack(push) if with_displacements else s
    return (x_new, beta * m + total, s_new), jnp.sum(depth * depth), jnp.max(depth, initial=0.0)


def _pair_steps(depth, idx_t):
    """Step of each slot's push (M, N): 2 / (c_a + c_b), c the number of overlaps of a sphere at this
    iterate (>= 1). An isolated pair gets 1 (back to contact). The pair's constraint row of the
    linearised problem (gap change per unit push: 2 on the diagonal, |n.n'| <= 1 per other overlap of
    a or b) sums to at most c_a + c_b, so this diagonal step dominates the Hessian (Gershgorin): the
    safe 1/L step of the accelerated method. Symmetric in a and b (equal and opposite pushes)."""
    n = idx_t.shape[1]
    count = jnp.maximum(jnp.sum(depth > 0, axis=0), 1).astype(depth.dtype)
    return 2.0 / (count[None, :] + count[jnp.minimum(idx_t, n - 1)])


def _momentum(restart, t):
    """FISTA's next (t, beta), with adaptive restart (O'Donoghue & Candes 2015): when the overlap
    function grew, t = 1 and beta = 0 (momentum dropped)."""
    t_new = (1.0 + jnp.sqrt(1.0 + 4.0 * t * t)) / 2.0
    return jnp.where(restart, 1.0, t_new).astype(t.dtype), jnp.where(restart, 0.0, (t - 1.0) / t_new).astype(t.dtype)


def _loop(start, box, idx_t, walls, tol, max_sweeps, with_displacements, record):
    """Sweeps until the deepest overlap is <= tol or max_sweeps; with `record`, also the buffers of
    the state entering each sweep ((max_sweeps, ...) for x, m, s) and of its beta (max_sweeps,)."""
    dtype = start.dtype

    def body(carry):
        state, acc, beta, t, f_prev, _, k, buf = carry
        if record:
            buf = jax.tree_util.tree_map(lambda b, v: b.at[k].set(v), buf, (state, beta))
        state, f, depth = _sweep(state, box, idx_t, walls, beta, with_displacements)
        t, beta = _momentum(f > f_prev, t)
        return state, (acc + state[2] if with_displacements else acc), beta, t, f, depth, k + 1, buf

    def not_done(carry):
        depth, k = carry[5], carry[6]
        return (depth > tol) & (k < max_sweeps)

    s0 = jnp.zeros((3,) + idx_t.shape if with_displacements else (), dtype)
    state0 = (start, jnp.zeros_like(start), s0)
    zero, inf = jnp.zeros((), dtype), jnp.asarray(jnp.inf, dtype)
    buf0 = jax.tree_util.tree_map(lambda v: jnp.zeros((max_sweeps,) + v.shape, dtype), (state0, zero)) if record else ()
    init = (state0, s0, zero, jnp.ones((), dtype), inf, inf, jnp.asarray(0, jnp.int32), buf0)
    state, acc, _, _, _, depth, k, buf = jax.lax.while_loop(not_done, body, init)
    return state[0], acc, k, depth <= tol, buf


def _sweeps(start, box, idx_t, *, walls, tol, max_sweeps, with_displacements):
    x, acc, k, converged, _ = _loop(start, box, idx_t, walls, tol, max_sweeps, with_displacements, False)
    return x, acc, k, converged


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def _sweeps_vjp(start, box, idx_t, walls, tol, max_sweeps, with_displacements):
    return _sweeps(start, box, idx_t, walls=walls, tol=tol, max_sweeps=max_sweeps,
                   with_displacements=with_displacements)


def _sweeps_fwd(start, box, idx_t, walls, tol, max_sweeps, with_displacements):
    x, acc, k, converged, buf = _loop(start, box, idx_t, walls, tol, max_sweeps, with_displacements, True)
    return (x, acc, k, converged), (buf, k, box, idx_t)


def _sweeps_bwd(walls, tol, max_sweeps, with_displacements, residuals, cotangents):
    (states, betas), k_taken, box, idx_t = residuals
    ct_x, ct_acc = cotangents[0], cotangents[1]

    def body(carry):
        k, ct, ct_box = carry
        k = k - 1
        state = jax.tree_util.tree_map(lambda b: b[k], states)

        def one(st, b):
            return _sweep(st, b, idx_t, walls, betas[k], with_displacements)[0]

        _, vjp = jax.vjp(one, state, box)
        # every sweep's per-slot momentum adds into the displacement output, so each receives its cotangent
        ct_in = (ct[0], ct[1], ct[2] + ct_acc) if with_displacements else ct
        ct_state, ct_box_k = vjp(ct_in)
        return k, ct_state, ct_box + ct_box_k

    ct0 = (ct_x, jnp.zeros_like(ct_x), jnp.zeros_like(states[2][0]))
    _, ct_start, ct_box = jax.lax.while_loop(lambda c: c[0] > 0, body, (k_taken, ct0, jnp.zeros_like(box)))
    return ct_start[0], ct_box, None


_sweeps_vjp.defvjp(_sweeps_fwd, _sweeps_bwd)


def _sweeps_reverse(start, box, idx_t, *, walls, tol, max_sweeps, with_displacements):
    return _sweeps_vjp(start, box, idx_t, walls, tol, max_sweeps, with_displacements)
