"""Coverage of dipjax analyze's single-run error bars, measured on independent replicas.

For each volume fraction, R independent runs of one small scene (seeds 0..R-1, each from its own
random packing) sample the stresses inside the time-step scan (`sample_every`) and are analyzed
one by one by `analysis.analyze`, from the in-scan series and, for comparison, from the saved
frames alone. For the pressure and the normal stresses (diagonals of Sigma^ICEP, Sigma^H,
Sigma^P, pooled), each run's 1-sigma (2-sigma) interval is counted as covering when
|m_i - mean over replicas| < e_i (2 e_i). Honest Gaussian errors cover 68% (95%); the issue asks
for 60-76% and 90-98%. The counts are reported whichever way they fall. (The replica mean has its
own error, sigma / sqrt(R), which lowers the expected coverage slightly: 67% at R = 40.)

Transient. The packing is not a state of the suspension. The discarded part is chosen from the
data, not guessed: the replica-averaged in-scan pressure, in blocks of --transient-block steps, is
compared with its mean over the second half of the run; the transient ends at the first block
after which every block lies within 3 standard errors (replica spread) of it. The benchmark stores
that profile, so the choice can be checked.

Phases (each small enough for a 15-minute turn of the shared CPU lock):

    python benchmarks/coverage.py simulate --phi 0.1 --seeds 0 20 [--n 100 --steps 6000 --save-every 50
                                           --sample-every 10 --dir /tmp/coverage_runs]
    python benchmarks/coverage.py report [--phis 0.1 0.4] [--replicas 40] [--dir ...]

Writes benchmarks/results/coverage.json (sizes, transient profile and choice, run length in
correlation times, counts from the in-scan series and from frames, device, dtype, jax version).
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import environment  # noqa: E402

import dipjax  # noqa: E402
from dipjax import analysis, driver, io, packing  # noqa: E402
from dipjax.observables import MIN_TAUS  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
OBSERVABLES = ("pressure", "pressure_contact", "stress_icep", "stress_h", "stress_p")
#: Every replica runs the scene as tuned (one compilation for all): the start-of-run Ewald check, where
#: the driver has it, would retune each packing by a hair and compile each replica anew.
SAME_SCENE = {"check_ewald": False} if "check_ewald" in inspect.signature(driver.simulate).parameters else {}
DEFAULTS = dict(n=100, steps=6000, save_every=50, sample_every=10, dt=0.01, tol=1e-3)


def run_path(directory, phi, seed):
    return os.path.join(directory, f"phi{phi}_seed{seed}.h5")


def simulate(args):
    scene = dipjax.Scene.from_phi(args.n, args.phi, tol=args.tol, dt=args.dt)
    os.makedirs(args.dir, exist_ok=True)
    t0 = time.perf_counter()
    for seed in range(*args.seeds):
        path = run_path(args.dir, args.phi, seed)
        done = io.last_step(path) if os.path.exists(path) else None
        if done == args.steps:
            continue                                        # finished in an earlier turn
        resume = done is not None and os.path.exists(path + ".ckpt")   # stopped by an earlier turn's time limit
        driver.simulate(scene, None if resume else packing.pack(scene, seed=seed), args.steps,
                        save_every=args.save_every, sample_every=args.sample_every, out=path, progress=False,
                        overwrite=not resume, resume=resume, **SAME_SCENE)
        print(f"phi {args.phi} seed {seed} done ({time.perf_counter() - t0:.0f} s)", flush=True)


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
                      spread_per_run=float(m.std(ddof=1)), median_single_error=float(np.median(e)),
                      median_tau_time=float(np.median(tau)),
                      relative_spread=float(m.std(ddof=1) / abs(m.mean())) if m.mean() != 0 else None,
                      cover_1sigma=int(c1.sum()), cover_2sigma=int(c2.sum()), converged_runs=int(ok.sum()))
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


def transient(paths, scene, block_steps):
    """The transient from the replica-averaged in-scan pressure: (skip in steps, profile)."""
    series = []
    for p in paths:
        s = analysis.read_in_scan(p)
        pi = -np.trace(s["values"]["icep"] + s["values"]["h"], axis1=-2, axis2=-1) / 3.0
        series.append(pi)
    series = np.asarray(series)                                     # (R, T) per save interval
    steps = analysis.read_in_scan(paths[0])["step"]
    per_block = max(1, block_steps // int(steps[1] - steps[0]))
    nb = series.shape[1] // per_block
    blocks = series[:, :nb * per_block].reshape(len(paths), nb, per_block).mean(axis=2)     # (R, nb)
    mean, err = blocks.mean(0), blocks.std(0, ddof=1) / np.sqrt(len(paths))
    late = blocks[:, nb // 2:].mean(1)
    late_mean, late_err = late.mean(), late.std(ddof=1) / np.sqrt(len(paths))
    z = (mean - late_mean) / np.hypot(err, late_err)
    first = next((b for b in range(nb) if np.all(np.abs(z[b:]) < 3.0)), None)
    resolved = first is not None
    first = nb // 2 if first is None else first     # no flat stretch: keep the second half, and say so
    profile = dict(block_steps=per_block * int(steps[1] - steps[0]), block_start_steps=[int(steps[b * per_block])
                                                                                          for b in range(nb)],
                   replica_mean_pressure=mean.tolist(), replica_error=err.tolist(), late_mean=float(late_mean),
                   late_error=float(late_err), z_against_late_mean=z.tolist(),
                   rule="first block after which every block is within 3 sigma of the second-half mean",
                   resolved=resolved)
    return int(steps[first * per_block]), profile


def guidance(runs, length, skip, args):
    """How long to run for a relative error of Pi, from R replicas of one phi: the error of one run's
    mean is the replica spread sd (no single-run estimate needed); it falls as 1/sqrt(length), so
    a relative error r needs length (sd / (r |Pi|))^2 steps, and at least MIN_TAUS correlation times."""
    pi = np.array([float(r["pressure"]["value"]) for r in runs])
    tau = np.array([float(r["pressure"]["tau"]) * args.save_every for r in runs])      # steps
    sd, mean = float(pi.std(ddof=1)), float(pi.mean())
    need = {f"{rel:g}": int(max(length * (sd / (rel * abs(mean))) ** 2, MIN_TAUS * float(np.median(tau))))
            for rel in (0.1, 0.01)}
    return dict(replicas=len(runs), n=int(args.n_of_phi), steps_used=int(length), skip_steps=int(skip),
                pressure_mean=mean,
                pressure_sd_of_run_means=sd, relative_error_of_one_run=sd / abs(mean),
                tau_pressure_steps_median=float(np.median(tau)),
                tau_pressure_time_median=float(np.median(tau)) * args.dt,
                tau_pressure_steps_range=[float(tau.min()), float(tau.max())],
                converged_runs=int(sum(r["pressure"]["converged"] for r in runs)),
                steps_after_transient_for_relative_error=need,
                rule="steps = max(length (sd / (r |Pi|))^2, MIN_TAUS tau); sd: spread of the replicas' run means")


def guidance_table(result) -> str:
    """The run-length guidance of a coverage.json as a plain-text table (for the README and
    `dipjax analyze --help`), every number copied from the JSON."""
    rows = ["phi   N    runs x steps  transient  tau(Pi) steps [time]  converged  Pi (eps E0^2)"
            "  steps for 10%  for 1%"]
    for phi, g in sorted(result["guidance"].items(), key=lambda kv: float(kv[0])):
        need = g["steps_after_transient_for_relative_error"]
        tau = f"{g['tau_pressure_steps_median']:.0f} [{g['tau_pressure_time_median']:.2g}]"
        total = g["steps_used"] + g["skip_steps"]
        rows.append(f"{float(phi):<5g} {g['n']:<4d} {g['replicas']:>3d} x {total:<6d} {g['skip_steps']:>8d}"
                    f"   {tau:<20s}  {g['converged_runs']:>3d}/{g['replicas']:<3d}   {g['pressure_mean']:>10.2e}"
                    f"   {need['0.1']:>12d}  {need['0.01']:>7d}")
    return "\n".join(rows)


def _keep_earlier_points(result, path):
    """Carry over from the results file at path the volume fractions this report did not measure (their
    runs may be gone), each marked `kept_from_earlier_report` with that report's run size, so a report
    over some phis does not drop the other rows of the guidance table."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        earlier = json.load(f)
    for phi, entry in earlier.get("phis", {}).items():
        if phi in result["phis"]:
            continue
        result["phis"][phi] = dict(entry, kept_from_earlier_report=dict(size=earlier.get("size"),
                                                                         environment=earlier.get("environment")))
        if phi in earlier.get("guidance", {}):
            result["guidance"][phi] = earlier["guidance"][phi]


def report(args):
    env = environment.describe("float64")
    result = dict(description="coverage of single-run 1/2-sigma errors of dipjax analyze against the replica mean",
                  size=dict(n=args.n, replicas=args.replicas, near_field=True, **{k: getattr(args, k) for k in
                                                                                    ("steps", "save_every",
                                                                                     "sample_every", "dt", "tol")}),
                  environment=env, dipjax_version=dipjax.__version__, phis={}, guidance={})
    t0 = time.perf_counter()
    for phi in args.phis:
        paths = [run_path(args.dir, phi, s) for s in range(args.replicas) if os.path.exists(run_path(args.dir, phi, s))]
        if len(paths) < 2:
            continue
        scene = analysis.read_scene(paths[0])    # its own N (phi = 0.6 needs N > 100 for the near field)
        skip, profile = transient(paths, scene, args.transient_block)
        if args.skip is not None:
            skip = args.skip
        rows, per_source = {}, {}
        for source, in_scan in (("in_scan", True), ("frames", False)):
            runs, kept = [], []
            for p in paths:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")     # x-y symmetry warnings: counted below instead
                    res = analysis.analyze(p, scene, OBSERVABLES, skip=skip, in_scan=in_scan, out=p + ".analysis.h5")
                runs.append(samples(res))
                kept.append(res)
            if in_scan:
                kept_scan = kept
                os.remove(p + ".analysis.h5")
            total, conv, per = coverage(runs)
            per_source[source] = runs
            pressure = [r["pressure"] for r in kept]
            tau_steps = np.array([float(r["tau"]) * args.save_every for r in pressure])
            length = io.last_step(paths[0]) - skip
            rows[source] = dict(all=total, converged_only=conv, per_quantity=per,
                                samples=pressure[0]["samples"],
                                pressure_tau_steps_median=float(np.median(tau_steps)),
                                run_length_in_pressure_taus_median=float(length / np.median(tau_steps)),
                                pressure_converged_runs=int(sum(r["converged"] for r in pressure)),
                                symmetry_warnings=int(sum(r[o]["xx_minus_yy"]["significance"] > analysis.SYMMETRY_SIGMAS
                                                          for r in kept for o in ("stress_h", "stress_p"))))
        result["phis"][str(phi)] = dict(replicas_done=len(paths), n=scene.n, steps=io.last_step(paths[0]),
                                        skip_steps=skip,
                                        transient=profile, **rows)
        args.n_of_phi = scene.n
        result["guidance"][str(phi)] = guidance(kept_scan, io.last_step(paths[0]) - skip, skip, args)
        # how much the in-scan series tighten the errors: one run's error from it over that from frames alone
        ratio = {q: float(np.median([a[q][1] / b[q][1] for a, b in zip(per_source["in_scan"], per_source["frames"])
                                     if b[q][1] > 0]))
                 for q in per_source["in_scan"][0]}
        result["phis"][str(phi)]["error_in_scan_over_frames_median"] = ratio
        print(phi, json.dumps({k: rows[k]["all"] for k in rows}), flush=True)
    _keep_earlier_points(result, args.out)
    result["guidance_table"] = guidance_table(result)
    print(result["guidance_table"])
    result["wall_s"] = time.perf_counter() - t0
    result["load_average_after"] = environment.describe("float64")["load_average"]
    environment.write_json(args.out, result, indent=1)
    return result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="phase", required=True)
    for name in ("simulate", "report"):
        p = sub.add_parser(name)
        for key, value in DEFAULTS.items():
            p.add_argument(f"--{key.replace('_', '-')}", type=type(value), default=value)
        p.add_argument("--dir", default=os.path.join("/tmp", "dipjax_coverage_runs"))
    sub.choices["simulate"].add_argument("--phi", type=float, required=True)
    sub.choices["simulate"].add_argument("--seeds", type=int, nargs=2, default=[0, 40], metavar=("FIRST", "END"))
    rep = sub.choices["report"]
    rep.add_argument("--phis", type=float, nargs="+", default=[0.1, 0.4])
    rep.add_argument("--replicas", type=int, default=40)
    rep.add_argument("--transient-block", type=int, default=500, help="steps per block of the transient profile")
    rep.add_argument("--skip", type=int, default=None, help="override the transient found from the data")
    rep.add_argument("--out", default=os.path.join(HERE, "results", "coverage.json"))
    args = ap.parse_args(argv)
    return simulate(args) if args.phase == "simulate" else report(args)


if __name__ == "__main__":
    main()
