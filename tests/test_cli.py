"""The `dipjax` command as a user meets it: each case runs the command in a subprocess."""
import os
import signal
import subprocess
import sys

import pytest

ENV = dict(os.environ, PYTHONWARNINGS="ignore", JAX_PLATFORMS="cpu")


def _dipjax(*args, timeout=300, cwd=None):
    return subprocess.run([sys.executable, "-m", "dipjax.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=cwd)


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["run", "--n", "abc"], ["run", "--phi", "0"],
                                  ["run", "--steps", "-3"], ["run", "--dt", "nan"], ["bogus"]])
def test_parsing_and_argument_errors_do_not_import_jax(argv):
    # --help and argument errors must answer before anything imports JAX (the slow part of startup)
    code = ("import sys\nfrom dipjax import cli\ntry:\n    cli.main(%r)\nexcept SystemExit:\n    pass\n"
            "print('JAX_IMPORTED' if 'jax' in sys.modules else 'NO_JAX')" % (argv,))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=60)
    assert res.stdout.strip().endswith("NO_JAX"), res.stdout + res.stderr
    assert "Traceback" not in res.stderr


# One small run shape for every simulation below (JAX compiles it once per process; subprocesses
# share a persistent compilation cache).
RUN = ["run", "--n", "60", "--phi", "0.3", "--steps", "300", "--save-every", "10", "--checkpoint-every", "50",
       "--tol", "1e-2", "--no-near-field", "--seed", "3", "--quiet"]


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory):
    folder = tmp_path_factory.mktemp("jax_cache")
    return dict(ENV, JAX_COMPILATION_CACHE_DIR=str(folder), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run, through the command's own code in this process."""
    from dipjax import cli, io

    path = tmp_path_factory.mktemp("reference") / "ref.h5"
    assert cli.main(RUN + ["--out", str(path)]) == 0
    return io.read_trajectory(path)


def _one_error_line(res, *fragments):
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert any(all(f in line for f in fragments) for line in lines), res.stderr


def test_out_never_replaces_an_existing_file_without_force(tmp_path):
    import h5py
    import numpy as np

    precious = tmp_path / "precious.h5"
    with h5py.File(precious, "w") as f:
        f["precious"] = np.arange(7)
    _one_error_line(_dipjax(*RUN, "--out", precious), "not a dipjax run", "precious", "--force")
    _one_error_line(_dipjax(*RUN, "--out", precious, "--resume"), "not a dipjax run")
    with h5py.File(precious, "r") as f:
        np.testing.assert_array_equal(f["precious"][()], np.arange(7))


def _start(args, env):
    return subprocess.Popen([sys.executable, "-m", "dipjax.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


def _wait_for(path, proc, timeout=300):
    import time

    t0 = time.monotonic()
    while not os.path.exists(path):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


def _assert_resumes_bit_identically(path, reference, capsys):
    import numpy as np

    from dipjax import cli, io

    assert cli.main(RUN + ["--out", str(path), "--resume"]) == 0, capsys.readouterr().err
    got = io.read_trajectory(path)
    np.testing.assert_array_equal(got["steps"], reference["steps"])
    np.testing.assert_array_equal(got["positions"], reference["positions"])  # bit for bit
    np.testing.assert_array_equal(got["velocities"], reference["velocities"])


@pytest.mark.parametrize("signum", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)])
def test_signal_saves_checkpoint_and_resume_reproduces_the_run(tmp_path, cache_env, reference, capsys, signum):
    from dipjax import cli, io

    path = tmp_path / "run.h5"
    proc = _start(RUN + ["--out", path], cache_env)
    _wait_for(path, proc)  # interrupted as soon as its file appears
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err and "continue with the same command and --resume" in err
    step = io.load_checkpoint(str(path) + ".ckpt")[0]["step"]
    assert io.last_step(path) == (int(step) - 10 if step else None)  # every frame before the checkpoint
    # a resume that would change the run is refused, naming the field
    assert cli.main(RUN[:-3] + ["--seed", "4", "--quiet", "--out", str(path), "--resume"]) == 2
    assert "seed=4 differs from the run's seed=3" in capsys.readouterr().err
    changed = [a if a != "10" else "20" for a in RUN]  # --save-every 20 (and --checkpoint-every 50 -> invalid)
    changed[changed.index("--checkpoint-every") + 1] = "60"
    assert cli.main(changed + ["--out", str(path), "--resume"]) == 2
    assert "save_every=20 differs from the run's save_every=10" in capsys.readouterr().err
    _assert_resumes_bit_identically(path, reference, capsys)


def _kill_and_resume(tmp_path, cache_env, reference, capsys, delay):
    import time

    import h5py

    path = tmp_path / f"killed_{delay:.2f}.h5"
    proc = _start(RUN + ["--out", path], cache_env)
    _wait_for(path, proc)
    time.sleep(delay)
    proc.kill()
    proc.communicate(timeout=60)
    with h5py.File(path, "r"):
        pass  # the file still opens
    _assert_resumes_bit_identically(path, reference, capsys)


def test_sigkill_leaves_a_resumable_file(tmp_path, cache_env, reference, capsys):
    # once the file exists the run compiles and runs ~6 chunks; 1.5 s in lands in its first chunks
    _kill_and_resume(tmp_path, cache_env, reference, capsys, 1.5)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_sigkill_at_random_moments_leaves_a_resumable_file(tmp_path, cache_env, reference, capsys, seed):
    import random

    _kill_and_resume(tmp_path, cache_env, reference, capsys, random.Random(seed).uniform(0.0, 15.0))


@pytest.mark.slow  # ~19 s under load (a fresh subprocess run)
def test_sigint_storm_after_the_run_completes_is_ignored(tmp_path, cache_env):
    # SIGINTs from the summary line until the process has gone land in interpreter teardown, where a
    # handler once raised (an ignored-exception traceback); the finished run must exit 0 and say nothing
    import time

    from dipjax import io

    path = tmp_path / "done.h5"
    proc = _start([a if a != "300" else "100" for a in RUN] + ["--out", path], cache_env)
    summary = proc.stdout.readline()  # printed once the run's work is done
    sent = 0
    while proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        sent += 1
        time.sleep(0.005)
    _, err = proc.communicate(timeout=60)
    assert "finished" in summary and sent > 0
    assert proc.returncode == 0 and "Traceback" not in err and "Exception ignored" not in err, err
    assert io.last_step(path) == 100


def test_too_large_dt_stops_naming_the_step_and_a_dt(tmp_path, cache_env):
    res = _dipjax(*[a if a != "300" else "100" for a in RUN], "--dt", "5", "--out", tmp_path / "fast.h5")
    assert "warning: dt=5 moves a sphere" in res.stderr
    _one_error_line(res, "unstable at step", "use dt <=")


def test_float32_mesh_runs_is_recorded_and_is_checked_on_resume(tmp_path, cache_env):
    """--float32-mesh: a run whose file records mesh_dtype float32; a resume without the flag is
    refused in one line naming it; bad combinations get one line and exit 2."""
    from dipjax import io

    short = [a if a != "300" else "50" for a in RUN]
    path = tmp_path / "mesh32.h5"
    res = _dipjax(*short, "--float32-mesh", "--out", path)
    assert res.returncode == 0, res.stderr
    assert io.read_trajectory(path)["scene"].mesh_dtype == "float32"
    _one_error_line(_dipjax(*[a if a != "50" else "100" for a in short], "--out", path, "--resume"),
                    "mesh_dtype is 'float32' there and 'float64' here")
    _one_error_line(_dipjax(*short, "--float32-mesh", "--float32", "--out", tmp_path / "both.h5"),
                    "--float32-mesh is not allowed with --float32")
    _one_error_line(_dipjax(*[a if a != "1e-2" else "1e-6" for a in short], "--float32-mesh", "--out",
                            tmp_path / "tight.h5"), "tol=1e-06 is not allowed", "float32 mesh")
    assert not os.path.exists(tmp_path / "both.h5") and not os.path.exists(tmp_path / "tight.h5")


def test_memory_estimate_refuses_a_billion_spheres(tmp_path):
    _one_error_line(_dipjax("run", "--n", "1000000000", "--out", tmp_path / "huge.h5"),
                    "n=1000000000 needs about", "GB of memory is available")
    assert not os.path.exists(tmp_path / "huge.h5")


def test_no_driving_warns_that_nothing_moves(tmp_path):
    res = _dipjax("run", "--n", "60", "--steps", "0", "--no-dep", "--no-icep", "--quiet", "--out", tmp_path / "still.h5")
    assert res.returncode == 0, res.stderr
    assert "warning: DEP and ICEP are both off: no velocity drives the spheres" in res.stderr


def test_ctrl_c_while_starting_is_one_line(tmp_path):
    import time

    proc = _start(["run", "--out", tmp_path / "never.h5"], ENV)
    time.sleep(1.0)  # inside `import jax` (several seconds here)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err
    # one line (two if the signal lands after JAX loaded: the stop notice, then the exit message)
    lines = err.strip().splitlines()
    assert 1 <= len(lines) <= 2 and all(line.startswith("dipjax") for line in lines) and "interrupted" in lines[-1]


def test_run_and_sweep_help_list_every_option_as_an_option():
    """`sweep` shares `run`'s options through a parent parser: neither help may show an option as a
    positional argument (argparse's conflict resolution on shared actions once did)."""
    import subprocess
    import sys

    for command, expected in (("run", ("--phi PHI", "--seed SEED", "--out OUT", "--force")),
                              ("sweep", ("--phi [PHI ...]", "--seeds SEEDS", "--out OUT"))):
        out = subprocess.run([sys.executable, "-m", "dipjax.cli", command, "--help"], capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        assert "positional arguments" not in out.stdout, out.stdout
        for option in expected:
            assert option in out.stdout, (command, option)
