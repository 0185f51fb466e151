"""Why Pi(chi) is flat in dipjax while the paper's falls (issue 8 item 6): wall contact forces,
the cutoff of the stresslet sums, pairs across the walls, and layering.

Reads the cached confined runs behind the notebooks (notebooks/paper_runs.py, DIPJAX_SIZE=medium:
n = 200, 2000 steps, phi = 0.05, 0.1, 0.2, chi = 0.05 ... 0.25, plus the periodic runs) and, frame by
frame after the transient, measures:

- `pressure`: the paper's Pi = -tr(Sigma^ICEP + Sigma^H)/3, as `dipjax analyze` computes it
  (minimum image in all three directions, cutoff min(box)/2 = Lz/2 with walls);
- `pressure_cut4_periodic_z`: the same sums with one cutoff, 4a, for every chi (the default cutoff
  shrinks with Lz, and these O(R^-3) sums depend on it);
- `pressure_cut4_walls`: cutoff 4a and no pair across a wall (z is not wrapped);
- `pressure_contact`: -tr(Sigma^P)/3 of sphere-sphere contacts, and `pressure_wall`, the virial
  of the sphere-wall contacts, Sigma^W = -(1/V) sum_i (x_i - x_contact) F_i^W, with each wall force
  taken at its contact point on the wall (origin-independent, as the pair virial is). Both from the
  contact projection of the step x + dt u that starts at the frame (as analyze's Sigma^P);
- `wall_force_per_area`: sum |F^W_z| / (2 Lx Ly), the mean normal force per area on each wall;
- the number density n(z)/n_mean across the slab (layering), in bins of 0.25a.

Run (the cached runs exist once the notebooks were executed with DIPJAX_SIZE=medium):
      python benchmarks/confinement_mechanism.py [more.h5 ...]
          -> benchmarks/results/confinement_mechanism.json and docs/figures/confinement_mechanism.png
The extra runs in the committed JSON (N and seed checks at phi = 0.2, chi = 0.25) were made with
      dipjax run --phi 0.2 --n 400 --walls --chi 0.25 --steps 2000 --save-every 10 --seed 0 --out A.h5
      dipjax run --phi 0.2 --n 200 --walls --chi 0.25 --steps 2000 --save-every 10 --seed 1 --out B.h5
"""
from __future__ import annotations

import json
import os
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype
import h5py
import jax.numpy as jnp
import numpy as np

from dipjax import analysis, contact, integrate, neighbors
from dipjax import observables as obs

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import environment

CACHE = HERE.parent / "notebooks" / ".cache"
SKIP_STEPS = 500          # t = 2.5: the medium runs' stresses have settled by then (see 06_confinement)
COMMON_CUTOFF = 4.0       # below Lz/2 = 4 at chi = 0.25, so the same sphere of pairs at every chi
PROFILE_BIN = 0.25


def _frame_quantities(scene):
    volume = float(jnp.prod(scene.box))
    box = scene.box
    far_z = obs.slab_box(box)                 # minimum image never wraps z: no pair across a wall

    def pressures(x):
        def pi(b, cutoff):
            s = obs.stresslets(x, b, scene.field, cutoff)
            return obs.particle_pressure(obs.particle_stress(s.icep + s.h, volume))
        return pi(box, None), pi(box, COMMON_CUTOFF), pi(far_z, COMMON_CUTOFF)

    @jax.jit
    def contacts(x, u, nbrs):
        nbrs = integrate.rebuild(nbrs, integrate.wrap(x, scene), box)
        moved = x + scene.dt * u
        x_new, disp, _ = contact.project(moved, nbrs.idx, scene, with_displacements=True)
        sigma_p = obs.particle_stress(obs.contact_stresslet(moved, nbrs.idx, disp, scene), volume)
        sigma_w = obs.wall_contact_stress(moved, x_new, disp, scene)
        force = obs.wall_contact_forces(moved, x_new, disp, scene)
        per_area = jnp.sum(jnp.abs(force)) / (2.0 * box[0] * box[1])
        return (obs.particle_pressure(sigma_p), obs.particle_pressure(sigma_w), per_area,
                jnp.sum(force != 0))

    return pressures, contacts


def measure(path: pathlib.Path) -> dict:
    scene = analysis.read_scene(str(path))
    with h5py.File(path, "r") as f:
        steps = f["particles/all/position/step"][()]
        keep = steps >= SKIP_STEPS
        pos = f["particles/all/position/value"][()][keep]
        vel = f["particles/all/velocity/value"][()][keep]
    pressures, contacts = _frame_quantities(scene)
    nf = neighbors.neighbor_fn(scene)
    nbrs = nf.allocate(integrate.wrap(jnp.asarray(pos[0]), scene), box=scene.box)
    rows = []
    for x, u in zip(pos, vel):
        x, u = jnp.asarray(x), jnp.asarray(u)
        rows.append([float(v) for v in (*pressures(x), *contacts(x, u, nbrs))])
    series = np.asarray(rows)
    names = ("pressure", "pressure_cut4_periodic_z", "pressure_cut4_walls", "pressure_contact",
             "pressure_wall", "wall_force_per_area", "wall_contacts")
    out = dict(file=path.name, n=scene.n, phi=float(scene.phi), chi=float(scene.chi) if scene.walls else None,
               box=[float(b) for b in scene.box], frames=len(pos), skip_steps=SKIP_STEPS)
    for k, name in enumerate(names):
        if name == "pressure_cut4_walls" and not scene.walls:
            continue                                     # no walls: dropping z-wrapped pairs is wrong
        est = obs.mean_error(jnp.asarray(series[:, k]))
        out[name] = float(est.mean)
        out[name + "_error"] = float(est.error)
        out[name + "_converged"] = bool(est.converged)
    if scene.walls:
        lz = float(scene.box[2])
        edges = np.arange(0.0, lz + PROFILE_BIN / 2, PROFILE_BIN)
        z = np.clip(pos[..., 2], 0.0, lz)
        counts, _ = np.histogram(z.ravel(), bins=edges)
        mean_density = scene.n / (lz - 2.0)                  # centres live in [1, Lz - 1]
        out["profile_z"] = [float(c) for c in 0.5 * (edges[1:] + edges[:-1])]
        out["profile_density_ratio"] = [float(c) / len(pos) / PROFILE_BIN / mean_density for c in counts]
    return out


def plot(results, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    main = [r for r in results if r["chi"] is not None and r["file"].endswith("_n200_steps2000_seed0.h5")]
    checks = [r for r in results if r["chi"] is not None and r not in main]
    for phi, colour in zip(sorted({round(r["phi"], 6) for r in main if r["phi"] < 0.25}), ("C0", "C1", "C2")):
        rs = sorted((r for r in main if abs(r["phi"] - phi) < 1e-6), key=lambda r: r["chi"])
        chi = [r["chi"] for r in rs]
        for ax, name, style in ((axes[0], "pressure", "-o"), (axes[0], "pressure_cut4_walls", "--s"),
                                (axes[1], "pressure_wall", "-o"), (axes[1], "pressure_contact", ":^")):
            ax.errorbar(chi, [r[name] for r in rs], [r[name + "_error"] for r in rs], fmt=style, color=colour,
                        capsize=2, label=f"{name}, phi={phi:g}")
        last = rs[-1]
        axes[2].plot(last["profile_z"], last["profile_density_ratio"], color=colour,
                     label=f"phi={phi:g}, chi={last['chi']:g}")
    for r in checks:
        label = f"N={r['n']}, {r['file'].split('_')[-1].removesuffix('.h5')}"
        axes[0].errorbar([r["chi"]], [r["pressure_cut4_walls"]], [r["pressure_cut4_walls_error"]], fmt="kx",
                         capsize=2, label=f"pressure_cut4_walls, phi={r['phi']:g}, {label}")
    axes[0].axhline(0, color="k", lw=0.5)
    axes[0].set(xlabel="chi = 2a/Lz", ylabel="Pi (eps E0^2)",
                title="paper's Pi: all pairs (-) / none across a wall (--)")
    axes[1].set(xlabel="chi = 2a/Lz", ylabel="Pi (eps E0^2)", title="contact pressures: walls (-), pairs (:)")
    axes[1].set_yscale("symlog", linthresh=1e-5)
    axes[2].set(xlabel="z (a)", ylabel="n(z) / n", title="layering (centres in [1, Lz - 1])")
    for ax in axes:
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    out = HERE / "results" / "confinement_mechanism.json"
    figure = HERE.parent / "docs" / "figures" / "confinement_mechanism.png"
    if sys.argv[1:] == ["--plot-only"]:
        return plot(json.loads(out.read_text())["results"], figure)
    extra = [pathlib.Path(p) for p in sys.argv[1:]]      # further runs, e.g. another N or seed
    paths = sorted(CACHE.glob("phi*_n200_steps2000_seed0.h5")) + extra
    if not paths:
        raise SystemExit(f"no cached medium runs in {CACHE}: run the notebooks at DIPJAX_SIZE=medium first")
    t0 = time.perf_counter()
    results = [measure(p) for p in paths if "periodic" not in p.name or any(f"phi{x}_" in p.name for x in ("0.05", "0.1", "0.2"))]
    doc = dict(environment.describe("float64"), note="frames of the cached medium runs (notebooks/.cache); "
               "machine shared with other jobs", wall_s=round(time.perf_counter() - t0, 1), results=results)
    out.write_text(json.dumps(doc, indent=1))
    plot(results, figure)
    for r in results:
        print(f"phi {r['phi']:.2f} chi {r['chi']}: " + "  ".join(
            f"{k} {r[k]:+.2e}±{r[k + '_error']:.1e}" for k in r if k + "_error" in r and k in ("pressure", "pressure_cut4_periodic_z",
                                                              "pressure_cut4_walls", "pressure_contact",
                                                              "pressure_wall")))


if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    main()
