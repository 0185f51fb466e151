"""Runs behind the paper-reproduction notebooks: one cached H5MD run per (phi, chi, n, steps, seed).

Sizes (environment variable DIPJAX_SIZE):
  small   CI: n = 120, 300 steps, two volume fractions and two confinements (about a minute);
  medium  n = 200, 2000 steps (t = 10), six volume fractions, five confinements;
  paper   what the committed notebooks show: the paper's box (L = 20 periodic, n from phi;
          Lz = 2/chi with walls), 10000 steps.
A run already in the cache with the same parameters is reused, so the notebooks share runs.
`python notebooks/paper_runs.py [phi] [chi]` makes the runs; `python notebooks/paper_runs.py replicas
PHI ... [--chi CHI] [--seeds K]` combines K (default REPLICA_SEEDS) independent runs per phi (errors
from their spread) into replicas.json; `python notebooks/paper_runs.py crossover PHI ... [--factor F]`
measures the crossover time on one long run per phi (F times the size's length, default LONG_RUN's)
into crossover.json.
"""
from __future__ import annotations

import json
import math
import os
import pathlib
import shutil
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
import dipjax  # noqa: E402
from dipjax import Scene, packing  # noqa: E402
from dipjax.scene import SPHERE_VOLUME  # noqa: E402

SIZES = {
    "small": dict(n=120, steps=300, phis=(0.1, 0.3), chis=(0.1, 0.2), chi_phis=(0.1,), save_every=10, long_phis=(0.1,),
                  long_factors=(6,)),
    "medium": dict(n=200, steps=2000, phis=(0.05, 0.1, 0.2, 0.3, 0.4, 0.5), chis=(0.05, 0.1, 0.15, 0.2, 0.25),
                   chi_phis=(0.05, 0.1, 0.2), save_every=10, long_phis=(0.1, 0.3), long_factors=(6, 6)),
    "paper": dict(n=None, steps=10000, phis=(0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6),
                  chis=(0.05, 0.1, 0.15, 0.2, 0.25), chi_phis=(0.05, 0.1, 0.15, 0.2, 0.25), save_every=10,
                  long_phis=(0.05, 0.1, 0.2, 0.3, 0.35, 0.4, 0.45, 0.475, 0.5),
                  long_factors=(24, 24, 24, 12, 24, 24, 12, 12, 12)),
}
DT = 0.005
PAPER_BOX = 20.0
CACHE = pathlib.Path(os.environ.get("DIPJAX_CACHE", pathlib.Path(__file__).parent / ".cache"))


def size() -> str:
    name = os.environ.get("DIPJAX_SIZE", "small")
    if name not in SIZES:
        raise ValueError(f"DIPJAX_SIZE={name!r}: choose one of {tuple(SIZES)}")
    return name


def settings() -> dict:
    return dict(SIZES[size()], size=size(), dt=DT)


def scene_for(phi: float, chi: float | None = None) -> Scene:
    """The Scene of one run: n spheres at phi, periodic, or between walls at confinement chi = 2/Lz."""
    s = settings()
    if chi is None:
        if s["n"] is None:
            return Scene.from_box((PAPER_BOX,) * 3, phi, dt=DT)
        return Scene.from_phi(s["n"], phi, dt=DT)
    lz = 2.0 / chi
    n = s["n"] if s["n"] is not None else int(round(phi * PAPER_BOX ** 2 * lz / SPHERE_VOLUME))
    lxy = math.sqrt(n * SPHERE_VOLUME / phi / lz)
    return Scene.create(n, (lxy, lxy, lz), walls=True, dt=DT)


def run(phi: float, chi: float | None = None, seed: int = 0, steps: int | None = None,
        save_every: int | None = None) -> pathlib.Path:
    """Path of the cached run at (phi, chi, seed), simulated first if it is not in the cache (or
    continued from a shorter cached run of the same phi, chi and seed, see `_shorter_run`); steps and
    save_every default to the size's."""
    s = dict(settings())
    s["steps"] = s["steps"] if steps is None else int(steps)
    s["save_every"] = s["save_every"] if save_every is None else int(save_every)
    scene = scene_for(phi, chi)
    tag = f"phi{phi:g}_" + ("periodic" if chi is None else f"chi{chi:g}") + f"_n{scene.n}_steps{s['steps']}_seed{seed}"
    if s["save_every"] != SIZES[size()]["save_every"]:
        tag += f"_every{s['save_every']}"
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{tag}.h5"
    done = CACHE / f"{tag}.json"
    if done.exists() and path.exists():
        return path
    for stale in (path, pathlib.Path(str(path) + ".ckpt")):
        if stale.exists():
            stale.unlink()
    parameters = dict(seed=seed, phi=phi, chi=-1.0 if chi is None else chi)
    shorter = _shorter_run(tag, s["steps"])
    t0 = time.perf_counter()
    record = dict(phi=phi, chi=chi, seed=seed, n=scene.n, steps=s["steps"], dt=DT)
    if shorter is None:
        dipjax.simulate(scene, packing.pack(scene, seed=seed), s["steps"], save_every=s["save_every"], out=str(path),
                        parameters=parameters)
        record["wall_s"] = round(time.perf_counter() - t0, 1)
    else:
        earlier = json.loads(shorter.with_suffix(".json").read_text())
        partial = path.with_name(path.name + ".extending")  # a copy interrupted half-way is never taken as done
        if not pathlib.Path(str(partial) + ".ckpt").exists():  # else an interrupted extension goes on
            for src, dst in ((shorter, partial), (pathlib.Path(str(shorter) + ".ckpt"),
                                                  pathlib.Path(str(partial) + ".ckpt"))):
                shutil.copyfile(src, dst)   # the resume drops what analyze wrote into the copy
        dipjax.simulate(scene, None, s["steps"], save_every=s["save_every"], out=str(partial), resume=True,
                        parameters=parameters)
        partial.rename(path)
        pathlib.Path(str(partial) + ".ckpt").rename(pathlib.Path(str(path) + ".ckpt"))
        record.update(wall_s=round(earlier["wall_s"] + time.perf_counter() - t0, 1), extended_from=shorter.name)
    done.write_text(json.dumps(record))
    return path


def _shorter_run(tag: str, steps: int) -> pathlib.Path | None:
    """The longest finished cached run that differs from `tag` only in its step count (fewer than
    `steps`) and still has its checkpoint, or None. `run` extends it by resuming (driver.simulate: steps
    may grow): the same trajectory continued, not bit for bit a run made at full length in one go (the
    last chunk of the shorter run was cut short, which moves the later neighbour-list rebuilds)."""
    head, tail = tag.split("_steps")
    rest = tail.split("_", 1)[1]
    best = None
    for h5 in CACHE.glob(f"{head}_steps*_{rest}.h5"):
        count = h5.name[len(head) + len("_steps"):].split("_", 1)[0]
        if not count.isdigit() or int(count) >= steps or f"{head}_steps{count}_{rest}.h5" != h5.name:
            continue
        if h5.with_suffix(".json").exists() and pathlib.Path(str(h5) + ".ckpt").exists():
            if best is None or int(count) > best[0]:
                best = (int(count), h5)
    return None if best is None else best[1]


#: The runs of `crossover`, by default 6x the size's length (t = 300 at the paper's size): the MSD must
#: turn diffusive well inside the lag window (at phi 0.1, C_uu is still 0.2-0.3 at t = 20), and the
#: crossover time's fit starts at a quarter of the largest lag. Each size's long_factors give the
#: factor per long_phis: at the paper's size 24 (t = 1200) at phi 0.05-0.2, where t = 300 does not
#: resolve t_c,z > 40 and the transverse t_c still drifts with the fit window, and at 0.35-0.4, where t_c
#: still rose with the window at t = 600 (those runs extended, see `run`); 12 (t = 600) at 0.3 and 0.45-0.5.
LONG_RUN = dict(factor=6, save_every=50)


def long_run(phi: float, factor: int = LONG_RUN["factor"]) -> pathlib.Path:
    """The cached long run (seed 0, periodic, `factor` times the size's length) of `crossover` at phi."""
    return run(phi, None, 0, steps=factor * settings()["steps"], save_every=LONG_RUN["save_every"])


def crossover(phi: float, factor: int = LONG_RUN["factor"]) -> dict:
    """Crossover times (x, y, z; their transverse mean and z) and first-minimum relaxation times (x, z)
    of the long run at phi, `factor` times the size's length (transient: its first fifth), over every
    lag the run holds. A crossover time is resolved (not NaN) up to lag_max / 6 (the fit window of
    dynamics.crossover_time)."""
    path = long_run(phi, factor)
    # every lag the run holds (analyze keeps DEFAULT_MAX_LAG frames by default: 250 time units here)
    res = dipjax.analyze(str(path), observables=("crossover_time", "relaxation_time", "vacf"),
                         skip=factor * skip_steps(), max_lag=None)
    t, c = res["vacf"]["time"], res["vacf"]["value"]
    lag_max = float(t[np.isfinite(c[:, 0])][-1])
    x, y, z = res["crossover_time"]["value"]
    return dict(crossover_time=res["crossover_time"]["value"], relaxation_time=res["relaxation_time"]["value"],
                fixed_windows=fixed_window_crossovers(path, factor * skip_steps()),
                # x and y are equivalent: their mean, with half their difference as a rough error
                transverse=float(np.mean([x, y])), transverse_error=float(abs(x - y) / 2), field=float(z),
                steps=factor * settings()["steps"], lag_max=lag_max,
                vacf_at={f"{lag:g}": round(float(np.interp(lag, t, c[:, 0])), 4) for lag in (5.0, 10.0, 20.0, 40.0)
                         if lag <= lag_max})


#: Fit windows (t_lo, t_hi) of fixed_window_crossovers, in time units: each twice the last, so that a
#: t_c that no longer moves from one to the next is converged in the window.
CROSSOVER_WINDOWS = ((5.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, 80.0), (80.0, 160.0), (160.0, 320.0))
#: Blocks of fixed_window_crossovers: at most this many, each at least twice its window's t_hi long.
CROSSOVER_MAX_BLOCKS = 8


def fixed_window_crossovers(path: pathlib.Path, skip: int) -> list[dict]:
    """t_c over each of CROSSOVER_WINDOWS that at least two blocks can hold, with the block error
    (observables.crossover_time_blocks): transverse (the per-block mean of x and y) and field.
    A window whose fit starts before 1.5 t_c in any block gives NaN (not diffusive there)."""
    from dipjax import io, observables

    traj = io.read_trajectory(path)
    keep = traj["steps"] >= skip
    x, u = traj["positions"][keep], traj["velocities"][keep]
    dt_frame = float(np.diff(traj["times"][keep][:2])[0])
    duration = x.shape[0] * dt_frame
    rows = []
    for window in CROSSOVER_WINDOWS:
        blocks = min(CROSSOVER_MAX_BLOCKS, int(duration // (2.0 * window[1])))
        if blocks < 2:
            continue
        res = observables.crossover_time_blocks(x, u, dt_frame, window, blocks=blocks)
        transverse = np.asarray(res.per_block)[:, :2].mean(axis=1)   # NaN where x or y is
        rows.append(dict(window=list(window), blocks=blocks, transverse=float(np.mean(transverse)),
                         transverse_error=float(np.std(transverse, ddof=1) / math.sqrt(blocks)),
                         field=float(res.value[2]), field_error=float(res.error[2])))
    return rows


#: Independent packings (seeds 0 .. REPLICA_SEEDS - 1) per phi of `replicas`.
REPLICA_SEEDS = 4


def replicas(phi: float, chi: float | None = None, observables=None, seeds: int = REPLICA_SEEDS) -> dict:
    """dipjax's replica combination (analysis.combine: error from the spread) of the runs of seeds 0 .. seeds - 1
    at (phi, chi); observables default to the pressure and the normal stresses, plus the slab pressure
    between walls."""
    from dipjax import analysis

    if observables is None:
        observables = ("pressure", "stress_icep", "stress_h") + (() if chi is None else ("pressure_in_slab",))

    paths = [str(run(phi, chi, seed)) for seed in range(seeds)]
    return analysis.combine(paths, observables, skip=skip_steps())


def wall_times() -> dict:
    """Wall time (s) of every cached run, keyed by file name."""
    return {p.stem: json.loads(p.read_text())["wall_s"] for p in sorted(CACHE.glob("*.json"))}


RESULTS = pathlib.Path(__file__).parent.parent / "benchmarks" / "results" / "paper"


def earlier_rows(name: str) -> tuple[dict, dict]:
    """The rows of this size's <name>.json and the command that made each ({} when there is none):
    `replicas PHI ...` and `crossover PHI ...` add their rows to them, so the runs of one phi need not
    be repeated for another."""
    path = RESULTS / size() / f"{name}.json"
    if not path.exists():
        return {}, {}
    old = json.loads(path.read_text())
    made_by = old["meta"].get("made_by") or {row: old["meta"]["command"] for row in old["data"]}
    return old["data"], made_by


def row_order(key: str) -> tuple:
    """Sort key of a results row named phi<phi>[_chi<chi>]: by phi, periodic first, then by chi."""
    phi, _, chi = key[3:].partition("_chi")
    return float(phi), -1.0 if not chi else float(chi)


def skip_steps() -> int:
    """Transient dropped before averaging: the first fifth of the run (the paper drops 100 steps)."""
    return settings()["steps"] // 5


def analyze(phi: float, chi: float | None = None, seed: int = 0, observables=None) -> dict:
    """dipjax.analyze of the cached run at (phi, chi, seed) (simulated first if needed)."""
    kwargs = {} if observables is None else dict(observables=tuple(observables))
    return dipjax.analyze(str(run(phi, chi, seed)), skip=skip_steps(), **kwargs)


def value(results: dict, name: str):
    """(value, error) of one observable as NumPy arrays (error None where it has none)."""
    import numpy as np

    r = results[name]
    return np.asarray(r["value"]), (None if r.get("error") is None else np.asarray(r["error"]))


def save(name: str, data: dict, fig=None, command=None, made_by=None) -> None:
    """Store a figure's numbers (and PNG) under benchmarks/results/paper/<size>/ (not in CI's small size),
    with the command that made them (default: executing a notebook); made_by: {row: command} where the
    rows were made by different commands."""
    if size() == "small":
        return
    out = RESULTS / size()
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(size=size(), settings={k: v for k, v in settings().items()}, jax=jax.__version__,
                dipjax=dipjax.__version__, device=str(jax.devices()[0]), dtype="float64",
                command=command or f"DIPJAX_SIZE={size()} python notebooks/src/execute.py notebooks/<notebook>.ipynb",
                run_wall_s=wall_times())
    if made_by:  # rows made earlier keep the wall times of their runs, whose cache may be gone
        meta["made_by"] = made_by
        if (out / f"{name}.json").exists():
            earlier = json.loads((out / f"{name}.json").read_text())["meta"].get("run_wall_s", {})
            meta["run_wall_s"] = {**earlier, **meta["run_wall_s"]}
    with open(out / f"{name}.json", "w") as fh:
        json.dump(dict(meta=meta, data=data), fh, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    if fig is not None:
        fig.savefig(out / f"{name}.png", dpi=120, bbox_inches="tight")


if __name__ == "__main__":
    import sys

    from dipjax import hostmemory

    hostmemory.reuse_large_blocks()  # the script is the whole program, as the dipjax command is
    s = settings()
    which = sys.argv[1:] or ["phi", "chi"]
    if which[0] in ("replicas", "crossover"):
        import argparse

        parser = argparse.ArgumentParser(prog=f"paper_runs.py {which[0]}")
        parser.add_argument("phis", type=float, nargs="+", metavar="PHI")
        if which[0] == "replicas":
            parser.add_argument("--chi", type=float, default=None, help="walls at this confinement (default periodic)")
            parser.add_argument("--seeds", type=int, default=REPLICA_SEEDS, help="independent packings per phi")
        else:
            parser.add_argument("--factor", type=int, default=LONG_RUN["factor"], help="run length / the size's")
        options = parser.parse_args(which[1:])
        command = f"DIPJAX_SIZE={size()} python notebooks/paper_runs.py {' '.join(which)}"
        chi = getattr(options, "chi", None)
        rows, made = {}, {}
        for phi in options.phis:
            key = f"phi{phi:g}" + ("" if chi is None else f"_chi{chi:g}")
            if which[0] == "replicas":
                r = replicas(phi, chi, seeds=options.seeds)
                rows[key] = {k: dict(value=v["value"], error=v["error"], source=v["error_source"],
                                     chi2=v["chi2"], single_error=v["single_error"], replicas=options.seeds)
                             for k, v in r.items()}
                print(f"{key}  Pi = {float(r['pressure']['value']):+.3e} +- {float(r['pressure']['error']):.1e} "
                      f"({r['pressure']['error_source']}, {options.seeds} replicas)", flush=True)
            else:
                rows[key] = row = crossover(phi, options.factor)
                print(f"{key}  crossover time (x, y, z) = {row['crossover_time']}, first minimum of C_uu = "
                      f"{row['relaxation_time']}", flush=True)
            made[key] = command
            # after each phi (hours of runs), merged with what the file holds now: another process may
            # be adding other rows
            table, made_by = earlier_rows(which[0])
            table = dict(sorted({**table, **rows}.items(), key=lambda kv: row_order(kv[0])))
            save(which[0], table, command=command, made_by={**made_by, **made})
        sys.exit()
    if "phi" in which:
        for phi in s["phis"]:
            print(run(phi), flush=True)
            print(run(phi, chi=0.1), flush=True)
    if "chi" in which:
        for phi in s["chi_phis"]:
            for chi in s["chis"]:
                print(run(phi, chi=chi), flush=True)
