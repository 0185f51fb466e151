"""Sensitivities of the particle pressure: chaos diagnostic, two estimators of d<Pi>/dchi (or
d<Pi>/dphi), and the confinement at which <Pi> takes a target value (optax).

The dynamics is chaotic. A tangent (or adjoint) of a trajectory grows like exp(lambda t), lambda
the largest Lyapunov exponent (`lyapunov`), so the end-to-end gradient of a long time average
explodes: its variance grows like exp(2 lambda t) and it is *not* an estimator of d<Pi>/dchi.
This module therefore offers

* method="fd": ensemble finite differences with common random numbers. Replicas at chi - delta,
  chi, chi + delta start from the same box-scaled packing, burn in, average Pi over a long run;
  the slope (Pi(chi + delta) - Pi(chi - delta)) / (2 delta) per replica, mean and standard error
  over the replicas. Unbiased up to O(delta^2); the baseline.
* method="pathwise": jax.grad of the Pi averaged over a short window (one to MAX_WINDOW_LYAPUNOV
  Lyapunov times), started from many points of steady-state trajectories (vmapped), averaged over
  the starts; error from the spread of the per-replica means. A window beyond MAX_WINDOW_LYAPUNOV
  Lyapunov times is refused.

Why the pathwise estimator is biased, and when to use which. A start is a stationary state at
chi carried to chi + dchi at fixed box-scaled coordinates, so the window gradient differentiates a
distribution that begins as the *affinely deformed* stationary state and reaches the stationary
state of the new box only after the structural relaxation time tau_s (the wall layers and pair
structure re-forming). With R(t) = <dPi_t/dchi> over starts (t after the start: R(0) the affine
response of the instantaneous Pi, R(inf) = d<Pi>/dchi by linear response), the window-W gradient
has mean (1/W) int_0^W R dt: a bias (1/W) int_0^W (R - R(inf)) dt that falls only like tau_s / W,
while the variance grows like exp(2 lambda W). No window is both unbiased and precise unless
tau_s << 1 / lambda. (Shadowing methods, e.g. least-squares shadowing, remove this trade-off; not
implemented.) Measured at N = 200, phi = 0.1 (benchmarks/results/gradients_validation.json): from a
hard-sphere packing <Pi> relaxes with tau_s = 2.4-6 time units; see that file for the pathwise
bias against the window. Use method="fd" for d<Pi>/dchi and d<Pi>/dphi (burn in several tau_s; a
small delta keeps the replicas correlated, so common random numbers pay off); "pathwise" measures
the short-time response and serves solve_confinement as a search direction: the root search stops
where <Pi> = target whatever the slope's size, provided its sign is right.

Every estimate carries an error bar. Geometry: at fixed N and phi, wrt="chi" changes Lz = 2 / chi
between walls with Lx = Ly = sqrt(V / Lz) (V = N (4/3) pi / phi); wrt="phi" scales a periodic cube
(no walls). A state is carried to a nearby box in box-scaled coordinates: x / L per axis, and
between walls (z - 1) / (Lz - 2), so spheres touching a wall keep touching it.
Units: Pi in eps E0^2, chi dimensionless, times eta / (eps E0^2).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import integrate, observables, packing
from dipjax.analysis import REGISTRY, frame_quantities
from dipjax.scene import SPHERE_VOLUME, Scene

#: Stress parts (analysis.frame_quantities keys) of each pressure `dipjax analyze` reports
#: (Pi = -tr(sum of parts) / 3).
PRESSURES = {"pressure": ("icep", "h"), "pressure_contact": ("p",), "pressure_total": ("icep", "h", "p"),
             "pressure_in_slab": ("icep_slab", "h_slab"), "pressure_wall": ("w",), "pressure_exact": ("exact",)}
#: Longest pathwise window, in Lyapunov times: the gradient's variance grows like exp(2 t / T_L).
MAX_WINDOW_LYAPUNOV = 3.0
WRT = ("chi", "phi")
METHODS = ("fd", "pathwise")


# ------------------------------------------------------------------------------------- geometry
def box_of(n: int, phi, chi=None):
    """Box (3,) of n spheres at volume fraction phi: with chi, Lz = 2/chi and Lx = Ly = sqrt(V/Lz);
    without, a cube. Differentiable in phi and chi (jnp)."""
    volume = n * SPHERE_VOLUME / phi
    if chi is None:
        side = volume ** (1.0 / 3.0)
        return jnp.stack([side, side, side])
    lz = 2.0 / chi
    lxy = jnp.sqrt(volume / lz)
    return jnp.stack([lxy, lxy, lz])


def rescale(positions, old_box, new_box, walls: bool):
    """Carry positions (N, 3) from old_box to new_box in box-scaled coordinates (x / L; between walls
    (z - 1) / (Lz - 2) in z). Differentiable in both boxes."""
    ratio = new_box / old_box
    x = positions * ratio
    if walls:
        z = 1.0 + (positions[:, 2] - 1.0) * (new_box[2] - 2.0) / (old_box[2] - 2.0)
        x = x.at[:, 2].set(z)
    return x


# ------------------------------------------------------------------------------------- pressure
def pressure_of(x, u, idx, scene: Scene, observable: str = "pressure"):
    """The pressure `observable` (a PRESSURES name) of one frame, from analyze's own per-frame
    quantities (analysis.frame_quantities): positions x and velocities u (N, 3), idx the Dense
    neighbour list. NaN for pressure_exact when its near-pair budget overflowed. Traceable."""
    q = frame_quantities(scene, REGISTRY[observable].needs, x, u, idx)
    if "exact" in q:
        q["exact"] = jnp.where(q["exact_overflow"], jnp.nan, q["exact"])
    return observables.particle_pressure(sum(q[p] for p in PRESSURES[observable]))


REMAT = ("nested", "step", "none")


def window_pressure(state: integrate.State, scene: Scene, steps: int, observable: str = "pressure",
                    autodiff: str = "reverse", segment: int | None = None, remat: str = "nested"):
    """Pi averaged over `steps` steps from `state` (each step's frame: positions and the velocity
    evaluated there). Returns (mean Pi, final state, StepFlags). Pure; jit/vmap/grad it.

    Reverse mode keeps only segment-boundary states and, while one segment is recomputed, that
    segment's states (two-level jax.checkpoint, segment default ~sqrt(steps)): memory
    O((steps / segment + segment) x state) at ~2 extra forward passes. remat="step" checkpoints
    each step only (O(steps x state)); "none" keeps every intermediate (for measurements).
    """
    if remat not in REMAT:
        _fail("remat", remat, f"choose one of {REMAT}")
    one = lambda s: integrate.step(s, scene, autodiff=autodiff)  # noqa: E731
    if remat != "none":
        one = jax.checkpoint(one)

    def body(carry, _):
        s, flags, total = carry
        new, u, info = one(s)
        pi = pressure_of(s.positions, u, new.nbrs.idx, scene, observable)
        return (new, integrate._update_flags(flags, s, new, u, info), total + pi), None

    def run(carry, length):
        return jax.lax.scan(body, carry, None, length=length)[0]

    if remat != "nested":
        final, flags, total = run((state, integrate.no_flags(), jnp.zeros((), state.positions.dtype)), steps)
        return total / steps, final, flags
    segment = max(1, int(math.isqrt(steps))) if segment is None else int(segment)
    whole = jax.checkpoint(lambda c: run(c, segment))
    carry = (state, integrate.no_flags(), jnp.zeros((), state.positions.dtype))
    carry = jax.lax.scan(lambda c, _: (whole(c), None), carry, None, length=steps // segment)[0]
    if steps % segment:
        carry = jax.checkpoint(lambda c: run(c, steps % segment))(carry)
    final, flags, total = carry
    return total / steps, final, flags


# ------------------------------------------------------------------------------------- Lyapunov
class LyapunovEstimate(NamedTuple):
    """Largest Lyapunov exponent (1 / time units) with its standard error; lyapunov_time = 1 /
    exponent; rates (blocks,) the growth rate of each renormalisation block (after the discarded
    transient); flags the StepFlags of the run; renormalize_every (steps)."""

    exponent: float
    error: float
    lyapunov_time: float
    rates: np.ndarray
    flags: Any
    renormalize_every: int


def _tangent_blocks(state, tangent, scene, blocks, every):
    def f(x, v, s):
        new, u, info = integrate.step(integrate.State(x, v, s.nbrs, s.step, s.key), scene, autodiff="forward")
        return (new.positions, new.velocity), (new, u, info)

    def inner(carry, _):
        s, (dx, dv), flags = carry
        _, tangent, (new, u, info) = jax.jvp(lambda x, v: f(x, v, s), (s.positions, s.velocity), (dx, dv),
                                             has_aux=True)
        return (new, tangent, integrate._update_flags(flags, s, new, u, info)), None

    def block(carry, _):
        carry, _ = jax.lax.scan(inner, carry, None, length=every)
        s, (dx, dv), flags = carry
        norm = jnp.sqrt(jnp.sum(dx * dx) + jnp.sum((scene.dt * dv) ** 2))
        return (s, (dx / norm, dv / norm), flags), jnp.log(norm)

    (final, _, flags), logs = jax.lax.scan(block, (state, tangent, integrate.no_flags()), None, length=blocks)
    return final, logs, flags


_tangent_blocks_jit = jax.jit(_tangent_blocks, static_argnames=("blocks", "every"))


def lyapunov(scene: Scene, state: integrate.State, steps: int, *, renormalize_every: int = 10,
             transient: float = 0.2, seed: int = 0, tangent=None) -> LyapunovEstimate:
    """Largest Lyapunov exponent of the dynamics from `state`, by forward-mode tangent propagation.

    A random tangent (positions and the AB2 velocity memory, unit norm with velocities weighted by
    dt) is pushed through `steps` steps with jax.jvp (contact projection in its forward-mode
    form) in a lax.scan, renormalised every `renormalize_every` steps; the first `transient`
    fraction of the blocks (alignment with the leading direction) is discarded. Exponent = mean
    log growth per unit time, error from the blocks' autocorrelation (observables.mean_error).
    state should be in steady state (burned in). tangent: optional initial (dx, dv), each (N, 3),
    instead of the random one. Returns LyapunovEstimate.
    """
    blocks = int(steps) // int(renormalize_every)
    if blocks < 10:
        raise ValueError(f"steps={steps} gives {blocks} renormalisation blocks of {renormalize_every} steps; "
                         "at least 10 are needed")
    if not (0 <= transient < 0.9):
        raise ValueError(f"transient={transient} is not allowed: a fraction in [0, 0.9)")
    if tangent is None:
        k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
        dx = jax.random.normal(k1, state.positions.shape, state.positions.dtype)
        dv = jax.random.normal(k2, state.velocity.shape, state.velocity.dtype)
    else:
        dx, dv = (jnp.asarray(t, state.positions.dtype) for t in tangent)
    norm = jnp.sqrt(jnp.sum(dx * dx) + jnp.sum((scene.dt * dv) ** 2))
    _, logs, flags = _tangent_blocks_jit(state, (dx / norm, dv / norm), scene, blocks=blocks,
                                         every=int(renormalize_every))
    rates = np.asarray(logs)[int(transient * blocks):] / (int(renormalize_every) * float(scene.dt))
    est = observables.mean_error(rates)
    exponent = float(est.mean)
    return LyapunovEstimate(exponent, float(est.error), (1.0 / exponent) if exponent > 0 else math.inf, rates,
                            jax.tree_util.tree_map(np.asarray, flags), int(renormalize_every))


# ------------------------------------------------------------------------------------- estimators
@dataclasses.dataclass(frozen=True)
class Derivative:
    """An estimate of d<Pi>/d(wrt) with its standard error (units eps E0^2 per unit chi or phi);
    pressure: <Pi> at the point with its error; details: method, windows, replicas, cost, Lyapunov
    time, per-replica values."""

    value: float
    error: float
    pressure: float
    pressure_error: float
    details: dict


def _fail(name, value, allowed):
    raise ValueError(f"{name}={value!r} is not allowed: {allowed}")


def _check_args(n, phi, chi, wrt, method, observable, replicas):
    if wrt not in WRT:
        _fail("wrt", wrt, f"choose one of {WRT}")
    if method not in METHODS:
        _fail("method", method, f"choose one of {METHODS}")
    if observable not in PRESSURES:
        _fail("observable", observable, f"choose a pressure that dipjax analyze reports: {tuple(PRESSURES)}")
    assert observable in REGISTRY  # one list of names with analyze
    if isinstance(replicas, bool) or not isinstance(replicas, (int, np.integer)) or replicas < 2:
        _fail("replicas", replicas, "an error bar needs at least 2 replicas")
    if wrt == "chi" and (chi is None or not (0 < float(chi) < 1)):
        _fail("chi", chi, "the confinement 2a/Lz must lie in (0, 1) (Lz > one diameter)")
    if not (0 < float(phi) < packing.PHI_RCP):
        _fail("phi", phi, f"the volume fraction must lie in (0, {packing.PHI_RCP})")


@dataclasses.dataclass(frozen=True)
class BoxOf:
    """p -> box (3,) at fixed n: p = chi at volume fraction phi (walls), or p = phi (a cube) when phi
    is None. Equal by value, so jitted functions taking it as a static argument compile once."""

    n: int
    phi: float | None = None

    def __call__(self, p):
        return box_of(self.n, p) if self.phi is None else box_of(self.n, self.phi, p)


def _geometry(n, phi, chi, wrt):
    """(parameter value, box function p -> box, walls)."""
    if wrt == "chi":
        return float(chi), BoxOf(int(n), float(phi)), True
    return float(phi), BoxOf(int(n)), False


def _packable(n, box_np, walls):
    if float(n * SPHERE_VOLUME / np.prod(box_np)) > packing.max_phi(box_np, walls):
        raise ValueError(f"phi={n * SPHERE_VOLUME / np.prod(box_np):.4g} cannot be packed in the box "
                         f"{np.round(box_np, 3).tolist()} (walls={walls}): at most {packing.max_phi(box_np, walls):.4g}")


def _packings(n, box, walls, replicas, seed):
    box_np = np.asarray(box, float)
    _packable(n, box_np, walls)
    return [packing.random_packing(n, box_np, walls=walls, seed=seed + r) for r in range(replicas)]


def _batch(n, boxes, walls, scene_kwargs):
    from dipjax import sweep
    return sweep.batch_scene(n, np.asarray(boxes, float), walls=walls, **scene_kwargs)


def _run_batch(batch, positions, fn):
    """fn(state, scene) vmapped over the batch; reallocates the neighbour list on overflow."""
    from dipjax import sweep
    capacity = None
    while True:
        state, _, capacity = sweep.init_batch(batch, positions, capacity=capacity)
        out = fn(state, batch.scene)
        if not bool(np.any(np.asarray(out[-1].overflow))):
            return out
        capacity = capacity.grown()  # the overflowed list is fn's: grow both


def _fold(flags):
    """StepFlags with a leading axis folded into one."""
    return integrate.StepFlags(jnp.any(flags.overflow, 0), jnp.any(flags.contact_capped, 0),
                               jnp.max(flags.max_sweeps, 0), jnp.max(flags.first_nonfinite_step, 0))


def _merge(a, b):
    """Two StepFlags combined (either went wrong: it went wrong)."""
    return integrate.StepFlags(a.overflow | b.overflow, a.contact_capped | b.contact_capped,
                               jnp.maximum(a.max_sweeps, b.max_sweeps),
                               jnp.where(a.first_nonfinite_step >= 0, a.first_nonfinite_step, b.first_nonfinite_step))


@jax.jit
def _take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def pressure_derivative(n: int, phi: float, chi: float | None = None, *, wrt: str = "chi", method: str = "fd",
                        observable: str = "pressure", replicas: int = 8, steps: int = 3000, burn_in: int = 2000,
                        window: int | None = None, window_lyapunov: float = 1.0, starts: int = 4, delta: float | None = None,
                        lyapunov_steps: int = 400, seed: int = 0, sample_every: int = 10,
                        **scene_kwargs) -> Derivative:
    """d<Pi>/dchi (wrt="chi", walls, fixed N and phi: Lz = 2/chi, Lx = Ly = sqrt(V/Lz)) or d<Pi>/dphi
    (wrt="phi", periodic cube, fixed N) with a standard error.

    method="fd": `replicas` packings at the point, each carried (box-scaled) to p - delta, p, p + delta
    (delta default 0.2 p), run burn_in steps (default 2000: 10 time units at dt 0.005; <Pi> relaxes from a packing with
    tau_s = 2.4-6 at N = 200, phi = 0.1), then Pi averaged over `steps` steps (every
    sample_every); per-replica slope by central difference; mean and spread error over replicas.
    method="pathwise": `replicas` trajectories at p burn in, then `starts` window starts per replica
    spaced by steps // starts; at each, jax.grad of Pi averaged over `window` steps (default
    window_lyapunov Lyapunov times, measured with `lyapunov` over lyapunov_steps); mean and error over the
    replicas' means. A window longer than MAX_WINDOW_LYAPUNOV Lyapunov times (or a non-chaotic
    run) is refused: long backpropagation through chaos explodes. Windows shorter than the
    structural relaxation time are biased (module docstring): compare with "fd".
    observable: a pressure `dipjax analyze` reports (PRESSURES). scene_kwargs go to Scene.create
    (tol, dt, near_field, ...).
    """
    _check_args(n, phi, chi, wrt, method, observable, replicas)
    p0, box_fn, walls = _geometry(n, phi, chi, wrt)
    t0 = time.perf_counter()
    box0 = np.asarray(box_fn(p0))
    xs = _packings(n, box0, walls, replicas, seed)
    if method == "fd":
        return _fd(n, p0, box_fn, walls, xs, observable, steps, burn_in, delta, sample_every, scene_kwargs, t0, wrt)
    return _pathwise(n, p0, box_fn, walls, xs, observable, steps, burn_in, window, window_lyapunov, starts,
                     lyapunov_steps, scene_kwargs, t0, wrt, seed)


@functools.cache
def _ensemble_program(burn_in, samples, sample_every, observable):
    """jit(vmap(state, scene -> (Pi per block of sample_every steps (samples,), flags))) after burn_in
    steps; cached per configuration so repeated estimates compile once per shape."""
    def run(state, scene):
        state, burn_flags = integrate.rollout(state, scene, burn_in)

        def block(carry, _):
            s, flags = carry
            pi, s, f = window_pressure(s, scene, sample_every, observable)
            return (s, _merge(flags, f)), pi

        (state, flags), pis = jax.lax.scan(block, (state, burn_flags), None, length=samples)
        return pis, flags

    return jax.jit(jax.vmap(run))


def _ensemble_pressure(n, ps, box_fn, walls, xs, box0, observable, steps, burn_in, sample_every, scene_kwargs):
    """<Pi> per replica (R, len(ps)): each packing in xs (at box0) carried to every box_fn(p)
    (common random numbers), burn_in steps, then Pi averaged over `steps` steps."""
    boxes = [np.asarray(box_fn(p)) for p in ps]
    batch = _batch(n, [b for _ in xs for b in boxes], walls, scene_kwargs)
    positions = [np.asarray(rescale(jnp.asarray(x), jnp.asarray(box0), jnp.asarray(b), walls)) for x in xs
                 for b in boxes]
    samples = max(1, steps // sample_every)
    pis, flags = _run_batch(batch, positions, _ensemble_program(burn_in, samples, sample_every, observable))
    _check_flags(flags)
    return np.asarray(pis).reshape(len(xs), len(ps), samples).mean(axis=-1)


def _fd(n, p0, box_fn, walls, xs, observable, steps, burn_in, delta, sample_every, scene_kwargs, t0, wrt):
    delta = 0.2 * p0 if delta is None else float(delta)
    if not (0 < delta < p0):
        _fail("delta", delta, f"a step in (0, {p0:g})")
    ps = (p0 - delta, p0, p0 + delta)
    means = _ensemble_pressure(n, ps, box_fn, walls, xs, np.asarray(box_fn(p0)), observable, steps, burn_in,
                               sample_every, scene_kwargs)
    slopes = (means[:, 2] - means[:, 0]) / (2 * delta)
    r = len(xs)
    return Derivative(float(slopes.mean()), float(slopes.std(ddof=1) / math.sqrt(r)), float(means[:, 1].mean()),
                      float(means[:, 1].std(ddof=1) / math.sqrt(r)),
                      dict(method="fd", wrt=wrt, point=p0, delta=delta, replicas=r, burn_in=burn_in, steps=steps,
                           slopes=slopes.tolist(), pressures=means.tolist(), simulated_steps=3 * r * (burn_in + steps),
                           wall_seconds=time.perf_counter() - t0))


def mean_pressure(n: int, phi: float, chis, *, observable: str = "pressure", replicas: int = 4, steps: int = 3000,
                  burn_in: int = 2000, sample_every: int = 10, seed: int = 0, **scene_kwargs):
    """<Pi>(chi) on a grid of confinements at fixed N and phi (walls; Lz = 2/chi, Lx = Ly = sqrt(V/Lz)):
    `replicas` packings made at chis[0], carried to every chi in box-scaled coordinates (common
    random numbers), burn_in steps, Pi averaged over `steps`. Returns (means (len(chis),), standard
    errors over the replicas (len(chis),), per-replica means (replicas, len(chis)))."""
    chis = [float(c) for c in np.atleast_1d(chis)]
    for c in chis:
        _check_args(n, phi, c, "chi", "fd", observable, replicas)
    box_fn = BoxOf(int(n), float(phi))
    box0 = np.asarray(box_fn(chis[0]))
    xs = _packings(n, box0, True, replicas, seed)
    for c in chis:
        _packable(n, np.asarray(box_fn(c)), True)
    m = _ensemble_pressure(n, chis, box_fn, True, xs, box0, observable, steps, burn_in, sample_every, scene_kwargs)
    return m.mean(axis=0), m.std(axis=0, ddof=1) / math.sqrt(replicas), m


def _check_flags(flags):
    f = jax.tree_util.tree_map(np.asarray, flags)
    if np.any(f.contact_capped) or np.any(f.first_nonfinite_step >= 0):
        raise FloatingPointError(f"a run went wrong (contact capped: {bool(np.any(f.contact_capped))}, first "
                                 f"non-finite step: {int(np.max(f.first_nonfinite_step))}); reduce dt")


def pathwise_gradients(scene: Scene, starts: integrate.State, box_fn, p0: float, window: int,
                       observable: str = "pressure"):
    """jax.grad of the window-averaged Pi w.r.t. the parameter p at p0, for a batch of start states
    (leading axis B, at box box_fn(p0)), each restarted (Euler first step) in box-scaled
    coordinates at box_fn(p). Returns (gradients (B,), window means (B,), StepFlags batched)."""
    walls = scene.walls

    def one(p, start):
        box = box_fn(p)
        sc = scene.replace(box=box)
        x = rescale(start.positions, scene.box, box, walls)
        s = integrate.State(x, jnp.zeros_like(x), start.nbrs, jnp.zeros_like(start.step), start.key)
        mean, _, flags = window_pressure(s, sc, window, observable)
        return mean, flags

    grad = jax.value_and_grad(one, has_aux=True)
    (values, flags), grads = jax.vmap(grad, in_axes=(None, 0))(jnp.asarray(p0, scene.real_dtype), starts)
    return grads, values, flags


_pathwise_jit = jax.jit(pathwise_gradients, static_argnames=("box_fn", "window", "observable"))


def pathwise_curve(scene: Scene, starts: integrate.State, box_fn, p0: float, steps: int,
                   observable: str = "pressure"):
    """dPi_t/dp at every step t = 1..steps after each start, by forward mode (one jax.jvp pass
    serves every window: the window-W pathwise gradient is the mean of the first W values, equal
    to pathwise_gradients' reverse-mode result). starts and box_fn as for pathwise_gradients.
    Returns (dpi (B, steps), pi (B, steps), StepFlags batched)."""
    walls = scene.walls

    def one(start):
        def trajectory(p):
            box = box_fn(p)
            sc = scene.replace(box=box)
            x = rescale(start.positions, scene.box, box, walls)
            s = integrate.State(x, jnp.zeros_like(x), start.nbrs, jnp.zeros_like(start.step), start.key)

            def body(carry, _):
                s, flags = carry
                new, u, info = integrate.step(s, sc, autodiff="forward")
                pi = pressure_of(s.positions, u, new.nbrs.idx, sc, observable)
                return (new, integrate._update_flags(flags, s, new, u, info)), pi

            (_, flags), pis = jax.lax.scan(body, (s, integrate.no_flags()), None, length=steps)
            return pis, flags

        p = jnp.asarray(p0, scene.real_dtype)
        pis, dpis, flags = jax.jvp(trajectory, (p,), (jnp.ones_like(p),), has_aux=True)
        return dpis, pis, flags

    return jax.vmap(one)(starts)


_curve_jit = jax.jit(pathwise_curve, static_argnames=("box_fn", "steps", "observable"))


@functools.cache
def _starts_program(burn_in, starts, spacing):
    """jit(vmap(state, scene -> (`starts` states every `spacing` steps after burn_in, the burned-in
    state, flags))), cached per configuration."""
    def run(state, scene_b):
        state, flags = integrate.rollout(state, scene_b, burn_in)

        def seg(s, _):
            s, f = integrate.rollout(s, scene_b, spacing)
            return s, (s, f)

        _, (states, fl) = jax.lax.scan(seg, state, None, length=starts)
        return states, state, _merge(flags, _fold(fl))

    return jax.jit(jax.vmap(run))


def _steady_starts(n, box0, walls, xs, burn_in, starts, spacing, scene_kwargs):
    batch = _batch(n, [box0] * len(xs), walls, scene_kwargs)
    states, burned, flags = _run_batch(batch, xs, _starts_program(burn_in, starts, spacing))
    _check_flags(flags)
    flat = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), states)
    return batch.members[0], flat, burned


def steady_starts(n: int, phi: float, chi: float | None = None, *, replicas: int = 4, starts: int = 4,
                  burn_in: int = 2000, spacing: int = 200, seed: int = 0, **scene_kwargs):
    """Window starts for the pathwise estimator: `replicas` packings (seeds seed, seed+1, ...) at
    the point (walls with chi; a periodic cube without) run burn_in steps, then `starts` states
    every `spacing` steps. Returns (scene, starts batched with leading axis replicas * starts,
    replica-major)."""
    wrt = "phi" if chi is None else "chi"
    _check_args(n, phi, chi, wrt, "pathwise", "pressure", replicas)
    p0, box_fn, walls = _geometry(n, phi, chi, wrt)
    box0 = np.asarray(box_fn(p0))
    scene, flat, _ = _steady_starts(n, box0, walls, _packings(n, box0, walls, replicas, seed), burn_in, starts,
                                    spacing, scene_kwargs)
    return scene, flat


def _pathwise(n, p0, box_fn, walls, xs, observable, steps, burn_in, window, window_lyapunov, starts,
              lyapunov_steps, scene_kwargs, t0, wrt, seed):
    box0 = np.asarray(box_fn(p0))
    spacing = max(1, steps // starts)
    scene, flat, burned = _steady_starts(n, box0, walls, xs, burn_in, starts, spacing, scene_kwargs)
    lyap = lyapunov(scene, _take(burned, 0), lyapunov_steps, seed=seed)
    if not (lyap.exponent > 2 * lyap.error):
        raise ValueError(f"the Lyapunov exponent {lyap.exponent:.3g} +- {lyap.error:.2g} is not resolved from "
                         "zero here: raise lyapunov_steps (the pathwise window is chosen from it)")
    t_l = lyap.lyapunov_time
    if window is None:
        window = max(1, int(round(float(window_lyapunov) * t_l / float(scene.dt))))
    window_tl = window * float(scene.dt) / t_l
    if window_tl > MAX_WINDOW_LYAPUNOV:
        raise ValueError(f"window={window} steps is {window_tl:.2g} Lyapunov times (T_L = {t_l:.3g}); the pathwise "
                         f"gradient explodes beyond {MAX_WINDOW_LYAPUNOV:g}: use window <= "
                         f"{int(MAX_WINDOW_LYAPUNOV * t_l / float(scene.dt))}")
    grads, values, gflags = _pathwise_jit(scene, flat, box_fn, p0, int(window), observable)
    _check_flags(gflags)
    r = len(xs)
    g = np.asarray(grads).reshape(r, starts)
    v = np.asarray(values).reshape(r, starts)
    per_replica = g.mean(axis=1)
    return Derivative(float(per_replica.mean()), float(per_replica.std(ddof=1) / math.sqrt(r)), float(v.mean()),
                      float(v.mean(axis=1).std(ddof=1) / math.sqrt(r)),
                      dict(method="pathwise", wrt=wrt, point=p0, window=int(window), window_lyapunov_times=window_tl,
                           lyapunov_exponent=lyap.exponent, lyapunov_error=lyap.error, lyapunov_time=t_l,
                           replicas=r, starts=starts, burn_in=burn_in, gradients=g.tolist(),
                           gradient_std=float(g.std(ddof=1)),
                           simulated_steps=r * (burn_in + starts * spacing) + lyapunov_steps,
                           gradient_steps=r * starts * int(window), wall_seconds=time.perf_counter() - t0))


# ------------------------------------------------------------------------------------- optax
@dataclasses.dataclass(frozen=True)
class Confinement:
    """The confinement chi at which <Pi> = target: chi with its standard error (from the pressure's
    error over the slope), converged (the residual fell within the noise), history (per iteration:
    chi, Pi, Pi error, slope, slope error)."""

    chi: float
    error: float
    converged: bool
    history: list


#: Times solve_confinement doubles lyapunov_steps when an iteration's exponent is not resolved from zero.
LYAPUNOV_RETRIES = 2


def _pathwise_with_resolved_lyapunov(n, phi, chi, replicas, seed, observable, history, kwargs):
    """One iteration's pathwise estimate; where the Lyapunov exponent is not resolved from zero (a
    noisy measurement over lyapunov_steps), it is measured again over twice the steps, up to
    LYAPUNOV_RETRIES times; then the one-line error names the iterations done so far."""
    kwargs = dict(kwargs)
    for attempt in range(LYAPUNOV_RETRIES + 1):
        try:
            return pressure_derivative(n, phi, chi, method="pathwise", replicas=replicas, seed=seed,
                                       observable=observable, **kwargs)
        except ValueError as exc:
            if "not resolved from zero" not in str(exc) or attempt == LYAPUNOV_RETRIES:
                done = "; ".join(f"chi {h['chi']:.4g}: {h['pressure']:.3g} +- {h['pressure_error']:.2g}" for h in history)
                raise ValueError(f"{exc} (after {len(history)} iterations{': ' + done if done else ''})") from None
            kwargs["lyapunov_steps"] = 2 * kwargs.get("lyapunov_steps", 400)


def solve_confinement(n: int, phi: float, target: float = 0.0, *, chi0: float, optimizer=None,
                      bracket=(0.05, 0.5), max_iter: int = 20, patience: int = 2, noise_sigmas: float = 2.0,
                      replicas: int = 4, bracket_steps: int = 1000, burn_in: int = 2000, seed: int = 0,
                      observable: str = "pressure", **pathwise_kwargs) -> Confinement:
    """Stochastic root search for <Pi>(chi) = target at fixed N and phi (walls) with an optax optimiser
    on the loss (Pi - target)^2, whose gradient 2 (Pi - target) dPi/dchi comes from the pathwise
    estimator (pressure_derivative(method="pathwise"), fresh seeds each iteration).

    First the bracket is checked: <Pi> - target at its two ends (mean_pressure, common random
    numbers, after burn_in steps) must differ in sign beyond noise_sigmas standard errors, else one
    ValueError line. (A short burn-in can show a transient sign change: at N = 200, phi = 0.1 the
    packing carried to chi = 0.05 has <Pi> < 0 for ~3.5 time units, while its steady <Pi> > 0.)
    Stops when |Pi - target| <= noise_sigmas x its error for `patience` iterations in a row (the
    residual is noise), or after max_iter (converged False). optimizer default optax.adam(0.01);
    chi is kept inside the bracket. observable: the pressure to bring to target (PRESSURES; e.g.
    "pressure_in_slab", without the pairs across the walls).
    """
    import optax

    _check_args(n, phi, float(chi0), "chi", "pathwise", observable, replicas)

    lo, hi = (float(b) for b in bracket)
    if not (0 < lo < float(chi0) < hi < 1):
        _fail("chi0", chi0, f"the start must lie inside the bracket ({lo:g}, {hi:g}) within (0, 1)")
    ends, errs, _ = mean_pressure(n, phi, [lo, hi], observable=observable, replicas=replicas, steps=bracket_steps,
                                  burn_in=burn_in, seed=seed,
                                  **{k: v for k, v in pathwise_kwargs.items() if k in ("tol", "dt")})
    res = ends - target
    if not (res[0] * res[1] < 0 and min(abs(res[0]) / errs[0], abs(res[1]) / errs[1]) > noise_sigmas):
        raise ValueError(f"no sign change of <{observable}> - target in chi in [{lo:g}, {hi:g}]: {ends[0]:.3g} +- "
                         f"{errs[0]:.2g} and {ends[1]:.3g} +- {errs[1]:.2g} against target {target:g}")
    opt = optimizer or optax.adam(0.01)
    chi = jnp.asarray(float(chi0))
    opt_state = opt.init(chi)
    history, calm = [], 0
    for it in range(int(max_iter)):
        est = _pathwise_with_resolved_lyapunov(n, phi, float(chi), replicas, seed + 1000 * (it + 1), observable,
                                               history, pathwise_kwargs)
        resid = est.pressure - target
        history.append(dict(chi=float(chi), pressure=est.pressure, pressure_error=est.pressure_error,
                            slope=est.value, slope_error=est.error))
        calm = calm + 1 if abs(resid) <= noise_sigmas * est.pressure_error else 0
        if calm >= patience:
            err = est.pressure_error / abs(est.value) if est.value else math.inf
            return Confinement(float(chi), err, True, history)
        grad = jnp.asarray(2.0 * resid * est.value)
        updates, opt_state = opt.update(grad, opt_state, chi)
        chi = jnp.clip(optax.apply_updates(chi, updates), lo, hi)
    last = history[-1]
    return Confinement(float(chi), last["pressure_error"] / abs(last["slope"]) if last["slope"] else math.inf,
                       False, history)
