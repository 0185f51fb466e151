"""H5MD trajectories, observables and checkpoints: round trips, interruption, resume, layout."""
import os
import shutil
import subprocess
import sys
import textwrap

import h5py
import jax
import numpy as np
import pytest

import dipjax
from dipjax import io
from dipjax.scene import Scene

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def scene():
    return Scene.create(16, (12.0, 12.0, 12.0), tol=1e-3)


@pytest.fixture(scope="module")
def wall_scene():
    return Scene.create(16, (12.0, 12.0, 12.0), tol=1e-3, walls=True, dtype="float32")


def frames(n, t, seed=0, dtype=np.float64):
    rng = np.random.default_rng(seed)
    return (rng.uniform(0, 12, (t, n, 3)).astype(dtype), rng.normal(size=(t, n, 3)).astype(dtype))


def assert_scene_equal(a: Scene, b: Scene):
    for name in io._TRACED:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    for name in io._STATIC:
        x, y = getattr(a, name), getattr(b, name)
        assert type(x) is type(y) and x == y, name


@pytest.mark.parametrize("which", ["scene", "wall_scene"])
def test_scene_dict_round_trip(which, request):
    s = request.getfixturevalue(which)
    back = io.scene_from_dict(io.scene_to_dict(s))
    assert_scene_equal(s, back)
    # same static part: the rebuilt Scene hits the same jit cache entry
    assert jax.tree_util.tree_structure(s) == jax.tree_util.tree_structure(back)


@pytest.mark.parametrize("which", ["scene", "wall_scene"])
def test_scene_written_before_mesh_dtype_reads_with_the_mesh_in_its_dtype(which, request, tmp_path):
    """Files and checkpoints from before Scene.mesh_dtype: the mesh ran in the scene's dtype. A run
    file without the key, read back, gives that scene (so a resume of such a run matches)."""
    s = request.getfixturevalue(which)
    old = io.scene_to_dict(s)
    del old["mesh_dtype"]
    assert_scene_equal(io.scene_from_dict(old), s)
    assert io.scene_from_dict(old).mesh_dtype == s.dtype
    with io.TrajectoryWriter(tmp_path / "old.h5", s):
        pass
    with h5py.File(tmp_path / "old.h5", "a") as f:
        del f["parameters/scene"].attrs["mesh_dtype"]
    assert_scene_equal(io.read_trajectory(tmp_path / "old.h5")["scene"], s)
    with io.TrajectoryWriter(tmp_path / "old.h5", s, mode="a"):  # appending (a resume) takes it as the same scene
        pass
    mixed = s.replace(mesh_dtype="float32") if s.dtype == "float64" else None
    if mixed is not None:  # and a float32 mesh survives the round trip
        assert io.scene_from_dict(io.scene_to_dict(mixed)).mesh_dtype == "float32"


def test_scene_from_dict_rejects_wrong_keys(scene):
    d = io.scene_to_dict(scene)
    del d["xi"]
    with pytest.raises(ValueError, match="missing \\['xi'\\]"):
        io.scene_from_dict(d)


def test_trajectory_round_trip_and_layout(tmp_path, scene):
    path = tmp_path / "run.h5"
    pos, vel = frames(scene.n, 5)
    params = {"seed": 3, "phi": 0.3, "note": "test", "nested": {"a": [1, 2, 3], "flag": True}}
    with io.TrajectoryWriter(path, scene, parameters=params) as w:
        for t in range(5):
            w.append(10 * t, 0.05 * t, pos[t], vel[t])
        w.write_observable("msd", np.arange(4.0), error=np.full(4, 0.1), step=np.arange(4), time=np.arange(4.0))
        w.write_observable("msd", np.arange(3.0))  # overwrite
    d = io.read_trajectory(path)
    assert np.array_equal(d["positions"], pos) and np.array_equal(d["velocities"], vel)
    assert d["positions"].dtype == np.float64
    assert np.array_equal(d["steps"], 10 * np.arange(5)) and d["steps"].dtype == np.int64
    assert np.allclose(d["times"], 0.05 * np.arange(5))
    assert np.array_equal(d["box"], np.asarray(scene.box))
    assert d["boundary"] == ["periodic"] * 3
    user = d["parameters"]["user"]
    nested = user.pop("nested")
    assert user == {"seed": 3, "phi": 0.3, "note": "test"}
    assert nested["flag"] is True and nested["a"].tolist() == [1, 2, 3]  # numeric lists come back as arrays
    assert d["parameters"]["dipjax_version"] == dipjax.__version__
    assert_scene_equal(d["scene"], scene)
    obs = io.read_observables(path)
    assert np.array_equal(obs["msd"]["value"], np.arange(3.0)) and obs["msd"]["error"] is None
    # H5MD 1.1 required metadata, checked by hand against the specification
    with h5py.File(path, "r") as f:
        assert list(f["h5md"].attrs["version"]) == [1, 1]
        assert f["h5md/author"].attrs["name"]
        assert f["h5md/creator"].attrs["name"] == "dipjax"
        assert f["h5md/creator"].attrs["version"] == dipjax.__version__
        box = f["particles/all/box"]
        assert box.attrs["dimension"] == 3
        assert [b.decode() if isinstance(b, bytes) else b for b in box.attrs["boundary"]] == ["periodic"] * 3
        for name in ("position", "velocity", "box/edges"):
            g = f["particles/all/" + name]
            assert set(g) == {"value", "step", "time"}
            assert g["value"].maxshape[0] is None and g["value"].chunks is not None
            assert g["step"].dtype.kind == "i" and g["time"].dtype.kind == "f"
            assert g["value"].shape[0] == g["step"].shape[0] == g["time"].shape[0] == 5


def test_walls_boundary_and_float32(tmp_path, wall_scene):
    path = tmp_path / "walls.h5"
    pos, vel = frames(wall_scene.n, 2, dtype=np.float32)
    with io.TrajectoryWriter(path, wall_scene) as w:
        w.append(0, 0.0, pos[0], vel[0])
        w.append(1, 0.1, pos[1], vel[1])
    d = io.read_trajectory(path)
    assert d["boundary"] == ["periodic", "periodic", "none"]
    assert d["positions"].dtype == np.float32 and np.array_equal(d["positions"], pos)
    assert_scene_equal(d["scene"], wall_scene)


def test_bad_arguments(tmp_path, scene):
    with pytest.raises(ValueError, match="mode"):
        io.TrajectoryWriter(tmp_path / "x.h5", scene, mode="r")
    with io.TrajectoryWriter(tmp_path / "x.h5", scene) as w:
        with pytest.raises(ValueError, match="positions has shape"):
            w.append(0, 0.0, np.zeros((3, 3)), np.zeros((scene.n, 3)))
        w.append(5, 0.0, np.zeros((scene.n, 3)), np.zeros((scene.n, 3)))
        with pytest.raises(ValueError, match="must exceed the last stored step 5"):
            w.append(5, 0.0, np.zeros((scene.n, 3)), np.zeros((scene.n, 3)))
    with pytest.raises(TypeError, match="None"):
        io.TrajectoryWriter(tmp_path / "y.h5", scene, parameters={"a": None})
    other = Scene.create(16, (12.0, 12.0, 12.0), tol=1e-3, dt=0.001)
    with pytest.raises(ValueError, match="different scene: dt"):
        io.TrajectoryWriter(tmp_path / "x.h5", other, mode="a")
    more = Scene.create(17, (12.0, 12.0, 12.0), tol=1e-3)
    with pytest.raises(ValueError, match="holds 16 particles, the scene has n=17"):  # not a closed-file error
        io.TrajectoryWriter(tmp_path / "x.h5", more, mode="a")


def test_append_mode_continues(tmp_path, scene):
    path = tmp_path / "run.h5"
    pos, vel = frames(scene.n, 6)
    with io.TrajectoryWriter(path, scene, parameters={"seed": 1}) as w:
        for t in range(3):
            w.append(t, 0.1 * t, pos[t], vel[t])
    with io.TrajectoryWriter(path, scene, parameters={"resumed": True}, mode="a") as w:
        assert w.last_step == 2
        for t in range(3, 6):
            w.append(t, 0.1 * t, pos[t], vel[t])
    d = io.read_trajectory(path)
    assert np.array_equal(d["positions"], pos) and np.array_equal(d["steps"], np.arange(6))
    assert d["parameters"]["user"] == {"seed": 1, "resumed": True}


def test_truncate_to_step_then_resume_without_duplicates(tmp_path, scene):
    path = tmp_path / "run.h5"
    pos, vel = frames(scene.n, 8)
    with io.TrajectoryWriter(path, scene) as w:
        for t in range(6):  # the run got to step 50, its last checkpoint was at step 30
            w.append(10 * t, t * 1.0, pos[t], vel[t])
    assert io.truncate_to_step(path, 30) == 4
    with io.TrajectoryWriter(path, scene, mode="a") as w:
        for t in range(4, 8):
            w.append(10 * t, t * 1.0, pos[t], vel[t])
    d = io.read_trajectory(path)
    assert np.array_equal(d["steps"], 10 * np.arange(8))
    assert np.array_equal(d["positions"], pos) and np.array_equal(d["velocities"], vel)
    with h5py.File(path, "r") as f:
        assert f["particles/all/box/edges/value"].shape == (8, 3)


def test_unclosed_writer_leaves_readable_file(tmp_path, scene):
    """Frames appended before an interruption survive it (the writer flushes after every frame)."""
    path = tmp_path / "run.h5"
    pos, vel = frames(scene.n, 3)
    w = io.TrajectoryWriter(path, scene)
    for t in range(3):
        w.append(t, 0.1 * t, pos[t], vel[t])
    copy = tmp_path / "copy.h5"  # what is on disk while the writer is still open
    shutil.copy(path, copy)
    d = io.read_trajectory(copy)
    assert np.array_equal(d["positions"], pos)
    del w
    d = io.read_trajectory(path)
    assert np.array_equal(d["positions"], pos)


def test_file_open_for_writing_elsewhere_is_named_as_such(tmp_path, scene):
    """A trajectory that a running process holds open for writing (HDF5's file lock) is reported as
    that, with what to do, not as a corrupted file; `dipjax analyze` says it in one line, exit 2."""
    path = tmp_path / "running.h5"
    with io.TrajectoryWriter(path, scene) as w:
        pos, vel = frames(scene.n, 1)
        w.append(0, 0.0, pos[0], vel[0])
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time, h5py
        f = h5py.File({str(path)!r}, "a")
        print("open", flush=True)
        time.sleep(60)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(ValueError, match="open for writing in another process"):
            io.last_step(path)
        cli = subprocess.run([sys.executable, "-m", "dipjax.cli", "analyze", str(path)], capture_output=True,
                             text=True, timeout=120, env=dict(os.environ, JAX_PLATFORMS="cpu"))
        lines = cli.stderr.strip().splitlines()
        assert cli.returncode == 2 and len(lines) == 1 and "open for writing in another process" in lines[0], cli.stderr
    finally:
        holder.kill()
        holder.wait()
    assert io.last_step(path) == 0  # readable again once the writer is gone


def test_killed_process_leaves_readable_file(tmp_path):
    """A process that dies (os._exit: no close, no cleanup) after 3 appends leaves 3 frames."""
    path = tmp_path / "killed.h5"
    code = textwrap.dedent(f"""
        import os, jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        from dipjax import io
        from dipjax.scene import Scene
        s = Scene.create(8, (10.0, 10.0, 10.0), tol=1e-3)
        w = io.TrajectoryWriter({str(path)!r}, s)
        for t in range(3):
            w.append(t, 0.1 * t, np.full((8, 3), t, float), np.zeros((8, 3)))
        os._exit(1)
    """)
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
               JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stderr
    d = io.read_trajectory(path)
    assert d["positions"].shape == (3, 8, 3) and np.array_equal(d["positions"][2], np.full((8, 3), 2.0))


def test_checkpoint_round_trip_bit_identical(tmp_path):
    key = np.asarray(jax.random.key_data(jax.random.PRNGKey(42)))
    arrays = {
        "key": key,
        "positions": np.random.default_rng(0).normal(size=(7, 3)),
        "velocity32": np.random.default_rng(1).normal(size=(7, 3)).astype(np.float32),
        "nbr_idx": np.arange(21, dtype=np.int32).reshape(7, 3),
        "step": np.asarray(1234, dtype=np.int64),
        "mask": np.array([True, False]),
        "weird": np.array([np.nan, -0.0, np.inf, 5e-324]),
    }
    attrs = {"step": 1234, "time": 6.17, "seed": 7, "scene": {"n": 7, "dtype": "float64"}, "tag": "ok"}
    path = tmp_path / "ckpt.h5"
    io.save_checkpoint(path, arrays, attrs)
    back, battrs = io.load_checkpoint(path)
    assert set(back) == set(arrays)
    for k, a in arrays.items():
        b = back[k]
        assert b.dtype == a.dtype and b.shape == a.shape and a.tobytes() == b.tobytes(), k
    assert battrs == attrs
    assert back["key"].dtype == np.uint32
    # overwrite: atomic replace, no temporary files left behind
    io.save_checkpoint(path, {"x": np.ones(2)}, {})
    assert set(io.load_checkpoint(path)[0]) == {"x"}
    assert os.listdir(tmp_path) == ["ckpt.h5"]


def test_failed_checkpoint_keeps_old_one(tmp_path):
    path = tmp_path / "ckpt.h5"
    io.save_checkpoint(path, {"x": np.arange(3)}, {"step": 1})
    with pytest.raises(TypeError, match="dtype"):
        io.save_checkpoint(path, {"x": np.arange(3), "bad": np.array(["a"], dtype=object)}, {"step": 2})
    arrays, attrs = io.load_checkpoint(path)
    assert attrs == {"step": 1} and np.array_equal(arrays["x"], np.arange(3))
    assert os.listdir(tmp_path) == ["ckpt.h5"]


def test_mdanalysis_reads_trajectory(tmp_path, scene):
    """An independent H5MD reader (MDAnalysis) reads positions, velocities, box, steps and times."""
    pytest.importorskip("MDAnalysis")
    from MDAnalysis.coordinates.H5MD import H5MDReader

    path = tmp_path / "run.h5"
    pos, vel = frames(scene.n, 4)
    with io.TrajectoryWriter(path, scene, parameters={"seed": 0}) as w:
        for t in range(4):
            w.append(100 * t, 0.5 * t, pos[t], vel[t])
    # convert_units=False: lengths are sphere radii, not a unit MDAnalysis can convert.
    r = H5MDReader(str(path), convert_units=False)
    try:
        assert r.n_atoms == scene.n and r.n_frames == 4
        for t, ts in enumerate(r):
            # MDAnalysis keeps coordinates in float32: compare at float32 resolution.
            np.testing.assert_allclose(ts.positions, pos[t], rtol=1e-6, atol=1e-5)
            np.testing.assert_allclose(ts.velocities, vel[t], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(ts.dimensions, [12.0, 12.0, 12.0, 90.0, 90.0, 90.0])
            assert ts.data["step"] == 100 * t and ts.time == pytest.approx(0.5 * t)
    finally:
        r.close()
