"""The contact-stress question (issue 8): how large is Sigma^P = -n <x F^P>, what sets it, and what
would the paper's O(1e-4) require?

For each case a hard-sphere packing is run for a burn-in, then for `--sample` steps during which
every step's contact projection is recorded on the device (lax.scan): its stresslet sum_pairs R F/2
and, for every pair in contact, the normal approach rate of its two spheres in that step, split
into the part the pair's own two-body velocity gives (exact two-sphere functions with the near field
on, far-field pair mobility with it off) and the rest (third bodies: the many-body far field).

Cases (phi = 0.4 unless given): dt = 0.01, 0.005, 0.0025; near field on and off; contact target
distance 2 (exact contact) and the paper's ~2.005; N = 100, 200, 400 at fixed phi.

The target distance d is applied by the same projection in coordinates scaled by 2/d (the
projection is purely geometric), so no second projection code exists.

Run:  python benchmarks/contact_stress.py            (writes benchmarks/results/contact_stress.json
                                                      and docs/figures/contact_stress.png)
      python benchmarks/contact_stress.py --quick    (small, for a smoke test)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64, the default Scene dtype
import jax.numpy as jnp
import numpy as np

import dipjax
from dipjax import contact, integrate, mobility, nearfield, neighbors, observables as obs, packing, tensors
from dipjax.scene import Scene

HERE = os.path.dirname(os.path.abspath(__file__))


def _two_body_velocity(R, scene: Scene):
    """Velocity of sphere a due to b alone at R = x_b - x_a, as the scene's mobility models it; (..., 3)."""
    c_s, c_t = scene.kernel_coefficients
    u = tensors.far_field_velocity(R, scene.field, c_s, c_t)
    if scene.near_field:
        u = u + nearfield.pair_correction(R, scene.field, scene.dep, scene.icep)
    return u


def step_to_distance(state, scene: Scene, distance: float):
    """One AB2 step whose contact projection puts touching pairs at `distance` (2: exact contact).
    Returns (new state, dict(idx, u, increment, moved, disp (N, M, 3) the per-pair projection
    displacements))."""
    nbrs = state.nbrs.update(integrate.wrap(state.positions, scene))
    idx = nbrs.idx
    u = mobility.velocity(state.positions, idx, scene)
    increment = jnp.where(state.step == 0, u, 1.5 * u - 0.5 * state.velocity)
    moved = state.positions + scene.dt * increment
    scale = 2.0 / distance
    scaled = scene.replace(box=scene.box * scale)
    projected = contact.project(moved * scale, idx, scaled, with_displacements=True)
    new = integrate.State(projected[0] / scale, u, nbrs, state.step + 1, state.key)
    return new, dict(idx=idx, u=u, increment=increment, moved=moved, disp=projected[1] / scale)


def _contact_record(state, scene: Scene, distance: float):
    """One AB2 step with the contact projection to `distance`, and its contact bookkeeping."""
    new, parts = step_to_distance(state, scene, distance)
    x, x_new, nbrs = state.positions, new.positions, new.nbrs
    idx, u, increment, moved, disp = (parts[k] for k in ("idx", "u", "increment", "moved", "disp"))
    sp = obs.contact_stresslet(moved, idx, disp, scene).sum(0)      # (3, 3), sum over spheres
    R, valid = neighbors.pair_displacements(moved, idx, scene.box)
    r = jnp.sqrt(jnp.maximum(jnp.sum(R * R, -1), 1e-30))
    rhat = R / r[..., None]
    force = contact.DRAG * jnp.linalg.norm(disp, axis=-1) / scene.dt          # |F| on a from b, (N, M)
    touching = valid & (force > 0)
    inc_b = increment[jnp.minimum(idx, scene.n - 1)]
    w_total = -jnp.sum((inc_b - increment[:, None, :]) * rhat, -1)             # approach rate, > 0 closing
    w_pair = jnp.sum(2.0 * _two_body_velocity(R, scene) * rhat, -1)           # -(U_b - U_a).R_hat, U_b = -U_a
    # the same approach rate from the near-field corrections alone (all bodies, and the pair's own)
    u_nf = mobility.near_field_velocity(x, idx, scene) if scene.near_field else jnp.zeros_like(u)
    w_nf = -jnp.sum((u_nf[jnp.minimum(idx, scene.n - 1)] - u_nf[:, None, :]) * rhat, -1)
    w_nf_pair = (jnp.sum(2.0 * nearfield.pair_correction(R, scene.field, scene.dep, scene.icep) * rhat, -1)
                 if scene.near_field else jnp.zeros_like(w_nf))
    virial = jnp.where(touching, 0.5 * force * r, 0.0)                         # R.F/2 per slot
    share = jnp.clip(jnp.where(touching & (w_total > 0), w_pair / jnp.where(w_total > 0, w_total, 1.0), 0.0), 0, 1)
    # What a potential evaluated on the saved (projected) configuration would report: the force
    # k (d - R), k = 3 pi eta a / dt (paper eq. 3), of the overlaps the projection left.
    R_after, valid_after = neighbors.pair_displacements(x_new, idx, scene.box)
    r_after = jnp.sqrt(jnp.maximum(jnp.sum(R_after * R_after, -1), 1e-30))
    left = jnp.where(valid_after & (r_after < distance), distance - r_after, 0.0)
    sp_after = -0.5 * jnp.sum(0.5 * (3.0 * jnp.pi / scene.dt) * left * r_after)  # tr sum R F/2 (repulsive < 0)
    record = dict(sp=sp, sp_after_trace=sp_after, virial=jnp.sum(virial), virial_pair=jnp.sum(virial * share),
                  contacts=jnp.sum(touching) / 2, w_total=jnp.sum(jnp.where(touching, w_total, 0.0)) / 2,
                  w_pair=jnp.sum(jnp.where(touching, w_pair, 0.0)) / 2,
                  w_nf=jnp.sum(jnp.where(touching, w_nf, 0.0)) / 2,
                  w_nf_pair=jnp.sum(jnp.where(touching, w_nf_pair, 0.0)) / 2,
                  overlap=2.0 - jnp.min(jnp.where(valid, r, jnp.inf)))
    return new, (record, nbrs.did_buffer_overflow)


def _window(state, scene, n_steps, distance):
    def body(s, _):
        return _contact_record(s, scene, distance)
    return jax.lax.scan(body, state, None, length=n_steps)


_window_jit = jax.jit(_window, static_argnames=("n_steps", "distance"))


def run_case(n, phi, dt, near_field, distance, burn, sample, seed=0, chunk=250):
    scene = Scene.from_phi(n, phi, dt=dt, near_field=near_field, tol=1e-4)
    x0 = packing.pack(scene, seed=seed)
    state = integrate.init_state(scene, x0)
    t0 = time.perf_counter()
    records = []
    total = burn + sample
    done = 0
    while done < total:
        m = min(chunk, total - done)
        new, (rec, overflow) = _window_jit(state, scene, m, float(distance))
        if bool(jnp.any(overflow)):
            raise RuntimeError("neighbour list overflowed: raise the capacity")
        state = dataclasses.replace(new, nbrs=integrate.rebuild(new.nbrs, integrate.wrap(new.positions, scene),
                                                               scene.box))
        if done + m > burn:
            keep = slice(max(0, burn - done), m)
            records.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[keep], rec))
        done += m
    wall = time.perf_counter() - t0
    rec = {k: np.concatenate([r[k] for r in records]) for k in records[0]}
    volume = float(scene.volume)
    sig = rec["sp"] / volume                                                   # Sigma^P per step (T, 3, 3)
    out = dict(n=n, phi=float(scene.phi), dt=dt, near_field=near_field, contact_distance=distance, burn=burn,
               sample=sample, wall_s=round(wall, 1))
    for name, series in (("sigma_p_xx", 0.5 * (sig[:, 0, 0] + sig[:, 1, 1])), ("sigma_p_zz", sig[:, 2, 2]),
                         ("pressure_contact", -np.trace(sig, axis1=1, axis2=2) / 3)):
        est = obs.block_analysis(jnp.asarray(series))
        out[name] = float(est.mean)
        out[name + "_error"] = float(est.error)
    est = obs.block_analysis(jnp.asarray(-rec["sp_after_trace"] / volume / 3.0))
    out["pressure_contact_from_projected_configuration"] = float(est.mean)
    out["pressure_contact_from_projected_configuration_error"] = float(est.error)
    contacts = rec["contacts"]
    out["contacts_per_sphere"] = float(np.mean(contacts) / n)
    out["two_body_share_of_virial"] = float(np.sum(rec["virial_pair"]) / max(np.sum(rec["virial"]), 1e-300))
    nc = max(float(np.sum(contacts)), 1.0)
    out["mean_approach_rate_total"] = float(np.sum(rec["w_total"]) / nc)
    out["mean_approach_rate_two_body"] = float(np.sum(rec["w_pair"]) / nc)
    # of the velocities at the step's start (AB2 mixes in the previous step's; the rates above use the increment)
    out["mean_approach_rate_near_field_all_bodies"] = float(np.sum(rec["w_nf"]) / nc)
    out["mean_approach_rate_near_field_two_body"] = float(np.sum(rec["w_nf_pair"]) / nc)
    out["deepest_overlap_before_projection"] = float(np.max(rec["overlap"]))
    return out


def plot(results, path):
    """Bar chart of the contact pressure and normal stresses of every case, with error bars."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"N={r['n']} dt={r['dt']:g}\n" + ("NF on" if r["near_field"] else "NF off")
              + f", d={r['contact_distance']:g}" for r in results]
    x = np.arange(len(results))
    fig, ax = plt.subplots(figsize=(9, 3.6))
    for k, (name, label) in enumerate((("pressure_contact", "$\\Pi^P = -\\mathrm{tr}\\,\\Sigma^P/3$"),
                                       ("sigma_p_xx", "$\\Sigma^P_{xx}$"), ("sigma_p_zz", "$\\Sigma^P_{zz}$"))):
        ax.bar(x + (k - 1) * 0.27, [r[name] for r in results], 0.27, yerr=[r[name + "_error"] for r in results],
               label=label, capsize=2)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("stress ($\\epsilon E_0^2$)")
    ax.set_title(f"Contact stress at $\\phi$ = {results[0]['phi']:.2f} (NF: near field; d: contact target distance)",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "contact_stress.json"))
    ap.add_argument("--figure", default=os.path.join(HERE, "..", "docs", "figures", "contact_stress.png"))
    ap.add_argument("--plot-only", action="store_true", help="redraw the figure from --out")
    ap.add_argument("--mechanism", action="store_true",
                    help="only the reference case (N = 200, dt = 0.005, near field on), into contact_mechanism.json")
    args = ap.parse_args()
    if args.plot_only:
        with open(args.out) as fh:
            plot(json.load(fh)["results"], args.figure)
        return
    burn, sample, n0 = (100, 200, 100) if args.quick else (400, 1200, 200)
    phi = 0.4
    cases = [dict(dt=dt, near_field=True, distance=2.0, n=n0) for dt in (0.01, 0.005, 0.0025)]
    cases += [dict(dt=0.005, near_field=False, distance=2.0, n=n0),
              dict(dt=0.005, near_field=True, distance=2.005, n=n0),
              dict(dt=0.005, near_field=False, distance=2.005, n=n0)]
    cases += [dict(dt=0.005, near_field=True, distance=2.0, n=n) for n in ((100, 400) if not args.quick else (150,))]
    if args.mechanism:
        cases = cases[1:2]
        args.out = os.path.join(os.path.dirname(args.out), "contact_mechanism.json")
    results = []
    for c in cases:
        steps_scale = 0.005 / c["dt"]        # same simulated time for every dt
        r = run_case(c["n"], phi, c["dt"], c["near_field"], c["distance"], int(burn * steps_scale),
                     int(sample * steps_scale))
        print(json.dumps(r), flush=True)
        results.append(r)
    meta = dict(device=str(jax.devices()[0]), dtype="float64", jax=jax.__version__, dipjax=dipjax.__version__,
                machine=platform.machine(), note="2-core CPU shared with other jobs; times are indicative only",
                command="python benchmarks/contact_stress.py" + (" --quick" if args.quick else ""))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(dict(meta=meta, phi=phi, results=results), fh, indent=1)
    if not args.mechanism:
        plot(results, args.figure)
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
