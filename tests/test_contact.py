"""Contact projection: convergence flags, empty lists, and its derivatives in both autodiff modes."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dipjax import Scene, contact, neighbors

L = 7.0


def _cluster(walls=False, seed=0):
    """20 touching and nearly touching spheres in a 7^3 box (phi = 0.24), squeezed by 3% towards the
    centre: overlaps up to ~0.06 in chains, so the projection takes several sweeps (dynamics
    leaves ~1e-3 per step). Contact-only scene (no far field)."""
    scene = Scene.create(20, (L, L, L), dep=False, icep=False, walls=walls)
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.uniform(1.0, L - 1.0, size=(20, 3)))
    nf = neighbors.neighbor_fn(scene)
    for _ in range(3):  # separate the random start on the full list (it moves spheres far)
        x = contact.project(x, nf.allocate(jnp.mod(x, scene.box)).idx, scene, with_displacements=True)[0]
    centre = jnp.asarray([L / 2, L / 2, L / 2 if walls else 0.0])
    x = centre + 0.97 * (x - centre)  # with walls, z also squeezed towards the mid-plane
    if walls:
        x = x.at[:, 2].set(jnp.clip(1.06 * (x[:, 2] - L / 2), -(L / 2 - 0.95), L / 2 - 0.95) + L / 2)
    idx = nf.allocate(jnp.mod(x, scene.box)).idx
    return scene, x, idx


@pytest.mark.parametrize("walls", [False, True])
def test_projection_converges_and_says_so(walls):
    scene, x, idx = _cluster(walls)
    assert float(contact.max_overlap(x, idx, scene)) > 0.01
    y, info = contact.project(x, idx, scene)
    assert bool(info.converged) and 2 < int(info.sweeps) < 256
    assert float(contact.max_overlap(y, idx, scene)) < 1e-9  # tolerance 1e-10 per sweep input


def test_sweep_cap_is_reported():
    scene, x, idx = _cluster()
    y, info = contact.project(x, idx, scene, max_sweeps=1)
    assert int(info.sweeps) == 1 and not bool(info.converged)
    assert float(contact.max_overlap(y, idx, scene)) > 1e-6  # one sweep cannot resolve the chains


def test_empty_neighbour_list():
    # a dilute scene can allocate zero slots per sphere: nothing to project but the walls
    scene = Scene.create(3, (12.0, 12.0, 6.0), dep=False, icep=False, walls=True)
    x = jnp.asarray([[1.0, 1.0, 0.5], [5.0, 5.0, 3.0], [9.0, 9.0, 5.8]])
    idx = jnp.zeros((3, 0), jnp.int32)
    y, info = contact.project(x, idx, scene)
    np.testing.assert_array_equal(np.asarray(y[:, 2]), [1.0, 3.0, 5.0])
    assert bool(info.converged) and float(contact.max_overlap(y, idx, scene)) == 0.0
    _, disp, _ = contact.project(x, idx, scene, with_displacements=True)
    assert disp.shape == (3, 0, 3)


def test_bad_autodiff_mode():
    scene, x, idx = _cluster()
    with pytest.raises(ValueError, match="autodiff='backward' is not allowed"):
        contact.project(x, idx, scene, autodiff="backward")


@pytest.mark.parametrize("walls", [False, True])
def test_reverse_and_forward_modes_agree_with_finite_differences(walls):
    """u . J v three ways: reverse mode (custom VJP), forward mode (jvp of the while_loop), central
    differences. The map is piecewise smooth; the step h = 1e-6 keeps the same sweep count and
    active pairs on both sides (checked), so FD error is O(h^2) + round-off 1e-16/h ~ 1e-10."""
    scene, x, idx = _cluster(walls, seed=1)
    rng = np.random.default_rng(2)
    v, u = jnp.asarray(rng.normal(size=x.shape)), jnp.asarray(rng.normal(size=x.shape))
    dbox = jnp.asarray([0.3, -0.2, 0.5])

    def scalar(x, box, mode):
        return jnp.sum(u * contact.project(x, idx, scene.replace(box=box), autodiff=mode)[0])

    rev = jax.grad(scalar, argnums=(0, 1))(x, scene.box, "reverse")
    rev_dir = float(jnp.sum(rev[0] * v) + jnp.sum(rev[1] * dbox))
    fwd_val, fwd_dir = jax.jvp(lambda a, b: scalar(a, b, "forward"), (x, scene.box), (v, dbox))
    assert float(fwd_val) == pytest.approx(float(scalar(x, scene.box, "reverse")), rel=1e-15)
    h = 1e-6
    plus, minus = x + h * v, x - h * v
    sweeps = [int(contact.project(p, idx, scene.replace(box=scene.box + s * h * dbox))[1].sweeps)
              for p, s in ((plus, 1), (minus, -1))]
    assert sweeps[0] == sweeps[1]
    fd = (scalar(plus, scene.box + h * dbox, "reverse") - scalar(minus, scene.box - h * dbox, "reverse")) / (2 * h)
    assert rev_dir == pytest.approx(float(fwd_dir), rel=1e-12)  # same algorithm, two AD modes
    assert rev_dir == pytest.approx(float(fd), rel=1e-6)


def test_gradients_finite_with_padding_and_distant_pairs():
    # a pair exactly at contact, a padded list and far-apart spheres: no sqrt(0) NaN anywhere
    scene = Scene.create(3, (12.0, 12.0, 12.0), dep=False, icep=False)
    x = jnp.asarray([[3.0, 3.0, 3.0], [5.0, 3.0, 3.0], [9.0, 9.0, 9.0]])
    idx = jnp.asarray([[1, 3, 3], [0, 3, 3], [3, 3, 3]])  # 3 = N marks empty slots
    for wd in (False, True):
        g = jax.grad(lambda p, wd=wd: jnp.sum(contact.project(p, idx, scene, with_displacements=wd)[1 if wd else 0] ** 2))(x)
        assert bool(jnp.all(jnp.isfinite(g)))


def test_displacement_output_is_reverse_differentiable():
    """The contact displacements (for the contact stresslet) differentiate through the custom VJP
    too: d/dx of sum(disp * w) against central differences (same sweeps on both sides)."""
    scene, x, idx = _cluster(seed=3)
    rng = np.random.default_rng(4)
    w = jnp.asarray(rng.normal(size=idx.shape + (3,)))
    v = jnp.asarray(rng.normal(size=x.shape))

    def f(p):
        return jnp.sum(w * contact.project(p, idx, scene, with_displacements=True)[1])

    g = float(jnp.sum(jax.grad(f)(x) * v))
    h = 1e-6
    fd = float((f(x + h * v) - f(x - h * v)) / (2 * h))
    assert g == pytest.approx(fd, rel=1e-6)  # FD error ~1e-10 relative, as above


def _dense_case(n, phi, seed):
    """A random packing at volume fraction phi (contact-only scene), every centre displaced by a normal
    deviate of 0.01 (a few times one step's move): overlaps up to ~0.03 in a jammed network."""
    from dipjax import packing

    side = (n * 4.0 / 3.0 * np.pi / phi) ** (1.0 / 3.0)
    scene = Scene.create(n, (side, side, side), dep=False, icep=False)
    x = packing.random_packing(n, np.asarray(scene.box), seed=seed)
    x0 = x + 0.01 * np.random.default_rng(0).normal(size=x.shape)
    idx = neighbors.neighbor_fn(scene).allocate(jnp.mod(jnp.asarray(x0), scene.box)).idx
    return scene, x0, idx, side


def _all_pair_distances(x, side):
    d = x[:, None] - x[None]
    d -= side * np.round(d / side)
    return np.sqrt(np.sum(d * d, axis=-1)) + 3.0 * np.eye(len(x))  # the diagonal is no pair


def _minimal_displacement(x0, side):
    """Independent reference: SLSQP on min |x - x0|^2 / 2 subject to |x_a - x_b|^2 >= 4 for every
    pair closer than 2.3 (the nearest feasible configuration, locally)."""
    from scipy.optimize import minimize

    n = len(x0)
    i, j = np.nonzero(np.triu(_all_pair_distances(x0, side) < 2.3, 1))

    def separation(z):
        d = z.reshape(n, 3)[i] - z.reshape(n, 3)[j]
        return d - side * np.round(d / side)

    def jac(z):
        d, rows = separation(z), np.arange(len(i))
        out = np.zeros((len(i), n, 3))
        out[rows, i], out[rows, j] = 2 * d, -2 * d
        return out.reshape(len(i), -1)

    res = minimize(lambda z: 0.5 * np.sum((z - x0.ravel()) ** 2), x0.ravel(), jac=lambda z: z - x0.ravel(),
                   method="SLSQP", options={"maxiter": 500, "ftol": 1e-14},
                   constraints=[{"type": "ineq", "fun": lambda z: np.sum(separation(z) ** 2, -1) - 4.0, "jac": jac}])
    assert np.min(np.sum(separation(res.x) ** 2, -1)) - 4.0 > -1e-12  # SLSQP's answer is feasible
    return res.fun


def _check_dense_projection(n, phi, seed, ratio_limit):
    scene, x0, idx, side = _dense_case(n, phi, seed)
    y, disp, info = contact.project(jnp.asarray(x0), idx, scene, with_displacements=True)
    y, disp = np.asarray(y), np.asarray(disp)
    assert bool(info.converged) and int(info.sweeps) < contact.MAX_SWEEPS
    # feasibility from all N^2 pairs, independent of the neighbour list; tolerance 1e-10 per sweep input
    assert np.min(_all_pair_distances(y, side)) > 2.0 - 1e-9
    # the per-slot displacements add up to each sphere's move, and are equal and opposite per pair
    np.testing.assert_allclose(disp.sum(axis=1), y - x0, atol=1e-12)
    idx_np = np.asarray(idx)
    for a, m in zip(*np.nonzero(np.abs(disp).sum(-1) > 0)):
        b = idx_np[a, m]
        (back,) = np.nonzero(idx_np[b] == a)
        np.testing.assert_allclose(disp[a, m], -disp[b, back[0]], atol=1e-12)
    # pushes only separate, so the result is feasible but not the nearest feasible configuration:
    # its squared displacement exceeds SLSQP's minimum by a bounded factor (see each caller)
    ratio = 0.5 * np.sum((y - x0) ** 2) / _minimal_displacement(x0, side)
    assert 1.0 - 1e-6 <= ratio <= ratio_limit
    return int(info.sweeps)


def test_dense_projection_is_feasible_and_close_to_the_minimal_displacement():
    # N = 48, phi = 0.63: 5 sweeps, squared displacement 1.04x the minimum (the previous Jacobi
    # sweeps: 1.06x); 1.15 bounds it with room for round-off in the sweep count
    _check_dense_projection(48, 0.63, seed=1, ratio_limit=1.15)


@pytest.mark.slow
def test_jammed_projection_is_feasible_and_close_to_the_minimal_displacement():
    # N = 64, phi = 0.63: 17 sweeps, 1.21x the minimum (previous Jacobi sweeps: 1.15x); SLSQP takes ~30 s
    assert _check_dense_projection(64, 0.63, seed=1, ratio_limit=1.3) > 10


@pytest.mark.parametrize("walls", [False, True])
def test_step_takes_its_contact_candidates_from_the_near_field_pairs(walls):
    """integrate.step selects contact candidates from the near field's pairs: the near list kept
    with the neighbour list (pairs closer than 4 + skin, a narrower list). The result must be the
    one the full list gives, bit for bit (the same pairs in the same order), and the candidates must
    really be the ones used: a list missing the touching pairs changes the result when marked
    usable, and is ignored when not."""
    from dipjax import integrate, mobility, packing
    scene = Scene.from_phi(200, 0.45, aspect=(1.0, 1.0, 0.8) if walls else (1.0, 1.0, 1.0), tol=1e-4, dt=0.01,
                           walls=walls)
    x = jnp.asarray(packing.pack(scene, seed=1))
    state = integrate.init_state(scene, x)
    for _ in range(3):
        state, _, _ = integrate.step(state, scene)
    nbrs = state.nbrs.update(state.positions, box=scene.box)
    u, pairs = mobility.velocity_and_near_pairs(state.positions, nbrs.idx, scene, mobility.near_list(nbrs))
    assert bool(pairs.complete) and pairs.idx.shape[1] < nbrs.idx.shape[1]
    assert np.array_equal(np.asarray(pairs.idx), np.asarray(nbrs.near_idx))
    moved = state.positions + scene.dt * (1.5 * u - 0.5 * state.velocity)
    expected, info_full = contact.project(moved, nbrs.idx, scene)
    assert int(info_full.sweeps) >= 1 and float(contact.max_overlap(moved, nbrs.idx, scene)) > 1e-4
    stepped, _, info = integrate.step(state, scene)
    np.testing.assert_array_equal(np.asarray(stepped.positions), np.asarray(expected))
    assert int(info.sweeps) == int(info_full.sweeps)
    (Rx, Ry, Rz), _ = neighbors.pair_components(moved, pairs.idx, scene.box)
    without_touching = jnp.where(Rx * Rx + Ry * Ry + Rz * Rz < 4.0, moved.shape[0], pairs.idx)
    broken, _ = contact.project(moved, nbrs.idx, scene, candidates=(without_touching, jnp.asarray(True)))
    assert float(jnp.max(jnp.abs(broken - expected))) > 1e-4
    ignored, _ = contact.project(moved, nbrs.idx, scene, candidates=(without_touching, jnp.asarray(False)))
    np.testing.assert_array_equal(np.asarray(ignored), np.asarray(expected))
    with pytest.raises(ValueError, match="with_displacements"):
        contact.project(moved, nbrs.idx, scene, candidates=(pairs.idx, jnp.asarray(True)), with_displacements=True)
    # the step's candidates proper: the near field's pairs closer than TOUCH_REACH before the move, in
    # the near list's order (every such pair, checked row by row against the separations here)
    assert bool(pairs.all_touching) and pairs.touching.shape == (x.shape[0], contact.CANDIDATES)
    (Rx, Ry, Rz), valid = neighbors.pair_components(state.positions, pairs.idx, scene.box)
    if walls:
        Rz = state.positions[jnp.minimum(pairs.idx, x.shape[0] - 1), 2] - state.positions[:, None, 2]
    reach = np.asarray(valid & (Rx * Rx + Ry * Ry + Rz * Rz < contact.TOUCH_REACH**2))
    for row in range(x.shape[0]):
        want = np.asarray(pairs.idx[row])[reach[row]]
        got = np.asarray(pairs.touching[row])
        assert np.array_equal(got[: len(want)], want) and np.all(got[len(want):] == x.shape[0]), row
    both = dict(candidates=(pairs.idx, jnp.asarray(True)))
    (Tx, Ty, Tz), _ = neighbors.pair_components(moved, pairs.touching, scene.box)
    broken_touching = jnp.where(Tx * Tx + Ty * Ty + Tz * Tz < 4.0, x.shape[0], pairs.touching)  # overlaps dropped
    broken, _ = contact.project(moved, nbrs.idx, scene, touching=(broken_touching, jnp.asarray(True)), **both)
    assert float(jnp.max(jnp.abs(broken - expected))) > 1e-4
    ignored, _ = contact.project(moved, nbrs.idx, scene, touching=(broken_touching, jnp.asarray(False)), **both)
    np.testing.assert_array_equal(np.asarray(ignored), np.asarray(expected))
    with pytest.raises(ValueError, match="touching needs candidates"):
        contact.project(moved, nbrs.idx, scene, touching=(pairs.touching, jnp.asarray(True)))
