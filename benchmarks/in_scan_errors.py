"""How much the in-scan samples tighten the error of the pressure, against saved frames alone.

From the coverage runs (benchmarks/coverage.py simulate: stresses sampled every 10 steps, frames
every 50), runs that save a frame every S steps are emulated for several S: the frame series
keeps every (S/50)-th frame's pressure; the in-scan series averages the samples over each S-step
interval. For each S and each series: the median single-run error (observables.mean_error, as
analyze reports it) and the true error of one run's mean, the spread between the replicas. The
in-scan series can only help where S is longer than the correlation time; the table shows where.

    python benchmarks/in_scan_errors.py [--phis 0.1 0.4] [--replicas 40] [--skip STEPS] [--dir ...]

Writes benchmarks/results/in_scan_errors.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import coverage  # noqa: E402
import environment  # noqa: E402

import dipjax  # noqa: E402
from dipjax import analysis  # noqa: E402
from dipjax import observables as obs  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def pressures(path, scene, skip):
    """(frame pressures (F,), in-scan interval pressures (F,), save_every) from the frames at steps >= skip."""
    streams = analysis._Streams(g=None, correlators=(), n=scene.n, dt_frame=1.0)
    q = analysis._scan_frames(path, scene, frozenset({"stress"}), streams, skip, 64, False)[0]
    frames = -np.trace(q["icep"] + q["h"], axis1=-2, axis2=-1) / 3.0
    s = analysis.read_in_scan(path, skip)
    scan = -np.trace(s["values"]["icep"] + s["values"]["h"], axis1=-2, axis2=-1) / 3.0
    return frames[:len(scan)], scan, int(s["step"][1] - s["step"][0])


def table(phi, args):
    """The rows of one phi (see the module docstring)."""
    scene = dipjax.Scene.from_phi(coverage.DEFAULTS["n"], phi, tol=coverage.DEFAULTS["tol"],
                                  dt=coverage.DEFAULTS["dt"])
    paths = [p for p in (coverage.run_path(args.dir, phi, s) for s in range(args.replicas)) if os.path.exists(p)]
    if len(paths) < 2:
        return None
    skip = args.skip
    if skip is None:   # the transient that the coverage report found from the same runs
        with open(os.path.join(HERE, "results", "coverage.json")) as f:
            skip = json.load(f)["phis"].get(str(phi), {}).get("skip_steps", 500)
    series = [pressures(p, scene, skip) for p in paths]
    save_every = series[0][2]
    rows = []
    for interval in args.intervals:
        k = interval // save_every
        row = dict(save_interval_steps=interval)
        for name, pick in (("frames", lambda f, s: f[:len(s) // k * k:k]),   # the same stretch of the run
                           ("in_scan", lambda f, s: s[:len(s) // k * k].reshape(-1, k).mean(1))):
            est = [obs.mean_error(pick(f, s)) for f, s, _ in series]
            means = np.array([float(e.mean) for e in est])
            row[name] = dict(samples_per_run=int(len(pick(*series[0][:2]))),
                             median_single_error=float(np.median([float(e.error) for e in est])),
                             spread_of_run_means=float(means.std(ddof=1)),
                             median_tau_intervals=float(np.median([float(e.tau) for e in est])),
                             converged_runs=int(sum(bool(e.converged) for e in est)))
        f, s = row["frames"], row["in_scan"]
        row["single_error_in_scan_over_frames"] = s["median_single_error"] / f["median_single_error"]
        row["spread_in_scan_over_frames"] = s["spread_of_run_means"] / f["spread_of_run_means"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    return dict(replicas=len(paths), skip_steps=int(skip), rows=rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phis", type=float, nargs="+", default=[0.1, 0.4])
    ap.add_argument("--replicas", type=int, default=40)
    ap.add_argument("--skip", type=int, default=None, help="default: coverage.json's transient for the phi")
    ap.add_argument("--intervals", type=int, nargs="+", default=[50, 100, 250, 500, 1000])
    ap.add_argument("--dir", default=os.path.join("/tmp", "dipjax_coverage_runs"))
    ap.add_argument("--out", default=os.path.join(HERE, "results", "in_scan_errors.json"))
    args = ap.parse_args(argv)
    result = dict(description=__doc__.splitlines()[0], n=coverage.DEFAULTS["n"],
                  sample_every=coverage.DEFAULTS["sample_every"], phis={}, environment=environment.describe("float64"))
    for phi in args.phis:
        result["phis"][str(phi)] = table(phi, args)
    environment.write_json(args.out, result, indent=1)


if __name__ == "__main__":
    main()
