"""Cost of the in-scan stress sampling (issue 10 item 2) against the plain time step.

For each scene, integrate.advance_frames runs the same chunk of steps without sampling and with
analysis.InScanSampler every k steps (k in --every), side by side in one process, alternating
and taking the best of --repeat, so that the load of the shared machine cancels in the ratio.
The sampler computes Sigma^ICEP and Sigma^H over unordered pairs and the contact stress Sigma^P
(one contact projection with pair displacements), the same quantities analyze takes from frames.

    python benchmarks/in_scan.py [--cases 100:0.1 100:0.4 1000:0.3] [--steps 100] [--every 1 5 10]

Writes benchmarks/results/in_scan_cost.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import environment  # noqa: E402

import dipjax  # noqa: E402
from dipjax import analysis, integrate, packing  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def seconds(state, scene, steps, sample, every, repeat):
    run = lambda: integrate.advance_frames(state, scene, 1, steps, sample, every)  # noqa: E731
    jax.block_until_ready(run())
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(run())
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["100:0.1", "100:0.4", "1000:0.3"])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--every", type=int, nargs="+", default=[1, 5, 10])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "in_scan_cost.json"))
    args = ap.parse_args(argv)
    result = dict(description=__doc__.splitlines()[0], steps_per_timing=args.steps, repeat=args.repeat,
                  environment=environment.describe("float64"), cases=[])
    for case in args.cases:
        n, phi = int(case.split(":")[0]), float(case.split(":")[1])
        scene = dipjax.Scene.from_phi(n, phi, tol=1e-3, dt=0.01)
        state = integrate.init_state(scene, packing.pack(scene, seed=0))
        state = integrate.advance_frames(state, scene, 1, 50)[0]   # past the first contacts
        plain = seconds(state, scene, args.steps, None, 1, args.repeat)
        row = dict(n=n, phi=phi, ms_per_step=1e3 * plain / args.steps, sampled={})
        for k in args.every:
            t = seconds(state, scene, args.steps, analysis.InScanSampler(), k, args.repeat)
            again = seconds(state, scene, args.steps, None, 1, args.repeat)   # the plain step again: drift check
            base = min(plain, again)
            row["sampled"][str(k)] = dict(ms_per_step=1e3 * t / args.steps, overhead=t / base - 1.0,
                                          plain_ms_per_step_again=1e3 * again / args.steps)
        result["cases"].append(row)
        print(json.dumps(row), flush=True)
    result["load_average_after"] = environment.describe("float64")["load_average"]
    environment.write_json(args.out, result, indent=1)


if __name__ == "__main__":
    main()
