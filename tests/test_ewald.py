"""SPME against an independent structure-factor Ewald sum (tests/ewald_reference.py).

The reference is proven first (xi independence, brute-force image sums, self images); then SPME's
relative RMS velocity error ||u - u_ref|| / ||u_ref|| is checked against the requested tolerance.
"""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipjax  # noqa: F401
from dipjax import Scene, ewald, neighbors, packing
from dipjax.scene import FLOAT32_TOL
from ewald_reference import UNUSUAL_CASES, brute_force_images, ewald_reference

L = 20.0
ICEP_DEP = (-9 / 8, -11 / 24 + 1 / 12)


def rel_rms(u, ref):
    u, ref = np.asarray(u), np.asarray(ref)
    return float(np.sqrt(np.mean((u - ref) ** 2) / np.mean(ref**2)))


@functools.lru_cache(maxsize=None)
def configuration(phi, box=(L, L, L), seed=3):
    n = int(round(phi * np.prod(box) / (4 / 3 * math.pi)))
    return packing.random_packing(n, box, seed=seed)


@functools.lru_cache(maxsize=None)
def reference(phi, box=(L, L, L), c_s=ICEP_DEP[0], c_t=ICEP_DEP[1]):
    return ewald_reference(configuration(phi, box), box, c_s=c_s, c_t=c_t, s=6.5)


def spme(x, scene):
    nbrs = neighbors.neighbor_fn(scene).allocate(jnp.asarray(x, scene.real_dtype))
    return jax.jit(ewald.velocity)(jnp.asarray(x, scene.real_dtype), nbrs.idx, scene)


# ---------- the reference is right ----------
def test_reference_independent_of_xi():
    rng = np.random.default_rng(0)
    box = np.array([9.0, 10.0, 11.0])
    x = rng.random((30, 3)) * box
    for c_s, c_t in ((1.0, 0.0), (0.0, 1.0)):
        a = ewald_reference(x, box, c_s=c_s, c_t=c_t, xi=0.35, s=7.0)
        b = ewald_reference(x, box, c_s=c_s, c_t=c_t, xi=0.8, s=7.0)
        # both truncations are ~exp(-49): the difference is round-off of sums of O(1) terms
        assert np.max(np.abs(a - b)) / np.max(np.abs(a)) < 1e-12


def test_reference_T_matches_image_sum_limit():
    """T's direct sum over spheres of whole cells converges absolutely (S's does not); it must tend to
    the Ewald value with no plateau: a wrong reference would leave the error stuck at its own error."""
    rng = np.random.default_rng(1)
    box = np.array([6.0, 6.0, 6.0])
    x = rng.random((8, 3)) * box
    ref = ewald_reference(x, box, c_s=0.0, c_t=1.0, s=7.0)
    errs = [rel_rms(brute_force_images(x, box, radius=r), ref) for r in (6.0, 10.0, 14.0)]
    assert errs[0] > errs[1] > errs[2]
    # the truncation error falls faster than radius^-3 (measured ~radius^-4.6): 14 cells -> < 5e-6
    assert math.log(errs[0] / errs[2]) / math.log(14 / 6) > 3.0
    assert errs[2] < 5e-6


def test_reference_self_images_vanish():
    box = np.array([7.0, 8.0, 9.0])
    u = ewald_reference(np.array([[1.0, 2.0, 3.0]]), box, c_s=1.0, c_t=1.0)
    assert np.max(np.abs(u)) < 1e-14


# ---------- SPME against the reference ----------
FAST_CASES = [(0.3, 1e-3), (0.3, 1e-5), (0.3, 1e-8), (0.05, 1e-6), (0.55, 1e-4)]
SLOW_CASES = [(phi, tol) for phi in (0.05, 0.3, 0.55) for tol in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)]


def _check_case(phi, tol):
    x = configuration(phi)
    scene = Scene.create(x.shape[0], (L, L, L), tol=tol)
    err = rel_rms(spme(x, scene), reference(phi))
    assert err <= tol, f"phi={phi} tol={tol:g}: achieved {err:.2e} (predicted {scene.predicted_error:.2e})"
    return err


@pytest.mark.parametrize("phi, tol", FAST_CASES)
def test_spme_reaches_tolerance(phi, tol):
    _check_case(phi, tol)


@pytest.mark.slow
@pytest.mark.parametrize("phi, tol", SLOW_CASES)
def test_spme_reaches_tolerance_full_matrix(phi, tol):
    _check_case(phi, tol)


def test_spme_non_cubic_box_and_oblique_field():
    box = (16.0, 20.0, 26.0)
    x = configuration(0.3, box)
    field = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
    ref = ewald_reference(x, box, e=field, c_s=ICEP_DEP[0], c_t=ICEP_DEP[1], s=6.5)
    for tol in (1e-4, 1e-7):
        scene = Scene.create(x.shape[0], box, tol=tol, field=field)
        assert rel_rms(spme(x, scene), ref) <= tol


def test_periodic_sums_separately():
    x = configuration(0.3)
    u_s, u_t = ewald.periodic_sums(x, (L, L, L), tol=1e-6)
    assert rel_rms(u_s, reference(0.3, c_s=1.0, c_t=0.0)) <= 1e-6
    assert rel_rms(u_t, reference(0.3, c_s=0.0, c_t=1.0)) <= 1e-6
    with pytest.raises(ValueError, match="NaN"):
        ewald.periodic_sums(np.full((3, 3), np.nan), (L, L, L))
    # the fast path: one cached function per (box, N, tol, dtype), its list kept between calls
    fn = ewald.periodic_sums_fn((L, L, L), x.shape[0], 1e-6)
    assert fn is ewald.periodic_sums_fn((L, L, L), x.shape[0], 1e-6)
    # a rigid shift within the skin gives the same sums, up to the mesh error (tol 1e-6 RMS; 1e-5 of
    # the largest velocity leaves room for the worst sphere)
    moved = np.mod(x + 0.1, L)
    np.testing.assert_allclose(fn(moved)[1], u_t, rtol=0, atol=1e-5 * float(np.max(np.abs(u_t))))
    with pytest.raises(ValueError, match="this function takes"):
        fn(x[:10])


def test_mean_velocity_is_zero():
    x = configuration(0.3)
    scene = Scene.create(x.shape[0], (L, L, L), tol=1e-4)
    u = np.asarray(spme(x, scene))
    # every term is odd in R and k = 0 is removed: the mean is round-off of O(1) sums
    assert np.max(np.abs(u.mean(axis=0))) < 1e-13 * np.sqrt(np.mean(u**2)) * x.shape[0]


def test_float32_reaches_1e5():
    x = configuration(0.3)
    scene = Scene.create(x.shape[0], (L, L, L), tol=1e-5, dtype="float32")
    u = spme(x, scene)
    assert u.dtype == jnp.float32
    assert rel_rms(u, reference(0.3)) <= 1e-5


def test_float32_mesh_in_a_float64_scene_reaches_1e4():
    """The opt-in float32 mesh (Scene mesh_dtype), on the path a run takes (ewald.velocity): its
    round-off fits a 1e-4 budget, the output and the gradient stay float64, and both differ from the
    float64 mesh by no more than FLOAT32_TOL, the floor the Scene admits (measured: 3e-6)."""
    x = configuration(0.3)
    scene = Scene.create(x.shape[0], (L, L, L), tol=1e-4, mesh_dtype="float32")
    full = scene.replace(mesh_dtype="float64")
    assert scene.mesh_dtype == "float32" and Scene.create(x.shape[0], (L, L, L), tol=1e-4).mesh_dtype == "float64"
    u, u64 = spme(x, scene), spme(x, full)
    assert u.dtype == jnp.float64
    assert rel_rms(u, reference(0.3)) <= 1e-4
    assert 0 < rel_rms(u, u64) <= FLOAT32_TOL  # > 0: the float32 mesh really ran
    xj = jnp.asarray(x)
    idx = neighbors.neighbor_fn(scene).allocate(xj).idx
    grads = [jax.grad(lambda p, s=s: jnp.sum(ewald.velocity(p, idx, s)[:, 2] ** 2))(xj) for s in (scene, full)]
    assert grads[0].dtype == jnp.float64
    assert 0 < float(jnp.linalg.norm(grads[0] - grads[1]) / jnp.linalg.norm(grads[1])) <= FLOAT32_TOL


def test_switches_change_kernel():
    x = configuration(0.05)
    dep_only = Scene.create(x.shape[0], (L, L, L), tol=1e-6, icep=False)
    ref = ewald_reference(x, (L, L, L), c_s=0.0, c_t=1 / 12, s=6.5)
    assert rel_rms(spme(x, dep_only), ref) <= 1e-6
    off = Scene.create(x.shape[0], (L, L, L), dep=False, icep=False)
    assert np.all(np.asarray(ewald.velocity(jnp.asarray(x), None, off)) == 0.0)


def test_gradients_match_finite_differences():
    """d(w . u)/dx and d(w . u)/dL by jax.grad against central differences (step 1e-5: truncation
    ~1e-10, round-off ~1e-11 relative to the O(1) derivative)."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(configuration(0.05))
    scene = Scene.create(x.shape[0], (L, L, L), tol=1e-8)
    idx = neighbors.neighbor_fn(scene).allocate(x).idx
    w = jnp.asarray(rng.normal(size=x.shape))

    def objective(pos, box):
        return jnp.sum(w * ewald.velocity(pos, idx, scene.replace(box=box)))

    gx, gb = jax.jit(jax.grad(objective, argnums=(0, 1)))(x, scene.box)
    h = 1e-5
    for a, d in ((0, 2), (7, 0), (11, 1)):
        dx = jnp.zeros_like(x).at[a, d].set(h)
        fd = (objective(x + dx, scene.box) - objective(x - dx, scene.box)) / (2 * h)
        np.testing.assert_allclose(gx[a, d], fd, rtol=1e-6, atol=1e-9)
    for d in range(3):
        db = jnp.zeros(3).at[d].set(h)
        fd = (objective(x, scene.box + db) - objective(x, scene.box - db)) / (2 * h)
        np.testing.assert_allclose(gb[d], fd, rtol=1e-6, atol=1e-9)


@pytest.mark.slow  # CI time; the sweep tests run vmapped Ewald over boxes end to end (batch == single runs)
def test_vmap_over_boxes():
    x = jnp.asarray(configuration(0.05))
    scene = Scene.create(x.shape[0], (L, L, L), tol=1e-4)
    idx = neighbors.neighbor_fn(scene).allocate(x).idx
    boxes = jnp.stack([scene.box, scene.box * 1.02])
    batched = jax.vmap(lambda b: ewald.velocity(x * b / scene.box, idx, scene.replace(box=b)))(boxes)
    single = ewald.velocity(x * boxes[1] / scene.box, idx, scene.replace(box=boxes[1]))
    np.testing.assert_allclose(batched[1], single, rtol=1e-12, atol=1e-14)


def test_blocked_spreading_matches_single_block(monkeypatch):
    """Large N spreads and interpolates in blocks of spheres (bounded memory), interpolating whole
    stencil blocks where one block of spheres gathers z-rows: same sums (round-off, 1e-13)."""
    x = jnp.asarray(configuration(0.3))
    scene = Scene.create(x.shape[0], (L, L, L), tol=1e-5)
    args = (scene.box, scene.xi, scene.field, scene.grid, scene.order, *scene.kernel_coefficients)
    whole = ewald.reciprocal_velocity(x, *args)
    for name in ("STENCIL_BLOCK_CPU", "STENCIL_BLOCK_ACCELERATOR"):  # 573 spheres -> 6 blocks of 96, 3 padded
        monkeypatch.setattr(ewald, name, 100)
    blocked = ewald.reciprocal_velocity(x, *args)  # in mesh-cell order, put back in the spheres' order
    np.testing.assert_allclose(blocked, whole, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(whole))))


def test_mesh_cell_order_is_a_permutation_sorted_by_cell():
    """ewald.mesh_cell_order: every sphere once, and their mesh cells (x slowest) in ascending order;
    spheres on the box's upper faces (wrapped coordinate rounding to L) stay in the last cell."""
    x = np.array(configuration(0.3))
    x[0] = [L, L, L]  # a coordinate at the upper face, as jnp.mod can return for -tiny
    grid = (24, 20, 30)
    box = jnp.asarray([L, L, L])
    order = np.asarray(ewald.mesh_cell_order(jnp.asarray(x), box, grid))
    assert sorted(order.tolist()) == list(range(len(x)))
    cell = np.minimum(np.floor(x[order] / L * np.array(grid)).astype(int), np.array(grid) - 1)
    key = (cell[:, 0] * grid[1] + cell[:, 1]) * grid[2] + cell[:, 2]
    assert np.all(np.diff(key) >= 0)
    assert key[list(order).index(0)] == math.prod(grid) - 1


# ---------- the contract on ordered and unusual configurations ----------
@functools.lru_cache(maxsize=None)
def unusual(name):
    x, box, walls = UNUSUAL_CASES[name]()
    return x, box, walls, ewald_reference(x, box, c_s=ICEP_DEP[0], c_t=ICEP_DEP[1], s=6.5)


def _check_retuned(name, tol):
    """After the a posteriori check (ewald.retune_for) SPME meets tol on the configuration."""
    x, box, walls, ref = unusual(name)
    tuned = Scene.create(x.shape[0], box, tol=tol, walls=walls)
    scene = ewald.retune_for(x, tuned)
    err = rel_rms(spme(x, scene), ref)
    assert err <= tol, f"{name} tol={tol:g}: achieved {err:.2e} (predicted {scene.predicted_error:.2e})"
    return tuned, scene


def test_perturbed_fcc_is_detected_and_retuned():
    """Velocities on a near-lattice nearly cancel (RMS ~1/4 of a random suspension's): the tuned
    parameters miss tol (measured 1.7e-4 at 1e-4), the check retunes and meets it. The real-space
    error sits in the neighbour shells just beyond r_cut (the 7th at 2.36 sqrt 7 = 6.24), which the
    uniform-density estimate misses: a cutoff of 6.25 (a retune measuring the mesh error alone) left
    1.25e-4 of it; the check measures it against the widest cutoff the box admits."""
    tuned, scene = _check_retuned("fcc_perturbed", 1e-4)
    assert (scene.xi, scene.grid, scene.order, scene.r_cut) != (tuned.xi, tuned.grid, tuned.order, tuned.r_cut)


def test_retune_that_fits_no_parameters_keeps_the_scene_and_says_so(monkeypatch):
    """Where the measured corrections leave the tuner nothing that fits the box (choose_ewald raises),
    retune_for keeps the parameters it has and reports the error predicted from its measurements,
    which exceeds tol on the perturbed fcc (1.7e-4 measured at tol 1e-4), instead of failing a run."""
    x, box, walls, _ = unusual("fcc_perturbed")
    tuned = Scene.create(x.shape[0], box, tol=1e-4, walls=walls)

    def fits_nothing(*args, **kwargs):
        raise ValueError("no Ewald parameters reach tol")

    monkeypatch.setattr(ewald.tuning, "choose_ewald", fits_nothing)
    kept = ewald.retune_for(x, tuned)
    assert (kept.xi, kept.r_cut, kept.grid, kept.order) == (tuned.xi, tuned.r_cut, tuned.grid, tuned.order)
    assert kept.predicted_error > kept.tol > tuned.predicted_error


def test_flat_box_between_walls_reaches_tolerance():
    """chi = 0.5 (Lz = 4; chi = 0.25 is in the slow matrix): the list cutoff exceeds Lz / 2, which is
    allowed with walls (z is not periodic for short-range physics); Ewald real space stays within it."""
    _, scene = _check_retuned("walls_chi0.5", 1e-4)
    assert 2 * scene.r_cut <= float(scene.box[2])


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(UNUSUAL_CASES))
@pytest.mark.parametrize("tol", [1e-4, 1e-6])
def test_unusual_configurations_full_matrix(name, tol):
    _check_retuned(name, tol)


@pytest.mark.slow
def test_retune_leaves_a_random_suspension_alone():
    """A random hard-sphere suspension is what the estimates assume: the check changes nothing."""
    x = configuration(0.3)
    scene = Scene.create(x.shape[0], (L, L, L), tol=1e-4)
    assert ewald.retune_for(x, scene) is scene


# ---------- the check at the start of a run (dipjax.simulate) ----------
@pytest.mark.slow  # ~45 s here (three compiled step programs); every fast simulate test runs the no-retune path
def test_simulate_retunes_a_perturbed_lattice_in_one_line_and_resumes_with_it(tmp_path):
    """A perturbed fcc lattice (108 spheres, L = 10) moves at 0.27 of a random suspension's RMS: the
    tuned parameters would miss tol by 3.4x, so the run says so in one warning and runs retuned; a
    resumed run adopts the checkpoint's retuned parameters (the user's scene is the tuned one)."""
    from ewald_reference import perturbed_fcc

    x, box, _ = perturbed_fcc(cells=3, length=10.0)
    scene = Scene.create(x.shape[0], box, tol=1e-4, near_field=False)
    out = tmp_path / "fcc.h5"
    with pytest.warns(UserWarning, match=r"Ewald parameters retuned .* > tol 0.0001") as caught:
        traj = dipjax.simulate(scene, x, 2, save_every=1, out=out)
    assert len([w for w in caught if "retuned" in str(w.message)]) == 1
    assert "\n" not in str(caught[0].message)
    retuned = traj.scene
    assert (retuned.grid, retuned.r_cut) != (scene.grid, scene.r_cut) and retuned.predicted_error <= 1e-4
    # the retuned parameters meet tol on this configuration (the reference: plain Ewald, no mesh)
    ref = ewald_reference(x, np.asarray(box), c_s=ICEP_DEP[0], c_t=ICEP_DEP[1], s=6.5)
    assert rel_rms(spme(x, retuned), ref) <= 1e-4
    more = dipjax.simulate(scene, None, 3, save_every=1, out=out, resume=True)
    assert more.scene.grid == retuned.grid and len(more.steps) == 4
    # without the check the tuned scene runs as given
    assert dipjax.simulate(scene, x, 1, save_every=1, check_ewald=False).scene is scene
