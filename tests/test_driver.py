"""The host driver (dipjax.driver): interrupts, checkpoints tied to their run, resume checks,
instability and memory guards, input checks. One small scene throughout, so JAX compiles once."""
import os
import shutil
import signal

import h5py
import numpy as np
import pytest

from dipjax import Scene, driver, io, packing

STEPS, SAVE, CHUNK = 120, 20, 40


@pytest.fixture(scope="module")
def scene():
    return Scene.from_phi(60, 0.3, tol=1e-2, near_field=False)


@pytest.fixture(scope="module")
def start(scene):
    return packing.pack(scene, seed=5)


@pytest.fixture(scope="module")
def full(scene, start, tmp_path_factory):
    path = tmp_path_factory.mktemp("full") / "full.h5"
    return driver.simulate(scene, start, STEPS, save_every=SAVE, chunk_steps=CHUNK, out=path,
                           parameters=dict(seed=5))


def _interrupted_run(scene, start, path, at_step, monkeypatch):
    """A run stopped as by a SIGINT arriving during the chunk that ends at `at_step`."""
    save = driver._save_state

    def save_and_signal(p, state, *args):
        save(p, state, *args)
        if int(state.step) == at_step:  # the signal lands while this chunk runs
            driver._active_flag.signum = signal.SIGINT
    monkeypatch.setattr(driver, "_save_state", save_and_signal)
    with pytest.raises(driver.RunInterrupted, match=f"SIGINT at step {at_step}") as info:
        driver.simulate(scene, start, STEPS, save_every=SAVE, chunk_steps=CHUNK, out=path, parameters=dict(seed=5))
    monkeypatch.setattr(driver, "_save_state", save)
    return info.value


@pytest.mark.parametrize("at_step", [0, 80])
def test_interrupt_keeps_frames_and_checkpoint_and_resume_is_bit_identical(scene, start, full, tmp_path,
                                                                           monkeypatch, at_step):
    path = tmp_path / "part.h5"
    stop = _interrupted_run(scene, start, path, at_step, monkeypatch)
    assert stop.step == at_step and stop.checkpoint == str(path) + ".ckpt"
    # the file holds every frame before the checkpoint's step (that frame is written by the next chunk)
    assert io.last_step(path) == (at_step - SAVE if at_step else None)
    resumed = driver.simulate(scene, None, STEPS, save_every=SAVE, out=path, resume=True, parameters=dict(seed=5))
    np.testing.assert_array_equal(resumed.steps, full.steps)
    np.testing.assert_array_equal(resumed.positions, full.positions)  # bit for bit
    np.testing.assert_array_equal(resumed.velocities, full.velocities)


def test_stale_and_foreign_checkpoints_are_never_used(scene, start, tmp_path, monkeypatch):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    _interrupted_run(scene, start, a, 40, monkeypatch)
    _interrupted_run(scene, start, b, 40, monkeypatch)
    assert io.read_run_id(a) != io.read_run_id(b)
    shutil.copy(str(a) + ".ckpt", str(b) + ".ckpt")  # a checkpoint of another run next to b
    with pytest.raises(ValueError, match="belongs to another run"):
        driver.simulate(scene, None, STEPS, save_every=SAVE, out=b, resume=True, parameters=dict(seed=5))
    # a new run over a (overwrite) removes a's checkpoint first; stopped at step 0 it has only its own
    old = io.load_checkpoint(str(a) + ".ckpt")[1]["run_id"]
    with driver.stop_on_signals() as flag:
        flag.signum = signal.SIGTERM
        with pytest.raises(driver.RunInterrupted, match="SIGTERM at step 0"):
            driver.simulate(scene, start, STEPS, save_every=SAVE, chunk_steps=CHUNK, out=a, overwrite=True)
    new = io.load_checkpoint(str(a) + ".ckpt")[1]
    assert new["run_id"] != old and new["run_id"] == io.read_run_id(a)
    with h5py.File(a, "r") as f:
        assert f["particles/all/position/value"].shape[0] == 0


def test_resume_refuses_changed_settings_naming_them(scene, start, tmp_path, monkeypatch):
    path = tmp_path / "run.h5"
    _interrupted_run(scene, start, path, 40, monkeypatch)
    resume = dict(out=path, resume=True)
    with pytest.raises(ValueError, match="save_every=10 differs from the run's save_every=20"):
        driver.simulate(scene, None, STEPS, save_every=10, parameters=dict(seed=5), **resume)
    with pytest.raises(ValueError, match="seed=6 differs from the run's seed=5"):
        driver.simulate(scene, None, STEPS, save_every=SAVE, parameters=dict(seed=6), **resume)
    with pytest.raises(ValueError, match="checkpoint_every=60 differs"):
        driver.simulate(scene, None, STEPS, save_every=SAVE, chunk_steps=60, parameters=dict(seed=5), **resume)
    other = Scene.from_phi(60, 0.3, tol=1e-2, near_field=False, dt=0.004)
    with pytest.raises(ValueError, match=r"different scene: dt is 0.005 there and 0.004 here"):
        driver.simulate(other, None, STEPS, save_every=SAVE, parameters=dict(seed=5), **resume)
    # a foreign or corrupted checkpoint is one clear error, not a KeyError
    with open(str(path) + ".ckpt", "wb") as fh:
        fh.write(b"not hdf5 at all")
    with pytest.raises(ValueError, match="cannot be opened as HDF5"):
        driver.simulate(scene, None, STEPS, save_every=SAVE, parameters=dict(seed=5), **resume)
    os.remove(str(path) + ".ckpt")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        driver.simulate(scene, None, STEPS, save_every=SAVE, parameters=dict(seed=5), **resume)


def test_existing_output_is_refused_unless_overwrite(scene, start, tmp_path):
    path = tmp_path / "precious.h5"
    with h5py.File(path, "w") as f:
        f["precious"] = np.arange(5)
    with pytest.raises(FileExistsError, match=r"not a dipjax run \(HDF5 holding: precious\)"):
        driver.simulate(scene, start, STEPS, save_every=SAVE, out=path)
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["precious"][()], np.arange(5))


def test_too_large_dt_is_stopped_naming_the_step(scene, start):
    fast = Scene.from_phi(60, 0.3, tol=1e-2, near_field=False, dt=5.0)
    with pytest.warns(UserWarning, match="likely unstable: use dt <="):
        with pytest.raises(driver.UnstableRunError, match=r"unstable at step \d+ .*use dt <= 0\.\d"):
            driver.simulate(fast, start, STEPS, save_every=SAVE, chunk_steps=CHUNK)


def test_healthy_run_reports_its_health(full):
    # default dt: spheres move ~1e-3 radii per step, contact leaves < 1e-9 (float64 projection tolerance 1e-10)
    assert 0 < full.health["max_displacement"] < 0.02
    assert full.health["max_overlap"] < 1e-9 and full.health["contact_capped_chunks"] == 0


def test_memory_estimate_refuses_a_billion_spheres():
    # the estimate is a closed-form count; a Scene of 1e9 spheres is cheap to build (no arrays)
    huge = Scene.from_phi(10**9, 0.3)
    need = sum(driver.memory_estimate(huge).values())
    assert need > 1e12  # > 1 TB: at least 3 positions x 8 bytes x 1e9 x the ~100 listed neighbours
    with pytest.raises(ValueError, match=r"n=1000000000 needs about .* GB .* GB of memory is available"):
        driver.check_memory(huge)


def test_default_checkpoint_interval_is_deterministic_and_bounded():
    assert driver.default_checkpoint_every(1000, 50) == 750  # 30 s at 4e-5 s per sphere-step
    assert driver.default_checkpoint_every(10**6, 50) == 50  # never below one frame
    assert driver.default_checkpoint_every(400, 7) % 7 == 0


def test_bad_positions_are_named(scene, start):
    twins = start.copy()
    twins[7] = twins[3]
    with pytest.raises(ValueError, match="spheres 3 and 7 have coincident centres"):
        driver.simulate(scene, twins, 20, save_every=10)
    with pytest.raises(ValueError, match="float64 resolves only"):
        driver.simulate(scene, start + 1e12, 20, save_every=10)
    with pytest.raises(ValueError, match="positions must be an array of numbers"):
        driver.simulate(scene, "abc", 20, save_every=10)
    # an offset of whole box lengths is wrapped on input: same check, same start
    shifted = start + 3 * np.asarray(scene.box)
    np.testing.assert_allclose(driver.check_positions(scene, shifted), start, atol=1e-12)


@pytest.mark.parametrize("kwargs, fragment", [(dict(steps="abc"), "steps='abc'"), (dict(save_every=2.5), "save_every=2.5"),
                                              (dict(parameters=[1]), "parameters must be a dict")])
def test_wrong_types_name_the_parameter(scene, start, kwargs, fragment):
    args = dict(steps=20, save_every=10) | kwargs
    with pytest.raises(ValueError, match=fragment):
        driver.simulate(scene, start, args.pop("steps"), **args)


def test_on_chunk_sees_every_chunk_with_its_health_and_frames(scene, start, full):
    seen = []
    traj = driver.simulate(scene, start, STEPS, save_every=SAVE, chunk_steps=CHUNK,
                           on_chunk=lambda step, health, pos: seen.append((step, health, pos.shape)))
    assert [s for s, _, _ in seen] == [40, 80, 120]
    assert all(shape == (CHUNK // SAVE, 60, 3) for _, _, shape in seen)
    # the run's health is the maximum over its chunks
    assert max(h["max_overlap"] for _, h, _ in seen) == traj.health["max_overlap"]
    assert max(h["max_sweeps"] for _, h, _ in seen) == traj.health["max_sweeps"] >= 1
    np.testing.assert_array_equal(traj.positions, full.positions)  # a file or none: the same bits


def test_a_signal_during_the_last_chunk_is_raised_again_after_the_run_is_saved(scene, start, full, tmp_path):
    # A stop request that lands in the last chunk cannot stop the run early (it is done), but it
    # must not be lost: simulate saves the complete run, then re-raises the signal to the handlers
    # it found (here Python's default SIGINT handler: KeyboardInterrupt).
    path = tmp_path / "last.h5"

    def request_stop(step, health, pos):
        if step == STEPS:
            driver._active_flag.signum = signal.SIGINT
    # the handler simulate finds is the one in place: make it Python's default whatever ran before
    # (in the full suite something left another one, and no KeyboardInterrupt came)
    assert driver._active_flag is None, "a driver's signal guard was left open"
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            driver.simulate(scene, start, STEPS, save_every=SAVE, chunk_steps=CHUNK, out=path, on_chunk=request_stop,
                            parameters=dict(seed=5))
    finally:
        signal.signal(signal.SIGINT, previous)
    data = io.read_trajectory(path)
    np.testing.assert_array_equal(data["steps"], full.steps)
    np.testing.assert_array_equal(data["positions"], full.positions)


def test_resume_of_a_corrupted_run_file_is_one_clear_error(scene, start, tmp_path, monkeypatch):
    path = tmp_path / "torn.h5"
    _interrupted_run(scene, start, path, 40, monkeypatch)
    size = os.path.getsize(path)
    with open(path, "r+b") as fh:  # a torn file: its second half is gone
        fh.truncate(size // 2)
    with pytest.raises(ValueError, match="cannot be opened as HDF5"):
        driver.simulate(scene, None, STEPS, save_every=SAVE, out=path, resume=True, parameters=dict(seed=5))
    with h5py.File(path, "w") as f:  # a foreign HDF5 file in its place
        f["something"] = 1
    with pytest.raises(ValueError, match="is not a dipjax H5MD trajectory"):
        driver.simulate(scene, None, STEPS, save_every=SAVE, out=path, resume=True, parameters=dict(seed=5))


def test_resume_with_more_steps_drops_what_analyze_wrote(scene, start, tmp_path):
    """A file analysed and then continued to more steps must not keep the shorter run's results."""
    import dipjax

    path = tmp_path / "run.h5"
    driver.simulate(scene, start, 2 * SAVE, save_every=SAVE, out=path, parameters=dict(seed=5))
    dipjax.analyze(str(path), observables=("msd",), skip=0)
    assert "msd" in io.read_observables(path)
    driver.simulate(scene, None, 4 * SAVE, save_every=SAVE, out=path, resume=True, parameters=dict(seed=5))
    assert "msd" not in io.read_observables(path)
    assert list(io.read_trajectory(path)["steps"]) == [0, SAVE, 2 * SAVE, 3 * SAVE, 4 * SAVE]
