"""`analyze`: the paper's observables of a run, streamed over its frames, with error bars.

Frames are read in chunks (from a Trajectory in memory or an H5MD file), every observable is
accumulated in fixed memory (block averages, histograms, correlators of fixed window), and only
the requested observables are computed. Results go to the run's H5MD file as
/observables/<name>/{value, error, step, time}.

Names: pressure, stress_icep, stress_h, stress_p (3x3 tensors, eps E0^2), pair_distribution
(g(sgn(x) r, z)), entropy (1 - S/S_max), msd, vacf, relaxation_time (x and z), mean_gap.

The contact stresslet S^P of a frame is that of the contact projection following an Euler
predictor step x + dt u from the frame's saved positions and velocities: the contact forces the
simulation applied at that step, up to the AB2-versus-Euler difference of the predictor.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from dipjax import contact, neighbors, observables as obs
from dipjax.scene import Scene

OBSERVABLES = ("pressure", "stress_icep", "stress_h", "stress_p", "pair_distribution", "entropy", "msd", "vacf",
               "relaxation_time", "mean_gap")
_NEEDS = {"pressure": {"stress"}, "stress_icep": {"stress"}, "stress_h": {"stress"}, "stress_p": {"contact"},
          "pair_distribution": {"g"}, "entropy": {"g"}, "msd": {"msd"}, "vacf": {"vacf"},
          "relaxation_time": {"vacf"}, "mean_gap": {"gap"}}
DEFAULT_SKIP = 100  # steps discarded as transient (the paper drops the first 100)


def _frames(source, chunk):
    """Yield (positions, velocities, steps) chunks and return metadata, from a Trajectory or a path."""
    if hasattr(source, "positions"):
        for i in range(0, len(source.steps), chunk):
            yield source.positions[i:i + chunk], source.velocities[i:i + chunk], source.steps[i:i + chunk]
        return
    import h5py
    with h5py.File(source, "r") as f:
        g = f["particles/all"]
        n = g["position/value"].shape[0]
        for i in range(0, n, chunk):
            yield g["position/value"][i:i + chunk], g["velocity/value"][i:i + chunk], g["position/step"][i:i + chunk]


def _frame_count_and_steps(source):
    if hasattr(source, "steps"):
        return np.asarray(source.steps)
    import h5py
    with h5py.File(source, "r") as f:
        return f["particles/all/position/step"][()]


def analyze(trajectory, scene: Scene | None = None, observables=OBSERVABLES, *, skip: int = DEFAULT_SKIP,
            out=None, r_max: float | None = None, bins=(40, 40), max_lag: int | None = None, chunk: int = 64):
    """Observables of a run with error bars, written to `out` (default: the run's file, if a path).

    trajectory: a dipjax Trajectory or the path of a dipjax H5MD file; scene: the run's Scene
    (read from the file when omitted); observables: names from OBSERVABLES; skip: steps discarded
    as transient; r_max (default min(box)/2) and bins: the g grid; max_lag: frames of MSD/C_uu
    (default all). Returns {name: {"value", "error", "step", "time"}}.
    """
    unknown = [o for o in observables if o not in OBSERVABLES]
    if unknown:
        raise ValueError(f"unknown observables {unknown}: choose from {OBSERVABLES}")
    if isinstance(skip, bool) or not isinstance(skip, (int, np.integer)) or skip < 0:
        raise ValueError(f"skip={skip!r} is not allowed: a non-negative number of steps is required")
    is_path = not hasattr(trajectory, "positions")
    if scene is None:
        if not is_path:
            scene = trajectory.scene
        else:
            from dipjax import io
            scene = io.read_trajectory(trajectory)["scene"]
    steps_all = _frame_count_and_steps(trajectory)
    used = steps_all[steps_all >= skip]
    if len(used) < 2:
        raise ValueError(f"only {len(used)} frame(s) at or after step {skip}: at least 2 are needed "
                         f"(the run has steps {steps_all.min() if len(steps_all) else None}.."
                         f"{steps_all.max() if len(steps_all) else None}); lower skip")
    needs = set().union(*(_NEEDS[o] for o in observables))
    dt = float(scene.dt)
    dt_frame = float(used[1] - used[0]) * dt
    box = scene.box
    volume = float(scene.volume)
    r_max = float(min(np.asarray(box)) / 2) if r_max is None else float(r_max)
    window = len(used) if max_lag is None else min(int(max_lag), len(used))
    acc = {}
    if "stress" in needs:
        acc["icep"], acc["h"], acc["pi"] = obs.block_init((3, 3)), obs.block_init((3, 3)), obs.block_init(())
        acc["pi_icep"], acc["pi_h"] = obs.block_init(()), obs.block_init(())
    if "contact" in needs:
        acc["p"] = obs.block_init((3, 3))
        nf = neighbors.neighbor_fn(scene)
        sp_fn = jax.jit(lambda x, u, idx: contact.interparticle_stresslet(
            x, idx, contact.project(x + scene.dt * u, idx, scene, with_displacements=True)[1], scene).sum(0))
    if "g" in needs:
        acc["g"] = obs.histogram_init("cylindrical", tuple(bins))
    if "msd" in needs:
        acc["msd"] = obs.correlator_init(window, scene.n)
    if "vacf" in needs:
        acc["vacf"] = obs.correlator_init(window, scene.n)
    if "gap" in needs:
        acc["gap"] = obs.block_init(())
    field = scene.field
    for pos, vel, stp in _frames(trajectory, chunk):
        keep = stp >= skip
        for x, u in zip(np.asarray(pos)[keep], np.asarray(vel)[keep]):
            xj, uj = jnp.asarray(x), jnp.asarray(u)
            sig_p = None
            if "contact" in needs:
                sig_p = sp_fn(xj, uj, nf.allocate(jnp.mod(xj, box)).idx) / volume
                acc["p"] = obs.block_update(acc["p"], sig_p)
            if "stress" in needs:
                s = obs.stresslets(xj, box, field)
                sig_i, sig_h = obs.particle_stress(s.icep, volume), obs.particle_stress(s.h, volume)
                acc["icep"] = obs.block_update(acc["icep"], sig_i)
                acc["h"] = obs.block_update(acc["h"], sig_h)
                acc["pi_icep"] = obs.block_update(acc["pi_icep"], obs.particle_pressure(sig_i))
                acc["pi_h"] = obs.block_update(acc["pi_h"], obs.particle_pressure(sig_h))
                total = sig_i + sig_h + (sig_p if sig_p is not None else 0.0)
                acc["pi"] = obs.block_update(acc["pi"], obs.particle_pressure(total))
            if "g" in needs:
                acc["g"] = obs.histogram_update(acc["g"], jnp.mod(xj, box), box, "cylindrical", r_max)
            if "msd" in needs:
                acc["msd"] = obs.correlator_update(acc["msd"], xj, "msd")
            if "vacf" in needs:
                acc["vacf"] = obs.correlator_update(acc["vacf"], uj, "vacf")
            if "gap" in needs:
                acc["gap"] = obs.block_update(acc["gap"], obs.mean_gap(jnp.mod(xj, box), box))
    last_step = int(used[-1])
    meta = dict(step=last_step, time=last_step * dt)
    results = {}

    def blocked(key):
        est = obs.block_finalize(acc[key])
        return np.asarray(est.mean), np.asarray(est.error)

    if "pressure" in observables:
        v, e = blocked("pi")
        parts = {k: blocked(k) for k in ("pi_icep", "pi_h")}
        results["pressure"] = dict(value=v, error=e, **meta,
                                   parts={"icep": parts["pi_icep"], "h": parts["pi_h"]})
    for name, key in (("stress_icep", "icep"), ("stress_h", "h"), ("stress_p", "p")):
        if name in observables:
            v, e = blocked(key)
            results[name] = dict(value=v, error=e, **meta)
    if "pressure" in observables and "stress_p" in observables:
        pp = -np.trace(results["stress_p"]["value"]) / 3
        results["pressure"]["parts"]["p"] = (pp, np.sqrt(np.sum(np.diag(results["stress_p"]["error"]) ** 2)) / 3)
    if "g" in needs:
        dist = obs.histogram_finalize(acc["g"], "cylindrical", r_max)
        g = np.asarray(dist.g)
        if "pair_distribution" in observables:
            results["pair_distribution"] = dict(value=g, error=None, **meta, edges=[np.asarray(e) for e in dist.edges])
        if "entropy" in observables:
            mask = np.asarray(dist.valid)
            results["entropy"] = dict(value=np.asarray(obs.normalized_entropy_deviation(jnp.asarray(g), jnp.asarray(mask))),
                                      error=None, **meta, shannon=np.asarray(obs.shannon_entropy(jnp.asarray(g), jnp.asarray(mask))))
    if "msd" in observables:
        t, m = obs.correlator_finalize(acc["msd"], dt_frame, "msd")
        results["msd"] = dict(value=np.asarray(m), error=None, step=None, time=np.asarray(t))
    if "vacf" in needs:
        t, c = obs.correlator_finalize(acc["vacf"], dt_frame, "vacf")
        t, c = np.asarray(t), np.asarray(c)
        if "vacf" in observables:
            results["vacf"] = dict(value=c, error=None, step=None, time=t)
        if "relaxation_time" in observables:
            ok = np.isfinite(c[:, 0])
            tau = [float(obs.relaxation_time(jnp.asarray(t[ok]), jnp.asarray(c[ok, d]))) for d in (0, 2)]
            results["relaxation_time"] = dict(value=np.asarray(tau), error=None, **meta, components=("x", "z"))
    if "mean_gap" in observables:
        v, e = blocked("gap")
        results["mean_gap"] = dict(value=v, error=e, **meta)
    target = out if out is not None else (trajectory if is_path else None)
    if target is not None:
        write_results(target, scene, results)
    return results


def write_results(path, scene: Scene, results: dict) -> None:
    """Write analyze's results to /observables/<name>/{value, error, step, time} of an H5MD file."""
    import os

    from dipjax import io
    mode = "a" if os.path.exists(path) else "w"
    with io.TrajectoryWriter(path, scene, mode=mode) as w:
        for name, r in results.items():
            w.write_observable(name, r["value"], error=r.get("error"), step=r.get("step"), time=r.get("time"))
            if name == "pair_distribution":
                for axis, edges in zip(("s", "z"), r["edges"]):
                    w.write_observable(f"pair_distribution_{axis}_edges", edges)
