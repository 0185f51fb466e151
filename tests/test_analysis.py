"""analyze(): observables of a run, error bars, H5 output, skipping unrequested work; replicas;
input checks; the CLI (bad input from a subprocess, as the user meets it)."""
import os
import shutil
import subprocess
import sys
import warnings

import h5py
import numpy as np
import pytest

import dipjax
import benchmark_scripts
from dipjax import Scene, analysis, cli, io, packing


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("run") / "run.h5"
    scene = Scene.from_phi(60, 0.3, tol=1e-3, dt=0.01)
    traj = dipjax.simulate(scene, packing.pack(scene, seed=1), 400, save_every=10, out=path)
    return scene, traj, path


@pytest.fixture(scope="module")
def analyzed(run):
    scene, traj, path = run
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = dipjax.analyze(traj, scene, skip=100, out=path, bins=(20, 20))
    return res, [str(w.message) for w in caught]


def test_analyze_all_observables(run, analyzed):
    scene, traj, path = run
    res, _ = analyzed
    assert set(res) == set(analysis.default_observables(scene))
    assert not {"pressure_in_slab", "pressure_wall"} & set(res)      # about walls: this run has none
    for name in ("stress_icep", "stress_h", "stress_p"):
        assert res[name]["value"].shape == (3, 3) and np.all(np.isfinite(res[name]["error"]))
    # S^H is traceless frame by frame, so its mean is too (to round-off)
    assert abs(np.trace(res["stress_h"]["value"])) < 1e-10
    # S^ICEP lives only in the field's row and column
    assert np.all(res["stress_icep"]["value"][:2, :2] == 0)
    assert np.isfinite(res["pressure"]["value"]) and res["pressure"]["error"] >= 0
    assert res["msd"]["value"].shape[1] == 3 and res["vacf"]["value"][0, 0] == pytest.approx(1.0)
    assert res["mean_gap"]["value"] > 0
    with h5py.File(path, "r") as f:
        for name in analysis.default_observables(scene):
            assert "value" in f[f"observables/{name}"]
        assert f["observables/pressure/step"][()] == 400


def test_pressures_are_the_papers_and_the_contact_part(analyzed):
    res, _ = analyzed
    tr = {k: np.trace(res[f"stress_{k}"]["value"]) for k in ("icep", "h", "p")}
    # the mean of a linear function of each frame's stresses is that function of the mean stresses
    np.testing.assert_allclose(res["pressure"]["value"], -(tr["icep"] + tr["h"]) / 3, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res["pressure_contact"]["value"], -tr["p"] / 3, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res["pressure_total"]["value"],
                               res["pressure"]["value"] + res["pressure_contact"]["value"], rtol=1e-12, atol=1e-15)
    # repulsive contacts: a positive contact pressure
    assert res["pressure_contact"]["value"] > 0
    for name in ("pressure", "pressure_contact", "pressure_total"):
        r = res[name]
        assert r["error"] > 0 and r["tau"] >= 1 and isinstance(r["converged"], bool)
        assert r["steps_needed"] == r["frames_needed"] * 10      # frames every 10 steps


def test_every_observable_explains_itself_in_the_file(run, analyzed):
    scene, _, path = run
    res, _ = analyzed
    with h5py.File(path, "r") as f:
        for name in analysis.default_observables(scene):
            g = f[f"observables/{name}"]
            assert g.attrs["units"] == analysis.REGISTRY[name].units
            assert g.attrs["description"] == analysis.REGISTRY[name].description
            for key in g:
                assert "units" in g[key].attrs and g[key].attrs["description"], (name, key)
        p = f["observables/pressure"]
        assert bool(p.attrs["converged"]) == res["pressure"]["converged"]
        np.testing.assert_allclose(p.attrs["tau"], res["pressure"]["tau"])
        assert p.attrs["tau_units"] == "frames" and p.attrs["steps_needed"] == res["pressure"]["steps_needed"]


def test_xy_symmetry_diagnostic(analyzed):
    res, messages = analyzed
    for name in ("stress_icep", "stress_h", "stress_p"):
        d = res[name]["xx_minus_yy"]
        v = res[name]["value"]
        np.testing.assert_allclose(d["value"], v[0, 0] - v[1, 1], rtol=1e-10, atol=1e-15)
        assert d["significance"] == pytest.approx(abs(d["value"]) / d["error"]) if d["error"] > 0 else True
        # a warning exactly where the difference is significant
        warned = any(m.startswith(f"{name}: xx - yy") for m in messages)
        assert warned == (d["significance"] > analysis.SYMMETRY_SIGMAS)
    text = analysis.format_summary({"stress_h": dict(res["stress_h"], xx_minus_yy=dict(value=1.0, error=0.1,
                                                                                      significance=10.0))}, "head")
    assert "x-y symmetry broken" in text
    # no diagnostic where x and y are not equivalent
    assert not analysis._xy_symmetric(Scene.create(60, (10.0, 11.0, 12.0), tol=1e-3))


def test_only_requested_observables_cost(run, monkeypatch):
    scene, traj, _ = run
    def forbidden(*a, **k):
        raise AssertionError("stresslets computed although not requested")
    monkeypatch.setattr(analysis.obs, "stresslet_sums", forbidden)
    res = dipjax.analyze(traj, scene, observables=("mean_gap",), skip=0)
    assert list(res) == ["mean_gap"]


def test_scan_equals_the_per_frame_reference(run):
    """analyze's chunked scan (unordered pairs, one neighbour list updated in the scan, a padded last
    chunk) against a per-frame computation over ordered pairs with a fresh list per frame and a
    NumPy pair histogram: the same numbers to round-off (sums in another order, ~1e-15 relative)."""
    import jax.numpy as jnp

    from dipjax import contact, neighbors
    from dipjax import observables as obs

    scene, traj, _ = run
    names = ("stress_icep", "stress_h", "stress_p", "pair_distribution", "mean_gap")
    res = dipjax.analyze(traj, scene, names, skip=300, bins=(8, 6), chunk=4)    # 11 frames: 3 chunks, padded
    keep = traj.steps >= 300
    box, volume = np.asarray(scene.box), float(scene.volume)
    nf = neighbors.neighbor_fn(scene)
    ref = {k: [] for k in ("icep", "h", "p", "gap")}
    r_max = box.min() / 2
    counts = np.zeros((8, 6))
    for x, u in zip(traj.positions[keep], traj.velocities[keep]):
        s = obs.stresslets(x, box, scene.field)
        ref["icep"].append(np.sum(s.icep, 0) / volume)
        ref["h"].append(np.sum(s.h, 0) / volume)
        idx = nf.allocate(jnp.mod(jnp.asarray(x), box)).idx
        disp = contact.project(jnp.asarray(x + scene.dt * u), idx, scene, with_displacements=True)[1]
        ref["p"].append(np.sum(obs.contact_stresslet(jnp.asarray(x), idx, disp, scene), 0) / volume)
        ref["gap"].append(float(obs.mean_gap(np.mod(x, box), box)))
        R = x[None, :, :] - x[:, None, :]
        R = (R - box * np.round(R / box))[~np.eye(len(x), dtype=bool)]
        sgn = np.where(R[:, 0] < 0, -1.0, 1.0) * np.hypot(R[:, 0], R[:, 1])
        counts += np.histogram2d(sgn, R[:, 2], bins=(8, 6), range=[[-r_max, r_max], [-r_max, r_max]])[0]
    for name, key in (("stress_icep", "icep"), ("stress_h", "h"), ("stress_p", "p")):
        np.testing.assert_allclose(res[name]["value"], np.mean(ref[key], 0), rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(res["mean_gap"]["value"], np.mean(ref["gap"]), rtol=1e-13)
    assert res["stress_h"]["frames"] == keep.sum()
    # integer pair counts: exact; g = counts / (frames N (N - 1) / V * bin volume)
    from dipjax.observables.structure import _bin_volumes_and_valid, _edges
    vol, valid = _bin_volumes_and_valid("cylindrical", _edges("cylindrical", r_max, (8, 6)), 2.0)
    g = counts / (keep.sum() * scene.n * (scene.n - 1) / volume * vol)
    np.testing.assert_allclose(res["pair_distribution"]["value"][valid], g[valid], rtol=1e-13)


def test_wall_observables_of_a_confined_run(run, tmp_path):
    """With walls: pressure_in_slab and pressure_wall are in the default set and are the frame means
    of the slab stresslet sums and the wall virial (one projection shared with Sigma^P); without
    walls, asked for, pressure_in_slab is pressure and pressure_wall is 0."""
    import jax.numpy as jnp

    from dipjax import contact, neighbors
    from dipjax import observables as obs

    scene = Scene.create(50, (12.0, 12.0, 6.0), walls=True, tol=1e-3, dt=0.01)
    traj = dipjax.simulate(scene, packing.pack(scene, seed=0), 100, save_every=25, out=tmp_path / "slab.h5")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)      # 5 frames: x-y symmetry is not resolved
        res = dipjax.analyze(tmp_path / "slab.h5", skip=0, observables=("pressure", "pressure_in_slab",
                                                                          "pressure_contact", "pressure_wall"))
    assert {"pressure_in_slab", "pressure_wall"} <= set(res)
    box, volume = scene.box, float(scene.volume)
    nf = neighbors.neighbor_fn(scene)
    slab, wall = [], []
    for x, u in zip(traj.positions, traj.velocities):
        # per sphere over all ordered pairs in the slab to min(Lx, Ly)/2, plus the tail beyond
        cut = float(min(box[0], box[1])) / 2
        s = obs.stresslets(jnp.asarray(x), obs.slab_box(box), scene.field, cut)
        t = obs.slab_tail_sums(jnp.asarray(x), box, scene.field, cut)
        slab.append(-np.trace(np.sum(s.icep + s.h, 0) + t.icep + t.h) / 3 / volume)
        idx = nf.allocate(jnp.mod(jnp.asarray(x), box)).idx
        moved = jnp.asarray(x + scene.dt * u)
        projected, disp, _ = contact.project(moved, idx, scene, with_displacements=True)
        wall.append(-float(obs.wall_contact_stress(moved, projected, disp, scene)[2, 2]) / 3)
    np.testing.assert_allclose(res["pressure_in_slab"]["value"], np.mean(slab), rtol=1e-11)
    np.testing.assert_allclose(res["pressure_wall"]["value"], np.mean(wall), rtol=1e-11)
    assert res["pressure_wall"]["value"] > 0              # the walls hold the spheres in
    assert abs(res["pressure_in_slab"]["value"] - res["pressure"]["value"]) > 1e-3 * abs(res["pressure"]["value"])
    assert {"pressure_in_slab", "pressure_wall"} <= set(analysis.default_observables(scene))
    scene_p, traj_p, _ = run
    both = dipjax.analyze(traj_p, scene_p, ("pressure", "pressure_in_slab", "pressure_wall"), skip=100)
    np.testing.assert_allclose(both["pressure_in_slab"]["value"], both["pressure"]["value"], rtol=1e-12)
    assert both["pressure_wall"]["value"] == 0


def test_in_scan_samples_are_the_frames_stresses_and_resume_bit_identically(run, tmp_path):
    """sample_every = save_every: each save interval holds one sample, taken at the frame's own step,
    so it must equal the frame's quantities (contact: another neighbour order, ~1e-13). A run
    stopped half way and resumed writes the same samples bit for bit; analyze prefers them and says
    so; resuming without sample_every is refused."""
    import jax.numpy as jnp

    from dipjax import neighbors

    scene = run[0]
    x0 = packing.pack(scene, seed=3)
    whole, half = tmp_path / "whole.h5", tmp_path / "half.h5"
    kw = dict(save_every=10, sample_every=10, chunk_steps=50)
    traj = dipjax.simulate(scene, x0, 100, out=whole, **kw)
    dipjax.simulate(scene, x0, 50, out=half, **kw)
    dipjax.simulate(scene, x0, 100, out=half, resume=True, **kw)
    a, b = analysis.read_in_scan(whole), analysis.read_in_scan(half)
    assert a["sample_every"] == 10 and np.all(a["count"] == 1) and list(a["step"]) == list(range(0, 100, 10))
    for key in ("icep", "h", "p"):
        np.testing.assert_array_equal(a["values"][key], b["values"][key])
    nf = neighbors.neighbor_fn(scene)
    for i, (x, u) in enumerate(zip(traj.positions[:-1], traj.velocities[:-1])):
        idx = nf.allocate(jnp.mod(jnp.asarray(x), scene.box)).idx
        q = analysis.frame_quantities(scene, {"stress", "contact"}, jnp.asarray(x), jnp.asarray(u), idx)
        for key in ("icep", "h", "p"):
            np.testing.assert_allclose(a["values"][key][i], q[key], rtol=1e-11, atol=1e-15)
    res = dipjax.analyze(whole, scene, ("pressure", "stress_h"), skip=0)
    assert res["pressure"]["samples"].startswith("in-scan samples every 10 steps")
    assert res["pressure"]["series_length"] == 10      # one interval per frame but the last
    pi = -np.trace(a["values"]["icep"] + a["values"]["h"], axis1=-2, axis2=-1) / 3
    np.testing.assert_allclose(res["pressure"]["value"], pi.mean(), rtol=1e-12)
    frames = dipjax.analyze(whole, scene, ("pressure",), skip=0, in_scan=False)
    assert frames["pressure"]["samples"] == "saved frames" and frames["pressure"]["series_length"] == 11
    with pytest.raises(ValueError, match="resume with the same sample_every"):
        dipjax.simulate(scene, x0, 150, out=half, resume=True, save_every=10, chunk_steps=50)
    with pytest.raises(ValueError, match="sample_every=3 is not allowed"):
        dipjax.simulate(scene, x0, 100, out=tmp_path / "x.h5", save_every=10, sample_every=3)


def test_bad_requests(run):
    scene, traj, _ = run
    with pytest.raises(ValueError, match="unknown observables"):
        dipjax.analyze(traj, scene, observables=("viscosity",))
    with pytest.raises(ValueError, match="lower skip"):
        dipjax.analyze(traj, scene, skip=10_000)


def test_replicas_combine_and_refuse_other_scenes(run, tmp_path):
    scene, _, path = run
    second = tmp_path / "second.h5"
    dipjax.simulate(scene, packing.pack(scene, seed=2), 400, save_every=10, out=second)
    names = ("pressure", "stress_h", "mean_gap")
    one = [dipjax.analyze(p, observables=names, skip=100) for p in (path, second)]
    both = dipjax.analyze([path, second], observables=names, skip=100, out=tmp_path / "combined.h5")
    p = both["pressure"]
    np.testing.assert_allclose(p["value"], (one[0]["pressure"]["value"] + one[1]["pressure"]["value"]) / 2)
    # two replicas: the spread alone (1 dof) is not trusted, the larger of it and the pooled error is used
    assert p["error_source"].startswith("max") and p["replicas"] == 2
    assert p["error"] >= p["single_error"] and p["error"] >= p["spread_error"]
    assert "chi2" in p and "xx_minus_yy" in both["stress_h"]
    # with fewer than 4 replicas the error leans on the single runs: supported only if each converged
    assert p["runs_converged"] == p["converged"] == (one[0]["pressure"]["converged"] and one[1]["pressure"]["converged"])
    with h5py.File(tmp_path / "combined.h5", "r") as f:
        assert f["observables/pressure"].attrs["error_source"] == p["error_source"]
    other = tmp_path / "other.h5"
    io.TrajectoryWriter(other, scene.replace(dt=0.02)).close()
    with pytest.raises(ValueError, match="dt"):
        dipjax.analyze([path, other], observables=names)
    with pytest.raises(ValueError, match="twice"):
        dipjax.analyze([path, path], observables=names)


def test_cli_analyze_and_errors(run, capsys):
    _, _, path = run
    assert cli.main(["analyze", str(path), "--observables", "pressure", "mean_gap", "--skip", "50"]) == 0
    out = capsys.readouterr().out
    assert "pressure" in out and "errors: 1 sigma" in out
    assert cli.main(["analyze", "missing.h5"]) == 2
    assert "error" in capsys.readouterr().err


def _in_process(capsys):
    """`dipjax analyze ...` through cli.main in this process: exit code, stdout, stderr."""
    def run(*args):
        code = cli.main(["analyze", *map(str, args)])
        out = capsys.readouterr()
        return code, out.out, out.err
    return run


def _subprocess(cwd):
    """`dipjax analyze ...` in a subprocess, as the user meets it: exit code, stdout, stderr."""
    def run(*args):
        p = subprocess.run([sys.executable, "-m", "dipjax.cli", "analyze", *map(str, args)], capture_output=True,
                           text=True, cwd=cwd, timeout=600)
        return p.returncode, p.stdout, p.stderr
    return run


def _input_checks(dipjax_analyze, run, tmp_path):
    _, _, path = run
    # stored positions with a NaN: refused, naming the frame's step; or skipped, and counted
    bad = tmp_path / "bad.h5"
    shutil.copy(path, bad)
    with h5py.File(bad, "a") as f:
        steps = f["particles/all/position/step"][()]
        f["particles/all/position/value"][25, 3, 0] = np.nan
    code, _, err = dipjax_analyze(bad, "--observables", "mean_gap")
    assert code == 2 and f"step {steps[25]}" in err and "--skip-bad-frames" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    code, out, err = dipjax_analyze(bad, "--observables", "mean_gap", "--skip-bad-frames")
    assert code == 0 and "1 non-finite frames skipped" in out, err
    # a run with no frame
    empty = tmp_path / "empty.h5"
    io.TrajectoryWriter(empty, run[0]).close()
    code, _, err = dipjax_analyze(empty)
    assert code == 2 and "no frames" in err and "lower skip" not in err
    # an unrelated HDF5 file (left as it was) and a corrupted one: one line each, no traceback
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["precious"] = np.arange(3)
    corrupt = tmp_path / "corrupt.h5"
    with open(path, "rb") as src:
        corrupt.write_bytes(src.read(4096))               # a truncated copy: the HDF5 signature, no data
    for target, words in ((foreign, "not a dipjax run"), (corrupt, "HDF5")):
        code, _, err = dipjax_analyze(target)
        assert code == 2 and words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    with h5py.File(foreign, "r") as f:
        assert list(f) == ["precious"]
    # g grids: a 1 x 1 grid works to the end; an enormous one is refused before any allocation
    code, out, err = dipjax_analyze(path, "--observables", "pair_distribution", "entropy", "--bins", "1", "1")
    assert code == 0 and "entropy" in out, err
    code, _, err = dipjax_analyze(path, "--bins", "100000", "100000")
    assert code == 2 and "at most" in err


def test_cli_input_checks(run, tmp_path, capsys):
    _input_checks(_in_process(capsys), run, tmp_path)


@pytest.mark.slow
def test_cli_input_checks_in_a_subprocess(run, tmp_path):
    _input_checks(_subprocess(tmp_path), run, tmp_path)


def _coverage_benchmark():
    """benchmarks/coverage.py as a module."""
    return benchmark_scripts.load("coverage")


@pytest.mark.slow
def test_error_bars_cover_the_replica_mean(tmp_path):
    """Issue 10's coverage test: 40 replicas of N = 100 at phi = 0.1 with in-scan sampling, the
    transient found from the data, the pressures and normal stresses pooled (360 intervals, binomial
    noise 2.5%): the single-run 1-sigma intervals cover the replica mean in 60-76% of cases, the
    2-sigma ones in 90-98%. Each run is 60000 steps (dt 0.01), about 66 correlation times of Pi
    (measured: 68.6% and 91.4%, coverage.json; at 22000 steps, 31 tau, they under-cover: 55.6% and
    82.5%). About 1 h on one core (~90 s a replica)."""
    import json
    bench = _coverage_benchmark()
    runs, out = str(tmp_path / "runs"), tmp_path / "coverage.json"
    bench.main(["simulate", "--phi", "0.1", "--seeds", "0", "40", "--steps", "60000", "--dir", runs])
    bench.main(["report", "--phis", "0.1", "--replicas", "40", "--dir", runs, "--out", str(out)])
    r = json.loads(out.read_text())["phis"]["0.1"]["in_scan"]["all"]
    assert 0.60 <= r["fraction_1sigma"] <= 0.76, r
    assert 0.90 <= r["fraction_2sigma"] <= 0.98, r


@pytest.mark.slow
def test_runs_too_short_for_their_error_bars_say_so(tmp_path):
    """The other side of the coverage test: at phi = 0.4, 40 replicas of 22000 steps (17 tau of Pi)
    under-cover (38.9% / 71.1%, coverage.json), so the estimator must not call them converged: at
    most 4 of the 40 pressures may be flagged converged (measured: 0), and the rest are reported as
    lower bounds. About 2 h on one core."""
    import json
    bench = _coverage_benchmark()
    runs, out = str(tmp_path / "runs"), tmp_path / "coverage.json"
    bench.main(["simulate", "--phi", "0.4", "--seeds", "0", "40", "--steps", "22000", "--dir", runs])
    bench.main(["report", "--phis", "0.4", "--replicas", "40", "--dir", runs, "--out", str(out)])
    r = json.loads(out.read_text())["phis"]["0.4"]["in_scan"]
    assert r["pressure_converged_runs"] <= 4, (r["pressure_converged_runs"], r["all"])


def test_analyze_help_guidance_is_the_committed_measurement():
    """The run-length table in `dipjax analyze --help` is benchmarks/results/coverage.json's, row by row
    (no number in the help that a committed run did not produce)."""
    import json
    path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "results", "coverage.json")
    with open(path) as f:
        table = json.load(f)["guidance_table"]
    for row in table.splitlines():
        assert row in cli._ANALYZE_DESCRIPTION, row


def test_summary_warns_when_replicas_scatter_beyond_their_errors():
    """The combined summary says when the replica spread exceeds what the single-run errors allow
    (chi2/dof 2.3 with 39 dof: tail probability ~1e-9, as measured for Pi over 40 replicas at phi 0.1
    in coverage.json), and stays quiet for chi2/dof 1.2 (p ~ 0.2); a tensor's identically zero
    components (chi2 nan) are ignored."""
    def results(chi2):
        return {"pressure": dict(value=4e-4, error=3e-6, converged=True, replicas=40, chi2=chi2,
                                 error_source="replica spread"),
                "stress_icep": dict(value=np.zeros((3, 3)), error=np.zeros((3, 3)), converged=True, replicas=40,
                                    chi2=np.full((3, 3), np.nan), error_source="replica spread")}
    assert "scatter more than their single-run errors allow in pressure" in analysis.format_summary(results(2.3), "")
    assert "scatter more" not in analysis.format_summary(results(1.2), "")
    assert not analysis._replicas_inconsistent(np.full((3, 3), np.nan), 40)
