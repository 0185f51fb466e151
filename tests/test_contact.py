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
        g = jax.grad(lambda p: jnp.sum(contact.project(p, idx, scene, with_displacements=wd)[1 if wd else 0] ** 2))(x)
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
