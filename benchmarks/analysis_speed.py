"""Analysis speed (issue 14 item 7): frames/s of `dipjax.analyze` against the per-frame loop it replaced.

Both paths run in one process on the same frames, so their ratio travels between machines. The new
path is `analysis.analyze` itself (a jitted lax.scan over chunks of frames, unordered pairs only,
no per-frame host round trip or neighbour-list allocation). The old path is the loop analyze ran
before (per frame: ordered-pair stresslets summed over particles, an ordered-pair histogram update,
a fresh neighbour list for the contact stress, a host transfer), reproduced here as the baseline,
and the two results are compared (they must agree to round-off).

Frames: one packing of N spheres at phi, jittered by 0.05 a per frame (the cost does not depend on
the dynamics), random velocities of 0.01.

    python benchmarks/analysis_speed.py [--n 1000] [--phi 0.3] [--frames 64] [--old-frames 16]

Writes benchmarks/results/analysis_speed.json.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import environment  # noqa: E402

import dipjax  # noqa: E402
from dipjax import analysis, contact, hostmemory, io, neighbors, packing  # noqa: E402
from dipjax import observables as obs  # noqa: E402
from dipjax.observables._common import _default_chunk, _scan_targets  # noqa: E402
from dipjax.observables.structure import Histogram, _bin_index  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
SETS = {"stresslets + pressure + g": ("pressure", "stress_icep", "stress_h", "pair_distribution", "entropy"),
        "+ contact stress": ("pressure", "stress_icep", "stress_h", "pair_distribution", "entropy", "stress_p",
                             "pressure_contact", "pressure_total")}


@functools.lru_cache(maxsize=None)
def _ordered_histogram(bins, r_max):
    """The ordered-pair histogram update analyze used before (every a != b, per target chunk)."""
    total = int(np.prod(bins))

    @jax.jit
    def update(state, positions, box):
        chunk = _default_chunk(positions.shape[0], None)

        def body(hist, R, valid, _):
            flat = jnp.where(valid, _bin_index("cylindrical", R, r_max, bins), total)
            return hist.at[flat.reshape(-1)].add(1.0), None

        hist, _ = _scan_targets(body, jnp.zeros(total + 1, positions.dtype), positions, box, chunk)
        n = positions.shape[0]
        return Histogram(state.counts + hist[:total].reshape(bins), state.pair_density + n * (n - 1) / jnp.prod(box),
                         state.frames + 1)
    return update


@jax.jit
def _sigma_p(x, u, idx, scene):
    disp = contact.project(x + scene.dt * u, idx, scene, with_displacements=True)[1]
    return obs.particle_stress(obs.contact_stresslet(x, idx, disp, scene), scene.volume)


def old_path(path, scene, names, bins=(40, 40)):
    """The per-frame loop of analyze before the scan; returns per-frame samples and the histogram."""
    data = io.read_trajectory(path)
    box, volume = scene.box, float(scene.volume)
    r_max = float(min(np.asarray(box)) / 2)
    acc = obs.histogram_accumulator("cylindrical", bins, r_max)
    update = _ordered_histogram(tuple(bins), r_max)
    state = acc.init()
    want_contact = "stress_p" in names
    nf = neighbors.neighbor_fn(scene) if want_contact else None

    out = {"icep": [], "h": [], "p": []}
    for x, u in zip(data["positions"], data["velocities"]):
        xj, uj = jnp.asarray(x), jnp.asarray(u)
        s = obs.stresslets(xj, box, scene.field)
        out["icep"].append(np.asarray(obs.particle_stress(s.icep, volume)))
        out["h"].append(np.asarray(obs.particle_stress(s.h, volume)))
        if want_contact:
            idx = nf.allocate(jnp.mod(xj, box)).idx
            out["p"].append(np.asarray(_sigma_p(xj, uj, idx, scene)))
        state = update(state, jnp.mod(xj, box), box)
    jax.block_until_ready(state)
    return {k: np.stack(v) for k, v in out.items() if v}, acc.finalize(state)


def make_frames(path, n, phi, frames, seed=0):
    scene = dipjax.Scene.from_phi(n, phi, tol=1e-3, dt=0.01)
    rng = np.random.default_rng(seed)
    x0 = np.asarray(packing.pack(scene, seed=seed))
    with io.TrajectoryWriter(path, scene, mode="w") as w:
        for i in range(frames):
            w.append(i, i * float(scene.dt), x0 + 0.05 * rng.standard_normal(x0.shape),
                     0.01 * rng.standard_normal(x0.shape))
    return scene


def timed(fn, repeat=2):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        r = fn()
        best = min(best, time.perf_counter() - t)
    return best, r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--phi", type=float, default=0.3)
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--old-frames", type=int, default=16)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "analysis_speed.json"))
    args = ap.parse_args(argv)
    result = dict(description=__doc__.splitlines()[0], size=dict(n=args.n, phi=args.phi, frames=args.frames,
                                                                   old_frames=args.old_frames, bins=[40, 40]),
                  environment=environment.describe("float64"), sets={})
    with tempfile.TemporaryDirectory() as tmp:
        new_file, old_file = os.path.join(tmp, "new.h5"), os.path.join(tmp, "old.h5")
        scene = make_frames(new_file, args.n, args.phi, args.frames)
        make_frames(old_file, args.n, args.phi, args.old_frames)
        for label, names in SETS.items():
            # compile both paths first (one chunk shape serves analyze; the old loop jits per frame)
            analysis.analyze(old_file, scene, names, skip=0, out=os.path.join(tmp, "w.h5"))
            old_path(old_file, scene, names)
            t_old, (ref, ref_g) = timed(lambda: old_path(old_file, scene, names), repeat=1)
            t_same, same = timed(lambda: analysis.analyze(old_file, scene, names, skip=0,
                                                          out=os.path.join(tmp, "w.h5")))
            t_new, _ = timed(lambda: analysis.analyze(new_file, scene, names, skip=0, out=os.path.join(tmp, "w.h5")))
            diff = {"stress_icep": np.max(np.abs(same["stress_icep"]["value"] - ref["icep"].mean(0))),
                    "stress_h": np.max(np.abs(same["stress_h"]["value"] - ref["h"].mean(0))),
                    "pair_distribution": np.nanmax(np.abs(same["pair_distribution"]["value"] - np.asarray(ref_g.g)))}
            if "p" in ref:
                diff["stress_p"] = np.max(np.abs(same["stress_p"]["value"] - ref["p"].mean(0)))
            result["sets"][label] = dict(
                observables=list(names),
                old_frames_per_s=args.old_frames / t_old, new_frames_per_s=args.frames / t_new,
                new_frames_per_s_same_frames=args.old_frames / t_same,
                speedup=(args.frames / t_new) / (args.old_frames / t_old),
                max_abs_difference_to_old={k: float(v) for k, v in diff.items()},
                note="new path timed through analysis.analyze on the file, writing its results (what the CLI does)")
            print(label, json.dumps(result["sets"][label], indent=1), flush=True)
        # the same analyze calls once the process keeps XLA's temporaries (what the dipjax command sets;
        # process-wide and not undone, hence after every default-malloc timing)
        result["reused_blocks_applied"] = hostmemory.reuse_large_blocks()
        for label, names in SETS.items():
            t_new, _ = timed(lambda: analysis.analyze(new_file, scene, names, skip=0, out=os.path.join(tmp, "w.h5")))
            result["sets"][label]["new_frames_per_s_reused_blocks"] = args.frames / t_new
            print(label, "reused blocks:", args.frames / t_new, "frames/s", flush=True)
    result["environment_after"] = environment.describe("float64")["load_average"]
    environment.write_json(args.out, result, indent=1)


if __name__ == "__main__":
    main()
