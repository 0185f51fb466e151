"""Stress tests of issue 9: a dense run in float64 and float32, and fault injection.

1. Dense run: phi = 0.64 with the near field on; after every chunk of CHUNK steps the driver's
   health (integrate.advance_frames) gives the deepest overlap left after any of its steps, the most
   contact sweeps a step used and whether a projection stopped at its cap; the saved frames are
   checked for non-finite values. Pass: no non-finite value, deepest overlap <= 1e-6 (float64) or
   1e-4 (float32), no capped projection.
2. Fault injection: `dipjax run` in a subprocess receives SIGINT, SIGTERM or SIGKILL at a random
   moment after its file appears. Each time the file must open, hold every frame before its
   checkpoint's step, and `dipjax run --resume` must reproduce the uninterrupted run bit for bit.

The issue asks for N = 1000 and 1e4 steps. A dense run goes in pieces: `--budget S` stops it at a
chunk boundary after S seconds (a SIGINT to itself: the driver writes the checkpoint) and the same
command resumes it from its checkpoint in `--work`; stress_dense.json records the steps done and
every piece (the JSON records the sizes used). The committed package (HEAD) is copied to a
temporary folder first and both this process and its subprocesses import that copy, so that edits to
the checkout during the run cannot make the runs differ. Each part writes
benchmarks/results/stress_<part>.json; when both exist they are merged into stress.json (+ stress.png).
Run: python benchmarks/stress.py [--part dense|faults|all|merge] [--n 1000 --steps 10000 --faults 20]
     [--dtype float64|float32|both --budget 780]
"""
import atexit
import os
import shutil
import subprocess
import sys
import tempfile

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SNAPSHOT = tempfile.mkdtemp(prefix="dipjax_stress_code_")
atexit.register(shutil.rmtree, SNAPSHOT, True)
# the committed package (git archive of HEAD), not the working tree, which may hold others' edits
_archive = subprocess.run(f"git -C '{_ROOT}' archive HEAD dipjax | tar -x -C '{SNAPSHOT}'", shell=True, check=False)
if _archive.returncode or not os.path.isdir(os.path.join(SNAPSHOT, "dipjax")):
    shutil.copytree(os.path.join(_ROOT, "dipjax"), os.path.join(SNAPSHOT, "dipjax"),
                    ignore=shutil.ignore_patterns("__pycache__"))
sys.path.insert(0, SNAPSHOT)
SNAPSHOT_COMMIT = subprocess.run(["git", "-C", _ROOT, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                 check=False).stdout.strip()

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype

import argparse
import json
import platform
import random
import signal
import threading
import time

import environment
import h5py
import numpy as np

import dipjax
from dipjax import Scene, cli, contact, driver, io, packing

HERE = os.path.dirname(os.path.abspath(__file__))
CHUNK = 50
SAVE_EVERY = 50
OVERLAP_LIMIT = {"float64": 1e-6, "float32": 1e-4}
FAULT_RUN = ["run", "--n", "60", "--phi", "0.3", "--steps", "300", "--save-every", "10", "--checkpoint-every", "50",
             "--tol", "1e-2", "--no-near-field", "--seed", "3", "--quiet"]
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGKILL)


def dense_run(n, steps, dtype, folder, budget=None, phi=0.64, run=True):
    """One dense run, resumable in pieces: the trajectory and its checkpoint live in `folder`; with
    `budget` (s) a SIGINT to this process stops the piece at the next chunk boundary (checkpoint
    written), and a rerun resumes it (driver.simulate, bit-identical by construction). The per-chunk
    health goes to a JSON-lines file next to the trajectory. Returns the run's summary so far (with
    run=False, that of what is recorded, without running)."""
    scene = Scene.from_phi(n, phi, dtype=dtype)
    out = os.path.join(folder, f"dense_{dtype}_n{n}.h5")
    log = out[:-3] + "_chunks.jsonl"
    resume = os.path.exists(out + ".ckpt")
    # one float64 packing for both dtypes (a float32 box can round to phi a hair above 0.64, which packing refuses)
    x = None if resume else packing.pack(Scene.from_phi(n, phi), seed=0)
    if run and not resume and os.path.exists(log):
        os.remove(log)

    def record(step, health, positions):
        row = {"step": step, "max_overlap": health["max_overlap"], "max_sweeps": int(health["max_sweeps"]),
               "contact_capped": bool(health["contact_capped"]), "max_displacement": health["max_displacement"],
               "nonfinite": int(np.count_nonzero(~np.isfinite(positions))), "wall_time": time.time()}
        with open(log, "a") as fh:
            fh.write(json.dumps(row) + "\n")

    timer = threading.Timer(budget, os.kill, (os.getpid(), signal.SIGINT)) if budget and run else None
    t0 = time.perf_counter()
    interrupted = None
    try:
        if timer:
            timer.start()
        if run:
            driver.simulate(scene, x, steps, save_every=SAVE_EVERY, chunk_steps=CHUNK, out=out, resume=resume,
                            overwrite=not resume, on_chunk=record)
    except driver.RunInterrupted as e:
        interrupted = e.step
    finally:
        if timer:
            timer.cancel()
    seconds = time.perf_counter() - t0 if run else 0.0
    with open(log) as fh:
        chunks = {r["step"]: r for r in map(json.loads, fh)}  # a step recorded twice (a resumed chunk) counts once
    chunks = [chunks[k] for k in sorted(chunks)]
    done = chunks[-1]["step"] if chunks else 0
    traj = io.read_trajectory(out)
    nonfinite = sum(c["nonfinite"] for c in chunks) + int(np.count_nonzero(~np.isfinite(traj["velocities"])))
    deepest = max(c["max_overlap"] for c in chunks)
    capped = sum(c["contact_capped"] for c in chunks)
    sweeps = [c["max_sweeps"] for c in chunks]
    return {"n": n, "phi": float(scene.phi), "steps": steps, "steps_done": done, "complete": done >= steps,
            "dtype": dtype, "dt": float(scene.dt), "tol": scene.tol, "near_field": scene.near_field,
            "contact_max_sweeps": contact.MAX_SWEEPS, "resumed": resume, "piece_seconds": seconds, "piece_interrupted_at": interrupted,
            "nonfinite_values": nonfinite, "deepest_overlap": deepest, "overlap_limit": OVERLAP_LIMIT[dtype],
            "chunks_with_capped_contact": capped, "max_sweeps": max(sweeps),
            "median_chunk_max_sweeps": float(np.median(sweeps)),
            "passed": bool(done >= steps and nonfinite == 0 and deepest <= OVERLAP_LIMIT[dtype] and capped == 0),
            "per_chunk": chunks}


def score(row, steps=300, save_every=10):
    """Judge one fault. The file must hold every frame before its checkpoint's step (or, for a run
    that completed before the signal, every frame); resume must be bit-identical; no traceback; the
    exit status 128 + signal (SIGKILL: -9), or, when the run had completed, 0 or -signal (a signal
    landing in interpreter teardown, after the file was closed, meets the default handler)."""
    c, last = row["checkpoint_step"], row["last_frame_step"]
    complete = c == steps and last == steps
    row["run_complete_before_signal"] = bool(complete)
    needed = c - save_every if c else None  # frames past it (a kill between flush and checkpoint) are truncated
    row["holds_frames_up_to_checkpoint"] = bool(complete or (c is not None and (
        needed is None or (last is not None and last >= needed))))
    signum = signal.Signals[row["signal"]]
    allowed = {128 + signum} if signum != signal.SIGKILL else {-9}
    if complete:
        allowed |= {0, -signum}
    row["passed"] = bool(row["file_opens"] and row["holds_frames_up_to_checkpoint"] and row["resume_bit_identical"]
                         and not row["traceback"] and row["returncode"] in allowed)
    return row


def _wait_for(path, proc, timeout=600):
    t0 = time.monotonic()
    while not os.path.exists(path):
        if proc.poll() is not None or time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.05)
    return True


def _start(path, env, folder):
    # cwd=folder: `python -m` puts the working directory first on sys.path, which must not be the
    # checkout (its code may have changed since this process imported the snapshot)
    proc = subprocess.Popen([sys.executable, "-m", "dipjax.cli", *FAULT_RUN, "--out", path],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=folder)
    return proc, _wait_for(path, proc)


def run_life(env, folder):
    """Seconds from the file's appearance to the exit of an uninterrupted FAULT_RUN subprocess
    (the same environment and warm compilation cache as the faults): the span a fault can hit."""
    proc, _ = _start(os.path.join(folder, "timing.h5"), env, folder)
    t0 = time.monotonic()
    proc.communicate(timeout=600)
    return time.monotonic() - t0


def fault_injection(count, seed, folder, on_row=None, max_delay=None):
    """`count` faults at random moments 0..max_delay s after the file appears (default: the measured
    life of the run after that, so that the moments cover the run itself). Returns the rows."""
    env = dict(os.environ, PYTHONWARNINGS="ignore", PYTHONPATH=SNAPSHOT, JAX_COMPILATION_CACHE_DIR=os.path.join(folder, "jax_cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    reference = os.path.join(folder, "reference.h5")
    assert cli.main(FAULT_RUN + ["--out", reference]) == 0
    ref = io.read_trajectory(reference)
    if max_delay is None:
        run_life(env, folder)                    # fills the compilation cache
        max_delay = run_life(env, folder)
        print(f"the run lives {max_delay:.2f} s after its file appears: faults land within that", flush=True)
    rng = random.Random(seed)
    rows = []
    for i in range(count):
        signum, delay = rng.choice(SIGNALS), rng.uniform(0.0, max_delay)
        path = os.path.join(folder, f"fault_{i}.h5")
        proc, started = _start(path, env, folder)
        time.sleep(delay)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=600)
        row = dict(signal=signal.Signals(signum).name, delay_after_file_s=round(delay, 3), returncode=proc.returncode,
                   file_appeared=started, traceback="Traceback" in err)
        try:
            with h5py.File(path, "r"):
                row["file_opens"] = True
        except OSError:
            row["file_opens"] = False
        ckpt = path + ".ckpt"
        row["checkpoint_step"] = int(io.load_checkpoint(ckpt)[0]["step"]) if os.path.exists(ckpt) else None
        last = io.last_step(path) if row["file_opens"] else None
        row["last_frame_step"] = last
        rc = cli.main(FAULT_RUN + ["--out", path, "--resume"])
        got = io.read_trajectory(path) if rc == 0 else None
        row["resume_returncode"] = rc
        row["resume_bit_identical"] = bool(got is not None and np.array_equal(got["steps"], ref["steps"])
                                           and np.array_equal(got["positions"], ref["positions"])
                                           and np.array_equal(got["velocities"], ref["velocities"]))
        score(row)
        rows.append(row)
        print(json.dumps(row), flush=True)
        if on_row is not None:
            on_row(rows, max_delay)
    return rows


def plot(dense, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for d in dense:
        steps = [c["step"] for c in d["per_chunk"]]
        ax.semilogy(steps, [max(c["max_overlap"], 1e-17) for c in d["per_chunk"]], label=f"{d['dtype']}")
        ax.axhline(d["overlap_limit"], ls=":", color="grey")
    ax.set_xlabel("step")
    ax.set_ylabel(f"deepest overlap per {CHUNK} steps (radii)")
    ax.set_title(f"phi={dense[0]['phi']:.2f}, N={dense[0]['n']}, near field on")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--part", choices=("dense", "faults", "all", "merge"), default="all")
    p.add_argument("--n", type=int, default=120)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--faults", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-delay", type=float, default=None,
                   help="faults land 0..this many s after the file appears (default: the run's measured life)")
    p.add_argument("--tag", default="", help="suffix of the faults part's file name")
    p.add_argument("--dtype", choices=("float64", "float32", "both"), default="both", help="dense runs to advance")
    p.add_argument("--budget", type=float, default=None,
                   help="stop each dense run after this many s (checkpointed); rerun the same command to resume")
    p.add_argument("--summarize", action="store_true", help="write stress_dense.json from the recorded pieces only")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "dipjax_stress_dense"),
                   help="folder of the dense runs' trajectories and checkpoints (kept between pieces)")
    args = p.parse_args()
    results = os.path.join(HERE, "results")
    os.makedirs(results, exist_ok=True)
    common = dict(device=str(jax.devices()[0]), jax_version=jax.__version__, dipjax_version=dipjax.__version__,
                  platform=platform.platform(), machine_shared_and_loaded=True)
    if args.part in ("dense", "all"):
        os.makedirs(args.work, exist_ok=True)
        path = os.path.join(results, "stress_dense.json")
        recorded = {}
        if os.path.exists(path):
            with open(path) as fh:
                recorded = {d["dtype"]: d for d in json.load(fh)["dense"] if d.get("n") == args.n}
        for dtype in ("float64", "float32") if args.dtype == "both" else (args.dtype,):
            if args.summarize and not os.path.exists(os.path.join(args.work, f"dense_{dtype}_n{args.n}_chunks.jsonl")):
                continue
            d = dense_run(args.n, args.steps, dtype, args.work, args.budget, run=not args.summarize)
            if args.summarize:
                recorded[dtype] = {**recorded.get(dtype, {}), **{k: v for k, v in d.items() if k not in (
                    "resumed", "piece_seconds", "piece_interrupted_at")}}
                continue
            before = recorded.get(dtype, {}) if d["resumed"] else {}
            d["seconds"] = before.get("seconds", 0.0) + d["piece_seconds"]
            d["pieces"] = before.get("pieces", []) + [{"seconds": d["piece_seconds"], "to_step": d["steps_done"],
                                                       "load_average": list(os.getloadavg()), "code": _code_version()}]
            recorded[dtype] = d
            print({k: v for k, v in d.items() if k != "per_chunk"}, flush=True)
        dense = [recorded[k] for k in ("float64", "float32") if k in recorded]
        _dump(path, {
            "requested": {"phi": 0.64, "n": 1000, "steps": 10000},
            "used": {"n": args.n, "steps": args.steps, "chunk": CHUNK, "save_every": SAVE_EVERY,
                     "note": "run in checkpointed pieces (--budget) under the shared CPU lock; resumed pieces "
                             "continue bit-identically from the checkpoint"},
            "dense": dense, **common, "environment": environment.describe(",".join(d["dtype"] for d in dense))})
    if args.part in ("faults", "all"):
        def save(faults, max_delay):  # after every fault, so that a cut-short run still records what it did
            _dump(os.path.join(results, f"stress_faults{args.tag}.json"), dict(
                requested=dict(faults=20), used=dict(faults=args.faults, done=len(faults), run=" ".join(FAULT_RUN),
                                                     max_delay_s=max_delay, seed=args.seed,
                                                     delays="given" if args.max_delay else "the run's measured life"),
                faults=faults, faults_passed=sum(r["passed"] for r in faults), faults_total=len(faults),
                faults_during_the_run=sum(not r["run_complete_before_signal"] for r in faults),
                fault_scheme="frames appended and flushed before the checkpoint is atomically replaced (os.replace); "
                             "resume truncates the file to the checkpoint; SIGINT/SIGTERM stop at a chunk boundary",
                **common))
        with tempfile.TemporaryDirectory() as folder:
            faults = fault_injection(args.faults, args.seed, folder, save, args.max_delay)
        print(f"faults passed {sum(r['passed'] for r in faults)}/{len(faults)}", flush=True)
    parts = [os.path.join(results, f"stress_{k}.json") for k in ("dense", "faults")]
    early = os.path.join(results, "stress_faults_early.json")
    for f in (parts[1], early):  # re-judge the recorded faults with `score`
        if args.part == "merge" and os.path.exists(f):
            with open(f) as fh:
                recorded = json.load(fh)
            recorded["faults"] = [score(r) for r in recorded["faults"]]
            recorded["faults_passed"] = sum(r["passed"] for r in recorded["faults"])
            _dump(f, recorded)
    if all(os.path.exists(f) for f in parts):
        merged = dict(description="issue 9 stress tests: dense runs (health after every chunk of steps) and fault "
                                  "injection; merged from " + ", ".join(os.path.basename(f) for f in parts))
        for f in parts:
            with open(f) as fh:
                merged.update(json.load(fh), used=None, requested=None)
        for f in parts:
            with open(f) as fh:
                part = json.load(fh)
            merged[os.path.basename(f)[:-5] + "_sizes"] = dict(used=part["used"], requested=part["requested"])
        if os.path.exists(early):
            with open(early) as fh:
                e = json.load(fh)
            merged["faults_early"] = dict(used=e["used"], faults=e["faults"], passed=e["faults_passed"],
                                          total=e["faults_total"])
        merged = {k: v for k, v in merged.items() if v is not None}
        _dump(os.path.join(results, "stress.json"), merged)
        plot(merged["dense"], os.path.join(results, "stress.png"))


def _code_version():
    """The commit whose dipjax/ this piece ran: HEAD when the snapshot was taken, at start."""
    return SNAPSHOT_COMMIT


def _dump(path, obj):
    with open(path, "w") as fh:
        json.dump(obj, fh, indent=1)


if __name__ == "__main__":
    main()
