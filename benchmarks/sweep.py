"""Wall time of a phi sweep: one batched `dipjax sweep` against the same members run one after
another with `dipjax run` (each its own process, compilation included: users pay it).

    python benchmarks/sweep.py                       # the issue's size: N = 400, 1000 steps, 8 members
    python benchmarks/sweep.py --n 60 --steps 100 --no-near-field   # a reduced size for a loaded CPU
    python benchmarks/sweep.py --layout-ratios --cpu-devices 2 --results benchmarks/results/sweep_cpu_devices.json

Writes benchmarks/results/sweep.json (device, dtype, jax version, sizes, both wall times, their
ratio, member-steps/s). Both sides run as subprocesses in this process's order, side by side.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


#: The jitted chunk program of each side (dipjax.sweep's batch program, integrate.advance_frames).
PROGRAMS = ("advance", "advance_frames")


def _timed(cmd):
    """Wall time of a subprocess and its compilations (JAX_LOG_COMPILES): dict(seconds,
    compilations (all jit compilations), program_compilations (of the chunk program),
    program_compile_s (XLA compilation seconds of the chunk program))."""
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, JAX_LOG_COMPILES="1"))
    seconds = time.perf_counter() - t0
    if done.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed: {done.stderr[-1500:]}")
    log = done.stderr
    program = [m for m in re.findall(r"Compiling jit\((\w+)\)", log) if m in PROGRAMS]
    compile_s = [float(s) for name, s in re.findall(r"Finished XLA compilation of jit\((\w+)\) in ([0-9.eE+-]+) sec", log)
                 if name in PROGRAMS]
    return dict(seconds=seconds, compilations=len(re.findall(r"Compiling jit\(", log)),
                program_compilations=len(program), program_compile_s=sum(compile_s))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=400)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--members", type=int, default=8)
    p.add_argument("--phi-min", type=float, default=0.1)
    p.add_argument("--phi-max", type=float, default=0.55)
    p.add_argument("--tol", type=float, default=1e-4)
    p.add_argument("--no-near-field", action="store_true")
    p.add_argument("--note", default="")
    p.add_argument("--layout-ratios", type=float, nargs="*", default=[2.0, 1.5],
                   help="also time the sweep split into batches of box volumes within each factor")
    p.add_argument("--cpu-devices", type=int, nargs="*", default=[],
                   help="also time the one-batch sweep split over each of these numbers of CPU devices")
    p.add_argument("--member-loops", nargs="*", default=["vmap"], choices=("map", "vmap"),
                   help="also time the one-batch sweep with each of these member loops (batched_s is the default's)")
    p.add_argument("--results", default=os.path.join(HERE, "results", "sweep.json"),
                   help="the JSON to write (its plot beside it, .png)")
    p.add_argument("--plot-only", action="store_true", help="redraw results/sweep.png from results/sweep.json")
    p.add_argument("--vmap-tax", action="store_true", help="add the per-step cost of vmap (B = 1) to results/sweep.json")
    args = p.parse_args(argv)
    if args.vmap_tax:
        import jax

        jax.config.update("jax_enable_x64", True)
        path = args.results
        with open(path) as fh:
            result = json.load(fh)
        from environment import describe

        result["vmap_tax"] = dict(vmap_tax(), environment=describe("float64"),
                                  note="measured separately, same shared CPU; best of 3 calls")
        with open(path, "w") as fh:
            json.dump(result, fh, indent=1)
        return print(json.dumps(result["vmap_tax"]))
    if args.plot_only:
        with open(args.results) as fh:
            return plot(json.load(fh), args.results[:-5] + ".png")
    import jax
    import numpy as np

    from dipjax import sweep

    phis = [round(float(x), 4) for x in np.linspace(args.phi_min, args.phi_max, args.members)]
    common = ["--n", str(args.n), "--steps", str(args.steps), "--save-every", "50", "--tol", str(args.tol), "--quiet"]
    if args.no_near_field:
        common.append("--no-near-field")
    exe = [sys.executable, "-m", "dipjax.cli"]
    from environment import describe

    before = describe("float64")
    with tempfile.TemporaryDirectory() as tmp:
        partial = args.results[:-5] + "_partial.json"  # what is measured so far, should the job be cut
        batched = _timed(exe + ["sweep", "--phi", *map(str, phis), "--out", os.path.join(tmp, "sweep"), *common])
        grouped = {str(r): _timed(exe + ["sweep", "--phi", *map(str, phis), "--out", os.path.join(tmp, f"sweep{r}"),
                                         "--layout-ratio", str(r), *common]) for r in args.layout_ratios}
        devices = {str(k): _timed(exe + ["sweep", "--phi", *map(str, phis), "--out", os.path.join(tmp, f"sweep_d{k}"),
                                         "--cpu-devices", str(k), *common]) for k in args.cpu_devices}
        loops = {loop: _timed(exe + ["sweep", "--phi", *map(str, phis), "--out", os.path.join(tmp, f"sweep_{loop}"),
                                     "--member-loop", loop, *common])
                 for loop in args.member_loops if loop != sweep.default_member_loop()}  # the default is batched_s
        sequential = []
        for k, phi in enumerate(phis):
            with open(partial, "w") as fh:
                json.dump(dict(n=args.n, steps=args.steps, phis=phis, environment=before, batched=batched,
                               sequential=sequential), fh, indent=1)
            sequential.append(_timed(exe + ["run", "--phi", str(phi), "--out", os.path.join(tmp, f"run{k}.h5"),
                                            *common]))
        os.remove(partial)
    member_steps = args.members * args.steps
    sequential_s = sum(r["seconds"] for r in sequential)
    result = dict(
        benchmark="sweep: batched dipjax sweep vs sequential dipjax run (wall time, compilation included)",
        device=str(jax.devices()[0]), platform=platform.platform(), processor=platform.processor(),
        cpu_count=os.cpu_count(), jax_version=jax.__version__, dtype="float64",
        environment_before=before, environment_after=describe("float64"),
        n=args.n, steps=args.steps, members=args.members, phis=phis, tol=args.tol,
        near_field=not args.no_near_field, save_every=50, checkpoint_every="default",
        batched_s=batched["seconds"], sequential_s=sequential_s,
        sequential_each_s=[r["seconds"] for r in sequential],
        ratio_batched_over_sequential=batched["seconds"] / sequential_s,
        layout_groups={r: dict(seconds=g["seconds"], ratio_over_sequential=g["seconds"] / sequential_s,
                               batches=len(sweep.layout_groups(sweep.plan(args.n, phis), float(r))),
                               program_compilations=g["program_compilations"],
                               program_compile_s=g["program_compile_s"])
                       for r, g in grouped.items()},
        cpu_devices={k: dict(seconds=d["seconds"], ratio_over_sequential=d["seconds"] / sequential_s,
                             ratio_over_one_device=d["seconds"] / batched["seconds"],
                             program_compile_s=d["program_compile_s"]) for k, d in devices.items()},
        default_member_loop=sweep.default_member_loop(),
        member_loops={loop: dict(seconds=d["seconds"], ratio_over_sequential=d["seconds"] / sequential_s,
                                 ratio_over_default=d["seconds"] / batched["seconds"],
                                 program_compile_s=d["program_compile_s"]) for loop, d in loops.items()},
        member_steps_per_s_batched=member_steps / batched["seconds"],
        member_steps_per_s_sequential=member_steps / sequential_s,
        compilations=dict(
            note="from JAX_LOG_COMPILES in each subprocess: program = the chunk program (sweep: jit(advance), "
                 "run: jit(advance_frames)); all = every jit compilation (small helpers included)",
            batched_program=batched["program_compilations"], batched_all=batched["compilations"],
            batched_program_compile_s=batched["program_compile_s"],
            sequential_program=[r["program_compilations"] for r in sequential],
            sequential_all=[r["compilations"] for r in sequential],
            sequential_program_compile_s=[r["program_compile_s"] for r in sequential]),
        target="batched <= 0.6 x sequential (issue 11, N = 400, 1000 steps, phi 0.1..0.55)",
        machine_note="shared 2-core CPU (other engineers' jobs may run beside it: see environment load_average); "
                     + (args.note or "the issue's size"),
    )
    os.makedirs(os.path.dirname(os.path.abspath(args.results)), exist_ok=True)
    with open(args.results, "w") as fh:
        json.dump(result, fh, indent=1)
    plot(result, args.results[:-5] + ".png")
    print(json.dumps(result, indent=1))


def vmap_tax(n=200, phis=(0.3, 0.25, 0.35, 0.4), reps=3, frames=2, save_every=10):
    """Seconds per member-step of the batch program against the unbatched integrate.advance_frames,
    side by side in this process, for a batch of 1 (phis[0]) and of len(phis) members (same scenes,
    list layout and capacity): the member sequence run one by one ("single", compiled once: the
    members share the static layout), the batch under a plain jax.vmap ("plain_vmap": lax.cond with
    per-member predicates becomes a select, both branches every step, the state before this
    session), under the member-axis vmap ("member_vmap": batching.member_cond keeps each branch a
    branch) and under lax.map ("member_map", dipjax.sweep's default on CPU)."""
    import jax

    from dipjax import driver, integrate, packing, sweep

    steps = frames * save_every
    out = {}
    for size in (1, len(phis)):
        members = sweep.plan(n, phis[:size])
        batch = sweep.batch_scene(n, [m.box for m in members], tol=1e-4)
        scenes = [s.replace(predicted_error=batch.scene.predicted_error) for s in batch.members]
        xs = [driver.check_positions(s, packing.pack(s, seed=0)) for s in scenes]
        state, nf, capacity = sweep.init_batch(batch, xs)
        singles = [integrate.init_state(s, x, None, nf, capacity) for s, x in zip(scenes, xs)]
        plain, member = sweep._programs(None, False)[0], sweep._programs(None, True)[0]
        mapped = sweep._programs(None, True, "map")[0]
        runs = dict(single=lambda: [integrate.advance_frames(st, s, frames, save_every)[0].positions
                                    for st, s in zip(singles, scenes)],
                    plain_vmap=lambda: plain(state, batch.scene, frames, save_every)[0].positions,
                    member_vmap=lambda: member(state, batch.scene, frames, save_every)[0].positions,
                    member_map=lambda: mapped(state, batch.scene, frames, save_every)[0].positions)
        best = {}
        for _ in range(reps + 1):  # the first round compiles
            for name, f in runs.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f())
                best[name] = min(best.get(name, float("inf")), (time.perf_counter() - t0) / (steps * size))
        out[f"batch_of_{size}"] = dict(phis=list(phis[:size]), s_per_member_step=best,
                                       plain_over_single=best["plain_vmap"] / best["single"],
                                       member_over_single=best["member_vmap"] / best["single"],
                                       map_over_single=best["member_map"] / best["single"])
    return dict(n=n, near_field=True, tol=1e-4, steps_per_call=steps, **out)


def plot(result, path=os.path.join(HERE, "results", "sweep.png")):
    """Stacked sequential run times against the one batched run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    bottom = 0.0
    for phi, t in zip(result["phis"], result["sequential_each_s"]):
        ax.bar(0, t, bottom=bottom, color="0.75", edgecolor="k")
        ax.text(0, bottom + t / 2, f"phi {phi:g}", ha="center", va="center", fontsize=7)
        bottom += t
    ax.bar(1, result["batched_s"], color="tab:blue", edgecolor="k")
    groups = result.get("layout_groups", {})
    for k, (r, g) in enumerate(groups.items()):
        ax.bar(2 + k, g["seconds"], color="tab:cyan", edgecolor="k")
    devices = result.get("cpu_devices", {})
    for k, (d, g) in enumerate(devices.items()):
        ax.bar(2 + len(groups) + k, g["seconds"], color="tab:green", edgecolor="k")
    loops = result.get("member_loops", {})
    for k, (name, g) in enumerate(loops.items()):
        ax.bar(2 + len(groups) + len(devices) + k, g["seconds"], color="tab:purple", edgecolor="k")
    default = f"dipjax sweep\n(member loop {result['default_member_loop']})" if "default_member_loop" in result \
        else "dipjax sweep"
    ax.set_xticks(range(2 + len(groups) + len(devices) + len(loops)), [f"{result['members']} x dipjax run", default]
                  + [f"--layout-ratio {r}\n({g['batches']} batches)" for r, g in groups.items()]
                  + [f"--cpu-devices {d}" for d in devices] + [f"--member-loop {name}" for name in loops], fontsize=7)
    ax.set_ylabel("wall time incl. compilation (s)")
    target = 0.6 * result["sequential_s"]
    ax.axhline(target, color="tab:green", ls="--", lw=1)
    label = dict(ha="left", va="bottom", fontsize=7, bbox=dict(facecolor="white", edgecolor="none", pad=1))
    ax.text(-0.4, target, "target 0.6 x sequential", color="tab:green", **label)
    densest = result["members"] * max(result["sequential_each_s"])
    ax.axhline(densest, color="tab:red", ls=":", lw=1)
    ax.text(-0.4, densest, f"{result['members']} x the slowest single run", color="tab:red", **label)
    compiled = result.get("compilations", {}).get("batched_program", "?")
    ax.set_title(f"N = {result['n']}, {result['steps']} steps: ratio {result['ratio_batched_over_sequential']:.2f}\n"
                 f"{compiled} compilation(s) of the sweep's program",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
