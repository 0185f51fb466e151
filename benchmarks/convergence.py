"""Convergence of the observables in the time step, and float32 against float64 (issue 9).

At phi = 0.1 and 0.4 (N = 150, near field on, seed 0: one packing per phi for every run) the same
time span T (--t-run) is run at dt = 0.01, 0.005 and 0.0025 in float64, and at dt = 0.005 in
float32; frames are saved every 0.05 time units and the first --t-skip are discarded. The observables and their
1-sigma errors come from `dipjax analyze` (analysis.analyze): pressures, the diagonal (normal)
stresses of the three mechanisms, the mean gap; g at contact (pairs with 2 <= r < 2 + G_SHELL per
frame, over the ideal-gas count) is a per-frame series with the same error estimator
(observables.mean_error). An error flagged unconverged is a lower bound. The trajectories
decorrelate after a few Lyapunov times (~6 time units at phi = 0.1), so long runs are compared
statistically (each difference also in units of the combined error), while runs shorter than that
still follow one trajectory and their differences show the time-step error itself. Writes
--out (default benchmarks/results/convergence.json; per phi, merged) and prints a markdown table.
Run: python benchmarks/convergence.py --phi 0.1 (then --phi 0.4; --table prints the table only)
"""
import argparse
import json
import os
import tempfile
import time

import environment
import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

import dipjax
from dipjax import Scene, analysis, driver, observables, packing

HERE = os.path.dirname(os.path.abspath(__file__))
RESULT = os.path.join(HERE, "results", "convergence.json")
N = 150
T_RUN, T_SKIP, T_FRAME = 30.0, 5.0, 0.05
RUNS = (("float64", 0.01), ("float64", 0.005), ("float64", 0.0025), ("float32", 0.005))
REFERENCE = ("float64", 0.0025)
G_SHELL = 0.05
OBSERVABLES = ("pressure", "pressure_contact", "pressure_total", "stress_icep", "stress_h", "stress_p", "mean_gap")
#: rows of the table: (label, analyze observable, tensor element or None)
ROWS = [("Pi (ICEP+H)", "pressure", None), ("Pi contact", "pressure_contact", None), ("Pi total", "pressure_total", None)]
ROWS += [(f"Sigma^{m}_{ij}", f"stress_{m.lower()}", {"xx": (0, 0), "zz": (2, 2)}[ij])
         for m in ("ICEP", "H", "P") for ij in ("xx", "zz") if (m, ij) != ("ICEP", "xx")]  # S^ICEP ~ ee: xx = 0
ROWS += [("mean gap", "mean_gap", None), ("g at contact", "g_contact", None)]


def g_at_contact(positions, box):
    """Per frame: pairs with 2 <= r < 2 + G_SHELL over the ideal-gas count of that shell, (F,)."""
    n = positions.shape[1]
    shell = 4.0 / 3.0 * np.pi * ((2.0 + G_SHELL) ** 3 - 8.0)
    ideal = 0.5 * n * (n - 1) * shell / float(np.prod(box))
    out = []
    for x in positions:
        d = x[:, None] - x[None]
        d -= box * np.round(d / box)
        r = np.sqrt(np.sum(d * d, axis=-1))[np.triu_indices(n, 1)]
        out.append(np.count_nonzero((r >= 2.0) & (r < 2.0 + G_SHELL)) / ideal)
    return np.asarray(out)


def one_run(phi, dtype, dt, folder, t_run=T_RUN, t_skip=T_SKIP):
    scene = Scene.from_phi(N, phi, dtype=dtype, dt=dt)
    x = packing.pack(Scene.from_phi(N, phi), seed=0)  # one packing per phi, whatever the dtype
    steps, save_every, skip = round(t_run / dt), round(T_FRAME / dt), round(t_skip / dt)
    path = os.path.join(folder, f"phi{phi}_{dtype}_dt{dt}.h5")
    t0 = time.perf_counter()
    traj = driver.simulate(scene, x, steps, save_every=save_every, out=path, overwrite=True, handle_signals=False)
    seconds = time.perf_counter() - t0
    res = analysis.analyze(path, observables=OBSERVABLES, skip=skip)
    row = {"dtype": dtype, "dt": dt, "steps": steps, "save_every": save_every, "skip_steps": skip,
           "run_seconds": seconds, "max_sweeps": int(traj.health["max_sweeps"]),
           "contact_capped_chunks": int(traj.health["contact_capped_chunks"]), "observables": {}}
    for name in OBSERVABLES:
        r = res[name]
        row["observables"][name] = {"value": np.asarray(r["value"]).tolist(), "error": np.asarray(r["error"]).tolist(),
                                    "converged": bool(r["converged"])}
    kept = np.asarray(traj.steps) >= skip
    est = observables.mean_error(g_at_contact(np.asarray(traj.positions)[kept], np.asarray(scene.box, float)))
    row["observables"]["g_contact"] = {"value": float(est.mean), "error": float(est.error),
                                       "converged": bool(est.converged)}
    return row


def _cell(o, element):
    v, e = np.asarray(o["value"]), np.asarray(o["error"])
    if element is not None:
        v, e = v[element], e[element]
    return float(v), float(e), o["converged"]


def table(result):
    lines = []
    for phi, runs in sorted(result["phis"].items()):
        by = {(r["dtype"], r["dt"]): r for r in runs}
        ref = by.get(REFERENCE)
        heads = [f"{'f32' if d == 'float32' else 'f64'} dt={dt}" for d, dt in RUNS if (d, dt) in by]
        meta = result.get("meta", {}).get(phi, {"t_run": result.get("t_run"), "t_skip": result.get("t_skip")})
        lines += [(f"\nphi = {phi}, N = {N}, T = {meta['t_run']} (first {meta['t_skip']} skipped); value +- 1 sigma "
                   "(`>=`: the error is flagged unconverged, a lower bound); [relative difference from f64 "
                   "dt=0.0025, that difference in combined sigmas]"), "",
                  "| observable | " + " | ".join(heads) + " |", "|---|" + "---|" * len(heads)]
        for label, name, element in ROWS:
            cells = []
            for key in RUNS:
                if key not in by:
                    continue
                v, e, conv = _cell(by[key]["observables"][name], element)
                cell = f"{v:.4g} +- {'' if conv else '>='}{e:.2g}"
                if ref is not None and key != REFERENCE:
                    rv, re_, _ = _cell(ref["observables"][name], element)
                    comb = np.hypot(e, re_)
                    rel = f"{(v - rv) / abs(rv):+.1%}" if rv else f"{v - rv:+.1e}"
                    cell += f" [{rel}, {(v - rv) / comb:+.1f}s]" if comb > 0 else f" [{rel}]"
                cells.append(cell)
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--phi", type=float, choices=(0.1, 0.4))
    p.add_argument("--table", action="store_true", help="print the table of the recorded results only")
    p.add_argument("--smoke", action="store_true", help="a 0.5-time-unit check of the script (nothing recorded)")
    p.add_argument("--t-run", type=float, default=T_RUN, help="time span of each run (eta/(eps E0^2))")
    p.add_argument("--t-skip", type=float, default=T_SKIP, help="transient discarded")
    p.add_argument("--out", default=RESULT, help="results JSON (merged per phi)")
    args = p.parse_args()
    result = {"phis": {}}
    if os.path.exists(args.out):
        with open(args.out) as fh:
            result = json.load(fh)
    if args.phi is not None and not args.table:
        with tempfile.TemporaryDirectory() as folder:
            rows = []
            for dtype, dt in RUNS:
                rows.append(one_run(args.phi, dtype, dt, folder, *((0.5, 0.1) if args.smoke else (args.t_run, args.t_skip))))
                print(json.dumps({k: v for k, v in rows[-1].items() if k != "observables"}), flush=True)
        if args.smoke:
            print(table({"phis": {str(args.phi): rows}}))
            return
        result["phis"][str(args.phi)] = rows
        result.setdefault("meta", {})[str(args.phi)] = {"t_run": args.t_run, "t_skip": args.t_skip}
        result.update(n=N, t_frame=T_FRAME, g_shell=G_SHELL, seed=0, near_field=True,
                      dipjax_version=dipjax.__version__, machine_shared_and_loaded=True)
        result.setdefault("environment", {})[str(args.phi)] = environment.describe("float64,float32")
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=1)
    print(table(result))


if __name__ == "__main__":
    main()
