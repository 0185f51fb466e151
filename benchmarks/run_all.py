"""Run the benchmark suite on one device kind: python benchmarks/run_all.py --device cpu|gpu [--quick].

Each benchmark runs in its own process with JAX_PLATFORMS set to the device kind (cpu, or cuda for
gpu), so the figures it writes to benchmarks/results/*.json are that device's; every one records the
device, dtype and jax version (benchmarks/environment.py). With --device gpu and no GPU visible to
JAX it stops at once with one line (exit 2); nothing in the suite needs a GPU on CPU. A summary
(exit codes, wall times, environment) goes to benchmarks/results/run_all_<device>.json.
"""
import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
PLATFORM = {"cpu": "cpu", "gpu": "cuda"}
#: (script, arguments for a quick run, arguments for a full run); scripts absent here are skipped.
SUITE = [
    ("ewald_time_vs_error.py", ["--quick-a"], []),
    ("periodic_sums.py", [], []),
    ("spme_levers.py", [], []),
    ("near_field_cost.py", [], []),
    ("near_list.py", [], []),
    ("scaling.py", ["--n", "1000", "10000", "--rounds", "4"], []),
    ("throughput.py", ["--rounds", "2"], []),
    ("analytic_differentiation.py", [], []),
    ("accuracy_unusual.py", [], []),
    ("step.py", ["--quick"], []),
    ("calibrate_costs.py", [], []),
    ("observables.py", ["--frames", "4", "--repeat", "1"], []),
    ("gradients.py", ["--quick"], []),
    ("sweep.py", [], []),
]


def device_check(device):
    """None if JAX sees the device kind, else the reason (one line)."""
    probe = f"import jax; d = jax.devices({device!r}); print(d[0])"
    env = dict(os.environ, JAX_PLATFORMS=PLATFORM[device])
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
    if done.returncode == 0:
        return None
    last = (done.stderr.strip().splitlines() or ["no output"])[-1]
    return f"JAX finds no {device.upper()} ({last[:200]})"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", choices=sorted(PLATFORM), required=True)
    ap.add_argument("--quick", action="store_true", help="the short variant of each benchmark")
    ap.add_argument("--only", default="", help="comma-separated script names to run (default: all)")
    args = ap.parse_args()
    problem = device_check(args.device)
    if problem:
        print(f"run_all: --device {args.device}: {problem}; run on a machine with one, or use --device cpu",
              file=sys.stderr)
        sys.exit(2)
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    env = dict(os.environ, JAX_PLATFORMS=PLATFORM[args.device])
    rows = []
    for script, quick, full in SUITE:
        if (only and script not in only) or not (HERE / script).exists():
            continue
        t = time.perf_counter()
        done = subprocess.run([sys.executable, str(HERE / script), *(quick if args.quick else full)], env=env,
                              capture_output=True, text=True)
        rows.append(dict(script=script, exit_code=done.returncode, seconds=time.perf_counter() - t,
                         stderr_tail=done.stderr[-1500:] if done.returncode else ""))
        print(f"{script}: exit {done.returncode}, {rows[-1]['seconds']:.0f} s", flush=True)
    sys.path.insert(0, str(HERE))
    os.environ["JAX_PLATFORMS"] = PLATFORM[args.device]
    from environment import describe
    out = dict(environment=describe("per benchmark"), quick=args.quick, runs=rows)
    (HERE / "results" / f"run_all_{args.device}.json").write_text(json.dumps(out, indent=1))
    sys.exit(max([r["exit_code"] for r in rows], default=0) and 1)


if __name__ == "__main__":
    main()
