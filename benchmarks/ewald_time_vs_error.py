"""SPME time against achieved error, cost against N, and the direct structure-factor Ewald.

Writes benchmarks/results/ewald.json and benchmarks/results/ewald.png.

(a) N = 1000, L = 20 (phi = 0.52, hard-sphere packing): time per velocity evaluation (jitted,
    neighbour-list update check included, no rebuild) against the relative RMS error measured
    against the structure-factor reference, tol = 1e-2 .. 1e-10, float64 and float32, with
    dipjax.hostmemory.reuse_large_blocks() set for the whole process, as the dipjax command does.
(b) phi = 0.3, tol = 1e-4: time per evaluation for N = 1e3 .. 1e5, fitted exponent, peak memory
    (each N in a fresh subprocess, ru_maxrss).
(c) the direct structure-factor Ewald (tests/ewald_reference.py, NumPy) on the same axes.

Run: python benchmarks/ewald_time_vs_error.py [--quick | --quick-a | --a-only]
"""
import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))


def time_call(f, *args, repeat=10):
    import jax
    jax.block_until_ready(f(*args))
    best = []
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(repeat):
            jax.block_until_ready(f(*args))
        best.append((time.perf_counter() - t) / repeat)
    return min(best)


def evaluation(scene, x):
    """Jitted (neighbour update check + velocity) and its rebuild cost."""
    import jax
    import jax.numpy as jnp
    from dipjax import ewald, neighbors
    nf = neighbors.neighbor_fn(scene)
    xj = jnp.asarray(x, scene.real_dtype)
    nbrs = nf.allocate(xj)

    @jax.jit
    def velocity(pos, nbrs):
        nbrs = nbrs.update(pos)
        return ewald.velocity(pos, nbrs.idx, scene), nbrs

    t_eval = time_call(velocity, xj, nbrs)
    rebuild = jax.jit(lambda pos, nb: nf.update(pos, nb, ))
    # a displacement beyond half the skin forces the rebuild branch
    shifted = jnp.mod(xj + scene.skin, scene.box)
    t_rebuild = time_call(rebuild, shifted, nbrs, repeat=3)
    u, _ = velocity(xj, nbrs)
    return np.asarray(u, dtype=np.float64), t_eval, t_rebuild


def part_a(quick):
    from dipjax import Scene, packing
    from ewald_reference import ewald_reference
    L, n = 20.0, 1000
    x = packing.random_packing(n, (L, L, L), seed=11)
    c = (-9 / 8, -11 / 24 + 1 / 12)
    t = time.perf_counter()
    ref = ewald_reference(x, (L, L, L), c_s=c[0], c_t=c[1], s=7.0)
    t_ref = time.perf_counter() - t
    rows = []
    tols = [1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10]
    if quick:
        tols = [1e-2, 1e-4, 1e-6]
    for dtype in ("float64", "float32"):
        for tol in tols:
            if dtype == "float32" and tol < 1e-5:
                continue
            scene = Scene.create(n, (L, L, L), tol=tol, dtype=dtype)
            u, t_eval, t_rebuild = evaluation(scene, x)
            err = float(np.sqrt(np.mean((u - ref) ** 2) / np.mean(ref**2)))
            rows.append(dict(dtype=dtype, tol=tol, error=err, predicted=scene.predicted_error, seconds=t_eval,
                             rebuild_seconds=t_rebuild, xi=float(scene.xi), r_cut=scene.r_cut, grid=scene.grid,
                             order=scene.order))
            print(f"(a) {dtype} tol {tol:.0e}: error {err:.2e} (predicted {scene.predicted_error:.2e}) "
                  f"{t_eval * 1e3:.2f} ms, rebuild {t_rebuild * 1e3:.1f} ms, grid {scene.grid} p {scene.order} "
                  f"r_c {scene.r_cut:.2f}", flush=True)
    # (c) direct structure-factor Ewald at a few truncations, same configuration
    direct = []
    for s in ([3.0, 4.0, 5.0] if quick else [2.5, 3.0, 3.5, 4.0, 5.0, 6.0]):
        t = time.perf_counter()
        u = ewald_reference(x, (L, L, L), c_s=c[0], c_t=c[1], s=s)
        dt = time.perf_counter() - t
        err = float(np.sqrt(np.mean((u - ref) ** 2) / np.mean(ref**2)))
        direct.append(dict(s=s, error=err, seconds=dt))
        print(f"(c) direct Ewald s={s}: error {err:.2e}, {dt:.2f} s", flush=True)
    return dict(n=n, L=L, reference_seconds=t_ref, spme=rows, direct=direct)


def one_size(n):
    """Subprocess body for (b): prints a JSON line."""
    from dipjax import Scene, packing
    phi = 0.3
    scene = Scene.from_phi(n, phi, tol=1e-4)
    L = float(scene.box[0])
    x = packing.random_packing(n, (L, L, L), seed=1) if n <= 20000 else _lattice(n, L)
    _, t_eval, t_rebuild = evaluation(scene, x)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps(dict(n=n, seconds=t_eval, rebuild_seconds=t_rebuild, peak_rss_mb=rss, grid=scene.grid,
                          order=scene.order, r_cut=scene.r_cut)))


def _lattice(n, L):
    """Jittered simple-cubic positions (non-overlapping at phi = 0.3) for the largest sizes."""
    m = math.ceil(n ** (1 / 3))
    g = (np.stack(np.meshgrid(*[np.arange(m)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n] + 0.5) * (L / m)
    rng = np.random.default_rng(0)
    return np.mod(g + rng.uniform(-0.1, 0.1, g.shape), L)


def part_b(quick):
    sizes = [1000, 3000, 10000] if quick else [1000, 3000, 10000, 30000, 100000]
    rows = []
    for n in sizes:
        out = subprocess.run([sys.executable, __file__, "--size", str(n)], capture_output=True, text=True)
        if out.returncode != 0:
            print(f"(b) N={n}: failed (exit {out.returncode}): {out.stderr.strip().splitlines()[-1:]}", flush=True)
            rows.append(dict(n=n, failed=out.returncode, stderr_tail=out.stderr[-2000:]))
            continue
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"(b) N={n}: {row['seconds'] * 1e3:.1f} ms, peak {row['peak_rss_mb']:.0f} MB, grid {row['grid']}",
              flush=True)
    ok = [r for r in rows if "seconds" in r]
    ns = np.array([r["n"] for r in ok], float)
    ts = np.array([r["seconds"] for r in ok])
    slope = float(np.polyfit(np.log(ns), np.log(ts), 1)[0])
    print(f"(b) fitted exponent {slope:.3f}")
    return dict(phi=0.3, tol=1e-4, rows=rows, exponent=slope)


def part_crossover(quick):
    """Direct structure-factor Ewald against SPME at small N (phi = 0.3, ~1e-4 error): the crossover."""
    from dipjax import Scene, packing
    from ewald_reference import ewald_reference
    c = (-9 / 8, -11 / 24 + 1 / 12)
    rows = []
    for n in ([30, 100, 300] if quick else [20, 50, 100, 200, 400, 1000]):
        L = (n * 4 / 3 * math.pi / 0.3) ** (1 / 3)
        x = packing.random_packing(n, (L, L, L), seed=2)
        t = time.perf_counter()
        ewald_reference(x, (L, L, L), c_s=c[0], c_t=c[1], s=3.5)
        direct = time.perf_counter() - t
        try:
            spme = evaluation(Scene.create(n, (L, L, L), tol=1e-4), x)[1]
        except ValueError as exc:  # box too small for the real-space cutoff at this tolerance
            spme = None
            print(f"(c) N={n}: SPME not possible: {exc}")
        rows.append(dict(n=n, direct_seconds=direct, spme_seconds=spme))
        print(f"(c) N={n}: direct {direct * 1e3:.1f} ms, SPME {spme and spme * 1e3:.2f} ms", flush=True)
    return rows


def plot(result, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 5.2))
    env = result.get("environment") or {}
    load = env.get("load_average")
    run = f" (this run, load {load[0]:.0f} on {env.get('cpus')} cores)" if load else ""
    if result.get("malloc_reuses_large_blocks"):
        run = run[:-1] + ", reused blocks)" if run else " (reused blocks)"
    for dtype, mk in (("float64", "o-"), ("float32", "s--")):
        rows = [r for r in result["a"]["spme"] if r["dtype"] == dtype]
        ax1.loglog([r["error"] for r in rows], [r["seconds"] * 1e3 for r in rows], mk, label=f"SPME {dtype}{run}")
    first = result.get("first_wave")
    if first:
        rows = [r for r in first["spme"] if r["dtype"] == "float64"]
        ax1.loglog([r["error"] for r in rows], [r["seconds"] * 1e3 for r in rows], "x:", color="grey",
                   label="first wave, float64 (idle machine)")
    d = result["a"]["direct"]
    ax1.loglog([r["error"] for r in d], [r["seconds"] * 1e3 for r in d], "^:", label="direct structure factor (NumPy)")
    ax1.set_xlabel("relative RMS velocity error")
    ax1.set_ylabel("time per evaluation (ms)")
    ax1.set_title("N = 1000, L = 20")
    ax1.invert_xaxis()
    ax1.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    b = [r for r in result["b"]["rows"] if "seconds" in r]
    ax2.loglog([r["n"] for r in b], [r["seconds"] * 1e3 for r in b], "o-", color="grey",
               label=f"SPME tol 1e-4, first wave's part (b) (exponent {result['b']['exponent']:.2f})")
    scaling_path = os.path.join(HERE, "results", "scaling.json")
    if os.path.exists(scaling_path):  # today's cost against N, every N interleaved in one process
        with open(scaling_path) as f:
            sc = json.load(f)
        ax2.loglog(sc["n"], [t * 1e3 for t in sc["median_seconds"]], "o-",
                   label=f"SPME + near field, tol 1e-4, scaling.py median (exponent {sc['exponent_from_median']:.2f})")
    cr = result.get("crossover", [])
    if cr:
        ax2.loglog([r["n"] for r in cr], [r["direct_seconds"] * 1e3 for r in cr], "^:", label="direct structure factor")
        ok = [r for r in cr if r["spme_seconds"]]
        ax2.loglog([r["n"] for r in ok], [r["spme_seconds"] * 1e3 for r in ok], "s--", label="SPME, small N")
    ax2.set_xlabel("N")
    ax2.set_ylabel("time per evaluation (ms)")
    ax2.set_title("phi = 0.3")
    ax2.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--size", type=int)
    ap.add_argument("--crossover-only", action="store_true")
    ap.add_argument("--quick-a", action="store_true", help="part (a) only, at 3 tolerances; (b) and the "
                    "crossover are kept from the existing ewald.json")
    ap.add_argument("--a-only", action="store_true", help="part (a) only, at every tolerance; (b) and the "
                    "crossover are kept from the existing ewald.json")
    args = ap.parse_args()
    if args.quick_a:
        args.quick = True
    only_a = args.quick_a or args.a_only
    if args.size:
        one_size(args.size)
        return
    out_path = os.path.join(HERE, "results", "ewald.json")
    if args.crossover_only:  # add the small-N crossover to an existing ewald.json
        with open(out_path) as f:
            result = json.load(f)
        result["crossover"] = part_crossover(args.quick)
        with open(out_path, "w") as f:
            json.dump(result, f, indent=1)
        plot(result, os.path.join(HERE, "results", "ewald.png"))
        return
    previous = {}
    if os.path.exists(out_path):
        with open(out_path) as f:
            previous = json.load(f)
    from environment import describe, fft_round_trip_seconds

    from dipjax import hostmemory
    # as the dipjax command runs: under glibc's default a velocity at N = 1000, tol 1e-4 took 15.8 ms
    # here against 6.0 ms with it (XLA's temporaries faulted in afresh on every call)
    reused = hostmemory.reuse_large_blocks()
    result = dict(environment=describe("float64 and float32 (rows say)"), malloc_reuses_large_blocks=reused,
                  fft_round_trip_64_seconds=fft_round_trip_seconds(),
                  a=part_a(args.quick), b=None if only_a else part_b(args.quick),
                  crossover=None if only_a else part_crossover(args.quick), machine=dict(cpus=os.cpu_count()))
    # the first wave's curve (time vs error, committed 9d550d3) stays in the file for comparison
    result["first_wave"] = previous.get("first_wave", previous.get("a"))
    if result["b"] is None:
        result["b"], result["crossover"] = previous.get("b"), previous.get("crossover")
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "ewald.json"), "w") as f:
        json.dump(result, f, indent=1)
    plot(result, os.path.join(HERE, "results", "ewald.png"))


if __name__ == "__main__":
    main()
