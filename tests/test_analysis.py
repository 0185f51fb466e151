"""analyze(): observables of a run, error bars, H5 output, skipping unrequested work; the CLI."""
import h5py
import numpy as np
import pytest

import dipjax
from dipjax import Scene, analysis, cli, packing


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("run") / "run.h5"
    scene = Scene.from_phi(60, 0.3, tol=1e-3, dt=0.01)
    traj = dipjax.simulate(scene, packing.pack(scene, seed=1), 400, save_every=10, out=path)
    return scene, traj, path


def test_analyze_all_observables(run):
    scene, traj, path = run
    res = dipjax.analyze(traj, scene, skip=100, out=path, bins=(20, 20))
    assert set(res) == set(analysis.OBSERVABLES)
    for name in ("stress_icep", "stress_h", "stress_p"):
        assert res[name]["value"].shape == (3, 3) and np.all(np.isfinite(res[name]["error"]))
    # S^H is traceless frame by frame, so its mean is too (to round-off of the block averages)
    assert abs(np.trace(res["stress_h"]["value"])) < 1e-10
    # S^ICEP lives only in the field's row and column
    assert np.all(res["stress_icep"]["value"][:2, :2] == 0)
    assert np.isfinite(res["pressure"]["value"]) and res["pressure"]["error"] >= 0
    assert res["msd"]["value"].shape[1] == 3 and res["vacf"]["value"][0, 0] == pytest.approx(1.0)
    assert res["mean_gap"]["value"] > 0
    with h5py.File(path, "r") as f:
        for name in analysis.OBSERVABLES:
            assert "value" in f[f"observables/{name}"]
        assert f["observables/pressure/step"][()] == 400


def test_only_requested_observables_cost(run, monkeypatch):
    scene, traj, _ = run
    def forbidden(*a, **k):
        raise AssertionError("stresslets computed although not requested")
    monkeypatch.setattr(analysis.obs, "stresslets", forbidden)
    res = dipjax.analyze(traj, scene, observables=("mean_gap",), skip=0)
    assert list(res) == ["mean_gap"]


def test_bad_requests(run):
    scene, traj, _ = run
    with pytest.raises(ValueError, match="unknown observables"):
        dipjax.analyze(traj, scene, observables=("viscosity",))
    with pytest.raises(ValueError, match="lower skip"):
        dipjax.analyze(traj, scene, skip=10_000)


def test_cli_analyze_and_errors(run, capsys):
    _, _, path = run
    assert cli.main(["analyze", str(path), "--observables", "pressure", "mean_gap", "--skip", "50"]) == 0
    assert "pressure" in capsys.readouterr().out
    assert cli.main(["analyze", "missing.h5"]) == 2
    assert "error" in capsys.readouterr().err
    assert cli.main(["run", "--phi", "0.9", "--n", "50", "--steps", "10"]) == 2
    assert "phi" in capsys.readouterr().err


def test_cli_run_small(tmp_path, capsys):
    out = tmp_path / "small.h5"
    assert cli.main(["run", "--phi", "0.2", "--n", "40", "--steps", "100", "--save-every", "50", "--out", str(out),
                     "--quiet", "--tol", "1e-3"]) == 0
    text = capsys.readouterr().out
    assert "steps 100" in text and out.exists()
    with h5py.File(out, "r") as f:
        assert f["particles/all/position/value"].shape == (3, 40, 3)
