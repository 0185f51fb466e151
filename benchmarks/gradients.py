"""Gradients benchmark: forward speed of the differentiable step, Lyapunov exponent against phi,
cost and memory of one pathwise gradient against the forward window, and the two d<Pi>/dchi
estimators side by side (bias of the pathwise one against the window).

Writes benchmarks/results/gradients.json (each section replaces its own entry) and gradients.png.
Run: python benchmarks/gradients.py [speed] [lyapunov] [cost] [estimators] [--quick]
Sizes are small (a shared 2-core CPU); the JSON records them.
"""
import argparse
import json
import math
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

from dipjax import Scene, gradients, integrate, packing

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results", "gradients.json")


def _meta():
    return dict(device=str(jax.devices()[0]), platform=platform.processor() or platform.machine(), dtype="float64",
                jax=jax.__version__, machine="shared 2-core CPU, loaded by other jobs: timings are noisy",
                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))


def _best(fn, arg, repeat=3):
    jax.block_until_ready(fn(arg))
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn(arg))
        ts.append(time.perf_counter() - t)
    return min(ts)


def speed(quick):
    """N=200, phi=0.3 steps/s: the reverse-differentiable projection (custom VJP) against the bare
    while_loop (autodiff="forward", the algorithm as it was), with and without jax.checkpoint."""
    scene = Scene.from_phi(200, 0.3, tol=1e-4)
    state = integrate.init_state(scene, packing.pack(scene, seed=0))
    steps = 50
    state, _ = jax.jit(lambda s: integrate.rollout(s, scene, 200))(state)  # leave the packing
    rows = []
    for mode, ckpt in (("forward", False), ("reverse", True), ("reverse", False), ("forward", False)):
        run = jax.jit(lambda s, m=mode, c=ckpt: integrate.rollout(s, scene, steps, autodiff=m, checkpoint=c)[0])
        t = _best(run, state, 2 if quick else 4)
        rows.append(dict(autodiff=mode, checkpoint=ckpt, steps_per_s=steps / t))
        print(f"speed: autodiff={mode} checkpoint={ckpt}: {steps / t:.1f} steps/s", flush=True)
    return dict(n=200, phi=0.3, tol=1e-4, steps=steps, rows=rows,
                note="'forward' is the bare while_loop, i.e. the projection before it became reverse-differentiable; "
                     "the first and last rows bracket the machine's drift")


def lyapunov(quick):
    n = 100  # the smallest N whose box at phi = 0.5 admits the near field and Ewald cutoffs
    burn, steps = (400, 600) if quick else (1000, 2000)
    rows = []
    for phi in (0.1, 0.3, 0.5):
        scene = Scene.from_phi(n, phi, tol=1e-3)
        t = time.perf_counter()
        state = integrate.init_state(scene, packing.pack(scene, seed=0))
        state, _ = jax.jit(lambda s: integrate.rollout(s, scene, burn))(state)
        est = gradients.lyapunov(scene, state, steps, renormalize_every=20)
        rows.append(dict(phi=phi, exponent=est.exponent, error=est.error, lyapunov_time=est.lyapunov_time,
                         lyapunov_time_steps=est.lyapunov_time / float(scene.dt), blocks=len(est.rates),
                         max_sweeps=int(est.flags.max_sweeps), contact_capped=bool(est.flags.contact_capped),
                         wall_seconds=time.perf_counter() - t))
        print(f"lyapunov: phi={phi}: {est.exponent:.4g} +- {est.error:.2g} (T_L = {est.lyapunov_time:.3g})", flush=True)
    return dict(n=n, tol=1e-3, dt=0.005, burn_in=burn, steps=steps, renormalize_every=20, rows=rows)


def cost(quick):
    """One pathwise gradient (value_and_grad of the window mean of Pi w.r.t. chi) against the
    forward window, and the compiled temporary memory against the window for each remat mode."""
    n, phi, chi = 60, 0.1, 0.1
    box_fn = lambda c: gradients.box_of(n, phi, c)  # noqa: E731
    box = np.asarray(box_fn(chi))
    scene = Scene.create(n, box, walls=True, tol=1e-3)
    state = integrate.init_state(scene, packing.random_packing(n, box, walls=True, seed=0))
    state, _ = jax.jit(lambda s: integrate.rollout(s, scene, 300))(state)
    windows = (25, 100) if quick else (25, 50, 100, 200, 400)
    rows = []
    for w in windows:
        for remat in ("nested", "step", "none"):
            def objective(c, remat=remat, w=w):
                b = box_fn(c)
                sc = scene.replace(box=b)
                x = gradients.rescale(state.positions, scene.box, b, True)
                s = integrate.State(x, jnp.zeros_like(x), state.nbrs, jnp.zeros_like(state.step), state.key)
                return gradients.window_pressure(s, sc, w, remat=remat)[0]
            fwd = jax.jit(objective)
            grad = jax.jit(jax.value_and_grad(objective))
            mem = grad.lower(chi).compile().memory_analysis()
            row = dict(window=w, remat=remat, grad_temp_bytes=int(mem.temp_size_in_bytes))
            if remat == "nested" or w <= 100:
                t_f, t_g = _best(fwd, chi, 2), _best(grad, chi, 2)
                row.update(forward_s=t_f, gradient_s=t_g, ratio=t_g / t_f)
            rows.append(row)
            print("cost:", row, flush=True)
    state_bytes = sum(int(np.asarray(a).nbytes) for a in jax.tree_util.tree_leaves(state))
    return dict(n=n, phi=phi, chi=chi, tol=1e-3, state_bytes=state_bytes, rows=rows,
                note="grad_temp_bytes: XLA's compiled temporary allocation of value_and_grad; ratio: gradient "
                     "time / forward-window time")


def estimators(quick, chis=(0.1, 0.2)):
    """fd and pathwise d<Pi>/dchi at the same point. The pathwise gradients for every window come
    from one forward-mode pass per start (gradients.pathwise_curve); windows are reported in
    Lyapunov times (measured at the point), with the bias against fd as z = difference / combined
    standard error."""
    n, phi = 60, 0.1
    reps, burn, steps = (3, 200, 300) if quick else (4, 500, 1000)
    out = dict(n=n, phi=phi, tol=1e-3, dt=0.005, replicas=reps, burn_in=burn, fd_steps=steps, points=[])
    for chi in chis:
        fd = gradients.pressure_derivative(n, phi, chi, method="fd", replicas=reps, steps=steps, burn_in=burn,
                                           tol=1e-3)
        print(f"fd chi={chi}: {fd.value:.3g} +- {fd.error:.2g} ({fd.details['wall_seconds']:.0f} s)", flush=True)
        point = dict(chi=chi, fd=dict(value=fd.value, error=fd.error, pressure=fd.pressure,
                                      pressure_error=fd.pressure_error, details=fd.details))
        t = time.perf_counter()
        starts_per = 2
        scene, starts = gradients.steady_starts(n, phi, chi, replicas=reps, starts=starts_per, burn_in=burn,
                                                spacing=250, tol=1e-3)
        lyap = gradients.lyapunov(scene, jax.tree_util.tree_map(lambda a: a[0], starts), 300 if quick else 800,
                                  renormalize_every=20)
        t_l = lyap.lyapunov_time if lyap.exponent > 0 else math.inf
        w_max = int(min(1.5 * t_l / float(scene.dt), 400 if quick else 1500))
        box_fn = lambda c: gradients.box_of(n, phi, c)  # noqa: E731
        dpi, _, flags = gradients.pathwise_curve(scene, starts, box_fn, chi, w_max)
        wall = time.perf_counter() - t
        g = np.cumsum(np.asarray(dpi), axis=1) / np.arange(1, w_max + 1)
        per_rep = g.reshape(reps, starts_per, -1).mean(1)
        rows = []
        for frac in (0.05, 0.1, 0.25, 0.5, 1.0, 1.5):
            w = int(round(frac * t_l / float(scene.dt)))
            if not 1 <= w <= w_max:
                continue
            v, e = float(per_rep[:, w - 1].mean()), float(per_rep[:, w - 1].std(ddof=1) / math.sqrt(reps))
            rows.append(dict(window=w, window_lyapunov_times=frac, value=v, error=e,
                             variance_over_starts=float(g[:, w - 1].var(ddof=1)),
                             z=(v - fd.value) / math.hypot(e, fd.error)))
            print(f"pathwise chi={chi} window={w} ({frac} T_L): {v:.3g} +- {e:.2g}; z vs fd = {rows[-1]['z']:.2f}",
                  flush=True)
        point["pathwise"] = dict(lyapunov_exponent=lyap.exponent, lyapunov_error=lyap.error, lyapunov_time=t_l,
                                 starts=reps * starts_per, max_window=w_max, ok=bool(np.all(np.asarray(flags.ok))),
                                 wall_seconds=wall, windows=rows)
        out["points"].append(point)
        yield out


def _plot(results):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    if "lyapunov" in results:
        r = results["lyapunov"]["rows"]
        axes[0].errorbar([x["phi"] for x in r], [x["exponent"] for x in r], [x["error"] for x in r], fmt="o-")
        axes[0].set_xlabel("phi")
        axes[0].set_ylabel("largest Lyapunov exponent (eps E0^2 / eta)")
    if "cost" in results:
        for remat, mk in (("nested", "o-"), ("step", "s--"), ("none", "^:")):
            r = [x for x in results["cost"]["rows"] if x["remat"] == remat]
            axes[1].loglog([x["window"] for x in r], [x["grad_temp_bytes"] for x in r], mk, label=remat)
        axes[1].set_xlabel("window (steps)")
        axes[1].set_ylabel("gradient temp memory (bytes)")
        axes[1].legend()
    if "estimators" in results:
        for p in results["estimators"]["points"]:
            pw = p["pathwise"]["windows"]
            axes[2].errorbar([x["window_lyapunov_times"] for x in pw], [x["value"] for x in pw],
                             [x["error"] for x in pw], fmt="o-", label=f"pathwise chi={p['chi']}")
            axes[2].axhspan(p["fd"]["value"] - p["fd"]["error"], p["fd"]["value"] + p["fd"]["error"], alpha=0.2)
        axes[2].set_xlabel("window (Lyapunov times)")
        axes[2].set_ylabel("d<Pi>/dchi (band: fd)")
        axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "results", "gradients.png"), dpi=110)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sections", nargs="*", default=["speed", "lyapunov", "cost", "estimators"])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    results = {}
    if os.path.exists(OUT):
        with open(OUT) as f:
            results = json.load(f)
    for name in args.sections:
        run = globals()[name](args.quick)
        for section in (run if name == "estimators" else [run]):  # estimators: saved after each point
            section["meta"] = _meta()
            section["quick"] = args.quick
            results[name] = section
            os.makedirs(os.path.dirname(OUT), exist_ok=True)
            with open(OUT, "w") as f:
                json.dump(results, f, indent=1)
    _plot(results)


if __name__ == "__main__":
    main()
