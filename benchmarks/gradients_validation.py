"""Validation of the two d<Pi>/dchi estimators at the issue's size (N = 200, phi = 0.1, walls,
chi = 0.1 and 0.2), run in resumable pieces so each locked job stays under ~15 minutes.

  fd        ensemble with common random numbers: R packings made at chi = 0.1 are carried
            (box-scaled) to every chi of CHIS and run together (one vmapped batch); Pi is sampled
            every SAMPLE_EVERY steps from step 0, so the burn-in is chosen at analysis. Each call
            adds steps until --budget seconds are spent and saves the batch state (resumable).
  pathwise  dPi_t/dchi at every step t after each start (gradients.pathwise_curve, forward mode:
            the window-W pathwise gradient is the mean of the first W values), the starts being
            the fd replicas' states at that chi (steady, independent replicas); one call adds
            starts until --budget. The Lyapunov time at the point is measured once (gradients.lyapunov).
  report    slopes, errors, agreement (z) against the window, wall times to a 5e-4 error bar;
            writes results/gradients_validation.json and gradients_validation.png.

Run (under the CPU lock): python benchmarks/gradients_validation.py fd --budget 800
                          python benchmarks/gradients_validation.py pathwise --chi 0.1 --budget 800
                          python benchmarks/gradients_validation.py report
Without fd.npz (a new work folder): `fd --chis 0.2 --budget 400` makes the starts at chi = 0.2 alone,
then `pathwise --chi 0.2` and `report`, which recomputes the recorded points' pathwise rows.
"""
import argparse
import json
import math
import operator
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

from dipjax import gradients, integrate, sweep

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import environment

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results", "gradients_validation.json")
N, PHI, TOL, CHI_PACK = 200, 0.1, 1e-3, 0.1
#: chi = 0.1 by central difference over 0.05..0.15; chi = 0.2 over 0.18..0.22 (Lz = 2/chi >= 9: the
#: neighbour-list cutoff 4.5 must fit in half the box, so chi <= 0.222); 0.1 and 0.2 give <Pi> and starts.
CHIS = (0.05, 0.10, 0.15, 0.18, 0.20, 0.22)
#: a second ensemble, the same packings, for chi = 0.1 by a small step (0.08, 0.12): nearby boxes stay
#: correlated longer (common random numbers work better) and relax from a smaller deformation.
SMALL_CHIS = (0.08, 0.12)
POINTS = {0.1: (0.05, 0.15), 0.2: (0.18, 0.22)}
REPLICAS, SAMPLE_EVERY, CHUNK_SAMPLES = 8, 10, 20
if os.environ.get("DIPJAX_VALIDATION_SMOKE"):  # a seconds-long check of the script itself
    REPLICAS, CHUNK_SAMPLES = 2, 2
TARGET_ERROR = 5e-4
box_fn = gradients.BoxOf(N, PHI)


def _work(args):
    os.makedirs(args.work, exist_ok=True)
    return os.path.join(args.work, "fd.npz"), os.path.join(args.work, "pathwise_{:.2f}.npz")


def _batch(chis=CHIS):
    """The batch (replica-major: member r * len(chis) + k at chis[k]); Ewald tuned once per chi."""
    one = gradients._batch(N, [np.asarray(box_fn(c)) for c in chis], True, dict(tol=TOL))
    members = one.members * REPLICAS
    return sweep.BatchScene(sweep.stack_scenes(members), members, np.tile(one.errors, REPLICAS), one.layout)


def _init_batch(batch, positions, capacity=None):
    """sweep.init_batch (one list layout and cell capacity for every member) -> (state, capacity)."""
    state, _, capacity = sweep.init_batch(batch, positions, capacity=capacity)
    return state, capacity


def _state(batch, positions, velocity, step, capacity):
    state, capacity = _init_batch(batch, positions, capacity)
    return integrate.State(state.positions, jnp.asarray(velocity), state.nbrs, jnp.asarray(step, jnp.int32),
                           state.key), capacity


def _chunk_fn():
    def run(state, scene):
        def sample(carry, _):
            s, flags = carry
            s, f = integrate.rollout(s, scene, SAMPLE_EVERY)
            pi = gradients.pressure_of(s.positions, s.velocity, s.nbrs.idx, scene)
            return (s, gradients._merge(flags, f)), pi

        return jax.lax.scan(sample, (state, integrate.no_flags()), None, length=CHUNK_SAMPLES)

    return jax.jit(jax.vmap(run))


def _fd_file(args, chis):
    """The fd ensemble's file: fd.npz for CHIS, fd_small.npz for SMALL_CHIS, fd_<chis>.npz otherwise."""
    path, _ = _work(args)
    if tuple(chis) == CHIS:
        return path
    return path.replace("fd.npz", "fd_small.npz" if tuple(chis) == SMALL_CHIS else
                        "fd_" + "_".join(f"{c:.2f}" for c in chis) + ".npz")


def fd(args):
    chis = SMALL_CHIS if args.small else (tuple(args.chis) if args.chis else CHIS)
    path = _fd_file(args, chis)
    t0 = time.perf_counter()
    batch = _batch(chis)
    if os.path.exists(path):
        saved = dict(np.load(path))
        x, v, step, capacity = saved["positions"], saved["velocity"], saved["step"], int(saved["capacity"])
        pis, walls_s = list(saved["pi"].T), float(saved["wall_seconds"])
        flags_log = saved["flags"].tolist()
    else:
        box0 = np.asarray(box_fn(CHI_PACK))
        xs = gradients._packings(N, box0, True, REPLICAS, 0)
        x = np.stack([np.asarray(gradients.rescale(jnp.asarray(p), jnp.asarray(box0), jnp.asarray(box_fn(c)), True))
                      for p in xs for c in chis])
        v, step, capacity, pis, walls_s, flags_log = np.zeros_like(x), np.zeros(len(x), np.int32), None, [], 0.0, []
    state, capacity = _state(batch, x, v, step, capacity)
    chunk = _chunk_fn()
    setup, chunks, last = time.perf_counter() - t0, 0, 0.0
    while chunks == 0 or time.perf_counter() - t0 + last < args.budget:  # stop before the budget, not after
        chunks += 1
        t = time.perf_counter()
        (new, flags), pi = chunk(state, batch.scene)
        jax.block_until_ready(pi)
        f = jax.tree_util.tree_map(np.asarray, flags)
        if np.any(f.overflow):  # redo the chunk with a larger neighbour list
            state, capacity = _state(batch, np.asarray(state.positions), np.asarray(state.velocity),
                                     np.asarray(state.step), math.ceil(capacity * 1.5) + 1)
            continue
        gradients._check_flags(flags)
        last = time.perf_counter() - t
        walls_s += last
        flags_log.append([int(np.max(f.max_sweeps)), int(np.any(f.contact_capped))])
        pis.extend(np.asarray(pi).T)  # (samples, members)
        state = new
        np.savez(path, positions=np.asarray(state.positions), velocity=np.asarray(state.velocity),
                 step=np.asarray(state.step), capacity=capacity, pi=np.asarray(pis).T, wall_seconds=walls_s,
                 flags=np.asarray(flags_log), load=np.asarray(os.getloadavg()))
        print(f"fd: {len(pis) * SAMPLE_EVERY} steps per member, {walls_s:.0f} s of stepping "
              f"({len(chis) * REPLICAS * len(pis) * SAMPLE_EVERY / walls_s:.0f} member-steps/s), "
              f"load {os.getloadavg()[0]:.1f}", flush=True)
    print(f"fd: setup {setup:.0f} s", flush=True)


def _starts(chi, args):
    """Start states at chi: each replica's latest state there (fresh neighbour lists), from the fd
    ensemble over CHIS if it is at hand, else from an ensemble at chi alone (`fd --chis chi`: the
    same packings carried to chi, the same burn-in)."""
    chis = CHIS if os.path.exists(_fd_file(args, CHIS)) else (chi,)
    saved = np.load(_fd_file(args, chis))
    k = chis.index(chi)
    members = [r * len(chis) + k for r in range(REPLICAS)]
    scene = _batch(chis).members[k]  # the fd run's Ewald parameters at chi
    same = sweep.BatchScene(sweep.stack_scenes([scene] * REPLICAS), (scene,) * REPLICAS, np.zeros(REPLICAS),
                            np.asarray(scene.box))
    stacked, _ = _init_batch(same, saved["positions"][members], int(saved["capacity"]))
    return scene, stacked, int(saved["step"][members[0]])


def pathwise(args):
    chi = float(args.chi)
    _, pattern = _work(args)
    path = pattern.format(chi).replace(".npz", f"{args.tag}.npz")
    t0 = time.perf_counter()
    scene, starts, start_step = _starts(chi, args)
    starts_from = ("fd ensemble over CHIS" if os.path.exists(_fd_file(args, CHIS))
                   else f"an ensemble at chi = {chi} alone, {start_step} steps from the packings")
    saved = dict(np.load(path)) if os.path.exists(path) else {}
    if "lyapunov_exponent" not in saved:
        t = time.perf_counter()
        lyap = gradients.lyapunov(scene, jax.tree_util.tree_map(lambda a: a[0], starts), args.lyapunov_steps,
                                  renormalize_every=20)
        saved.update(lyapunov_exponent=lyap.exponent, lyapunov_error=lyap.error, lyapunov_seconds=time.perf_counter() - t,
                     lyapunov_steps=args.lyapunov_steps)
        np.savez(path, **saved)
        print(f"pathwise chi={chi}: lambda = {lyap.exponent:.4g} +- {lyap.error:.2g} (T_L = {lyap.lyapunov_time:.3g}; "
              f"{saved['lyapunov_seconds']:.0f} s)", flush=True)
    t0 = time.perf_counter()  # the budget is for the gradient curves
    done = int(saved["dpi"].shape[0]) if "dpi" in saved else 0
    curve = jax.jit(lambda s: gradients.pathwise_curve(scene, s, box_fn, chi, args.window))
    calls, sec = 0, 0.0
    while done < REPLICAS and (calls == 0 or time.perf_counter() - t0 + sec < args.budget):
        calls += 1
        idx = list(range(done, min(REPLICAS, done + args.per_call)))
        t = time.perf_counter()
        dpi, pi, flags = curve(jax.tree_util.tree_map(operator.itemgetter(np.asarray(idx)), starts))
        jax.block_until_ready(dpi)
        gradients._check_flags(flags)
        sec = time.perf_counter() - t
        for key, val in (("dpi", np.asarray(dpi)), ("pi", np.asarray(pi))):
            saved[key] = np.concatenate([saved[key], val]) if key in saved else val
        saved["seconds"] = np.append(saved.get("seconds", np.zeros(0)), [sec] * len(idx))
        saved["start_step"] = start_step
        saved["starts_from"] = starts_from
        done = saved["dpi"].shape[0]
        np.savez(path, **saved)
        print(f"pathwise chi={chi}: {done} starts x {args.window} steps ({sec:.0f} s for {len(idx)}), "
              f"load {os.getloadavg()[0]:.1f}", flush=True)


def _mean_error(a):
    a = np.asarray(a, float)
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(len(a)))


def _fd_slope(saved, chis, a, b, burn_in):
    """Central-difference slope over (a, b) per replica, mean and error, with its cost and the
    check of the burn-in (the slope against the discarded steps)."""
    pi = saved["pi"]  # (members, samples), member = replica * len(chis) + chi index
    steps_done = pi.shape[1] * SAMPLE_EVERY
    burn = min(burn_in, steps_done // 2)
    ia, ib = chis.index(a), chis.index(b)

    def slopes(skip):
        m = pi[:, skip // SAMPLE_EVERY:].mean(axis=1).reshape(REPLICAS, len(chis))
        return (m[:, ib] - m[:, ia]) / (b - a)

    value, error = _mean_error(slopes(burn))
    rate = pi.size * SAMPLE_EVERY / float(saved["wall_seconds"])  # member-steps/s of that ensemble
    avg = steps_done - burn
    # this estimate's own cost: two chi members per replica, burn-in included
    return dict(value=value, error=error, chi_pair=[a, b], slopes=slopes(burn).tolist(), steps_per_member=steps_done,
                burn_in=burn, averaged_steps=avg, member_steps_per_second=rate,
                wall_seconds=2 * REPLICAS * steps_done / rate,
                wall_seconds_to_target=2 * REPLICAS * (burn + avg * (error / TARGET_ERROR) ** 2) / rate,
                target_error=TARGET_ERROR,
                burn_in_check=[dict(zip(("burn_in", "value", "error"), (k, *_mean_error(slopes(k)))))
                               for k in range(0, steps_done - 199, 250)])


def _report_pathwise_only(args):
    """Without the fd ensemble's file: the recorded points' pathwise rows are (re)computed from the
    pathwise files at hand, against each point's recorded fd slope."""
    _, pattern = _work(args)
    with open(OUT) as f:
        out = json.load(f)
    for point in out["points"]:
        for key, tag in (("pathwise", ""), ("pathwise_long", "_long")):
            ppath = pattern.format(point["chi"]).replace(".npz", f"{tag}.npz")
            if os.path.exists(ppath):
                pw = np.load(ppath)
                if "dpi" in pw and pw["dpi"].shape[0] >= 2:
                    point[key] = _pathwise_rows(pw, point["fd"]["value"], point["fd"]["error"], args)
                    point[key]["starts_from"] = str(pw["starts_from"]) if "starts_from" in pw else "fd ensemble"
    with open(OUT, "w") as f:
        json.dump(out, f, indent=1)
    _plot(out)
    print(json.dumps(out["points"], indent=1)[:4000])


def report(args):
    fd_path, pattern = _work(args)
    if not os.path.exists(fd_path):
        return _report_pathwise_only(args)
    saved = np.load(fd_path)
    small_path = fd_path.replace("fd.npz", "fd_small.npz")
    small = np.load(small_path) if os.path.exists(small_path) else None
    pi = saved["pi"]
    steps_done = pi.shape[1] * SAMPLE_EVERY
    burn = min(args.burn_in, steps_done // 2)
    means = pi[:, burn // SAMPLE_EVERY:].mean(axis=1).reshape(REPLICAS, len(CHIS))
    trace = pi.reshape(REPLICAS, len(CHIS), -1).mean(axis=0)  # ensemble-mean Pi(t) per chi: the relaxation
    blocks = trace.reshape(len(CHIS), -1, 10).mean(axis=-1)  # 100-step blocks
    out = dict(environment=environment.describe("float64"), shared_machine=True, n=N, phi=PHI, tol=TOL, dt=0.005,
               chis=list(CHIS), packed_at_chi=CHI_PACK, replicas=REPLICAS, sample_every=SAMPLE_EVERY,
               steps_per_member=steps_done, burn_in=burn, averaged_steps=steps_done - burn,
               fd_wall_seconds=float(saved["wall_seconds"]),
               max_contact_sweeps=int(saved["flags"][:, 0].max()), contact_capped=bool(saved["flags"][:, 1].any()),
               pressure=[dict(chi=c, value=_mean_error(means[:, k])[0], error=_mean_error(means[:, k])[1])
                         for k, c in enumerate(CHIS)],
               relaxation=dict(block_steps=10 * SAMPLE_EVERY, chis=list(CHIS), mean_pi=blocks.tolist()), points=[])
    for chi, (a, b) in POINTS.items():
        point = dict(chi=chi, fd=_fd_slope(saved, CHIS, a, b, args.burn_in))
        if chi == 0.1 and small is not None:  # the small step is the estimate; the wide one is kept
            point["fd_wide"], point["fd"] = point["fd"], _fd_slope(small, SMALL_CHIS, *SMALL_CHIS, args.burn_in)
        for key, tag in (("pathwise", ""), ("pathwise_long", "_long")):
            ppath = pattern.format(chi).replace(".npz", f"{tag}.npz")
            if os.path.exists(ppath):
                pw = np.load(ppath)
                if "dpi" in pw and pw["dpi"].shape[0] >= 2:
                    point[key] = _pathwise_rows(pw, point["fd"]["value"], point["fd"]["error"], args)
        out["points"].append(point)
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    kept = {}
    if os.path.exists(OUT):
        with open(OUT) as f:
            kept = {k: v for k, v in json.load(f).items() if k.startswith("confinement")}
    with open(OUT, "w") as f:
        json.dump({**out, **kept}, f, indent=1)
    _plot(out)
    print(json.dumps(out["points"], indent=1)[:4000])


def _pathwise_rows(pw, fd_value, fd_error, args):
    dpi = pw["dpi"]
    lam = float(pw["lyapunov_exponent"])
    t_l = 1.0 / lam if lam > 0 else math.inf
    steps = dpi.shape[1]
    g = np.cumsum(dpi, axis=1) / np.arange(1, steps + 1)  # window-mean gradients (starts, windows)
    sec_per_step = float(np.mean(pw["seconds"])) / steps  # one start, one tangent step (forward mode)
    rows = []
    for w in sorted({int(x) for x in np.geomspace(20, steps, 12).astype(int)}):
        v, e = _mean_error(g[:, w - 1])
        rows.append(dict(window=w, window_lyapunov_times=w * 0.005 / t_l, value=v, error=e,
                         z=(v - fd_value) / math.hypot(e, fd_error), bias=v - fd_value,
                         bias_error=math.hypot(e, fd_error),
                         wall_seconds_per_start=sec_per_step * w,
                         wall_seconds_to_target=sec_per_step * w * g.shape[0] * (e / TARGET_ERROR) ** 2))
    blocks = np.array_split(np.arange(steps), 10)
    return dict(lyapunov_exponent=lam, lyapunov_error=float(pw["lyapunov_error"]), lyapunov_time=t_l,
                lyapunov_steps=int(pw["lyapunov_steps"]), starts=int(dpi.shape[0]), max_window=steps,
                start_step=int(pw["start_step"]), wall_seconds=float(np.sum(pw["seconds"])), windows=rows,
                affine=dict(zip(("value", "error"), _mean_error(dpi[:, 0]))),  # t = 0: the box deformation alone
                instantaneous=[dict(t_from=float(b[0] * 0.005), t_to=float((b[-1] + 1) * 0.005),
                                    value=_mean_error(dpi[:, b].mean(axis=1))[0],
                                    error=_mean_error(dpi[:, b].mean(axis=1))[1]) for b in blocks])


def _save_section(name, section):
    results = {}
    if os.path.exists(OUT):
        with open(OUT) as f:
            results = json.load(f)
    results[name] = section
    with open(OUT, "w") as f:
        json.dump(results, f, indent=1)


def _zero_of_fit(chis, means, errors):
    """Zero of the weighted straight line through <Pi>(chi), with its standard error (delta method)."""
    (slope, icpt), cov = np.polyfit(chis, means, 1, w=1 / np.asarray(errors), cov="unscaled")
    root = -icpt / slope
    jac = np.array([icpt / slope**2, -1 / slope])
    return float(root), float(np.sqrt(jac @ cov @ jac)), float(slope)


def _confinement_section(args):
    return "confinement" if args.observable == "pressure" else f"confinement_{args.observable}"


def confinement(args):
    """<Pi>(chi) on the admissible chi grid (Lx = Ly >= 9 and Lz >= 9 for the batched neighbour list)
    at each phi; where the ends differ in sign beyond 2 standard errors, the zero of the fitted
    line against gradients.solve_confinement's chi* (optax, pathwise slopes)."""
    from dipjax.scene import SPHERE_VOLUME
    n, rows = args.n, []
    if args.solve_only:   # the recorded grid of this observable, solve_confinement only
        with open(OUT) as f:
            rows = [r for r in json.load(f)[_confinement_section(args)]["rows"] if r["phi"] in args.phis]
    for phi in ([] if args.solve_only else args.phis):
        chi_min = 2 * 9.0**2 / (n * SPHERE_VOLUME / phi)  # Lx = Ly = sqrt(V chi / 2) >= 9
        lo = max(0.05, math.ceil(chi_min * 100 + 0.5) / 100)
        grid = np.round(np.linspace(lo, 0.22, args.grid), 3)
        t = time.perf_counter()
        m, e, per = gradients.mean_pressure(n, phi, grid, observable=args.observable, replicas=args.replicas,
                                            steps=args.steps, burn_in=args.steps // 3, tol=TOL)
        row = dict(phi=phi, chis=grid.tolist(), pressure=m.tolist(), error=e.tolist(), per_replica=per.tolist(),
                   wall_seconds=time.perf_counter() - t)
        row["sign_change"] = bool(m[0] * m[-1] < 0 and min(abs(m[0]) / e[0], abs(m[-1]) / e[-1]) > 2)
        if row["sign_change"]:
            row["fit_zero"], row["fit_zero_error"], row["fit_slope"] = _zero_of_fit(grid, m, e)
        print(f"confinement phi={phi}: <{args.observable}> = {np.round(m, 6)} +- {np.round(e, 6)}; sign change: {row['sign_change']}",
              flush=True)
        rows.append(row)
        _save_section(_confinement_section(args), dict(n=n, tol=TOL, replicas=args.replicas, steps=args.steps,
                                                        observable=args.observable,
                                          environment=environment.describe("float64"), rows=rows))
    for row in rows:
        if not (row["sign_change"] and (args.solve or args.solve_only)):
            continue
        t = time.perf_counter()
        lo, hi = row["chis"][0], row["chis"][-1]
        try:
            sol = gradients.solve_confinement(n, row["phi"], chi0=0.5 * (lo + hi), bracket=(lo, hi), replicas=4,
                                              observable=args.observable,
                                              bracket_steps=args.steps, burn_in=args.steps // 3, max_iter=args.max_iter,
                                              steps=400, starts=2, window=100, lyapunov_steps=1000, tol=TOL)
            row["solve_confinement"] = dict(chi=sol.chi, error=sol.error, converged=sol.converged,
                                            iterations=len(sol.history), history=sol.history,
                                            wall_seconds=time.perf_counter() - t,
                                            z_against_fit=(sol.chi - row["fit_zero"]) / math.hypot(
                                                sol.error, row["fit_zero_error"]))
        except ValueError as exc:  # one line from the solver: recorded, not hidden
            row["solve_confinement"] = dict(error_message=str(exc), wall_seconds=time.perf_counter() - t)
        print("solve_confinement:", row["solve_confinement"], flush=True)
        _save_section(_confinement_section(args), dict(n=n, tol=TOL, replicas=args.replicas, steps=args.steps,
                                                        observable=args.observable,
                                          environment=environment.describe("float64"), rows=rows))


def _plot(out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    rel = out["relaxation"]
    t = (np.arange(len(rel["mean_pi"][0])) + 0.5) * rel["block_steps"] * out["dt"]
    for c, trace in zip(rel["chis"], rel["mean_pi"]):
        axes[3].plot(t, trace, label=f"chi={c}")
    axes[3].set_xlabel("time from the packing (eta / eps E0^2)")
    axes[3].set_ylabel("replica-mean Pi")
    axes[3].legend(fontsize=7)
    p = out["pressure"]
    axes[0].errorbar([x["chi"] for x in p], [x["value"] for x in p], [x["error"] for x in p], fmt="o")
    axes[0].set_xlabel("chi")
    axes[0].set_ylabel("<Pi> (eps E0^2)")
    axes[0].set_title(f"N={out['n']}, phi={out['phi']}, {out['replicas']} replicas, steps {out['burn_in']}-"
                      f"{out['steps_per_member']}", fontsize=8)
    for k, pt in enumerate(out["points"]):
        c = f"C{k}"
        axes[1].axhspan(pt["fd"]["value"] - 2 * pt["fd"]["error"], pt["fd"]["value"] + 2 * pt["fd"]["error"],
                        color=c, alpha=0.15, label=f"fd chi={pt['chi']} (2 s.e.)")
        if "pathwise" in pt:
            w = pt["pathwise"]["windows"]
            axes[1].errorbar([x["window_lyapunov_times"] for x in w], [x["value"] for x in w],
                             [2 * x["error"] for x in w], fmt="o-", color=c, label=f"pathwise chi={pt['chi']}")
            ins = pt["pathwise"]["instantaneous"]
            axes[2].errorbar([0.5 * (x["t_from"] + x["t_to"]) for x in ins], [x["value"] for x in ins],
                             [x["error"] for x in ins], fmt="o-", color=c, label=f"chi={pt['chi']}")
            axes[2].axhline(pt["fd"]["value"], color=c, ls=":")
    axes[1].set_xscale("log")
    axes[1].set_xlabel("window (Lyapunov times)")
    axes[1].set_ylabel("d<Pi>/dchi")
    axes[1].legend(fontsize=7)
    axes[2].set_xlabel("time after the start (eta / eps E0^2)")
    axes[2].set_ylabel("<dPi_t/dchi> over starts (dotted: fd)")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "results", "gradients_validation.png"), dpi=110)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=("fd", "pathwise", "report", "confinement"))
    ap.add_argument("--budget", type=float, default=800.0, help="seconds of stepping in this call")
    ap.add_argument("--chi", type=float, default=0.1)
    ap.add_argument("--small", action="store_true", help="fd: the small-step ensemble SMALL_CHIS")
    ap.add_argument("--chis", type=float, nargs="+", default=None,
                    help="fd: an ensemble at these chi only (e.g. the starts of a pathwise point)")
    ap.add_argument("--tag", default="", help="pathwise: a second curve file (e.g. _long windows)")
    ap.add_argument("--window", type=int, default=2000, help="pathwise curve length (steps)")
    ap.add_argument("--per-call", type=int, default=2, help="pathwise starts per compiled call")
    ap.add_argument("--lyapunov-steps", type=int, default=1000)
    ap.add_argument("--burn-in", type=int, default=1000, help="fd steps discarded (report)")
    ap.add_argument("--work", default="/tmp/dipjax_gradients_validation")
    ap.add_argument("--n", type=int, default=100, help="confinement: spheres")
    ap.add_argument("--phis", type=float, nargs="+", default=[0.1, 0.25, 0.3], help="confinement: volume fractions")
    ap.add_argument("--grid", type=int, default=4, help="confinement: chi values")
    ap.add_argument("--replicas", type=int, default=3, help="confinement: replicas")
    ap.add_argument("--steps", type=int, default=1200, help="confinement: averaged steps (burn-in a third)")
    ap.add_argument("--observable", default="pressure", help="confinement: the pressure (gradients.PRESSURES)")
    ap.add_argument("--solve-only", action="store_true", help="confinement: solve on the recorded grid rows")
    ap.add_argument("--solve", action="store_true", help="confinement: run solve_confinement where Pi changes sign")
    ap.add_argument("--max-iter", type=int, default=10)
    args = ap.parse_args()
    globals()[args.what](args)


if __name__ == "__main__":
    main()
