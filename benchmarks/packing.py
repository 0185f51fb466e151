"""Run time of `dipjax.packing.random_packing` for N = 1200 (periodic) and between walls.

Writes benchmarks/results/packing.json: wall-clock seconds (median of `--repeats` seeds) and the
minimum pair distance for each case. Run: python benchmarks/packing.py [--repeats 3]
"""
from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype

import argparse
import json
import os
import platform
import time

import numpy as np

from dipjax import packing

CASES = [  # (label, phi, Lz or None)
    ("periodic phi=0.3", 0.3, None),
    ("periodic phi=0.55", 0.55, None),
    ("periodic phi=0.64", 0.64, None),
    ("walls Lz=10 phi=0.55", 0.55, 10.0),
]


def box_for(n: int, phi: float, lz: float | None) -> np.ndarray:
    v = n * packing.SPHERE_VOLUME / phi
    if lz is None:
        return np.full(3, v ** (1 / 3))
    side = (v / lz) ** 0.5
    return np.array([side, side, lz])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=1200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "packing.json"))
    args = ap.parse_args()
    rows = []
    for label, phi, lz in CASES:
        box = box_for(args.n, phi, lz)
        times, gaps = [], []
        for seed in range(args.repeats):
            t0 = time.perf_counter()
            x = packing.random_packing(args.n, box, walls=lz is not None, seed=seed)
            times.append(time.perf_counter() - t0)
            gaps.append(packing.min_distance(x, box, lz is not None))
        rows.append(dict(case=label, n=args.n, phi=phi, lz=lz, seconds_median=float(np.median(times)),
                         seconds=times, min_pair_distance=min(gaps)))
        print(f"{label:24s} median {np.median(times):6.2f} s  (runs {', '.join(f'{t:.2f}' for t in times)})"
              f"  min distance {min(gaps):.9f}", flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(),
                       note="2-core CPU shared with other jobs; times are wall clock", results=rows), fh, indent=1)


if __name__ == "__main__":
    main()
