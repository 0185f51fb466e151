"""dipjax.plot: each figure builds from real observables output and saves as a PNG."""
import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")

import dipjax  # noqa: E402,F401
from dipjax import observables as ob  # noqa: E402
from dipjax import plot  # noqa: E402


def _saved(fig, path):
    from matplotlib.figure import Figure
    assert isinstance(fig, Figure)
    fig.savefig(path, dpi=60)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
    return fig


def test_matplotlib_is_imported_lazily():
    """No module-level matplotlib import in plot.py or observables.py (a fresh-interpreter check would
    cost a full `import dipjax`, ~10 s here)."""
    import ast
    for module in (plot, ob):
        tree = ast.parse(open(module.__file__).read())
        names = [a.name for node in tree.body if isinstance(node, ast.Import) for a in node.names]
        names += [node.module for node in tree.body if isinstance(node, ast.ImportFrom) and node.module]
        assert not any(n.split(".")[0] == "matplotlib" for n in names), module.__name__


def test_pair_distribution_map(tmp_path):
    rng = np.random.default_rng(0)
    L = 12.0
    x = rng.uniform(0, L, (2, 200, 3))
    d = ob.pair_distribution(x, np.full(3, L), r_max=5.0, bins=(20, 20))
    fig = _saved(plot.pair_distribution_map([d, d], labels=[r"$\phi=0.1$", r"$\phi=0.2$"]), tmp_path / "g.png")
    assert len(fig.axes) == 3                                   # two panels and a colour bar
    quad = fig.axes[0].collections[0]
    assert np.ma.count_masked(quad.get_array()) == int((~np.asarray(d.valid)).sum())   # excluded volume white
    with pytest.raises(ValueError):
        plot.pair_distribution_map(ob.radial_distribution(x, np.full(3, L), 5.0, 10))


def test_normal_stresses_and_pressure(tmp_path):
    phi = np.array([0.1, 0.2, 0.3, 0.4])
    icep = np.zeros((4, 3, 3))
    icep[:, 2, 2] = [-0.3, -0.5, 0.2, 0.4]
    h = np.zeros((4, 3, 3))
    h[:, 0, 0] = h[:, 1, 1] = [0.1, 0.2, -0.1, 0.05]
    h[:, 2, 2] = -2 * h[:, 0, 0]
    fig = _saved(plot.normal_stresses(phi, {"ICEP": icep, "H": h}, errors={"H": 0.01 * np.ones((4, 3, 3))}),
                 tmp_path / "stress.png")
    assert len(fig.axes) == 2
    pi = ob.particle_pressure(icep + h)
    _saved(plot.pressure(phi, {"periodic": pi, "confined": pi - 0.05}, error={"periodic": 0.01 * np.ones(4)}),
           tmp_path / "pressure.png")
    with pytest.raises(ValueError):
        plot.normal_stresses(phi, {"ICEP": icep[:, 0]})
    with pytest.raises(ValueError):
        plot.pressure(phi, pi[:2])


def test_msd_and_vacf(tmp_path):
    rng = np.random.default_rng(1)
    u = rng.normal(size=(400, 50, 3))
    for k in range(1, 400):                                    # a correlated velocity
        u[k] = 0.9 * u[k - 1] + np.sqrt(1 - 0.81) * u[k]
    t, m = ob.msd(np.cumsum(u * 0.1, 0), 0.1, max_lag=100)
    tc, c = ob.velocity_autocorrelation(u, 0.1, max_lag=100)
    fig = _saved(plot.msd({r"$\phi=0.1$": (t, m), r"$\phi=0.2$": (t, 2 * m)}), tmp_path / "msd.png")
    assert fig.axes[0].get_xscale() == "log"
    taus = {"a": (1.0, 1.0, np.nan)}
    _saved(plot.velocity_autocorrelation({"a": (tc, c)}, relaxation_times=taus), tmp_path / "vacf.png")
    with pytest.raises(ValueError):
        plot.msd({"bad": (t, m[:, :2])})
