"""benchmarks/throughput.py: its error measure and its rows (issue 14, item 8)."""
import numpy as np
import pytest

import benchmark_scripts


@pytest.fixture(scope="module")
def bench():
    return benchmark_scripts.load("throughput")


def test_relative_rms_is_the_rms_of_the_difference_over_the_rms_of_the_reference(bench):
    """A reference scaled by 1 + eps on every sphere differs by exactly eps (relative RMS); a
    change d on one sphere alone gives sqrt(|d|^2 / sum of |ref|^2 over the spheres)."""
    rng = np.random.default_rng(0)
    reference = rng.normal(size=(50, 3))
    assert bench.relative_rms(reference * (1 + 3e-5), reference) == pytest.approx(3e-5, rel=1e-9)
    moved = reference.copy()
    moved[7] += [0.1, -0.2, 0.3]
    expected = np.sqrt(0.14 / np.sum(reference**2))
    assert bench.relative_rms(moved, reference) == pytest.approx(expected, rel=1e-12)


@pytest.mark.slow
def test_each_contract_meets_its_tolerance_and_throughput_is_n_over_the_fastest_time(bench):
    """At N = 400 (phi 0.3) the float32 / tol 1e-4 and float64 / tol 1e-6 rows achieve their tol
    against the tol / 100 reference (the tuner's SAFETY of 1.5 keeps achieved errors below tol), and
    their throughputs are N over the fastest call and the fastest in-scan evaluation."""
    from dipjax import packing
    from dipjax.scene import Scene

    n = 400
    box = tuple(float(b) for b in Scene.from_phi(n, bench.memory.PHI).box)
    positions = packing.random_packing(n, box, seed=1)
    rows, _ = bench.measure(n, positions, rounds=1, check=n)
    assert [(r["dtype"], r["tol"]) for r in rows] == list(bench.CONTRACTS)
    for row in rows:
        assert 0 < row["achieved_error"] <= row["tol"], row
        rates = row["particle_evaluations_per_second"]
        assert rates["call"] == pytest.approx(n / row["call_seconds"]["best"])
        assert rates["in_scan"] == pytest.approx(n / row["in_scan_seconds_per_evaluation"]["best"])


def test_results_keep_the_rows_of_other_sizes(bench, tmp_path):
    """A run for some N replaces that N's rows and keeps the others, sorted by (n, dtype); rows
    written before rows carried their own environment take the file's."""
    path = tmp_path / "throughput_cpu.json"
    path.write_text(bench.json.dumps({"environment": {"device": "old"}, "runs": [
        {"n": 1000, "dtype": "float64", "rate": 1}, {"n": 10000, "dtype": "float32", "rate": 2}]}))
    fresh = [{"n": 1000, "dtype": "float64", "rate": 3, "environment": {"device": "new"}},
             {"n": 100, "dtype": "float32", "rate": 4, "environment": {"device": "new"}}]
    runs = bench.merged(path, fresh)["runs"]
    assert [(r["n"], r["dtype"], r["rate"]) for r in runs] == [(100, "float32", 4), (1000, "float64", 3),
                                                                (10000, "float32", 2)]
    assert [r["environment"]["device"] for r in runs] == ["new", "new", "old"]
