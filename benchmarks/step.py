"""Steps per second of the full simulator, with each physics switch, float64 and float32.

N = 200 and 1000 at phi = 0.3, and N = 1222 at phi = 0.64 (L = 20); Ewald tolerance 1e-4.
Also the rollout overhead of `simulate` (host round trips, saving to H5MD, checkpoints) at
save_every = 50 against a bare jitted lax.scan rollout. Writes benchmarks/results/step.json and a
plot. Run: python benchmarks/step.py [--quick]
"""
import argparse
import json
import math
import os
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype

import dipjax
from dipjax import Scene, integrate, packing

CONFIGS = [  # the near field is on by default in a Scene: every row says it
    ("far field + contact", dict(near_field=False)),
    ("far field + near field + contact", dict(near_field=True)),
    ("ICEP only + contact", dict(dep=False, near_field=False)),
    ("contact only", dict(dep=False, icep=False)),
]


def steps_per_second(scene, x, steps):
    state = integrate.init_state(scene, x)
    run = jax.jit(lambda s: integrate.rollout(s, scene, steps))
    jax.block_until_ready(run(state))  # compile
    t = time.perf_counter()
    jax.block_until_ready(run(state))
    return steps / (time.perf_counter() - t)


def overhead(scene, x, steps, save_every):
    bare = steps_per_second(scene, x, steps)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "run.h5")
        dipjax.simulate(scene, x, steps, save_every=save_every, out=path, chunk_steps=250, overwrite=True)  # compile
        t = time.perf_counter()
        dipjax.simulate(scene, x, steps, save_every=save_every, out=path, chunk_steps=250, overwrite=True)
        full = steps / (time.perf_counter() - t)
    return dict(bare_steps_per_s=bare, simulate_steps_per_s=full, overhead=bare / full - 1.0)


def n1000(here, steps=100):
    """Steps/s at N = 1000, phi = 0.3 (float64) for each physics switch, interleaved with the FFT yardstick."""
    from environment import describe, fft_round_trip_seconds

    n, phi = 1000, 0.3
    L = (n * 4 / 3 * math.pi / phi) ** (1 / 3)
    x = packing.random_packing(n, (L, L, L), seed=0)
    rows = []
    for label, kw in CONFIGS:
        scene = Scene.create(n, (L, L, L), tol=1e-4, **kw)
        best = max(steps_per_second(scene, x, steps) for _ in range(2))
        rows.append(dict(physics=label, steps_per_s=best, grid=scene.grid, order=scene.order, r_cut=scene.r_cut,
                         fft_round_trip_64_ms=1e3 * fft_round_trip_seconds()))
        print(f"N={n} phi={phi} {label:34s} float64: {best:7.1f} steps/s", flush=True)
    with open(os.path.join(here, "results", "step.json")) as f:
        out = json.load(f)
    out["n1000"] = dict(environment=describe("float64"), n=n, phi=phi, steps=steps, rows=rows,
                        near_field_adds=rows[0]["steps_per_s"] / rows[1]["steps_per_s"] - 1.0,
                        target="far field + near field + contact >= 60 steps/s; near field adds <= 10%")
    with open(os.path.join(here, "results", "step.json"), "w") as f:
        json.dump(out, f, indent=1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--overhead-only", action="store_true")
    ap.add_argument("--n1000-only", action="store_true", help="N = 1000 at phi 0.3 only, float64, side by side "
                    "with the 64^3 FFT round trip; stored under 'n1000' in the existing step.json")
    args = ap.parse_args()
    here = os.path.dirname(os.path.abspath(__file__))
    if args.overhead_only:  # refresh only the simulate-overhead entry of an existing step.json
        n = 1000
        L = (n * 4 / 3 * math.pi / 0.3) ** (1 / 3)
        ov = overhead(Scene.create(n, (L, L, L), tol=1e-4), packing.random_packing(n, (L, L, L), seed=0), 500, 50)
        print(f"simulate overhead at save_every=50 (N=1000): {100 * ov['overhead']:.1f}%")
        with open(os.path.join(here, "results", "step.json")) as f:
            out = json.load(f)
        out["overhead"] = ov
        with open(os.path.join(here, "results", "step.json"), "w") as f:
            json.dump(out, f, indent=1)
        return
    if args.n1000_only:
        n1000(here)
        return
    cases = [(200, 0.3), (1000, 0.3), (1222, 0.64)]
    steps = 50 if args.quick else 200
    rows = []
    for n, phi in cases:
        L = 20.0 if n == 1222 else (n * 4 / 3 * math.pi / phi) ** (1 / 3)
        x = packing.random_packing(n, (L, L, L), seed=0)
        for label, kw in CONFIGS:
            for dtype in ("float64", "float32"):
                scene = Scene.create(n, (L, L, L), tol=1e-4, dtype=dtype, **kw)
                sps = steps_per_second(scene, x, steps)
                rows.append(dict(n=n, phi=round(n * 4 / 3 * math.pi / L**3, 4), physics=label, dtype=dtype,
                                 steps_per_s=sps, grid=scene.grid, order=scene.order, r_cut=scene.r_cut))
                print(f"N={n} phi={rows[-1]['phi']} {label:34s} {dtype}: {sps:7.1f} steps/s", flush=True)
    n = 1000
    L = (n * 4 / 3 * math.pi / 0.3) ** (1 / 3)
    ov = overhead(Scene.create(n, (L, L, L), tol=1e-4), packing.random_packing(n, (L, L, L), seed=0),
                  500 if not args.quick else 100, 50)
    print(f"simulate overhead at save_every=50 (N=1000): {100 * ov['overhead']:.1f}%")
    from environment import describe
    out = dict(environment=describe("float64 and float32 (rows say)"), rows=rows, overhead=ov)
    os.makedirs(os.path.join(here, "results"), exist_ok=True)
    with open(os.path.join(here, "results", "step.json"), "w") as f:
        json.dump(out, f, indent=1)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4))
    labels = [f"{r['physics']}\n{r['dtype']}" for r in rows if r["n"] == 1000]
    for n_, mk in ((200, "o"), (1000, "s"), (1222, "^")):
        ax.plot(range(len(labels)), [r["steps_per_s"] for r in rows if r["n"] == n_], mk + "-", label=f"N={n_}")
    ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("steps / s")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(here, "results", "step.png"), dpi=120)


if __name__ == "__main__":
    main()
