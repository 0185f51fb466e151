"""Reverse-mode gradients against central finite differences (float64).

Every map here is smooth except at contact events (a pair starting or stopping to touch, a sphere
reaching a wall), where it is piecewise smooth. The configurations have their contacts in place
from the first step (overlapping pairs that attract along the field, spheres inside the wall
layer), so the finite-difference steps below move nothing across an event; each test says why its
step size keeps truncation (O(h^2)) and round-off (eps / h) errors below the 1e-6 tolerance.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dipjax import Scene, ewald, gradients, integrate, neighbors, observables, sweep
from dipjax.scene import SPHERE_VOLUME

BOX = (12.0, 12.0, 11.0)
STEPS = 20


def _contact_configuration(lz):
    """20 spheres: nine field-aligned pairs overlapping by 0.01 on a 4-spaced x-y grid (they attract,
    so they stay in contact and are projected every step) and two spheres 0.02 inside the walls'
    reach (z = 0.98 and Lz - 0.98: clipped on the first step when there are walls)."""
    rng = np.random.default_rng(0)
    x = []
    for gx in (2.0, 6.0, 10.0):
        for gy in (2.0, 6.0, 10.0):
            cx, cy = gx + rng.normal(scale=0.02), gy + rng.normal(scale=0.02)
            x += [[cx, cy, lz / 2 - 0.995], [cx + rng.normal(scale=0.02), cy, lz / 2 + 0.995]]
    x += [[4.0, 4.0, 0.98], [8.0, 8.0, lz - 0.98]]
    return np.asarray(x)


def _field(theta):
    return jnp.stack([jnp.sin(theta), jnp.zeros_like(theta), jnp.cos(theta)])


# the periodic case runs under -m slow (CI time): the walled one exercises the same rollout plus walls
@pytest.mark.parametrize("walls", [pytest.param(False, marks=pytest.mark.slow), True])
def test_rollout_gradient_matches_finite_differences(walls):
    """d/d(Lz, positions, field angle) of sum(w * x_final) after 20 AB2 steps with contact.

    Box-scaled: x0 = box * s0, so changing Lz stretches the configuration with the box (walls
    included); the neighbour list's candidate pairs stay fixed under an infinitesimal change.
    FD steps h = 1e-6 (lengths ~10, angle ~0.1): truncation ~h^2 |f'''| ~ 1e-12 relative, round-off
    ~1e-16 |f| / h ~ 1e-10 relative, both far below 1e-6.
    """
    scene = Scene.create(20, BOX, walls=walls, tol=1e-3, dt=0.02)  # FD checks the computed map: any tol
    x0 = _contact_configuration(BOX[2])
    state = integrate.init_state(scene, x0)
    s0 = jnp.asarray(x0) / scene.box
    w = jnp.asarray(np.random.default_rng(1).normal(size=x0.shape))

    def final(lz, shift, theta):
        box = scene.box.at[2].set(lz)
        sc = scene.replace(box=box, field=_field(theta))
        start = integrate.State(s0 * box + shift, state.velocity, state.nbrs, state.step, state.key)
        out, flags = integrate.rollout(start, sc, STEPS)
        return jnp.sum(w * out.positions), flags

    args = (jnp.asarray(BOX[2]), jnp.zeros_like(s0), jnp.asarray(0.1))
    (value, flags), grads = jax.jit(jax.value_and_grad(final, argnums=(0, 1, 2), has_aux=True))(*args)
    assert bool(flags.ok) and int(flags.max_sweeps) >= 2  # contacts were projected, none capped
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)
    f = jax.jit(lambda *a: final(*a)[0])
    h = 1e-6
    direction = jnp.asarray(np.random.default_rng(2).normal(size=x0.shape))
    fd_lz = (f(args[0] + h, *args[1:]) - f(args[0] - h, *args[1:])) / (2 * h)
    fd_x = (f(args[0], h * direction, args[2]) - f(args[0], -h * direction, args[2])) / (2 * h)
    fd_theta = (f(*args[:2], args[2] + h) - f(*args[:2], args[2] - h)) / (2 * h)
    assert float(grads[0]) == pytest.approx(float(fd_lz), rel=1e-6)
    assert float(jnp.sum(grads[1] * direction)) == pytest.approx(float(fd_x), rel=1e-6)
    assert float(grads[2]) == pytest.approx(float(fd_theta), rel=1e-6)
    assert abs(float(grads[0])) > 1e-3 and abs(float(grads[2])) > 1e-3  # non-trivial derivatives


def test_ewald_sum_gradient_under_affine_box_change():
    """d/de of sum(w * u) for box -> box (1 + e d), positions scaled with it (fractional coordinates
    fixed): the SPME sum with order-6 splines is smooth; the real-space cutoff is fixed and no pair
    sits within 1e-5 of it. h = 1e-6: errors ~1e-10 relative, as above."""
    scene = Scene.create(20, BOX, tol=1e-6)
    x0 = jnp.asarray(_contact_configuration(BOX[2]))
    s0 = x0 / scene.box
    idx = neighbors.neighbor_fn(scene).allocate(jnp.mod(x0, scene.box)).idx
    w = jnp.asarray(np.random.default_rng(3).normal(size=x0.shape))
    d = jnp.asarray([0.3, -0.5, 1.0])
    c_s, c_t = scene.kernel_coefficients

    def f(e):
        box = scene.box * (1.0 + e * d)
        u = ewald.ewald_sum(s0 * box, idx, box, scene.xi, scene.field, scene.r_cut, scene.grid, scene.order, c_s, c_t)
        return jnp.sum(w * u)

    R, valid = neighbors.pair_displacements(x0, idx, scene.box)
    r = np.asarray(jnp.sqrt(jnp.sum(R * R, -1)))[np.asarray(valid)]
    assert np.min(np.abs(r - scene.r_cut)) > 1e-5
    g = float(jax.grad(f)(0.0))
    h = 1e-6
    fd = float((f(h) - f(-h)) / (2 * h))
    assert g == pytest.approx(fd, rel=1e-6) and abs(g) > 1e-3


def test_stresslet_pressure_gradient():
    """Pi = -tr(Sigma^ICEP + Sigma^H) / 3 from the stresslet observables: d/d(positions, box scale,
    field angle) against FD with h = 1e-6 (a smooth pair sum; the cutoff 5.0 is fixed and no pair
    sits within 1e-5 of it). Errors ~1e-10 relative."""
    x0 = jnp.asarray(_contact_configuration(BOX[2]))
    box0 = jnp.asarray(BOX)
    s0 = x0 / box0
    direction = jnp.asarray(np.random.default_rng(4).normal(size=x0.shape))
    cutoff = 5.0

    def pressure(e, shift, theta):
        box = box0 * (1.0 + e * jnp.asarray([0.2, 0.2, 1.0]))
        s = observables.stresslets(s0 * box + shift, box, _field(theta), cutoff)
        sigma = observables.particle_stress(s.icep + s.h, box[0] * box[1] * box[2])
        return observables.particle_pressure(sigma)

    args = (jnp.asarray(0.0), jnp.zeros_like(x0), jnp.asarray(0.3))
    g = jax.grad(pressure, argnums=(0, 1, 2))(*args)
    h = 1e-6
    fd_e = (pressure(h, *args[1:]) - pressure(-h, *args[1:])) / (2 * h)
    fd_x = (pressure(args[0], h * direction, args[2]) - pressure(args[0], -h * direction, args[2])) / (2 * h)
    fd_t = (pressure(*args[:2], args[2] + h) - pressure(*args[:2], args[2] - h)) / (2 * h)
    assert float(g[0]) == pytest.approx(float(fd_e), rel=1e-6)
    assert float(jnp.sum(g[1] * direction)) == pytest.approx(float(fd_x), rel=1e-6)
    assert float(g[2]) == pytest.approx(float(fd_t), rel=1e-6)


# ------------------------------------------------------------------------------ dipjax.gradients
def _dilute_state(walls=False, steps=0):
    scene = Scene.create(20, BOX, walls=walls, tol=1e-3, dt=0.02)
    state = integrate.init_state(scene, _contact_configuration(BOX[2]))
    if steps:
        state, _ = jax.jit(lambda s: integrate.rollout(s, scene, steps))(state)
    return scene, state


def test_lyapunov_tangent_matches_twin_trajectory():
    """The tangent's total log growth over 100 steps equals that of a twin trajectory started
    1e-7 away along the same direction (linear regime: relative error ~1e-7, over a growth of
    order 1, so agreement to 1e-4 in the log); a uniform translation is a symmetry of the periodic
    dynamics, so its growth is zero (up to the mesh's breaking of that symmetry)."""
    scene, state = _dilute_state(steps=20)
    rng = np.random.default_rng(5)
    dx = jnp.asarray(rng.normal(size=state.positions.shape))
    dx = dx / jnp.linalg.norm(dx)
    est = gradients.lyapunov(scene, state, 100, renormalize_every=10, transient=0.0, tangent=(dx, 0 * dx))
    total = float(np.sum(est.rates)) * 10 * float(scene.dt)
    eps = 1e-7
    run = jax.jit(lambda s: integrate.rollout(s, scene, 100, autodiff="forward"))
    a, _ = run(state)
    b, _ = run(integrate.State(state.positions + eps * dx, state.velocity, state.nbrs, state.step, state.key))
    d = jnp.sqrt(jnp.sum((b.positions - a.positions) ** 2) + jnp.sum((scene.dt * (b.velocity - a.velocity)) ** 2))
    assert total == pytest.approx(float(jnp.log(d / eps)), abs=1e-4)
    assert abs(total) > 1e-2  # the tangent did change size
    shift = jnp.ones_like(dx) / jnp.sqrt(dx.size)
    still = gradients.lyapunov(scene, state, 100, renormalize_every=10, transient=0.0, tangent=(shift, 0 * shift))
    # SPME's mesh breaks translation invariance at the level of its error: measured ~1.5e-9 per unit
    # time, 1e8 below the exponents of the chaotic dynamics (~0.1)
    assert np.max(np.abs(still.rates)) < 1e-6


def _pressure_of_checks(names, needs):
    """pressure_of(name) equals analyze's reported value (the registry's NumPy series of the frame
    quantities) and, where an independent sum exists, the per-sphere stresslets summed (other
    code: per-sphere sums against analyze's unordered pair sums); d/d positions matches central
    differences (h = 1e-6; smooth pair sums, no pair within 1e-5 of a cutoff: FD error ~h^2)."""
    from dipjax import analysis, observables
    scene, state = _dilute_state(walls=True, steps=10)
    x, idx, u = state.positions, state.nbrs.idx, state.velocity
    q = {k: np.asarray(v) for k, v in analysis.frame_quantities(scene, frozenset(needs), x, u, idx).items()}
    direction = jnp.asarray(np.random.default_rng(2).normal(size=x.shape))
    h = 1e-6
    for name, smooth in names:
        f = lambda y: gradients.pressure_of(y, u, idx, scene, name)  # noqa: E731
        assert float(f(x)) == pytest.approx(float(analysis.REGISTRY[name].series(q)), rel=1e-12, abs=1e-18), name
        if name == "pressure":
            s = observables.stresslets(x, scene.box, scene.field, jnp.min(scene.box) / 2)
            sigma = observables.particle_stress(s.icep + s.h, scene.volume)
            assert float(f(x)) == pytest.approx(float(observables.particle_pressure(sigma)), rel=1e-12), name
        if name == "pressure_in_slab":  # the pairs in the slab to min(Lx, Ly)/2 and the tail beyond
            cut = jnp.minimum(scene.box[0], scene.box[1]) / 2
            s = observables.stresslets(x, observables.slab_box(scene.box), scene.field, cut)
            t = observables.slab_tail_sums(x, scene.box, scene.field, cut)
            sigma = observables.particle_stress(s.icep + s.h, scene.volume) + (t.icep + t.h) / scene.volume
            assert float(f(x)) == pytest.approx(float(observables.particle_pressure(sigma)), rel=1e-12), name
        if smooth:
            g = float(jnp.sum(jax.grad(f)(x) * direction))
            assert g == pytest.approx(float((f(x + h * direction) - f(x - h * direction)) / (2 * h)), rel=1e-6), name
            assert abs(g) > 1e-8


def test_pressures_are_analyzes_and_differentiable():
    _pressure_of_checks((("pressure", False), ("pressure_in_slab", True), ("pressure_wall", False)),
                        {"stress", "stress_slab", "wall"})


@pytest.mark.slow  # ~30 s on 2 cores (stress_exact compiled for analyze, pressure_of and its gradient)
def test_exact_pressure_is_analyzes_and_differentiable():
    _pressure_of_checks((("pressure_exact", True),), {"stress_exact"})


@pytest.mark.slow  # ~110 s on 2 cores; the rollout gradients above check the same machinery against FD
def test_pathwise_window_gradient_matches_finite_differences():
    """The pathwise estimator's core (value_and_grad of the window-averaged Pi w.r.t. chi, starts
    carried to the box box_of(chi) in box-scaled coordinates, vmapped) against central differences
    of the same window means; h = 1e-6 on chi = 0.18 (Lz ~ 11): errors ~1e-9 relative."""
    n, phi = 20, 20 * SPHERE_VOLUME / (BOX[0] * BOX[1] * BOX[2])
    box_fn = lambda c: gradients.box_of(n, phi, c)  # noqa: E731
    chi = 2.0 / BOX[2]
    np.testing.assert_allclose(np.asarray(box_fn(chi)), sweep.member_box(n, phi, chi), rtol=1e-12)
    scene, state = _dilute_state(walls=True, steps=10)
    starts = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), state)
    starts = integrate.State(starts.positions.at[1].add(0.01), starts.velocity, starts.nbrs, starts.step, starts.key)
    scene = scene.replace(box=box_fn(chi))
    grads, values, flags = gradients.pathwise_gradients(scene, starts, box_fn, chi, 15)
    assert bool(jnp.all(flags.ok))
    h = 1e-6
    plus = gradients.pathwise_gradients(scene, starts, box_fn, chi + h, 15)[1]
    minus = gradients.pathwise_gradients(scene, starts, box_fn, chi - h, 15)[1]
    np.testing.assert_allclose(np.asarray(grads), np.asarray((plus - minus) / (2 * h)), rtol=1e-6)
    assert float(jnp.min(jnp.abs(grads))) > 1e-6
    # forward mode gives every window in one pass; its 15-step mean is the same derivative
    dpi, pi, _ = gradients.pathwise_curve(scene, starts, box_fn, chi, 15)
    np.testing.assert_allclose(np.asarray(dpi.mean(axis=1)), np.asarray(grads), rtol=1e-10)  # round-off only
    np.testing.assert_allclose(np.asarray(pi.mean(axis=1)), np.asarray(values), rtol=1e-12)


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(wrt="lz"), "wrt='lz' is not allowed"), (dict(method="adjoint"), "method='adjoint'"),
    (dict(observable="entropy"), "observable='entropy'"), (dict(replicas=1), "replicas=1"),
    (dict(chi=1.5), "chi=1.5"), (dict(phi=0.7), "phi=0.7"),
])
def test_pressure_derivative_bad_input(kwargs, fragment):
    args = dict(n=20, phi=0.1, chi=0.1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(")):
        gradients.pressure_derivative(**args)


def test_unpackable_volume_fraction_is_one_line():
    with pytest.raises(ValueError, match="cannot be packed"):
        gradients.pressure_derivative(200, 0.6, 0.9)


def test_solve_confinement_bad_start():
    with pytest.raises(ValueError, match="chi0=0.9 is not allowed"):
        gradients.solve_confinement(20, 0.05, chi0=0.9, bracket=(0.1, 0.3))


@pytest.mark.parametrize("observable", ["pressure", "pressure_in_slab"])
def test_solve_confinement_without_sign_change_is_one_line(observable):
    # |<Pi>| ~ 1e-3 here: a target of 10 cannot be crossed in any bracket
    with pytest.raises(ValueError, match=f"no sign change of <{observable}> - target in chi in"):
        gradients.solve_confinement(20, 0.05, 10.0, chi0=0.15, bracket=(0.12, 0.18), replicas=2, bracket_steps=20,
                                    burn_in=10, tol=1e-2, observable=observable)


def test_solve_confinement_remeasures_an_unresolved_lyapunov_exponent(monkeypatch):
    """An iteration whose Lyapunov exponent is not resolved from zero is measured again over twice the
    steps (the search goes on); when it never is, the one-line error names the iterations done."""
    calls = []

    def estimate(n, phi, chi, *, lyapunov_steps=400, **kwargs):
        calls.append(lyapunov_steps)
        if lyapunov_steps < 1600 or len(calls) > 4:
            raise ValueError("the Lyapunov exponent 0.02 +- 0.02 is not resolved from zero here: raise lyapunov_steps")
        return gradients.Derivative(-1e-2, 1e-3, 1e-3 * (1 - 100 * (chi - 0.15)), 1e-4, {})

    monkeypatch.setattr(gradients, "mean_pressure", lambda *a, **k: (np.array([1e-3, -1e-3]), np.array([1e-4] * 2), None))
    monkeypatch.setattr(gradients, "pressure_derivative", estimate)
    with pytest.raises(ValueError, match=r"not resolved from zero .*\(after 1 iterations: chi 0.15: 0.001") as info:
        gradients.solve_confinement(20, 0.1, chi0=0.15, bracket=(0.1, 0.2), lyapunov_steps=400, max_iter=5)
    assert calls == [400, 800, 1600, 400, 800, 1600] and "\n" not in str(info.value)


@pytest.mark.parametrize("phi, bracket, fragment", [
    (0.6, (0.4, 0.6), "cannot be packed"),  # at chi = 0.4 (Lz = 5) 20 spheres at phi = 0.6 do not fit
    (0.1, (0.1, 0.2), "too small for the neighbour list"),  # Lx = Ly = 6.5 < 9 at chi = 0.1, N = 20
])
def test_solve_confinement_impossible_bracket_is_one_line(phi, bracket, fragment):
    with pytest.raises(ValueError, match=fragment) as info:
        gradients.solve_confinement(20, phi, chi0=sum(bracket) / 2, bracket=bracket)
    assert "\n" not in str(info.value)


def test_box_of_is_a_value_for_jit():
    # equal by value: jitted functions taking it as a static argument compile once per (n, phi)
    assert gradients.BoxOf(200, 0.1) == gradients.BoxOf(200, 0.1)
    assert hash(gradients.BoxOf(200, 0.1)) == hash(gradients.BoxOf(200, 0.1))
    np.testing.assert_allclose(np.asarray(gradients.BoxOf(200, 0.1)(0.2)), sweep.member_box(200, 0.1, 0.2), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(gradients.BoxOf(200)(0.2)), sweep.member_box(200, 0.2), rtol=1e-12)
