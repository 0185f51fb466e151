"""Exact two-sphere stresslets (dipjax.observables.exact) against the paper's eqs. 11-12.

    python benchmarks/stresslets.py [--n 1000] [--repeat 15] [--science-n 500]

1. Cost, side by side in one process, jitted, N = n at phi = 0.3 from a hard-sphere packing, the
   calls interleaved round by round:
   - the totals analyze uses: `exact.stress_exact` (icep + h, each pair once) against the paper's
     `stress.stresslet_sums` (target: exact <= 1.5x paper);
   - in analyze's fused pair pass: the paper's sums alone against the paper's sums plus the
     exact part in the same pass (run_pair_parts: one gather and minimum image per pair);
   - per particle: `exact.stresslets_exact` against `stress.stresslets`.
2. Science (no dynamics): at phi = 0.1 ... 0.5 from hard-sphere packings (dipjax.packing: an
   equilibrium hard-sphere structure, not the field-driven one of the paper's runs), the paper's
   and the exact normal stresses and Pi, and the DEP stress with Pi_dep / Pi_exact.

Writes benchmarks/results/stresslets.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype
import jax.numpy as jnp
import numpy as np

from dipjax import neighbors, packing
from dipjax.observables import exact, pair_chunk, run_pair_parts, stress

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import environment

HERE = os.path.dirname(os.path.abspath(__file__))
Z = jnp.array([0.0, 0.0, 1.0])


def box_for(n, phi):
    return np.full(3, (n * 4.0 / 3.0 * np.pi / phi) ** (1.0 / 3.0))


def timed(fns, repeat):
    """{name: (min, median)} wall time of each fn() (blocked), after one warm-up call each
    (compilation), the calls interleaved round by round so that load changes hit all alike; the
    minimum is the least load-sensitive figure on a shared machine."""
    for fn in fns.values():
        jax.block_until_ready(fn())
    ts = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            ts[k].append(time.perf_counter() - t0)
    return {k: (float(np.min(v)), float(np.median(v))) for k, v in ts.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--science-n", type=int, default=500)
    ap.add_argument("--phis", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5])
    args = ap.parse_args(argv)

    box = box_for(args.n, 0.3)
    x = jnp.asarray(packing.random_packing(args.n, box, seed=0))
    b = jnp.asarray(box)
    cut = float(np.min(box) / 2)
    chunk = pair_chunk(args.n, None)

    @jax.jit
    def fused_paper(x):
        return run_pair_parts((stress.stresslet_pair_part(Z, cut, x.dtype),), x, b, chunk)

    @jax.jit
    def fused_paper_exact(x):   # analyze's pass: the exact part beside the paper's, on relabelled positions
        return run_pair_parts((stress.stresslet_pair_part(Z, cut, x.dtype), exact.exact_pair_part(Z, cut, x.dtype)),
                              exact.relabelled(x), b, chunk)

    load_before = environment.describe("float64")
    t = timed({"paper_sums": lambda: stress.stresslet_sums(x, b, Z),
               "stress_exact": lambda: exact.stress_exact(x, b, Z),
               "stress_exact_dep": lambda: exact.stress_exact(x, b, Z, mechanisms=exact.EXACT_MECHANISMS),
               "stress_exact_far_only": lambda: exact.stress_exact(x, b, Z, near_per_particle=1),
               "fused_paper": lambda: fused_paper(x),
               "fused_paper_plus_exact": lambda: fused_paper_exact(x),
               "paper_per_particle": lambda: stress.stresslets(x, b, Z),
               "exact_per_particle": lambda: exact.stresslets_exact(x, b, Z)}, args.repeat)
    ratio = lambda a, c, k: t[a][k] / t[c][k]
    cost = {"n": args.n, "phi": 0.3, "repeat": args.repeat, "seconds_min_median": t,
            "ratio_stress_exact_over_paper_sums_min": ratio("stress_exact", "paper_sums", 0),
            "ratio_stress_exact_over_paper_sums_median": ratio("stress_exact", "paper_sums", 1),
            "ratio_stress_exact_with_dep_over_paper_sums_min": ratio("stress_exact_dep", "paper_sums", 0),
            "ratio_fused_paper_plus_exact_over_fused_paper_min": ratio("fused_paper_plus_exact", "fused_paper", 0),
            "ratio_fused_paper_plus_exact_over_fused_paper_median": ratio("fused_paper_plus_exact", "fused_paper", 1),
            "ratio_exact_over_paper_per_particle_min": ratio("exact_per_particle", "paper_per_particle", 0),
            "ratio_exact_over_paper_per_particle_median": ratio("exact_per_particle", "paper_per_particle", 1),
            "overflow": bool(exact.stress_exact(x, b, Z).overflow) or bool(exact.stresslets_exact(x, b, Z).overflow),
            "what": "per frame, jitted. paper_sums: stress.stresslet_sums (sum_a S^ICEP_a and S^H_a, each pair "
                    "once); stress_exact: exact.stress_exact (icep + h; _dep: with dep; _far_only: a near budget "
                    "of 1 per offset, i.e. the far field and the compaction without the near evaluation: the "
                    "cost split); fused_*: analyze's single pair pass (run_pair_parts) with the paper's part "
                    "alone or with exact.exact_pair_part too, i.e. the exact stress's added cost in analyze; "
                    "*_per_particle: the (N, 3, 3) per-particle stresslets (stress.stresslets, "
                    "exact.stresslets_exact)",
            "environment_before": load_before, "load_average_after": environment.describe("float64")["load_average"]}
    print(json.dumps(cost, indent=1), flush=True)

    science = []
    for phi in args.phis:
        bx = box_for(args.science_n, phi)
        xs = packing.random_packing(args.science_n, bx, seed=1)
        res = exact.stress_comparison(jnp.asarray(xs), jnp.asarray(bx), Z)
        gaps = np.asarray(jnp.linalg.norm(neighbors.minimum_image(xs[:, None] - xs[None], jnp.asarray(bx)), axis=-1))
        gaps = gaps[np.triu_indices(len(xs), 1)] - 2.0
        res.update({"phi": phi, "n": args.science_n, "near_pairs_per_particle": float(2 * np.sum(gaps < 2.0) / len(xs)),
                    "pressure_by_gap": exact.pressure_by_gap(xs, bx, np.asarray(Z))})
        science.append(res)
        print(json.dumps(res), flush=True)

    out = {"benchmark": "stresslets", "device": str(jax.devices()[0]), "backend": jax.default_backend(),
           "dtype": "float64", "jax": jax.__version__, "python": platform.python_version(),
           "machine": f"{platform.machine()} {os.cpu_count()} cores, shared with other jobs (run under the CPU lock)",
           "environment": environment.describe("float64"),
           "cost": cost, "science": science,
           "notes": "Exact: two-sphere pair stresslets for R < 4, their O(R^-3) far field beyond (the paper's "
                    "tensor forms with the solver's coefficients), pairwise additive; configurations are "
                    "hard-sphere packings, not field-driven suspensions."}
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "stresslets.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    plot(science, os.path.join(HERE, "results", "stresslets.png"))


def plot(science, path):
    """Pi against phi (paper, exact, DEP) and, at the middle phi, Pi by gap."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    phi = [s["phi"] for s in science]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6))
    a1.plot(phi, [s["paper"]["Pi"] for s in science], "o-", label="paper eqs. 11-12")
    a1.plot(phi, [s["exact"]["Pi"] for s in science], "s-", label="exact (icep + h)")
    a1.plot(phi, [s["dep"]["Pi_dep"] for s in science], "^-", label="DEP (exact)")
    a1.set_xlabel("phi (hard-sphere packings)")
    a1.set_ylabel("Pi  [eps E0^2]")
    a1.legend(fontsize=8)
    mid = science[len(science) // 2]
    g = mid["pressure_by_gap"]
    labels = [f"{lo:g}-{hi:.3g}" for lo, hi in zip(g["edges"][:-1], g["edges"][1:])]
    k = np.arange(len(labels))
    a2.bar(k - 0.27, g["paper"], 0.27, label="paper")
    a2.bar(k, g["exact"], 0.27, label="exact")
    a2.bar(k + 0.27, g["dep"], 0.27, label="DEP")
    a2.set_xticks(k, labels, rotation=45, fontsize=7)
    a2.set_xlabel(f"gap |R| - 2 (phi = {mid['phi']})")
    a2.set_ylabel("share of Pi")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
