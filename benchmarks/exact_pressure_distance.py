"""Is the exact-stresslet pressure determined once the contact model fixes the smallest gap?
(issue 8: "from phi = 0.3 the exact Pi is not determined").

With exact contact (d = 2) the projection holds touching pairs at gap 0, where the two-sphere
stresslets keep changing (`--gap-traces`: the h part's trace with the field normal to the line of
centres rises without a limit in sight, from fresh two-sphere solves at gaps 0.01 down to 3e-4);
the tables hold them at their R = 2.001 values below gap 1e-3, so Pi_exact then depends on the
table's end, not on physics. A contact model with a finite target distance d > 2.001 (the
paper's ~2.005) keeps every pair inside the tables. This runs the paper's method (near field on,
dt 0.005) with the contact projection to d = 2, 2.002 and 2.005 (contact_stress.step_to_distance)
at phi 0.3, 0.4, 0.5, and records on frames every FRAME_EVERY steps after a burn-in:
  pressure_exact (the exact stresslets of the paper's mechanisms icep + h), the paper-formula Pi,
  and the pairs per sphere and Pi_exact share of gaps below 0.01, all from one
  observables.exact.pressure_by_gap per frame (its bins sum to stress_exact's total).
Errors: observables.mean_error over the frames (Sokal window; `converged` says whether the series
was long enough).

    python benchmarks/exact_pressure_distance.py [--n 200 ...] [--phis ...] [--distances ...] [--seeds K]
        [--burn 2000] [--sample 8000] [--out PATH]
writes benchmarks/results/exact_pressure_distance.json and .png (a summary per (N, phi, d) over the seeds);
    python benchmarks/exact_pressure_distance.py --gap-traces
adds the stresslet traces of fresh two-sphere solves at gaps 0.01 to 3e-4 to that JSON (about a minute).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from contact_stress import step_to_distance  # noqa: E402
from dipjax import Scene, integrate, observables as obs, packing  # noqa: E402
from dipjax.observables import exact  # noqa: E402
from environment import describe  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
FRAME_EVERY = 100
PHIS = (0.3, 0.4, 0.5)
DISTANCES = (2.0, 2.002, 2.005)


@jax.jit
def _frames(state, scene, distance):
    """FRAME_EVERY steps to `distance`; returns (new state, overflow)."""
    def body(s, _):
        new, _ = step_to_distance(s, scene, distance)
        return new, new.nbrs.did_buffer_overflow
    new, overflow = jax.lax.scan(body, state, None, length=FRAME_EVERY)
    return new, jnp.any(overflow)


def run_case(n, phi, distance, burn, sample, dt=0.005, seed=0):
    scene = Scene.from_phi(n, phi, dt=dt, near_field=True, tol=1e-4)
    state = integrate.init_state(scene, packing.pack(scene, seed=seed))
    t0 = time.perf_counter()
    pi_exact, pi_paper, close_pairs, close_share = [], [], [], []
    for k in range((burn + sample) // FRAME_EVERY):
        state, overflow = _frames(state, scene, distance)
        if bool(overflow):
            raise RuntimeError("neighbour list overflowed: raise the capacity")
        state = dataclasses.replace(state, nbrs=integrate.rebuild(
            state.nbrs, integrate.wrap(state.positions, scene), scene.box))
        if (k + 1) * FRAME_EVERY <= burn:
            continue
        # the bins sum to stress_exact's and the paper formulas' totals (equal to round-off)
        by_gap = exact.pressure_by_gap(integrate.wrap(state.positions, scene), scene.box, scene.field,
                                       edges=(0.0, 0.01, 2.0))
        pi_exact.append(float(np.sum(by_gap["exact"])))
        pi_paper.append(float(np.sum(by_gap["paper"])))
        close_pairs.append(float(by_gap["pairs"][0]))
        close_share.append(float(by_gap["exact"][0]))
    out = dict(n=n, phi=round(float(scene.phi), 4), dt=dt, contact_distance=distance, seed=seed, burn=burn,
               sample=sample,
               frames=len(pi_exact), wall_s=round(time.perf_counter() - t0, 1))
    for name, series in (("pressure_exact", pi_exact), ("pressure_paper", pi_paper),
                         ("pressure_exact_from_gaps_below_0.01", close_share)):
        est = obs.mean_error(jnp.asarray(series))
        out[name] = float(est.mean)
        out[name + "_error"] = float(est.error)
        out[name + "_converged"] = bool(est.converged)
    out["pairs_per_sphere_gap_below_0.01"] = float(np.mean(close_pairs))
    return out


GAPS = (0.01, 0.003, 0.001, 0.0003)


def stresslet_traces_near_contact():
    """tr S of one sphere of a pair, per mechanism, with the field along the line of centres (par)
    and normal to it (perp), from fresh twosphere solves at GAPS: how the exact stresslets behave
    as the gap closes (eps E0^2 a^3)."""
    from dipjax import twosphere

    rows = []
    for gap in GAPS:
        sol = twosphere.solve(2.0 + gap)
        row = dict(gap=gap, L=sol["L"])
        for m in twosphere.STRESSLET_MECHANISMS:
            zz_par, xx_par, zz_perp, xx_perp, yy_perp, _ = (float(v) for v in sol["stresslet"][m][0])
            row[f"{m}_trace_par"] = zz_par + 2.0 * xx_par
            row[f"{m}_trace_perp"] = zz_perp + xx_perp + yy_perp
        rows.append(row)
    return rows


def summarise(results):
    """Per (n, phi, contact distance): Pi_exact and the paper-formula Pi averaged over the seeds
    (observables.combine_replicas from two seeds on): `_error` the single-run errors combined
    (sqrt(sum e^2) / K; lower bounds, see the module notes), `_spread_error` the seeds' spread
    (std / sqrt K), `_combined_error` the error combine_replicas uses (the single-run error for one seed)."""
    groups = {}
    for r in results:
        groups.setdefault((r["n"], r["phi"], r["contact_distance"]), []).append(r)
    rows = []
    for (n, phi, d), rs in sorted(groups.items()):
        row = dict(n=n, phi=phi, contact_distance=d, seeds=len(rs))
        for name in ("pressure_exact", "pressure_paper"):
            means, errors = [r[name] for r in rs], [r[name + "_error"] for r in rs]
            if len(rs) == 1:
                row.update({name: means[0], name + "_error": errors[0], name + "_combined_error": errors[0]})
                continue
            est = obs.combine_replicas(means, errors)
            row.update({name: float(est.mean), name + "_error": float(est.single_error),
                        name + "_spread_error": float(est.spread_error), name + "_combined_error": float(est.error)})
        rows.append(row)
    return rows


def plot(summary, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.3))
    for n, d in sorted({(r["n"], r["contact_distance"]) for r in summary}):
        rows = [r for r in summary if r["contact_distance"] == d and r["n"] == n]
        phis = [r["phi"] for r in rows]
        label = f"N = {n}, d = {d:g}"
        axes[0].errorbar(phis, [r["pressure_exact"] for r in rows],
                         yerr=[r["pressure_exact_combined_error"] for r in rows], marker="o", capsize=2, label=label)
        axes[1].errorbar(phis, [r["pressure_paper"] for r in rows],
                         yerr=[r["pressure_paper_combined_error"] for r in rows], marker="s", capsize=2, label=label)
    for ax, title in zip(axes, ("Pi from the exact stresslets", "Pi from the paper's eqs. 11-12")):
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("phi")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("Pi (eps E0^2)")
    fig.suptitle("contact target distance d (near field on, dt 0.005; errors: observables.combine_replicas "
                 "over the seeds)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[200], help="sphere numbers (the box follows from phi)")
    ap.add_argument("--phis", type=float, nargs="+", default=list(PHIS))
    ap.add_argument("--distances", type=float, nargs="+", default=list(DISTANCES),
                    help="contact target distances d (>= 2, lengths a)")
    ap.add_argument("--seeds", type=int, default=1, help="independent packings per case (seeds 0 .. K-1)")
    ap.add_argument("--burn", type=int, default=2000, help="steps dropped (t = 10 at dt 0.005)")
    ap.add_argument("--sample", type=int, default=8000, help="steps sampled, a frame every FRAME_EVERY")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "exact_pressure_distance.json"))
    ap.add_argument("--gap-traces", action="store_true",
                    help="only add stresslet_traces_near_contact to --out (about a minute)")
    args = ap.parse_args()
    if args.gap_traces:
        with open(args.out) as fh:
            payload = json.load(fh)
        payload["stresslet_traces_near_contact"] = stresslet_traces_near_contact()
        with open(args.out, "w") as fh:
            json.dump(payload, fh, indent=1)
        print(json.dumps(payload["stresslet_traces_near_contact"], indent=1))
        return
    if args.burn < 0:
        ap.error(f"--burn={args.burn}: a number of steps >= 0 is required")
    if args.sample < 2 * FRAME_EVERY:
        ap.error(f"--sample={args.sample}: at least {2 * FRAME_EVERY} steps (two frames) are required")
    if args.seeds < 1:
        ap.error(f"--seeds={args.seeds}: at least one packing is required")
    if min(args.n) < 2:
        ap.error(f"--n {min(args.n)}: at least two spheres are required")
    if not all(0.0 < p < 0.64 for p in args.phis):
        ap.error(f"--phis {args.phis}: volume fractions in (0, 0.64) are required")
    if min(args.distances) < 2.0:
        ap.error(f"--distances {args.distances}: contact distances >= 2 (touching spheres) are required")
    command = (f"python benchmarks/exact_pressure_distance.py --n {' '.join(map(str, args.n))} "
               f"--phis {' '.join(f'{p:g}' for p in args.phis)} --distances {' '.join(f'{d:g}' for d in args.distances)} "
               f"--seeds {args.seeds} --burn {args.burn} --sample {args.sample}")
    if args.out != ap.get_default("out"):
        command += f" --out {os.path.relpath(args.out)}"
    results = []
    for n in args.n:
        for phi in args.phis:
            for d in args.distances:
                for seed in range(args.seeds):
                    results.append(run_case(n, phi, d, args.burn, args.sample, seed=seed))
                    print(json.dumps(results[-1]), flush=True)
                    payload = dict(environment=describe("float64"), frame_every=FRAME_EVERY, results=results,
                                   summary=summarise(results), command=command)
                    with open(args.out, "w") as fh:
                        json.dump(payload, fh, indent=1)
    plot(summarise(results), os.path.splitext(args.out)[0] + ".png")
    print("written", args.out)


if __name__ == "__main__":
    main()
