"""Peak resident memory and time at N = 1e3 ... 1e6 (phi = 0.3, tol 1e-4, float64, near field on).

Each N runs in a fresh subprocess, which records ru_maxrss (the peak resident set so far) after
each stage: import, Scene (tuning), neighbour-list allocation, one velocity evaluation (compile,
then the fastest of VELOCITY_CALLS timed calls, one at 1e6), one full step (integrate.step with
contact; compile, then timed). Positions are made in another process beforehand (the packing's own memory is not the simulator's): a random
hard-sphere packing (packing.random_packing) where that is affordable here, else a jittered cubic
lattice (minimum distance 2), which the JSON says.

    flock /tmp/dipjax-cpu.lock python benchmarks/memory.py [--n 1000 10000 100000] [--lattice-above 100000]
                                                           [--reused-blocks]

Writes benchmarks/results/memory.json (merging with earlier entries for other N).
"""
import argparse
import json
import math
import os
import pathlib
import resource
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results" / "memory.json"
CACHE = pathlib.Path(os.environ.get("DIPJAX_BENCH_CACHE", "/tmp/dipjax-bench-cache"))
PHI, TOL = 0.3, 1e-4
#: Timed velocity calls per N (the fastest is reported, and the cost exponent fitted to it): single
#: calls here vary by 2x between minutes.
VELOCITY_CALLS = 5


def rss_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # Linux: KiB


def box_length(n):
    return (n * 4.0 / 3.0 * math.pi / PHI) ** (1.0 / 3.0)


def jittered_lattice(n, seed=0):
    """n sites of a cubic lattice filling the box, each moved by at most (spacing - 2) / 2 per axis."""
    import numpy as np

    L = box_length(n)
    m = math.ceil(n ** (1.0 / 3.0))
    spacing = L / m
    grid = np.stack(np.meshgrid(*[np.arange(m)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    jitter = np.random.default_rng(seed).uniform(-1, 1, (n, 3)) * 0.5 * (spacing - 2.0) / math.sqrt(3)
    return np.mod((grid + 0.5) * spacing + jitter, L)


def positions_file(n, lattice):
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"positions_{n}_{'lattice' if lattice else 'packing'}.npy"
    if not path.exists():
        code = (f"import numpy as np, sys; sys.path.insert(0, {str(HERE)!r}); import memory; "
                f"from dipjax import packing; n = {n}; L = memory.box_length(n); "
                f"x = memory.jittered_lattice(n) if {lattice!r} else packing.random_packing(n, (L, L, L), seed=0); "
                f"np.save({str(path)!r}, x)")
        subprocess.run([sys.executable, "-c", code], check=True)
    return path


def velocity_inputs(n, positions=None, tol=TOL, **scene_options):
    """(Scene, positions (n, 3) in its dtype, neighbour list) for n spheres at PHI: by default the
    cached packing and tol TOL; scene_options go to Scene.from_phi (dtype, near_field, ...)."""
    import jax.numpy as jnp
    import numpy as np

    from dipjax import integrate, neighbors
    from dipjax.scene import Scene

    scene = Scene.from_phi(n, PHI, tol=tol, **scene_options)
    x = jnp.asarray(np.load(positions_file(n, lattice=False)) if positions is None else positions, scene.real_dtype)
    return scene, x, neighbors.neighbor_fn(scene).allocate(integrate.wrap(x, scene), box=scene.box)


def step_velocity(x, nbrs, scene):
    """The velocity (N, 3) a step evaluates (integrate.step): far field plus the near field over the
    list's near pairs. Without them mobility.velocity searches the whole list for the pairs closer than
    4, which at N = 1e5 took 289-316 ms against 112-116 ms over the near list (1e3: 1.25-1.41 against
    1.01-1.30 ms), a cost a run never pays."""
    from dipjax import mobility

    return mobility.velocity_and_near_pairs(x, nbrs.idx, scene, mobility.near_list(nbrs))[0]


def child(n, path, reused_blocks=False):
    stages = {}
    t0 = time.perf_counter()
    if reused_blocks:
        from dipjax import hostmemory

        stages["reused_blocks_applied"] = hostmemory.reuse_large_blocks()
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from dipjax import integrate, neighbors
    from dipjax.scene import Scene

    stages["import"] = {"seconds": time.perf_counter() - t0, "peak_rss_gb": rss_gb()}
    t = time.perf_counter()
    scene = Scene.from_phi(n, PHI, tol=TOL)
    stages["scene"] = {"seconds": time.perf_counter() - t, "peak_rss_gb": rss_gb()}
    x = jnp.asarray(np.load(path))
    t = time.perf_counter()
    nbrs = neighbors.neighbor_fn(scene).allocate(integrate.wrap(x, scene), box=scene.box)
    jax.block_until_ready(nbrs.idx)
    stages["neighbour_list"] = {"seconds": time.perf_counter() - t, "peak_rss_gb": rss_gb(),
                                    "max_occupancy": int(nbrs.max_occupancy), "cell_capacity": nbrs.cell_list_capacity,
                                    "overflow": bool(nbrs.did_buffer_overflow)}
    velocity = jax.jit(step_velocity)
    t = time.perf_counter()
    jax.block_until_ready(velocity(x, nbrs, scene))
    first = time.perf_counter() - t
    calls = []
    for _ in range(VELOCITY_CALLS if n <= 100_000 else 1):  # one call is ~40 s at 1e6
        t = time.perf_counter()
        u = jax.block_until_ready(velocity(x, nbrs, scene))
        calls.append(time.perf_counter() - t)
    stages["velocity"] = {"first_call_seconds": first, "seconds": min(calls), "calls_seconds": calls,
                          "peak_rss_gb": rss_gb(), "rms": float(jnp.sqrt(jnp.mean(jnp.sum(u * u, axis=1))))}
    state = integrate.State(x, jnp.zeros_like(x), nbrs, jnp.asarray(0, jnp.int32), jax.random.PRNGKey(0))
    step = jax.jit(lambda s: integrate.step(s, scene)[0])
    t = time.perf_counter()
    new = jax.block_until_ready(step(state))
    first = time.perf_counter() - t
    t = time.perf_counter()
    new = jax.block_until_ready(step(new))
    stages["step"] = {"first_call_seconds": first, "seconds": time.perf_counter() - t, "peak_rss_gb": rss_gb(),
                          "overflow": bool(new.nbrs.did_buffer_overflow)}
    grid = tuple(int(k) for k in scene.grid)
    return {"n": n, "box": float(scene.box[0]), "grid": grid, "order": int(scene.order), "r_cut": float(scene.r_cut),
                "mesh_points": grid[0] * grid[1] * grid[2], "stages": stages, "peak_rss_gb": rss_gb()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--lattice-above", type=int, default=100000,
                    help="use the jittered lattice for N above this (a packing of 1e5 takes ~3 min here)")
    ap.add_argument("--reused-blocks", action="store_true",
                    help="children keep XLA's temporaries (dipjax.hostmemory, as the dipjax command does); "
                         "their rows go to runs_reused_blocks")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--positions", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print("RESULT " + json.dumps(child(args.child, args.positions, args.reused_blocks)))
        return
    sys.path.insert(0, str(HERE))
    from environment import describe

    out = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    key = "runs_reused_blocks" if args.reused_blocks else "runs"
    runs = {str(r["n"]): r for r in out.get(key, [])}
    for n in args.n:
        lattice = n > args.lattice_above
        path = positions_file(n, lattice)
        t = time.perf_counter()
        done = subprocess.run([sys.executable, __file__, "--child", str(n), "--positions", str(path)]
                              + (["--reused-blocks"] if args.reused_blocks else []),
                              check=False, capture_output=True, text=True)
        wall = time.perf_counter() - t
        lines = [ln for ln in done.stdout.splitlines() if ln.startswith("RESULT ")]
        if done.returncode != 0 or not lines:
            row = {"n": n, "failed": True, "returncode": done.returncode, "stderr_tail": done.stderr[-1500:]}
        else:
            row = json.loads(lines[-1][7:])
        row.update(positions="jittered cubic lattice" if lattice else "random hard-sphere packing", wall_seconds=wall,
                   load_after=list(os.getloadavg()))
        runs[str(n)] = row
        print(json.dumps({k: row.get(k) for k in ("n", "peak_rss_gb", "failed", "wall_seconds")}), flush=True)
        out.update({"task": f"peak resident memory (ru_maxrss, fresh process per N) and time; phi={PHI}, tol={TOL}, "
                            "float64, near field on; stages: import, Scene, list allocation, velocity (step_velocity: the one a step evaluates), one step",
                    "target": "peak < 2 GB at N = 1e5", "environment": describe("float64"),
                    key: sorted(runs.values(), key=lambda r: r["n"])})
        ok = [r for r in out[key] if not r.get("failed") and 1000 <= r["n"] <= 100000]
        if len(ok) >= 2:  # cost exponent of one velocity evaluation, least squares in log-log
            import numpy as np

            ln = np.log([r["n"] for r in ok])
            lt = np.log([r["stages"]["velocity"]["seconds"] for r in ok])
            suffix = "_reused_blocks" if args.reused_blocks else ""
            out["velocity_cost_exponent_1e3_1e5" + suffix] = float(np.polyfit(ln, lt, 1)[0])
        RESULTS.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
