"""The notebooks execute end to end at their small (CI) size, without overwriting the committed,
executed copies. The paper-reproduction notebooks share one run cache per test session."""
import pathlib
import signal

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
#: Executed only under -m slow: the gradient study compiles a rollout per box and takes minutes even
#: small; the two-sphere trajectories (not one of the paper's suspension figures, 40-50 s of CI)
#: integrate nearfield.pair_functions, which tests/test_nearfield.py checks against fresh solves.
SLOW = {"03_gradients.ipynb", "07_pair_trajectories.ipynb"}


@pytest.fixture(scope="session")
def run_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("notebook_runs")


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW else p for p in NOTEBOOKS],
                         ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, monkeypatch, run_cache):
    monkeypatch.setenv("DIPJAX_NOTEBOOK_N", "60")
    monkeypatch.setenv("DIPJAX_NOTEBOOK_STEPS", "300")
    monkeypatch.setenv("DIPJAX_SIZE", "small")
    monkeypatch.setenv("DIPJAX_CACHE", str(run_cache))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    # nbclient adds and removes an asyncio SIGINT handler, and asyncio's removal installs Python's
    # default handler, not the one it found: in a process that ignores SIGINT (a CI job started in the
    # background) the tests after this one would see another handler. Put back what was there.
    sigint = signal.getsignal(signal.SIGINT)
    try:
        nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                resources={"metadata": {"path": str(path.parent)}}).execute()
    finally:
        signal.signal(signal.SIGINT, sigint)
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    errors = [f"{o.get('ename')}: {o.get('evalue')}" for o in outputs if o.get("output_type") == "error"]
    assert not errors, errors


def test_committed_notebooks_carry_their_outputs():
    """A reader sees every figure without running anything: each committed notebook is executed."""
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code and all(c.get("execution_count") is not None for c in code), \
            f"{path.name} is committed unexecuted"
        assert any(o.get("data", {}).get("image/png") for c in code for o in c.get("outputs", [])), \
            f"{path.name} holds no figure"


def test_there_are_notebooks():
    assert NOTEBOOKS, "notebooks/ holds no notebook"


def test_paper_runs_extends_a_shorter_cached_run(tmp_path, monkeypatch):
    """A longer run of the same (phi, seed) continues the cached shorter one (resume with more steps):
    its first frames are the shorter run's, bit for bit, and the record names where it came from."""
    import importlib
    import json
    import sys

    import numpy as np

    import dipjax
    from dipjax import io

    monkeypatch.setenv("DIPJAX_CACHE", str(tmp_path))
    monkeypatch.setenv("DIPJAX_SIZE", "small")
    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).parents[1] / "notebooks"))
    sys.modules.pop("paper_runs", None)
    pr = importlib.import_module("paper_runs")
    short = pr.run(0.1, steps=20, save_every=10)
    dipjax.analyze(str(short), observables=("msd",), skip=0)   # written into the short run's file
    extended = pr.run(0.1, steps=40, save_every=10)
    assert "msd" in io.read_observables(short) and "msd" not in io.read_observables(extended)
    a, b = io.read_trajectory(short), io.read_trajectory(extended)
    assert list(b["steps"]) == [0, 10, 20, 30, 40]
    np.testing.assert_array_equal(b["positions"][:3], a["positions"])
    assert np.all(np.isfinite(b["positions"])) and np.any(b["positions"][4] != b["positions"][2])
    record = json.loads(extended.with_suffix(".json").read_text())
    assert record["extended_from"] == short.name and record["steps"] == 40
    assert not list(tmp_path.glob("*.extending*"))
    sys.modules.pop("paper_runs", None)
