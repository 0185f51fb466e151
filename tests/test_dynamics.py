"""Dynamics: mobility assembly, contact, AB2, rollouts, simulate, restart."""
import math

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipjax
from dipjax import Scene, contact, ewald, integrate, mobility, neighbors, observables, packing


def _idx(scene, x):
    return neighbors.neighbor_fn(scene).allocate(jnp.mod(jnp.asarray(x), scene.box)).idx


def test_isolated_sphere_does_not_move():
    # one sphere in a periodic box: its own images cancel (odd kernels), so it stays put
    box = jnp.array([12.0, 13.0, 14.0])
    x = jnp.array([[3.0, 4.0, 5.0]])
    idx = jnp.full((1, 1), 1)  # no neighbours
    u = ewald.ewald_sum(x, idx, box, 0.6, jnp.array([0.0, 0.0, 1.0]), 4.0, (16, 16, 16), 6, -9 / 8, -3 / 8)
    assert float(jnp.max(jnp.abs(u))) < 1e-14


def _pair_distance_after(offset, steps=200):
    scene = Scene.create(2, (40.0, 40.0, 40.0), tol=1e-5, dt=0.01)
    x = np.array([[20.0, 20.0, 20.0], [20.0, 20.0, 20.0]]) + np.array([[0, 0, 0], offset])
    traj = dipjax.simulate(scene, x, steps, save_every=steps)
    d = traj.positions[-1, 1] - traj.positions[-1, 0]
    return float(np.linalg.norm(d)), traj


def test_aligned_pair_attracts_side_by_side_pair_repels():
    d_aligned, _ = _pair_distance_after([0.0, 0.0, 3.0])
    d_side, _ = _pair_distance_after([3.0, 0.0, 0.0])
    assert d_aligned < 3.0 - 0.05
    assert d_side > 3.0 + 0.05


def test_mean_velocity_zero_for_any_configuration():
    rng = np.random.default_rng(0)
    scene = Scene.from_phi(150, 0.2, tol=1e-6)
    x = packing.pack(scene, seed=1) + rng.normal(scale=0.01, size=(150, 3))
    u = np.asarray(mobility.velocity(jnp.asarray(x), _idx(scene, x), scene))
    assert np.max(np.abs(u.mean(axis=0))) < 1e-14 * 150


def test_switches_remove_their_cost():
    scene = Scene.from_phi(50, 0.1, dep=False, icep=False)
    x = packing.pack(scene, seed=0)
    jaxpr = jax.make_jaxpr(mobility.velocity)(jnp.asarray(x), _idx(scene, x), scene)
    assert "fft" not in str(jaxpr) and "erfc" not in str(jaxpr)  # no mesh, no real-space kernel


def test_health_overlap_reads_the_near_list_only_where_it_holds_every_overlap():
    """integrate.deepest_overlap (a run's per-step health check) equals contact.max_overlap over the
    whole list where it reads the near list; and it does read it there, and the whole list where the
    step moved a sphere 1 or more or the list overflowed: a near list with the overlapping pair
    removed then gives a shallower overlap only in the first case."""
    import dataclasses

    scene = Scene.from_phi(200, 0.45, tol=1e-4, near_field=True)
    x = jnp.asarray(packing.pack(scene, seed=3))
    state = integrate.init_state(scene, x)
    n = x.shape[0]
    (Rx, Ry, Rz), valid = neighbors.pair_components(x, state.nbrs.near_idx, scene.box)
    r = np.where(np.asarray(valid[0]), np.sqrt(np.asarray(Rx[0] ** 2 + Ry[0] ** 2 + Rz[0] ** 2)), np.inf)
    b = int(state.nbrs.near_idx[0, np.argmin(r)])  # sphere 0's nearest neighbour
    R = np.asarray([Rx[0, np.argmin(r)], Ry[0, np.argmin(r)], Rz[0, np.argmin(r)]])
    overlapped = x.at[0].add(R * (1.0 - 1.9 / np.linalg.norm(R)))  # sphere 0 moved to 1.9 from b
    state = dataclasses.replace(state, positions=overlapped)
    whole = float(contact.max_overlap(overlapped, state.nbrs.idx, scene))
    assert abs(whole - 0.1) < 1e-9  # the pair made here is the deepest
    assert float(integrate.deepest_overlap(state, 0.1, scene)) == whole
    near = state.nbrs.near_idx
    without = jnp.where((jnp.arange(n)[:, None] == 0) & (near == b) | (jnp.arange(n)[:, None] == b) & (near == 0), n, near)
    broken = dataclasses.replace(state, nbrs=dataclasses.replace(state.nbrs, near_idx=without))
    assert float(integrate.deepest_overlap(broken, 0.1, scene)) < whole  # the near list was read
    assert float(integrate.deepest_overlap(broken, 1.0, scene)) == whole  # moved too far: the whole list
    overflowed = dataclasses.replace(broken, nbrs=dataclasses.replace(broken.nbrs, error=jnp.asarray(1, jnp.uint8)))
    assert float(integrate.deepest_overlap(overflowed, 0.1, scene)) == whole


def test_contact_projection_resolves_cluster():
    scene = Scene.from_phi(200, 0.55, tol=1e-3)
    x = packing.pack(scene, seed=2)
    rng = np.random.default_rng(3)
    squeezed = jnp.asarray(x + rng.normal(scale=0.02, size=x.shape))
    idx = _idx(scene, squeezed)
    assert float(contact.max_overlap(squeezed, idx, scene)) > 1e-3
    fixed, disp, info = contact.project(squeezed, idx, scene, with_displacements=True)
    assert bool(info.converged) and int(info.sweeps) > 1
    assert float(contact.max_overlap(fixed, idx, scene)) < 1e-9
    S = observables.contact_stresslet(squeezed, idx, disp, scene)
    assert float(jnp.trace(S.sum(axis=0))) < 0  # repulsive contact forces: compressive virial


def test_walls_keep_spheres_inside():
    scene = Scene.create(120, (14.0, 14.0, 10.0), walls=True, tol=1e-3, dt=0.01)
    x = packing.pack(scene, seed=0)
    traj = dipjax.simulate(scene, x, 300, save_every=50)
    z = traj.positions[..., 2]
    assert z.min() >= 1 - 1e-9 and z.max() <= 10.0 - 1 + 1e-9


def test_time_step_converges_at_second_order():
    """10 well separated spheres over t = 1: error(dt) against a dt/8 reference falls ~4x per halving."""
    L = 24.0
    x = packing.random_packing(10, (L, L, L), seed=7)
    finals = {}
    for dt in (0.04, 0.02, 0.01, 0.0025):
        scene = Scene.create(10, (L, L, L), tol=1e-8, dt=dt)
        steps = int(round(1.0 / dt))
        # chunks of 25 steps for every dt: dt is traced, so one compiled chunk serves all four runs
        finals[dt] = dipjax.simulate(scene, x, steps, save_every=25, chunk_steps=25,
                                    check_ewald=False).positions[-1]
    ref = finals[0.0025]
    errs = [np.max(np.abs(finals[dt] - ref)) for dt in (0.04, 0.02, 0.01)]
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(1.7 < p < 2.5 for p in orders), (errs, orders)


def test_rollout_vmaps_over_states():
    scene = Scene.from_phi(40, 0.1, tol=1e-4)
    xs = np.stack([packing.pack(scene, seed=s) for s in (0, 1)])
    batched = integrate.init_batch(scene, xs)
    out, flags = jax.jit(jax.vmap(lambda s: integrate.rollout(s, scene, 20)))(batched)
    assert bool(jnp.all(flags.ok))
    single_state = jax.tree_util.tree_map(lambda a: a[1], batched)
    single, _ = jax.jit(lambda s: integrate.rollout(s, scene, 20))(single_state)
    # same program per member; vmap only changes the batching of identical arithmetic
    np.testing.assert_allclose(out.positions[1], single.positions, rtol=0, atol=1e-12)
    assert float(jnp.max(jnp.abs(out.positions[0] - out.positions[1]))) > 0.1


def test_nan_is_reported_with_its_step():
    scene = Scene.from_phi(30, 0.1, tol=1e-3)
    state = integrate.init_state(scene, packing.pack(scene, seed=0))
    poisoned = state.__class__(state.positions, state.velocity.at[3, 1].set(jnp.nan), state.nbrs,
                               jnp.asarray(5, jnp.int32), state.key)
    _, _, _, bad, _ = integrate.advance_frames(poisoned, scene, 2, 3)
    assert int(bad) == 5


@pytest.mark.parametrize(
    "kwargs, fragment",
    [(dict(steps=-1), "steps="), (dict(steps=10, save_every=3), "multiple"), (dict(steps=10, save_every=0), "save_every=")],
)
def test_bad_run_arguments(kwargs, fragment):
    scene = Scene.from_phi(20, 0.05)
    with pytest.raises(ValueError, match=fragment):
        dipjax.simulate(scene, packing.pack(scene), **kwargs)


def test_bad_positions_rejected():
    scene = Scene.from_phi(20, 0.05)
    x = packing.pack(scene)
    with pytest.raises(ValueError, match="NaN"):
        dipjax.simulate(scene, np.where(np.arange(60).reshape(20, 3) == 7, np.nan, x), 10, save_every=5)
    x2 = x.copy()
    x2[1] = x2[0] + [1.0, 0, 0]
    with pytest.raises(ValueError, match="overlap"):
        dipjax.simulate(scene, x2, 10, save_every=5)


def test_resume_is_bit_identical(tmp_path):
    scene = Scene.from_phi(60, 0.3, tol=1e-4)
    x = packing.pack(scene, seed=5)
    full = dipjax.simulate(scene, x, 120, save_every=20, out=tmp_path / "full.h5", chunk_steps=40)
    # interrupted run: the first 80 steps, then resume to 120 from its checkpoint
    dipjax.simulate(scene, x, 80, save_every=20, out=tmp_path / "part.h5", chunk_steps=40)
    resumed = dipjax.simulate(scene, None, 120, save_every=20, out=tmp_path / "part.h5", resume=True, chunk_steps=40)
    np.testing.assert_array_equal(resumed.steps, full.steps)
    np.testing.assert_array_equal(resumed.positions, full.positions)
    np.testing.assert_array_equal(resumed.velocities, full.velocities)
    with h5py.File(tmp_path / "part.h5", "r") as f:
        assert f["particles/all/position/value"].shape == (7, 60, 3)
    # The checkpoint records both list widths (the near list's too), so the resume rebuilt the shapes
    # of the uninterrupted run; a checkpoint from before the near list (no near_capacity) still
    # resumes, sizing the near list from the positions.
    from dipjax import io
    arrays, attrs = io.load_checkpoint(str(tmp_path / "part.h5") + ".ckpt")
    assert neighbors.Capacity.from_attrs(attrs) == neighbors.capacity_of(full.final_state.nbrs)
    assert full.final_state.nbrs.has_near_list
    del attrs["near_capacity"]
    io.save_checkpoint(str(tmp_path / "part.h5") + ".ckpt", arrays, attrs)
    older = dipjax.simulate(scene, None, 140, save_every=20, out=tmp_path / "part.h5", resume=True, chunk_steps=40)
    assert older.final_state.nbrs.has_near_list and int(older.final_state.step) == 140
    with h5py.File(tmp_path / "part.h5", "r") as f:
        assert f["particles/all/position/value"].shape == (8, 60, 3)


@pytest.mark.slow
def test_dense_suspension_keeps_overlaps_below_1e6():
    scene = Scene.from_phi(300, 0.6, tol=1e-3, dt=0.005)
    x = packing.pack(scene, seed=0)
    traj = dipjax.simulate(scene, x, 2000, save_every=100)
    worst = max(float(contact.max_overlap(jnp.asarray(p), _idx(scene, p), scene)) for p in traj.positions[-5:])
    assert worst < 1e-6


def test_near_field_pair_matches_two_sphere_solution():
    """The scene's velocity of an isolated pair in a periodic box is the exact two-sphere velocity
    plus the periodic images' far field: periodic sum (structure-factor reference) minus free pair."""
    from dipjax import nearfield, tensors
    from ewald_reference import ewald_reference
    L = 60.0
    theta = 0.7
    R = 2.5 * np.array([np.sin(theta), 0.0, np.cos(theta)])
    x = np.array([[30.0, 30.0, 30.0], 30.0 + R])
    scene = Scene.create(2, (L, L, L), tol=1e-8, near_field=True)
    u = np.asarray(mobility.velocity(jnp.asarray(x), _idx(scene, x), scene))
    exact = np.asarray(sum(nearfield.two_sphere_velocity(jnp.asarray(R), scene.field, m) for m in ("dep", "icep")))
    c_s, c_t = scene.kernel_coefficients
    images = ewald_reference(x, (L, L, L), c_s=c_s, c_t=c_t, s=7.0)[0] - np.asarray(
        tensors.far_field_velocity(jnp.asarray(R), scene.field, c_s, c_t))
    # SPME at tol 1e-8 and the tables' 1e-10 interpolation: agreement to ~1e-8 of |u|
    np.testing.assert_allclose(u[0], exact + images, atol=1e-7 * np.linalg.norm(exact))
    np.testing.assert_allclose(u[1], -(exact + images), atol=1e-7 * np.linalg.norm(exact))
    far = Scene.create(2, (L, L, L), tol=1e-8, near_field=False)
    u_far = np.asarray(mobility.velocity(jnp.asarray(x), _idx(far, x), far))
    assert np.linalg.norm(u_far[0] - exact) > 1e-2 * np.linalg.norm(exact)  # the correction matters at R = 2.5


def test_near_field_cost_is_zero_when_off():
    scene = Scene.from_phi(50, 0.2, near_field=False)
    x = packing.pack(scene, seed=0)
    jaxpr = str(jax.make_jaxpr(mobility.velocity)(jnp.asarray(x), _idx(scene, x), scene))
    on = Scene.from_phi(50, 0.2, near_field=True)
    jaxpr_on = str(jax.make_jaxpr(mobility.velocity)(jnp.asarray(x), _idx(on, x), on))
    # the tables are evaluated in log(R - 2): a `log` appears only when the near field is on
    assert len(jaxpr_on) > len(jaxpr) and " log " in jaxpr_on and " log " not in jaxpr


@pytest.mark.parametrize("near_field", [False, True])
def test_neighbour_overflow_is_rebuilt_and_recomputed(monkeypatch, near_field):
    """A list allocated too small overflows on the first step; simulate must grow it and recompute the
    chunk, giving the same trajectory as a run whose list was large enough (no pair dropped). A
    loose tol keeps the compilations (one per capacity) cheap. With the near field the near list
    (whose width follows the capacity) is reallocated with the list."""
    scene = Scene.from_phi(80, 0.3, tol=1e-3, near_field=near_field)
    x = packing.pack(scene, seed=4)
    good = dipjax.simulate(scene, x, 40, save_every=10)
    original = neighbors.neighbor_fn
    # 0.7 of the needed capacity: one regrowth (x 1.5) suffices, so two compilations instead of four
    monkeypatch.setattr(neighbors, "neighbor_fn", lambda s: original(s, capacity_multiplier=0.7))
    grown = dipjax.simulate(scene, x, 40, save_every=10)
    assert grown.final_state.nbrs.max_occupancy > 0.7 * good.final_state.nbrs.max_occupancy
    assert grown.final_state.nbrs.has_near_list == near_field and not grown.final_state.nbrs.did_buffer_overflow
    # same pairs; only the padding (summation order) differs
    np.testing.assert_allclose(grown.positions, good.positions, rtol=0, atol=1e-11)


def test_near_list_step_equals_the_per_step_search_and_survives_rebuilds():
    """The step reads the near field's and contact's pairs from the near list kept with the
    neighbour list; without it (the same state, its near list dropped) the step searches the rows
    of the list each step. Along 40 steps (with rebuilds of the list, and the near list with it),
    each step's velocity from the same state agrees on both paths to round-off: 1e-13, the same pair
    terms summed in another order (velocities ~1). The positions after contact are not compared:
    the projection's discrete decisions (which pairs overlap, FISTA's restarts) can flip on round-off.
    Measured (unoptimised LLVM, as this tier compiles): at one step the moved positions were 8.9e-16
    apart and their projections, even from the full list, 2.6e-3 apart, both without overlaps.
    That the projection over the near list equals the full list's is tests/test_contact's."""
    import dataclasses

    scene = Scene.from_phi(150, 0.35, tol=1e-3, dt=0.05)
    state = integrate.init_state(scene, packing.pack(scene, seed=2))
    assert state.nbrs.has_near_list  # and analysis, which reads idx only, builds none:
    assert not neighbors.neighbor_fn(scene, near_list=False).allocate(integrate.wrap(state.positions, scene)).has_near_list

    def searched(s):
        return dataclasses.replace(s, nbrs=dataclasses.replace(s.nbrs, near_idx=jnp.zeros((150, 0), jnp.int32)))

    def body(s, _):
        new, u, _ = integrate.step(s, scene)
        other, u_searched, _ = integrate.step(searched(s), scene)
        assert not other.nbrs.has_near_list
        return new, (jnp.max(jnp.abs(u - u_searched)), new.nbrs.error,
                     jnp.any(new.nbrs.reference_position != s.nbrs.reference_position))

    final, (gap, error, rebuilt) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=40))(state)
    assert int(np.max(error)) == 0 and int(np.sum(rebuilt)) >= 1 and final.nbrs.has_near_list
    assert float(np.max(gap)) < 1e-13
    # a near list too narrow for its rows is flagged as an overflow of the run
    narrow = dataclasses.replace(state.nbrs, near_idx=jnp.zeros((150, 3), jnp.int32))
    narrow = jax.jit(lambda nb, p: nb.update(p, box=scene.box, rebuild=True))(narrow, integrate.wrap(state.positions,
                                                                                                   scene))
    assert int(narrow.error) == neighbors.NEAR_OVERFLOW
    assert bool(jax.jit(lambda s: integrate.rollout(s, scene, 2))(dataclasses.replace(state, nbrs=narrow))[1].overflow)
