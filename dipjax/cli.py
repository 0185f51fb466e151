"""The `dipjax` command: `dipjax run ...` simulates a suspension and writes an H5MD file;
`dipjax analyze run.h5 [--observables ...] [--skip N]` computes the observables into it.

    dipjax run --phi 0.3 --n 400 --steps 2000 --out run.h5 [--walls --chi 0.1] [--dt 0.005]
               [--tol 1e-4] [--seed 0] [--save-every 50] [--checkpoint-every N] [--no-near-field]
               [--resume] [--force]

A bad argument gets a one-line error (exit status 2), never a traceback; --help and argument
errors answer before JAX is imported. An existing --out is never replaced without --force.
SIGINT/SIGTERM stop `run` after the current chunk with its frames and checkpoint saved (exit 130 /
143; a second signal exits at once); `--resume` continues bit for bit. The command keeps XLA's large
CPU temporaries in the heap between calls (dipjax.hostmemory; MALLOC_MMAP_THRESHOLD_ set by the user wins).
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
import warnings


def _number(kind, minimum, strict, what):
    """An argparse type: a finite number of `kind` above (strict) or at least `minimum`."""
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not math.isfinite(v) or v < minimum or (strict and v == minimum):
            raise argparse.ArgumentTypeError(f"{text!r} is not allowed: {what} is required")
        return v
    return parse


_POSITIVE_INT = _number(int, 1, False, "a positive integer")
_COUNT = _number(int, 0, False, "a non-negative integer")
_POSITIVE = _number(float, 0.0, True, "a finite positive number")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dipjax", description="Dipolophoresis of ideally conductive spheres (JAX).")
    sub = p.add_subparsers(dest="command", required=True)
    common = _common_options()
    run = sub.add_parser("run", parents=[common], help="simulate a suspension and write an H5MD trajectory")
    run.add_argument("--phi", type=_POSITIVE, default=0.3, help="volume fraction (0, 0.64]")
    run.add_argument("--seed", type=_COUNT, default=0, help="seed of the initial hard-sphere packing")
    run.add_argument("--chi", type=float, default=None, help="confinement 2a/Lz (with --walls)")
    run.add_argument("--out", default="run.h5", help="output H5MD file")
    run.add_argument("--force", action="store_true", help="replace an existing --out file")
    run.add_argument("--sample-every", type=_POSITIVE_INT, default=None,
                     help="also sample the stresses every K steps inside the scan (K divides --save-every); "
                          "`dipjax analyze` then averages those instead of the saved frames")
    _add_sweep_parser(sub, common)
    ana = sub.add_parser("analyze", help="observables of a run (or of replicas of one scene), written into its file",
                         description=_ANALYZE_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    ana.add_argument("paths", nargs="+", metavar="RUN.h5",
                     help="the run's H5MD file; several files: independent replicas of one scene, combined")
    ana.add_argument("--observables", nargs="+", default=None,
                     help="names (default: all; pressure_in_slab and pressure_wall only with walls)")
    ana.add_argument("--skip", type=int, default=100, help="transient steps to discard")
    ana.add_argument("--bins", type=int, nargs=2, default=(40, 40), help="g grid (s, z), at most 2^20 bins in all")
    ana.add_argument("--skip-bad-frames", action="store_true",
                     help="drop frames with non-finite positions or velocities instead of refusing the run")
    ana.add_argument("--out", default=None, help="H5MD file for the combined results of several replicas")
    return p


def _common_options() -> argparse.ArgumentParser:
    """The options `run` and `sweep` share (a parent parser)."""
    c = argparse.ArgumentParser(add_help=False)
    c.add_argument("--n", type=_POSITIVE_INT, default=400, help="number of spheres")
    c.add_argument("--steps", type=_COUNT, default=2000, help="number of time steps")
    c.add_argument("--save-every", type=_POSITIVE_INT, default=50, help="steps between saved frames")
    c.add_argument("--checkpoint-every", type=_POSITIVE_INT, default=None,
                   help="steps between checkpoints (a multiple of --save-every; default about 30 s of work)")
    c.add_argument("--dt", type=_POSITIVE, default=0.005, help="time step, units eta/(eps E0^2)")
    c.add_argument("--tol", type=_POSITIVE, default=1e-4, help="relative RMS tolerance of the Ewald sums")
    c.add_argument("--walls", action="store_true", help="walls normal to z at z = 0 and z = Lz")
    c.add_argument("--near-field", action=argparse.BooleanOptionalAction, default=True,
                   help="exact two-sphere near field for R < 4 (the paper's method; on by default)")
    c.add_argument("--no-dep", action="store_true", help="switch dielectrophoresis off")
    c.add_argument("--no-icep", action="store_true", help="switch induced-charge electrophoresis off")
    c.add_argument("--float32", action="store_true", help="single precision")
    c.add_argument("--float32-mesh", action="store_true",
                   help="run the SPME mesh in float32 inside float64 sums: 1.3x faster far field on a CPU, relative "
                        "round-off about 4e-6, so it needs --tol >= 1e-5 (see Scene.create's mesh_dtype)")
    c.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    return c


def _add_sweep_parser(sub, common):
    """`dipjax sweep`: the options it shares with `run`, with lists for --phi and --chi."""
    sw = sub.add_parser("sweep", parents=[common],
                        help="a phi (or chi) sweep as one batched program: DIR/<member>.h5 and DIR/sweep.json",
                        description="A phi (or chi) sweep as one batched program. With --resume, the sweep in --out "
                                    "is brought up to the members and --steps given: members already at --steps are "
                                    "left untouched, unfinished ones continue from their checkpoints, and new "
                                    "members run as a new batch, so a sweep grows without rerunning its members. "
                                    "A directory of a sweep with other run options is refused.")
    sw.add_argument("--phi", type=_POSITIVE, nargs="*", default=[0.3], help="volume fractions of the members")
    sw.add_argument("--chi", type=_POSITIVE, nargs="*", default=None, help="confinements 2a/Lz (with --walls)")
    sw.add_argument("--seeds", type=_POSITIVE_INT, default=1, help="independent packings (replicas) per point")
    sw.add_argument("--seed", type=int, default=0, help="seed of the first replica's packing")
    sw.add_argument("--out", required=True, help="output directory")
    sw.add_argument("--force", action="store_true", help="replace an existing sweep in --out")
    sw.add_argument("--layout-ratio", type=float, default=None,
                    help="run the members as several batches of similar boxes: each batch's union box (per-axis "
                         "largest lengths) within this factor (>= 1) of its smallest member's volume; one "
                         "compilation each, and a wide phi or chi sweep runs faster. Default: one batch")
    sw.add_argument("--cpu-devices", type=_POSITIVE_INT, default=1,
                    help="on a CPU, split each batch over this many JAX CPU devices (one per core; JAX's "
                         "jax_num_cpu_devices), each stepping its share of the members: on this project's 2-core CPU "
                         "the 8-member sweep of N 400 ran 1.11x faster on 2 devices than on one (1.36x under "
                         "--member-loop vmap). A batch uses the largest "
                         "count that divides its members; results equal one device's to round-off, not bit for "
                         "bit. Default 1")
    sw.add_argument("--member-loop", choices=("map", "vmap"), default=None,
                    help="how a batch's program steps its members: map (one after another; the default on CPU, "
                         "where it ran 1.3x faster per member-step) or vmap (together; the default on "
                         "accelerators). A resumed sweep keeps the loop it ran with")


def sweep(args) -> int:
    from dipjax import sweep as sweeps

    _interruptible()  # the sweep writes its description before its chunk loop takes signals over
    members = sweeps.plan(args.n, args.phi, chis=args.chi, seeds=args.seeds, walls=args.walls, first_seed=args.seed)
    t0 = time.perf_counter()
    res = sweeps.run(args.out, members, args.steps, n=args.n, save_every=args.save_every,
                     chunk_steps=args.checkpoint_every, tol=args.tol, walls=args.walls, near_field=args.near_field,
                     dep=not args.no_dep, icep=not args.no_icep, dt=args.dt,
                     dtype="float32" if args.float32 else "float64", mesh_dtype=_mesh_dtype(args),
                     resume=args.resume, force=args.force,
                     progress=not args.quiet, command=" ".join(sys.argv), layout_ratio=args.layout_ratio,
                     member_loop=args.member_loop)
    print(sweeps.format_result(res, time.perf_counter() - t0, args.out))
    return 0


def _mesh_dtype(args):
    """Scene.create's mesh_dtype from --float32-mesh (None: the scene's dtype)."""
    if args.float32_mesh and args.float32:
        raise ValueError("--float32-mesh is not allowed with --float32: a single-precision run's mesh is float32 "
                         "already; give one of them")
    return "float32" if args.float32_mesh else None


def _scene(args):
    from dipjax import Scene

    common = dict(tol=args.tol, dt=args.dt, dep=not args.no_dep, icep=not args.no_icep, near_field=args.near_field,
                  walls=args.walls, dtype="float32" if args.float32 else "float64", mesh_dtype=_mesh_dtype(args))
    if args.chi is not None and not args.walls:
        raise ValueError("--chi is only meaningful with --walls")
    if args.walls and args.chi is not None:
        if not (0 < args.chi < 1) or not math.isfinite(args.chi):
            raise ValueError(f"--chi={args.chi} is not allowed: the confinement 2a/Lz must lie in (0, 1)")
        lz = 2.0 / args.chi
        lxy = math.sqrt(args.n * 4.0 / 3.0 * math.pi / args.phi / lz)
        return Scene.create(args.n, (lxy, lxy, lz), **common)
    return Scene.from_phi(args.n, args.phi, **common)


def _summary(traj, scene, seconds, path) -> str:
    import numpy as np

    v = traj.velocities
    lines = [
        "dipjax run finished",
        f"  spheres {scene.n}   phi {float(scene.phi):.4f}   box {np.round(np.asarray(scene.box), 3).tolist()}"
        + (f"   walls (chi {float(scene.chi):.4f})" if scene.walls else "   periodic"),
        f"  physics: DEP {'on' if scene.dep else 'off'}, ICEP {'on' if scene.icep else 'off'}, "
        f"near field {'on' if scene.near_field else 'off'}, contact on",
        f"  Ewald: xi {float(scene.xi):.4f}, r_cut {scene.r_cut:.3f}, grid {scene.grid}, order {scene.order}, "
        f"predicted error {scene.predicted_error:.2e} (tol {scene.tol:g})",
        f"  steps {int(traj.steps[-1])}   dt {float(scene.dt):g}   t_end {float(traj.times[-1]):g}   frames {len(traj.steps)}",
        f"  |U| rms {float(np.sqrt(np.mean(np.sum(v ** 2, axis=-1)))):.4g}   U_z rms {float(np.sqrt(np.mean(v[..., 2] ** 2))):.4g}   "
        f"U_x rms {float(np.sqrt(np.mean(v[..., 0] ** 2))):.4g}   (units eps a E0^2/eta)",
        f"  wall time {seconds:.1f} s   ({int(traj.steps[-1]) / max(seconds, 1e-9):.1f} steps/s incl. compilation)",
        f"  written to {path}",
    ]
    return "\n".join(lines)


def run(args) -> int:
    from dipjax import driver, io, packing

    if args.steps % args.save_every:
        raise ValueError(f"--steps={args.steps} is not allowed: it must be a multiple of --save-every={args.save_every}")
    if args.checkpoint_every is not None and args.checkpoint_every % args.save_every:
        raise ValueError(f"--checkpoint-every={args.checkpoint_every} is not allowed: it must be a multiple of "
                         f"--save-every={args.save_every}")
    if not args.resume:
        driver.refuse_existing(args.out, args.force, "--force")
    elif io.file_kind(args.out) not in ("dipjax", "missing"):
        raise ValueError(f"--resume: {args.out} is not a dipjax run ({io.file_kind(args.out)})")
    scene = _scene(args)
    driver.check_memory(scene)
    # Signals during the packing are held too: the run then stops at step 0 with a checkpoint.
    _interruptible()
    with warnings.catch_warnings(), driver.stop_on_signals():
        warnings.simplefilter("always", UserWarning)
        warnings.showwarning = lambda message, *_a, **_k: print(f"dipjax run: warning: {message}", file=sys.stderr)
        positions = None if args.resume else packing.pack(scene, seed=args.seed)
        t0 = time.perf_counter()
        traj = driver.simulate(scene, positions, args.steps, save_every=args.save_every, out=args.out,
                               resume=args.resume, progress=not args.quiet, chunk_steps=args.checkpoint_every,
                               overwrite=args.force, sample_every=args.sample_every,
                               parameters=dict(seed=args.seed, phi=args.phi, command=" ".join(sys.argv)))
        print(_summary(traj, traj.scene, time.perf_counter() - t0, args.out))  # a signal here only sets the flag
    return 0


_ANALYZE_DESCRIPTION = """\
Observables of a run with 1-sigma errors from the integrated autocorrelation time; an error the run
is too short to support is marked as a lower bound, with the run length it asks for. Several files:
independent replicas of one scene, combined (error from the replica spread). Pressures: `pressure` is
the paper's Pi = -tr(Sigma^ICEP + Sigma^H)/3, `pressure_contact` = -tr(Sigma^P)/3 (contact forces),
`pressure_total` their sum. Runs made with `dipjax run --sample-every K` are analyzed from the
stresses sampled every K steps in the scan (the summary says which series it used).

How long to run (measured: N as listed, dt = 0.01, near field on, periodic; replicas from independent
packings; tau from the in-scan series in save intervals of 50 steps; steps after the transient;
"steps for 10%" = max(steps giving a 10% relative error of Pi from the replica spread, 50 tau);
benchmarks/results/coverage.json):

  phi   N    runs x steps  transient  tau(Pi) steps [time]  converged  Pi (eps E0^2)  steps for 10%  for 1%
  0.1   100   40 x 60000       500   902 [9]                28/40      4.14e-04          45086   483786
  0.2   100    4 x 3000        500   182 [1.8]               0/4       7.98e-04           9120   115379
  0.3   100    4 x 3000        500   205 [2.1]               0/4      -7.71e-04          46255  4625549
  0.4   100   40 x 22000      1500   1225 [12]               0/40     -7.01e-03          61247  1361065
  0.5   100    4 x 3000        500   168 [1.7]               0/4      -5.23e-03           8391   649436

Where few runs are converged, tau and the lengths above are lower bounds: at phi 0.4, tau(Pi) grew from
353 to 1225 steps when the runs grew from 6000 to 22000 steps, and at phi 0.1 from 410 (8000 steps) to
691 (22000) and 902 (60000, where 28/40 runs converged and the 1- and 2-sigma intervals covered 69% and
91%, as honest errors do). Larger N averages over
more pairs per frame; these lengths were not measured at other N."""


def _analyze_targets(paths) -> list:
    """The run files `dipjax analyze PATH...` works on, in order (one file: one run)."""
    return list(paths)


def analyze(args) -> int:
    from dipjax import analysis

    _interruptible()  # analyze writes /observables into the run files
    if len(args.paths) == 1 and os.path.isdir(args.paths[0]):  # a sweep directory: every member, then the summary
        return _analyze_sweep(args)
    paths = _analyze_targets(args.paths)
    names = tuple(args.observables) if args.observables else None    # None: analysis.default_observables
    if args.out is not None and len(paths) < 2:
        raise ValueError("--out is for the combined results of several replicas; one run is written into its file")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)   # the summary reports broken symmetry itself
        res = analysis.analyze(paths[0] if len(paths) == 1 else paths, observables=names, skip=args.skip,
                               bins=tuple(args.bins), skip_bad_frames=args.skip_bad_frames, out=args.out)
    first = next(iter(res.values()), {})
    where = "each file's /observables" + (f" and {args.out}" if args.out else "") if len(paths) > 1 else "/observables"
    head = (f"dipjax analyze {' '.join(paths)} (skip {args.skip} steps; {first.get('frames', '?')} frames"
            + (f", {first['bad_frames']} non-finite frames skipped" if first.get("bad_frames") else "")
            + f"): written to {where}")
    if len(paths) > 1:
        head = f"dipjax analyze: {len(paths)} replicas (skip {args.skip} steps): written to {where}"
    print(analysis.format_summary(res, head))
    return 0


def _analyze_sweep(args) -> int:
    from dipjax import sweep as sweeps

    names = tuple(args.observables) if args.observables else None
    rows = sweeps.summarize(args.paths[0], analyze_members=True, observables=names, skip=args.skip,
                            bins=tuple(args.bins), skip_bad_frames=args.skip_bad_frames)
    print(sweeps.format_summary(rows, args.paths[0]))
    return 0


def _exit_interrupted(command: str, what: str, code: int = 130) -> None:
    """Leave at once after a Ctrl-C outside the run loop (os._exit: no teardown of half-started
    JAX threads, which can crash)."""
    print(f"dipjax {command}: interrupted {what}".rstrip(), file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(code)


def _interruptible() -> None:
    """From here on a command may write: Ctrl-C raises KeyboardInterrupt (or the run's own stop
    handler takes it) instead of the direct exit of the start."""
    signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv=None) -> int:
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    code = _main(argv, program=argv is None)
    for s, handler in previous.items():
        # the program itself (argv None): its work is done, so a late signal must not raise during
        # teardown; called from Python: the caller's handlers come back
        signal.signal(s, signal.SIG_IGN if argv is None else handler)
    return code


def _main(argv=None, program=False) -> int:
    args = _parser().parse_args(argv)
    if program:  # the whole process is ours: XLA's per-call temporaries are reused, not faulted in anew
        from dipjax import hostmemory

        hostmemory.reuse_large_blocks()
    warnings.simplefilter("ignore", FutureWarning)
    signal.signal(signal.SIGTERM, lambda *_: _exit_interrupted(args.command, "by SIGTERM", 143))
    # A Ctrl-C while JAX loads, or anywhere before a command writes, can land in a callback (the GC's,
    # XLA's) that swallows KeyboardInterrupt: exit directly until the command takes signals over.
    signal.signal(signal.SIGINT, lambda *_: _exit_interrupted(args.command, "while starting; nothing was written"))
    import jax

    jax.config.update("jax_enable_x64", True)  # the command is the whole program: float64 by default
    if getattr(args, "cpu_devices", 1) > 1:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)  # before any backend starts
    from dipjax import driver

    try:
        if args.command == "run":
            return run(args)
        if args.command == "sweep":
            return sweep(args)
        if args.command == "analyze":
            return analyze(args)
    except driver.RunInterrupted as exc:  # run and sweep: stopped at a chunk boundary, everything saved
        print(f"dipjax {args.command}: {exc}; continue with the same command and --resume", file=sys.stderr)
        return 128 + exc.signum
    except (ValueError, FileNotFoundError, FloatingPointError, OSError) as exc:
        print(f"dipjax {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _exit_interrupted(args.command, "")
    return 0


if __name__ == "__main__":
    sys.exit(main())
