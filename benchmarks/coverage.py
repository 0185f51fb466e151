"""Coverage of dipjax analyze's single-run error bars, measured on independent replicas.

For each volume fraction, R independent runs of one small scene (seeds 0..R-1) are analyzed one by
one. For the pressure and the normal stresses (diagonals of Sigma^ICEP, Sigma^H, Sigma^P, pooled),
each run's 1-sigma (2-sigma) interval is counted as covering when |m_i - mean over replicas| <
e_i (2 e_i). Honest Gaussian errors cover 68% (95%); the issue asks for 60-76% and 90-98%. The
counts are reported whichever way they fall, split by whether the run called its error converged.

    python benchmarks/coverage.py [--n 100] [--phis 0.1 0.4] [--replicas 40] [--steps 2000]
                                  [--save-every 10] [--skip 500] [--dt 0.01] [--tol 1e-3]

Writes benchmarks/results/coverage.json (sizes, counts, device, dtype, jax version, wall time).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype
import numpy as np

import dipjax
from dipjax import analysis, driver, packing

HERE = os.path.dirname(os.path.abspath(__file__))
OBSERVABLES = ("pressure", "pressure_contact", "stress_icep", "stress_h", "stress_p")


def samples(res):
    """(value, error, converged, tau in time units) of every pooled quantity of one run: pressures and
    normal stresses (the ICEP xx and yy components vanish identically and are left out)."""
    out = {}
    for name in ("pressure", "pressure_contact"):
        r = res[name]
        out[name] = (float(r["value"]), float(r["error"]), r["converged"], float(r["tau_time"]))
    for name in ("stress_icep", "stress_h", "stress_p"):
        for i, axis in enumerate("xyz"):
            if name == "stress_icep" and axis != "z":
                continue
            r = res[name]
            out[f"{name}_{axis}{axis}"] = (float(r["value"][i, i]), float(r["error"][i, i]), r["converged"],
                                           float(r["tau_time"][i, i]))
    return out


def coverage(runs):
    """Counts of 1- and 2-sigma coverage of the replica mean, pooled over quantities."""
    names = list(runs[0])
    total = {"intervals": 0, "cover_1sigma": 0, "cover_2sigma": 0}
    conv = {"intervals": 0, "cover_1sigma": 0, "cover_2sigma": 0}
    per = {}
    for q in names:
        m = np.array([r[q][0] for r in runs])
        e = np.array([r[q][1] for r in runs])
        ok = np.array([r[q][2] for r in runs])
        tau = np.array([r[q][3] for r in runs])
        dev = np.abs(m - m.mean())
        c1, c2 = dev < e, dev < 2 * e
        per[q] = dict(mean=float(m.mean()), spread_error=float(m.std(ddof=1) / np.sqrt(len(m))),
                      median_single_error=float(np.median(e)), median_tau_time=float(np.median(tau)),
                      relative_spread=float(m.std(ddof=1) / abs(m.mean())) if m.mean() != 0 else None,
                      cover_1sigma=int(c1.sum()), cover_2sigma=int(c2.sum()),
                      converged_runs=int(ok.sum()))
        for d, mask in ((total, np.ones_like(ok)), (conv, ok)):
            d["intervals"] += int(mask.sum())
            d["cover_1sigma"] += int(c1[mask].sum())
            d["cover_2sigma"] += int(c2[mask].sum())
    for d in (total, conv):
        n = max(d["intervals"], 1)
        d["fraction_1sigma"] = d["cover_1sigma"] / n
        d["fraction_2sigma"] = d["cover_2sigma"] / n
        d["binomial_noise_1sigma"] = float(np.sqrt(0.68 * 0.32 / n))
    return total, conv, per


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--phis", type=float, nargs="+", default=[0.1, 0.4])
    ap.add_argument("--replicas", type=int, default=40)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--save-every", type=int, default=10)
    ap.add_argument("--skip", type=int, default=500)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--tol", type=float, default=1e-3)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "coverage.json"))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    result = dict(
        description="coverage of single-run 1/2-sigma errors of dipjax analyze against the replica mean",
        size=dict(n=args.n, replicas=args.replicas, steps=args.steps, save_every=args.save_every, skip=args.skip,
                  dt=args.dt, tol=args.tol, near_field=True),
        device=jax.devices()[0].device_kind, dtype="float64", jax_version=jax.__version__,
        dipjax_version=dipjax.__version__, platform=platform.platform(),
        note="CPU shared with five other engineers' jobs (loaded machine)", phis={})
    with tempfile.TemporaryDirectory() as tmp:
        for phi in args.phis:
            scene = dipjax.Scene.from_phi(args.n, phi, tol=args.tol, dt=args.dt)
            runs = []
            for seed in range(args.replicas):
                path = os.path.join(tmp, f"phi{phi}_seed{seed}.h5")
                driver.simulate(scene, packing.pack(scene, seed=seed), args.steps, save_every=args.save_every,
                                out=path, progress=False)
                res = analysis.analyze(path, scene, OBSERVABLES, skip=args.skip)
                runs.append(samples(res))
                os.remove(path)
                print(f"phi {phi} replica {seed + 1}/{args.replicas} ({time.perf_counter() - t0:.0f} s)", flush=True)
                if len(runs) >= 2:    # written after every replica: an interrupted benchmark keeps its counts
                    total, conv, per = coverage(runs)
                    result["phis"][str(phi)] = dict(replicas_done=len(runs), all=total, converged_only=conv,
                                                    per_quantity=per)
                    result["wall_s"] = time.perf_counter() - t0
                    os.makedirs(os.path.dirname(args.out), exist_ok=True)
                    with open(args.out, "w") as f:
                        json.dump(result, f, indent=1)
    print(json.dumps({k: v["all"] for k, v in result["phis"].items()}, indent=1))


if __name__ == "__main__":
    main()
