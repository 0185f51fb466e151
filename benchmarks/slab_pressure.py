"""The cutoff-independent in-slab pressure against confinement (issue 8): a walled chi sweep run
with `dipjax sweep`, analysed with `dipjax analyze`, and set against the mean-field slab term.

pressure_in_slab sums the pair stresslets inside the slab to min(Lx, Ly)/2 and adds the lateral
mean-field tail beyond (observables.slab_tail_sums). For uncorrelated hard spheres (a spherical
hole of radius 2 around each) in a laterally infinite slab with the field normal to it, that sum is
-pi n^2 (the ICEP trace (9/8)(1 - 3 cos^2)/R^3 summed plane by plane: 8 pi / 3 from the hole, the
Lorentz-cavity term), which a spherical cutoff leaves out. Writes results/slab_pressure.json.

    python benchmarks/slab_pressure.py [--dir DIR] [--reuse]   (--reuse: analyse DIR as it is)
"""
import argparse
import csv
import json
import math
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
PHI, N, CHIS, SEEDS, STEPS, SKIP = 0.2, 200, (0.05, 0.107, 0.163, 0.22), 4, 3000, 500


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dir", default="slab_pressure_runs")
    p.add_argument("--reuse", action="store_true", help="analyse the sweep already in --dir")
    args = p.parse_args(argv)
    exe = [sys.executable, "-m", "dipjax.cli"]
    sweep = ["sweep", "--phi", str(PHI), "--n", str(N), "--walls", "--chi", *map(str, CHIS), "--seeds", str(SEEDS),
             "--steps", str(STEPS), "--save-every", "10", "--out", args.dir, "--quiet"]
    t0 = time.perf_counter()
    if not args.reuse:
        subprocess.run(exe + sweep + ["--force"], check=True)
    analyze = ["analyze", args.dir, "--observables", "pressure", "pressure_in_slab", "pressure_wall", "stress_icep",
               "--skip", str(SKIP)]
    subprocess.run(exe + analyze, check=True, capture_output=True)
    n_density = PHI / (4.0 / 3.0 * math.pi)
    mean_field = -math.pi * n_density ** 2
    rows = []
    with open(os.path.join(args.dir, "summary_points.csv")) as fh:
        for r in csv.DictReader(fh):
            row = {k: float(r[k]) for k in ("chi", "replicas", "pressure", "pressure_error", "pressure_in_slab",
                                            "pressure_in_slab_error", "pressure_wall", "pressure_wall_error")}
            row["pressure_in_slab_less_mean_field"] = row["pressure_in_slab"] - mean_field
            rows.append(row)
    sys.path.insert(0, HERE)
    from environment import describe

    out = dict(description=__doc__.splitlines()[0], phi=PHI, n=N, seeds=SEEDS, steps=STEPS, skip=SKIP,
               commands=["dipjax " + " ".join(sweep), "dipjax " + " ".join(analyze)],
               mean_field_minus_pi_n2=mean_field, rows=rows, environment=describe("float64"),
               seconds=time.perf_counter() - t0)
    with open(os.path.join(HERE, "results", "slab_pressure.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
