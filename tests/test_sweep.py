"""Sweeps: box-scaled neighbour lists, the batch tuner, batched runs (dipjax.sweep)."""
import json
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pair_sets import brute_force_pairs as _brute_force_pairs
from pair_sets import listed_pairs as _listed_pairs

from dipjax import neighbors


@pytest.mark.parametrize("boxes", [
    [[16, 16, 16], [18, 17, 21], [16.5, 24, 19]],  # >= 5 list cutoffs a side: cell list
    [[9, 9, 9], [10, 11, 9.5], [12, 9, 13]],       # small boxes: all-pairs build
])
def test_one_layout_lists_exactly_the_pairs_of_every_box(boxes):
    # One list layout (the per-axis minimum box), updated under vmap with each member's traced box,
    # must list exactly the pairs a brute-force minimum-image search finds closer than the list
    # cutoff: the comparison is of integer pair sets, so it is exact (no tolerance).
    boxes = np.asarray(boxes, float)
    layout = neighbors.layout_box(boxes)
    config = SimpleNamespace(box=layout, list_cutoff=3.1, skin=0.5, near_list_cutoff=2.3)
    nf = neighbors.neighbor_fn(config, layout=layout)
    s = np.random.default_rng(1).uniform(size=(3, 150, 3))
    xs = s * boxes[:, None, :]
    capacity = max(nf.allocate(jnp.asarray(x), box=jnp.asarray(b)).max_occupancy for x, b in zip(xs, boxes))
    template = nf.allocate(jnp.asarray(xs[0]), extra_capacity=capacity, box=jnp.asarray(boxes[0]))
    lists = jax.jit(jax.vmap(lambda x, b: template.update(x, box=b, rebuild=True)))(jnp.asarray(xs),
                                                                                  jnp.asarray(boxes))
    for k in range(len(boxes)):
        assert not lists.did_buffer_overflow[k]
        assert _listed_pairs(np.asarray(lists.idx[k])) == _brute_force_pairs(xs[k], boxes[k], 3.1)
        assert _listed_pairs(np.asarray(lists.near_idx[k])) == _brute_force_pairs(xs[k], boxes[k], 2.3)
    # An affine deformation (same s, another box) leaves a list valid: no rebuild is triggered
    # (the reference is in layout coordinates u = s * layout, unchanged), and the pairs it lists
    # are the brute-force pairs of the new box within the physics cutoff (list cutoff - skin).
    member = jax.tree_util.tree_map(lambda a: a[1], lists)
    wider = boxes[1] * np.array([1.0, 1.0, 1.15])
    moved = member.update(jnp.asarray(s[1] * wider), box=jnp.asarray(wider))
    assert np.array_equal(np.asarray(moved.idx), np.asarray(member.idx))
    assert _brute_force_pairs(s[1] * wider, wider, 3.1 - 0.5) <= _listed_pairs(np.asarray(moved.idx))


def test_member_cond_runs_the_rare_branch_only_when_some_member_needs_it():
    from dipjax import batching

    calls = []

    def f(x):
        def rare():
            jax.debug.callback(lambda: calls.append(1))  # counts the rare branch's evaluations
            return x * 2.0
        return batching.member_cond(x > 10.0, rare, lambda: x + 1.0)

    over_members = jax.jit(jax.vmap(f, axis_name=batching.MEMBER_AXIS))
    usual, mixed = jnp.array([1.0, 2.0, 3.0]), jnp.array([1.0, 20.0, 3.0])
    assert np.array_equal(over_members(usual), [2.0, 3.0, 4.0])
    jax.effects_barrier()
    assert calls == []  # never evaluated
    # one member needs it: both branches run, each member keeps its own (exactly lax.cond's values)
    assert np.array_equal(over_members(mixed), [2.0, 40.0, 4.0])
    jax.effects_barrier()
    assert calls
    calls.clear()
    jax.block_until_ready(jax.jit(jax.vmap(f))(usual))  # a plain vmap: the cond became a select
    jax.effects_barrier()
    assert calls
    assert float(f(jnp.asarray(20.0))) == 40.0 and float(jax.grad(f)(1.0)) == 1.0  # unbatched: lax.cond


# ------------------------------------------------------------------------------------ batch tuner
N = 40
PHIS = (0.05, 0.1, 0.15)
TOL = 1e-3
RUN = dict(n=N, save_every=10, tol=TOL, near_field=False, progress=False, handle_signals=False)


def test_batch_tuner_shares_the_layout_and_meets_tol_for_every_member():
    from dipjax import sweep, tensors, tuning

    members = sweep.plan(N, PHIS)
    batch = sweep.batch_scene(N, [m.box for m in members], tol=TOL, near_field=False)
    assert batch.scene.box.shape == (3, 3) and batch.scene.xi.shape == (3,)
    c_s, c_t = tensors.kernel_coefficients(True, True)
    for m, s, err in zip(members, batch.members, batch.errors):
        assert (s.grid, s.order, s.r_cut) == (batch.scene.grid, batch.scene.order, batch.scene.r_cut)
        # Re-evaluated independently from the member's own box and xi: the reported error is the
        # tuner's estimate for exactly these parameters, and it is within the tolerance.
        again = tuning.evaluate_choice(N, m.box, float(s.xi), s.r_cut, s.grid, s.order, c_s, c_t)
        assert again.predicted_error == pytest.approx(err, rel=1e-12) and err <= TOL
    assert np.all(batch.layout == np.min([m.box for m in members], axis=0))
    # phi is carried by the box: N (4/3 pi) / V
    assert np.allclose([float(s.phi) for s in batch.members], PHIS, rtol=1e-12)


def test_walls_members_hold_phi_through_lx_ly():
    from dipjax import sweep

    members = sweep.plan(100, [0.2], chis=[0.1, 0.2], walls=True)
    for m in members:
        lx, ly, lz = m.box
        assert lz == pytest.approx(2.0 / m.chi) and lx == ly
        assert 100 * 4.0 / 3.0 * np.pi / (lx * ly * lz) == pytest.approx(0.2, rel=1e-12)


def test_batch_tuner_reaches_the_papers_strongest_confinement():
    # With walls z is not periodic for the short-range physics, so (as for a single Scene) only Lx
    # and Ly must hold the neighbour-list cutoff; Lz/2 bounds the Ewald real-space cutoff alone.
    # chi = 0.25 (Lz = 8 < 2 (4 + skin)) was refused before. Each member's error is re-evaluated
    # from its own parameters, as in the test above.
    from dipjax import sweep, tensors, tuning

    members = sweep.plan(200, [0.1], chis=[0.1, 0.25], walls=True)
    batch = sweep.batch_scene(200, [m.box for m in members], tol=1e-4, walls=True, near_field=True)
    c_s, c_t = tensors.kernel_coefficients(True, True)
    for m, s, err in zip(members, batch.members, batch.errors):
        assert 2 * s.r_cut <= min(m.box) and s.list_cutoff <= min(m.box[:2]) / 2
        again = tuning.evaluate_choice(200, m.box, float(s.xi), s.r_cut, s.grid, s.order, c_s, c_t)
        assert again.predicted_error == pytest.approx(err, rel=1e-12) and err <= 1e-4


@pytest.mark.slow  # ~20 s (four far-field programs); every fast sweep run takes the check's no-retune path
def test_start_of_run_ewald_check_retunes_a_batch_with_a_lattice_member():
    """A perturbed fcc member (108 spheres, L = 10: RMS velocity 0.27 of a random suspension's) beside
    a random packing: the check (as dipjax.simulate's, for each member) flags the lattice member
    alone, and under the tighter tolerance it returns every member meets tol at its measured
    velocities; the single-run check agrees on the lattice member."""
    from ewald_reference import perturbed_fcc

    from dipjax import Scene, ewald, packing, sweep, tuning

    x_fcc, box_fcc, _ = perturbed_fcc(cells=3, length=10.0)
    n = x_fcc.shape[0]
    box_random = np.full(3, (n * 4.0 / 3.0 * np.pi / 0.3) ** (1 / 3))
    batch = sweep.batch_scene(n, [box_fcc, box_random], tol=1e-4, near_field=False)
    positions = [x_fcc, packing.pack(batch.members[1], seed=0)]
    state, _, _ = sweep.init_batch(batch, positions)
    tighter, note = sweep.checked_batch_tol(batch, state.positions, state.nbrs.idx, 1e-4)
    assert tighter is not None and tighter < 1e-4 / 2 and "member(s) 0 (" in note and "1 (" not in note
    single = Scene.create(n, box_fcc, tol=1e-4, near_field=False)
    assert ewald.checked_for_run(x_fcc, single, state.nbrs.idx[0])[1] is not None
    retuned = sweep.batch_scene(n, [box_fcc, box_random], tol=tighter, near_field=False)
    state, _, _ = sweep.init_batch(retuned, positions)
    assert sweep.checked_batch_tol(retuned, state.positions, state.nbrs.idx, 1e-4) == (None, None)
    for k, s in enumerate(retuned.members):
        u = np.asarray(ewald.jit_velocity(state.positions[k], state.nbrs.idx[k], s))
        assert ewald._error_at(s, float(np.sqrt(np.mean(np.sum(u**2, axis=1))))) <= tuning.SAFETY * 1e-4


def test_members_with_different_cell_capacities_share_one_list_layout():
    # Each member's own allocation would set its own static cell capacity (spheres per cell) and
    # slot count; allocate_batch gives all members the largest of each, so the lists stack into one
    # batched list. The pairs stay exactly the brute-force ones, and asking for more slots (the
    # reallocation after an overflow) also widens the cells.
    from dipjax import integrate

    box = np.array([30.0, 30.0, 30.0])                  # 9 cells a side: a cell-list build
    config = SimpleNamespace(box=box, list_cutoff=3.1, skin=0.5, near_list_cutoff=None)
    nf = neighbors.neighbor_fn(config, layout=box)
    rng = np.random.default_rng(2)
    sparse = rng.uniform(size=(1000, 3)) * box
    clustered = sparse.copy()
    clustered[:20] = rng.uniform(0.2, 3.1, size=(20, 3))    # 20 more spheres in the corner cell
    xs = [jnp.asarray(sparse), jnp.asarray(clustered)]
    own = [nf.allocate(x, box=jnp.asarray(box)) for x in xs]
    assert own[0].cell_list_capacity < own[1].cell_list_capacity and own[0].max_occupancy < own[1].max_occupancy
    lists = nf.allocate_batch(xs, [box, box])
    assert {nb.cell_list_capacity for nb in lists} == {own[1].cell_list_capacity}
    assert {nb.max_occupancy for nb in lists} == {own[1].max_occupancy}
    stacked = integrate.stack_lists(lists)
    for k in range(2):
        assert not stacked.did_buffer_overflow[k]
        assert _listed_pairs(np.asarray(stacked.idx[k])) == _brute_force_pairs(np.asarray(xs[k]), box, 3.1)
    wider = nf.allocate_batch(xs, [box, box], own[1].max_occupancy + 7)
    assert wider[0].max_occupancy == own[1].max_occupancy + 7
    assert wider[0].cell_list_capacity == own[1].cell_list_capacity + 7
    assert np.array_equal(np.asarray(wider[1].idx[:, :own[1].max_occupancy]), np.asarray(lists[1].idx))


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(phis=[]), "empty"),
    (dict(phis=[0.1, 0.1]), "twice"),
    (dict(phis=[0.1], chis=[0.1]), "only meaningful with walls"),
    (dict(phis=[0.6], chis=[0.5], walls=True), "cannot be packed"),
])
def test_plan_refuses_bad_sweeps(kwargs, fragment):
    from dipjax import sweep

    with pytest.raises(ValueError, match=fragment):
        sweep.plan(N, **kwargs)


# ------------------------------------------------------------------------------------ batched runs
@pytest.fixture(scope="module")
def batch_run(tmp_path_factory):
    from dipjax import sweep

    out = tmp_path_factory.mktemp("sweep") / "full"
    members = sweep.plan(N, PHIS)
    res = sweep.run(out, members, 40, chunk_steps=20, **RUN)
    return out, members, res


def test_batch_equals_single_runs(batch_run):
    import dataclasses

    from dipjax import driver, integrate, io, mobility, packing, sweep

    out, members, res = batch_run
    batch = sweep.batch_scene(N, [m.box for m in members], tol=TOL, near_field=False)
    positions = [driver.check_positions(s, packing.pack(s, seed=m.seed)) for m, s in zip(members, batch.members)]
    _, nf, capacity = sweep.init_batch(batch, positions)
    for m, s, x, path in zip(members, batch.members, positions, res.paths):
        # A single run with the same static parameters: the member's Scene (predicted_error, static,
        # set to the batch's), the batch's list layout and capacity, the same chunks of 20 steps
        # with a list rebuild between them, run by the unbatched integrate.advance_frames.
        scene = s.replace(predicted_error=batch.scene.predicted_error)
        state = integrate.init_state(scene, x, None, nf, capacity)
        frames = []
        for _ in range(2):
            state, (pos, vel, _), _, _, _ = integrate.advance_frames(state, scene, 2, 10)
            state = dataclasses.replace(state, nbrs=integrate.rebuild(state.nbrs, integrate.wrap(state.positions, scene),
                                                                      scene.box))
            frames += list(zip(np.asarray(pos), np.asarray(vel)))
        frames.append((np.asarray(state.positions), np.asarray(mobility.velocity(state.positions, state.nbrs.idx,
                                                                                 scene))))
        data = io.read_trajectory(path)
        assert list(data["steps"]) == [0, 10, 20, 30, 40]
        # vmap evaluates the same per-member arithmetic (its conds become selects, whose taken
        # branch is the unbatched one): agreement to round-off, 1e-12 being far above it. (With a
        # list laid out for the member's own box, i.e. driver.simulate, the slot order differs and
        # the runs were measured to agree to ~1e-8 after 40 steps: a contact projection stopping at
        # its 1e-10 tolerance one sweep apart turns round-off into ~1e-10 steps, then amplified.)
        assert np.max(np.abs(data["positions"] - np.stack([f[0] for f in frames]))) < 1e-12
        assert np.max(np.abs(data["velocities"] - np.stack([f[1] for f in frames]))) < 1e-12


def test_vmap_member_loop_equals_the_map_loop(batch_run, tmp_path):
    """The fixture ran under the CPU default, lax.map (each member its own unbatched step); under
    vmap (the accelerators' default) the members step together, their branches kept by
    batching.member_cond. Same per-member arithmetic, so the frames agree to round-off (1e-12: far
    above it, far below a mixed-up member's O(1))."""
    from dipjax import io, sweep

    out, members, _ = batch_run
    assert json.loads((out / "sweep.json").read_text())["groups"][0]["member_loop"] == "map"
    res = sweep.run(tmp_path / "vmap", members, 20, chunk_steps=20, member_loop="vmap", **RUN)
    assert json.loads((tmp_path / "vmap" / "sweep.json").read_text())["groups"][0]["member_loop"] == "vmap"
    for m, path in zip(members, res.paths):
        a, b = io.read_trajectory(out / f"{m.name}.h5"), io.read_trajectory(path)
        assert list(b["steps"]) == [0, 10, 20]
        assert np.max(np.abs(a["positions"][:3] - b["positions"])) < 1e-12
        assert np.max(np.abs(a["velocities"][:3] - b["velocities"])) < 1e-12
    with pytest.raises(ValueError, match="give one of map, vmap"):
        sweep.run(tmp_path / "bad", members, 20, chunk_steps=20, member_loop="pmap", **RUN)


def test_layout_groups_split_by_box_volume_and_keep_the_order():
    from dipjax import sweep

    members = sweep.plan(N, (0.05, 0.3, 0.1, 0.15, 0.32), seeds=1)
    assert sweep.layout_groups(members) == [members]
    # volumes ~1/phi: 0.3 and 0.32 within 1.5, 0.1 and 0.15 within 1.5, 0.05 alone
    groups = sweep.layout_groups(members, 1.6)
    assert [[m.phi for m in g] for g in groups] == [[0.05], [0.3, 0.32], [0.1, 0.15]]
    assert sweep.layout_groups(members, 1e9) == [members]
    # equal volumes (phi fixed) but different shapes: the chi members split by aspect
    confined = sweep.plan(200, (0.1,), chis=(0.2, 0.05, 0.22, 0.06), walls=True)
    assert [[m.chi for m in g] for g in sweep.layout_groups(confined, 1.6)] == [[0.2, 0.22], [0.05, 0.06]]
    for bad in (0.5, float("nan"), True, "2"):
        with pytest.raises(ValueError, match="give a number >= 1"):
            sweep.layout_groups(members, bad)


@pytest.mark.slow  # ~30-57 s on 2 cores (two more batches compiled); test_layout_groups_split_by_box_volume_and_keep_the_order
# is its fast sibling, and the growing test runs two groups in one call
def test_layout_groups_run_as_their_own_batches(batch_run, tmp_path):
    """With layout_ratio the fixture's three members run as two batches ([0.05], [0.1, 0.15]), each
    bit for bit the sweep of its members alone (its own tuning, layout and program)."""
    from dipjax import io, sweep

    _, members, _ = batch_run
    res = sweep.run(tmp_path / "grouped", members, 20, chunk_steps=20, layout_ratio=1.6, **RUN)
    description = json.loads((tmp_path / "grouped" / "sweep.json").read_text())
    assert [g["members"] for g in description["groups"]] == [[members[0].name], [m.name for m in members[1:]]]
    assert [m.name for m in res.members] == [m.name for m in members]
    alone = sweep.run(tmp_path / "alone", members[1:], 20, chunk_steps=20, **RUN)
    for m, path in zip(members[1:], alone.paths):
        a, b = io.read_trajectory(tmp_path / "grouped" / f"{m.name}.h5"), io.read_trajectory(path)
        assert np.array_equal(a["positions"], b["positions"]) and np.array_equal(a["velocities"], b["velocities"])


def test_member_files_are_single_run_files(batch_run):
    from dipjax import analysis, io

    out, members, res = batch_run
    scene = analysis.read_scene(res.paths[1])  # the member's own Scene, as `dipjax run` writes it
    assert float(scene.phi) == pytest.approx(PHIS[1], rel=1e-12)
    assert io.read_trajectory(res.paths[1])["positions"].shape == (5, N, 3)


def test_batch_resume_is_bit_identical(batch_run, tmp_path):
    from dipjax import io, sweep

    out, members, res = batch_run
    part = tmp_path / "part"
    sweep.run(part, members, 20, chunk_steps=20, **RUN)
    with pytest.raises(ValueError, match="were run with member_loop='map'"):  # another program would not be bit-identical
        sweep.run(part, members, 40, chunk_steps=20, resume=True, member_loop="vmap", **RUN)
    sweep.run(part, members, 40, chunk_steps=20, resume=True, **RUN)
    for m in members:
        a, b = io.read_trajectory(out / f"{m.name}.h5"), io.read_trajectory(part / f"{m.name}.h5")
        assert np.array_equal(a["steps"], b["steps"])
        assert np.array_equal(a["positions"], b["positions"]) and np.array_equal(a["velocities"], b["velocities"])


@pytest.mark.slow
def test_growing_while_resuming_continues_the_old_members_and_runs_the_new(batch_run, grown, tmp_path):
    from dipjax import io, sweep

    out, members, _ = batch_run
    part = tmp_path / "part"
    sweep.run(part, members, 20, chunk_steps=20, **RUN)
    # Resumed while growing by a second replica of every point: the unfinished members continue
    # from their checkpoint, the new ones run as a group of their own.
    more = sweep.plan(N, PHIS, seeds=2)
    again = sweep.run(part, more, 40, chunk_steps=20, resume=True, **RUN)
    assert sorted(again.ran) == sorted(m.name for m in more)
    for m in members:  # bit-identical to not stopping
        a, b = io.read_trajectory(out / f"{m.name}.h5"), io.read_trajectory(part / f"{m.name}.h5")
        assert np.array_equal(a["positions"], b["positions"]) and np.array_equal(a["velocities"], b["velocities"])
    # A new member's file does not depend on what else is in the directory: bit for bit the one
    # that growing the finished sweep from the command line wrote (same program, same packing).
    for m in more[1::2]:
        a, b = io.read_trajectory(grown[0] / f"{m.name}.h5"), io.read_trajectory(part / f"{m.name}.h5")
        assert np.array_equal(a["positions"], b["positions"]) and np.array_equal(a["velocities"], b["velocities"])


def _grow_argv(out):
    return ["sweep", "--n", str(N), "--steps", "40", "--save-every", "10", "--checkpoint-every", "20", "--tol", str(TOL),
            "--no-near-field", "--quiet", "--out", str(out), "--phi", *map(str, PHIS)]


@pytest.fixture(scope="module")
def grown(batch_run, tmp_path_factory):
    """The fixture's finished sweep, copied, then grown by a user from the command line (a
    subprocess) by a second replica of every point: (directory, its files' bytes before, the
    completed process)."""
    import shutil
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("grow") / "grown"
    shutil.copytree(batch_run[0], out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    done = subprocess.run([sys.executable, "-m", "dipjax.cli", *_grow_argv(out), "--seeds", "2", "--resume"],
                          capture_output=True, text=True, timeout=900)
    return out, before, done


def test_sweep_grows_from_the_command_line_without_rerunning_its_members(batch_run, grown):
    import json

    from dipjax import driver, io, packing, sweep

    out, before, done = grown
    assert done.returncode == 0, done.stderr[-2000:]
    assert "3 run now (3 already done, untouched)" in done.stdout
    old, new = batch_run[1], sweep.plan(N, PHIS, seeds=2)[1::2]
    for name in [m.name + ".h5" for m in old] + ["sweep.ckpt"]:  # the finished members: not rewritten
        assert (out / name).read_bytes() == before[name], name
    description = json.loads((out / "sweep.json").read_text())
    assert [e["name"] for e in description["members"]] == [m.name for m in old + new]
    assert [g["members"] for g in description["groups"]] == [[m.name for m in old], [m.name for m in new]]
    assert [g["steps_done"] for g in description["groups"]] == [40, 40]
    # The new members started from their own packings (seed 1) and ran every step.
    batch = sweep.batch_scene(N, [m.box for m in new], tol=TOL, near_field=False)
    for m, s in zip(new, batch.members):
        data = io.read_trajectory(out / f"{m.name}.h5")
        assert list(data["steps"]) == [0, 10, 20, 30, 40] and np.all(np.isfinite(data["positions"]))
        assert np.array_equal(data["positions"][0], driver.check_positions(s, packing.pack(s, seed=m.seed)))
    rows = sweep.summarize(out, plot=False)  # the summary reads the grown sweep: one row per member
    assert [r["member"] for r in rows] == [m.name for m in old + new] and {r["steps"] for r in rows} == {40}


@pytest.mark.parametrize("change, fragment", [
    (["--n", "41"], "its n is 40, not 41"),
    (["--walls"], "its walls is False, not True"),
    (["--dt", "0.01"], "its dt is 0.005, not 0.01"),
    (["--steps", "20"], "steps=20 is not allowed"),
    (["--phi", "0.05", "0.1"], "its member phi0.15_seed0 is not in this one"),
    (["--float32-mesh"], "its mesh_dtype is 'float64', not 'float32'"),
])
def test_growing_refuses_a_directory_of_another_sweep_in_one_line(batch_run, tmp_path, capsys, change, fragment):
    import shutil

    from dipjax import cli

    d = tmp_path / "d"
    d.mkdir()
    shutil.copy(batch_run[0] / "sweep.json", d)  # refused before anything else is read or written
    assert cli.main([*_grow_argv(d), *change, "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and len(err.splitlines()) == 1
    assert sorted(p.name for p in d.iterdir()) == ["sweep.json"]


def test_a_sweep_described_before_mesh_dtype_is_the_same_sweep(batch_run, tmp_path, capsys):
    """sweep.json from before sweeps recorded mesh_dtype: its mesh ran in its dtype, so growing it
    with the same options is not refused for mesh_dtype (only for what really differs)."""
    import json

    from dipjax import cli

    d = tmp_path / "old"
    d.mkdir()
    description = json.loads((batch_run[0] / "sweep.json").read_text())
    assert description.pop("mesh_dtype") == "float64"
    (d / "sweep.json").write_text(json.dumps(description))
    assert cli.main([*_grow_argv(d)[:-3], "--phi", "0.05", "0.1", "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "its member phi0.15_seed0 is not in this one" in err and "mesh_dtype" not in err


def test_batch_tuner_passes_a_float32_mesh_to_every_member():
    from dipjax import sweep

    batch = sweep.batch_scene(N, [m.box for m in sweep.plan(N, PHIS)], tol=TOL, near_field=False, mesh_dtype="float32")
    assert batch.scene.mesh_dtype == "float32" and {m.mesh_dtype for m in batch.members} == {"float32"}
    with pytest.raises(ValueError, match="tol=1e-06 is not allowed"):
        sweep.batch_scene(N, [m.box for m in sweep.plan(N, PHIS)], tol=1e-6, near_field=False, mesh_dtype="float32")


def test_nan_in_one_member_names_it_and_keeps_every_file(batch_run, tmp_path, monkeypatch):
    from dipjax import io, sweep

    out, members, res = batch_run
    original = sweep.batch_scene

    def one_bad_dt(*args, **kwargs):  # member 1 gets a time step far too large: it goes unstable
        b = original(*args, **kwargs)
        dt = b.scene.dt.at[1].set(1e4)
        return sweep.BatchScene(b.scene.replace(dt=dt), (b.members[0], b.members[1].replace(dt=dt[1]),
                                                          b.members[2]), b.errors, b.layout)

    monkeypatch.setattr(sweep, "batch_scene", one_bad_dt)
    with pytest.raises(FloatingPointError, match=f"sweep member {members[1].name}"):
        sweep.run(tmp_path / "bad", members, 40, chunk_steps=20, **RUN)
    steps = [io.read_trajectory(tmp_path / "bad" / f"{m.name}.h5")["steps"] for m in members]
    assert list(steps[0]) == [0, 10] and list(steps[2]) == [0, 10]  # the good members' whole chunk
    assert list(steps[1]) == [0]  # the bad member's frames before its first bad step
    arrays, _ = io.load_checkpoint(tmp_path / "bad" / "sweep.ckpt")
    assert np.all(arrays["step"] == 0) and np.all(np.isfinite(arrays["positions"]))


def test_existing_directory_of_another_sweep_is_refused(batch_run):
    from dipjax import sweep

    out, members, _ = batch_run
    with pytest.raises(FileExistsError, match="already holds this sweep"):
        sweep.run(out, members, 40, chunk_steps=20, **RUN)
    with pytest.raises(ValueError, match="different sweep"):
        sweep.run(out, members[:2], 40, chunk_steps=20, resume=True, **RUN)


# ------------------------------------------------------------------------------------ devices
_SHARDED_SCRIPT = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from dipjax import io, sweep
members = sweep.plan(20, [0.03, 0.04, 0.05, 0.06])
run = dict(n=20, save_every=10, chunk_steps=10, tol=1e-3, near_field=False, handle_signals=False)
out = {}
for loop in sweep.MEMBER_LOOPS:
    a = sweep.run(f"{sys.argv[1]}/sharded_{loop}", members, 20, shard_devices=True, member_loop=loop, **run)
    b = sweep.run(f"{sys.argv[1]}/plain_{loop}", members, 20, shard_devices=False, member_loop=loop, **run)
    diff = max(float(np.max(np.abs(io.read_trajectory(p)["positions"] - io.read_trajectory(q)["positions"])))
               for p, q in zip(a.paths, b.paths))
    out[loop] = dict(used=a.devices, plain=b.devices, diff=diff)
print(json.dumps(dict(devices=len(jax.devices()), loops=out)))
"""


@pytest.mark.slow  # ~25-50 s (a subprocess with 2 host devices); test_batch_equals_single_runs is its fast sibling
def test_sharded_batch_equals_unsharded(tmp_path):
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", _SHARDED_SCRIPT, str(tmp_path)], env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["devices"] == 4
    for loop in ("map", "vmap"):
        assert result["loops"][loop]["used"] == 4 and result["loops"][loop]["plain"] == 1
    # Each device runs the same per-member arithmetic (shard_map: a lax.map or vmap of its own
    # members); members never communicate, so the split can only change round-off: XLA compiles a
    # batch of 1 per device apart from a batch of 4, and a contact projection stopping at its 1e-10
    # tolerance one sweep apart turns that into ~1e-10 jumps (measured: 1.1e-16 after 20 steps under
    # both loops, 2e-9 with jit's own partitioning before shard_map). A member mixed up or
    # mis-sharded differs by O(1).
    for loop in ("map", "vmap"):
        assert result["loops"][loop]["diff"] < 1e-7


def test_cli_sweep_interrupted_by_ctrl_c_says_so_and_resumes(tmp_path, capsys):
    """Ctrl-C during `dipjax sweep` (a subprocess): the notice, then one line naming the step and the
    checkpoint, exit 130, no traceback; every member's frames up to the checkpoint stay readable; a resume under
    another member loop is refused in one line, and the plain resume finishes every member."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from dipjax import cli, io

    out = tmp_path / "s"
    args = ["sweep", "--n", "20", "--phi", "0.03", "0.04", "--steps", "3000", "--save-every", "10",
            "--checkpoint-every", "10", "--tol", "1e-3", "--no-near-field", "--quiet", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "dipjax.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    def stepping():  # a checkpoint past step 0: the chunk loop, with its signal guard, is running
        try:
            return int(io.load_checkpoint(out / "sweep.ckpt")[0]["step"][0]) > 0
        except (OSError, KeyError, ValueError):   # not there yet, or being replaced
            return False

    t0 = time.monotonic()
    while not stepping():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < 300
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    last = err.strip().splitlines()[-1]   # after the notice that the signal was received
    assert "Traceback" not in err and len(err.strip().splitlines()) == 2, err
    assert "interrupted by SIGINT" in last and "continue with the same command and --resume" in last
    step = int(io.load_checkpoint(out / "sweep.ckpt")[0]["step"][0])
    assert step < 3000
    for name in ("phi0.03_seed0", "phi0.04_seed0"):
        assert io.last_step(out / f"{name}.h5") == step - 10   # frame `step` is written by the next chunk
    assert cli.main(args + ["--resume", "--member-loop", "vmap"]) == 2
    assert "were run with member_loop='map'" in capsys.readouterr().err
    assert cli.main(args + ["--resume"]) == 0
    for name in ("phi0.03_seed0", "phi0.04_seed0"):
        assert io.read_trajectory(out / f"{name}.h5")["steps"][-1] == 3000


def test_cli_cpu_devices_splits_the_batch(tmp_path):
    """`dipjax sweep --cpu-devices 2` (the user's way to use both cores) runs the batch on two CPU
    devices and says so; a count below 1 gets argparse's usage and one error line, exit status 2. (Equality with one device is test_sharded_batch_equals_unsharded's.)"""
    import os
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "dipjax.cli", "sweep", "--n", "20", "--phi", "0.03", "0.04", "--steps", "20",
           "--save-every", "10", "--tol", "1e-3", "--no-near-field", "--quiet", "--out", str(tmp_path / "s")]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    done = subprocess.run(cmd + ["--cpu-devices", "2"], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "2 device(s)" in done.stdout, done.stdout
    bad = subprocess.run(cmd + ["--cpu-devices", "0", "--force"], env=env, capture_output=True, text=True, timeout=120)
    last = bad.stderr.strip().splitlines()[-1]   # argparse: its usage lines, then the one error line
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "--cpu-devices" in last, bad.stderr


# ------------------------------------------------------------------------------------ summary
def _fake_sweep(directory, values, errors, seeds):
    """A sweep directory whose member files hold given observables (no simulation)."""
    import json

    from dipjax import Scene, io, sweep

    members = sweep.plan(20, [0.05, 0.1], seeds=seeds)
    description = dict(n=20, walls=False, members=[dict(name=m.name, phi=m.phi, chi=None, seed=m.seed,
                                                        box=list(m.box), file=m.name + ".h5") for m in members])
    directory.mkdir()
    (directory / "sweep.json").write_text(json.dumps(description))
    for k, m in enumerate(members):
        if values[k] is None:
            continue  # a member that crashed before writing anything
        scene = Scene.create(20, m.box, dep=False, icep=False)
        with io.TrajectoryWriter(directory / f"{m.name}.h5", scene) as w:
            w.append(0, 0.0, np.zeros((20, 3)), np.zeros((20, 3)))
            w.append(30, 0.15, np.zeros((20, 3)), np.zeros((20, 3)))
            w.write_observable("pressure", np.asarray(values[k]), np.asarray(errors[k]))
            w.write_observable("stress_icep", np.diag([1.0, 2.0, 3.0]) * values[k], np.eye(3) * errors[k])
    return members


def test_summary_rows_and_replica_errors_on_synthetic_data(tmp_path):
    import csv

    from dipjax import sweep

    # two points x three seeds; the last member of the second point never wrote its file
    values = [1.0, 1.2, 1.4, 2.0, 2.6, None]
    errors = [0.01, 0.01, 0.01, 0.5, 0.5, None]
    members = _fake_sweep(tmp_path / "fake", values, errors, seeds=3)
    rows = sweep.summarize(tmp_path / "fake")
    with open(tmp_path / "fake" / "summary.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [r["member"] for r in table] == [m.name for m in members]
    assert list(table[0])[1:6] == ["phi", "chi", "seed", "n", "steps"]
    assert float(table[1]["pressure"]) == 1.2 and float(table[1]["pressure_error"]) == 0.01
    assert float(table[1]["stress_icep_zz"]) == pytest.approx(3.6) and float(table[1]["stress_icep_zz_error"]) == 0.01
    assert int(table[1]["steps"]) == 30
    assert rows[5]["status"].startswith("failed") and np.isnan(rows[5]["pressure"])
    with open(tmp_path / "fake" / "summary_points.csv") as fh:
        points = list(csv.DictReader(fh))
    # point 1: spread 0.2 / sqrt(3) = 0.1155 dominates the pooled block error sqrt(3) 0.01 / 3
    assert float(points[0]["pressure"]) == pytest.approx(1.2)
    assert float(points[0]["pressure_error"]) == pytest.approx(0.2 / np.sqrt(3))
    # point 2 (two surviving replicas): spread |2.6 - 2.0| / sqrt(2) / sqrt(2) = 0.3 is below the
    # pooled block error sqrt(2 * 0.25) / 2 = 0.354, which is kept
    assert int(points[1]["replicas"]) == 2 and float(points[1]["pressure"]) == pytest.approx(2.3)
    assert float(points[1]["pressure_error"]) == pytest.approx(np.sqrt(0.5) / 2)
    assert (tmp_path / "fake" / "summary.png").stat().st_size > 0


# ------------------------------------------------------------------------------------ d/d box
@pytest.mark.slow  # CI time; tests/test_gradients.py checks d/dLz (box-scaled) against finite differences
def test_box_derivative_is_an_affine_deformation():
    # x0 = box * s0 with a traced box, through integrate.rollout with scene.replace(box=...): the
    # list built once (layout = the concrete box) serves every nearby box, so jax.grad in Lz equals
    # a central difference of the same function. phi = 0.05: no contact acts in these 4 steps
    # (asserted), so the function is smooth; the difference's truncation (~h^2 times the third
    # derivative) and round-off (~1e-16 / h) are both below 1e-10 relative at h = 1e-3.
    import jax.numpy as jnp

    from dipjax import Scene, integrate, packing

    scene = Scene.from_phi(N, 0.05, tol=TOL, near_field=False)
    s0 = jnp.asarray(packing.pack(scene, seed=0)) / scene.box
    state = integrate.init_state(scene, scene.box * s0)

    def mean_z2(lz):
        box = scene.box.at[2].set(lz)
        start = integrate.State(box * s0, state.velocity, state.nbrs, state.step, state.key)
        end, flags = integrate.rollout(start, scene.replace(box=box), 4)
        return jnp.mean((end.positions[:, 2] - box[2] / 2) ** 2), flags.max_sweeps

    lz, h = float(scene.box[2]), 1e-3
    assert int(mean_z2(lz)[1]) <= 1  # one contact sweep that finds nothing to resolve
    fd = (mean_z2(lz + h)[0] - mean_z2(lz - h)[0]) / (2 * h)
    assert float(jax.grad(lambda x: mean_z2(x)[0])(lz)) == pytest.approx(float(fd), rel=1e-8)


# ------------------------------------------------------------------------------------ command line
@pytest.mark.parametrize("argv, fragment", [
    (["--phi"], "empty"),
    (["--phi", "0.1", "0.1"], "given twice"),
    (["--phi", "0.6", "--walls", "--chi", "0.5"], "cannot be packed"),
    (["--phi", "0.1", "--chi", "0.1"], "only meaningful with walls"),
    (["--phi", "0.1", "0.2", "--layout-ratio", "0.5"], "give a number >= 1"),
    (["--phi", "0.1", "0.2", "--layout-ratio", "nan"], "give a number >= 1"),
])
def test_sweep_command_refuses_bad_input_in_one_line(argv, fragment, tmp_path, capsys):
    from dipjax import cli

    assert cli.main(["sweep", *argv, "--n", "40", "--steps", "10", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and len(err.splitlines()) == 1
    assert not (tmp_path / "d").exists()


def test_sweep_command_refuses_a_directory_of_another_sweep(tmp_path, capsys):
    import json

    from dipjax import cli

    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "sweep.json").write_text(json.dumps(dict(n=40, members=[])))
    assert cli.main(["sweep", "--phi", "0.1", "--n", "40", "--steps", "50", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert "a different sweep" in err and len(err.splitlines()) == 1
