"""Writes notebooks/03_gradients.ipynb (run: python notebooks/src/make_gradients.py)."""
import pathlib

import nbformat as nbf
cells = []
md = lambda s: cells.append(nbf.v4.new_markdown_cell(s))
code = lambda s: cells.append(nbf.v4.new_code_cell(s))
md("""# Gradients of the particle pressure

How the particle pressure Pi = -tr(Sigma^ICEP + Sigma^H)/3 responds to confinement chi = 2a/Lz at
fixed N and phi (Lz = 2/chi, Lx = Ly = sqrt(V/Lz)), with two estimators of d<Pi>/dchi from
`dipjax.gradients`:

* **ensemble finite differences** with common random numbers (`method="fd"`): unbiased, error from replicas;
* **windowed pathwise gradients** (`method="pathwise"`): autodiff through windows of about one Lyapunov time
  from many steady-state starts.

The dynamics is chaotic: a gradient through a long window grows like exp(lambda t) and estimates nothing.
The last figure shows that explosion. Units: Pi in eps E0^2, times in eta/(eps E0^2).
The sizes are small so the notebook runs quickly (CI: `DIPJAX_NOTEBOOK_N=60`, `DIPJAX_NOTEBOOK_STEPS=300`);
at such sizes the error bars are wide. The issue's sizes are N = 200 and 3000 steps.""")
code("""import os
import numpy as np
import matplotlib.pyplot as plt
import jax
jax.config.update("jax_enable_x64", True)
from dipjax import gradients

N = int(os.environ.get("DIPJAX_NOTEBOOK_N", 200))
STEPS = int(os.environ.get("DIPJAX_NOTEBOOK_STEPS", 3000))
PHI, CHI, DELTA = 0.1, 0.15, 0.05
REPLICAS = 3 if N < 100 else 8
SCENE = dict(tol=1e-3)""")
md("""## Ensemble finite differences

Replicas packed at chi = 0.15 are carried (box-scaled) to chi -+ 0.05, burn in, and average Pi.
The same call returns <Pi> at the three confinements.""")
code("""fd = gradients.pressure_derivative(N, PHI, CHI, method="fd", delta=DELTA, replicas=REPLICAS, steps=STEPS,
                                   burn_in=STEPS // 3, **SCENE)
chis = np.array([CHI - DELTA, CHI, CHI + DELTA])
pis = np.array(fd.details["pressures"])            # (replicas, 3)
pi_mean, pi_err = pis.mean(0), pis.std(0, ddof=1) / np.sqrt(len(pis))
print(f"d<Pi>/dchi (fd) = {fd.value:.3g} +- {fd.error:.2g}   ({fd.details['wall_seconds']:.0f} s)")""")
md("""## Lyapunov time and pathwise gradients

Steady-state starts (states along burned-in trajectories), the largest Lyapunov exponent from a
tangent propagated with `jax.jvp`, then dPi_t/dchi at every step after each start in one
forward-mode pass (`pathwise_curve`): the window-W pathwise gradient is the mean of its first W values.""")
code("""starts_per_replica = 4
scene, starts = gradients.steady_starts(N, PHI, CHI, replicas=REPLICAS, starts=starts_per_replica,
                                        burn_in=STEPS // 3, spacing=max(1, STEPS // 10), **SCENE)
lyap = gradients.lyapunov(scene, jax.tree_util.tree_map(lambda a: a[0], starts), STEPS, renormalize_every=20)
print(f"lambda = {lyap.exponent:.3g} +- {lyap.error:.2g}  ->  Lyapunov time {lyap.lyapunov_time:.3g}")
box_fn = lambda c: gradients.box_of(N, PHI, c)
dpi, pi, flags = gradients.pathwise_curve(scene, starts, box_fn, CHI, STEPS)
assert bool(np.all(np.asarray(flags.ok)))
windows = np.arange(1, STEPS + 1)
g = np.cumsum(np.asarray(dpi), axis=1) / windows        # (starts, windows): window-mean gradients
per_replica = g.reshape(REPLICAS, starts_per_replica, -1).mean(1)
t_window = windows * float(scene.dt)
w_star = int(min(STEPS, max(1, round(lyap.lyapunov_time / float(scene.dt))))) if lyap.exponent > 0 else STEPS
pw, pw_err = per_replica[:, w_star - 1].mean(), per_replica[:, w_star - 1].std(ddof=1) / np.sqrt(REPLICAS)
print(f"d<Pi>/dchi (pathwise, window {w_star} steps = {w_star * float(scene.dt) / lyap.lyapunov_time:.2g} T_L) "
      f"= {pw:.3g} +- {pw_err:.2g}")
print(f"difference / combined error: {(pw - fd.value) / np.hypot(pw_err, fd.error):.2f}")""")
md("## Pi(chi) with both slopes as tangents")
code("""fig, ax = plt.subplots(figsize=(5, 3.5))
ax.errorbar(chis, pi_mean, pi_err, fmt="o", label="<Pi> (replicas)")
c = np.linspace(chis[0], chis[-1], 10)
ax.plot(c, pi_mean[1] + fd.value * (c - CHI), "-", label=f"fd slope {fd.value:.2g} +- {fd.error:.1g}")
ax.plot(c, pi_mean[1] + pw * (c - CHI), "--", label=f"pathwise slope {pw:.2g} +- {pw_err:.1g}")
ax.set_xlabel("chi = 2a / Lz"); ax.set_ylabel("Pi (eps E0^2)"); ax.set_title(f"phi = {PHI}, N = {N}")
ax.legend(fontsize=8); fig.tight_layout()""")
md("""## Zero-pressure confinement chi*(phi)

<Pi>(chi) on a chi grid for several phi (common random numbers across chi), a linear fit, and its
zero where the fitted line changes sign inside the grid. (`gradients.solve_confinement` searches the
same zero with optax and the pathwise gradient; it refuses a bracket without a sign change.)""")
code("""grid = np.array([0.1, 0.15, 0.2])  # Lz >= 10: the neighbour-list cutoff needs Lz >= 9
phis = (0.05, 0.15, 0.25)
roots = []
for phi in phis:
    try:
        m, e, _ = gradients.mean_pressure(N, phi, grid, replicas=2, steps=STEPS, burn_in=STEPS // 3, **SCENE)
    except ValueError as exc:  # small N: the box at this phi is too narrow for the neighbour list
        print(f"phi={phi}: skipped at N={N}: {exc}")
        roots.append(np.nan)
        continue
    slope, icpt = np.polyfit(grid, m, 1, w=1 / np.maximum(e, 1e-12))
    root = -icpt / slope
    inside = grid[0] <= root <= grid[-1]
    roots.append(root if inside else np.nan)
    print(f"phi={phi}: <Pi> = {np.round(m, 6)} +- {np.round(e, 6)};",
          f"chi* = {root:.3f}" if inside else "no zero of the fit inside the chi grid")
fig, ax = plt.subplots(figsize=(5, 3.5))
ax.plot(phis, roots, "o-")
ax.set_xlabel("phi"); ax.set_ylabel("chi* (zero of <Pi>)"); ax.set_title("NaN: no zero in [0.1, 0.2]")
fig.tight_layout()""")
md("""## Why long windows fail: the pathwise gradient's spread against the window

The spread of the window-mean gradient across starts grows once the window passes a few Lyapunov
times (exp(lambda t)); short windows are precise but miss the slow structural response (bias
against the fd band).""")
code("""fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
a1.semilogy(t_window / lyap.lyapunov_time, g.var(axis=0) + 1e-300)
a1.set_xlabel("window (Lyapunov times)"); a1.set_ylabel("variance of the window gradient over starts")
a2.plot(t_window / lyap.lyapunov_time, per_replica.mean(0), label="pathwise mean")
a2.fill_between(t_window / lyap.lyapunov_time, per_replica.mean(0) - per_replica.std(0, ddof=1) / np.sqrt(REPLICAS),
                per_replica.mean(0) + per_replica.std(0, ddof=1) / np.sqrt(REPLICAS), alpha=0.3)
a2.axhspan(fd.value - fd.error, fd.value + fd.error, color="C1", alpha=0.3, label="fd")
a2.set_xlabel("window (Lyapunov times)"); a2.set_ylabel("d<Pi>/dchi"); a2.legend(fontsize=8)
fig.tight_layout()""")
md("""## Which estimator, when (measured at N = 200)

`benchmarks/gradients_validation.py` ran both estimators at the issue's size: N = 200, phi = 0.1,
walls, tol 1e-3 (numbers in `benchmarks/results/gradients_validation.json`, figure
`gradients_validation.png`).

* **Lyapunov time** at chi = 0.1: T_L = 27 time units (lambda = 0.038 +- 0.008), about 5300 steps.
* **Structural relaxation**: from a hard-sphere packing, <Pi> relaxes on tau_s = 2.4-6 time units and
  is still rising after 5 (1000 steps) at every chi. The finite differences need burn-ins of several
  tau_s; their error bars (from 8 replicas) cover only the statistical part.
* **fd with common random numbers** (8 replicas, steps 500-1000 averaged): d<Pi>/dchi =
  +3.0e-3 +- 0.4e-3 at chi = 0.1 (chi 0.05 / 0.15; still falling as the burn-in grows: 4.1e-3 with no
  burn-in, 2.6e-3 with 750 steps) and -1.2e-3 +- 0.4e-3 at chi = 0.2 (chi 0.18 / 0.22; stable against
  the burn-in). A small step keeps the replicas correlated: the error at chi = 0.2 with
  delta = 0.02 is as small as at chi = 0.1 with delta = 0.05.
* **pathwise** (4 starts, windows up to 0.19 T_L): the mean response R(t) = <dPi_t/dchi> starts at the
  affine value -3.4e-3 +- 1.0e-3 (the box deformation alone) and moves *away* from the fd slope for
  about 2.5 time units (-1.36e-2), then turns back only slowly (-1.24e-2 at t = 5). The window
  gradient is -4.2e-3 at 20 steps and -1.16e-2 +- 0.05e-2 at 1000 steps: 7 to 23 combined standard
  errors below fd. The two estimators do **not** agree, and the bias grows with the window over the
  windows that are affordable, instead of shrinking.

Why: a window starts from a stationary state carried to the new box at fixed box-scaled
coordinates, so the gradient differentiates a relaxation that begins at the affinely deformed
structure. Its mean over a window W is (1/W) int_0^W R dt; it reaches d<Pi>/dchi = R(inf) only once
W is many times the time R takes to settle, while the gradient's variance grows like exp(2 W / T_L).

**Use `method="fd"` for d<Pi>/dchi** (long burn-in, small delta, replicas for the error bar). The
pathwise gradient is the short-time response to a change of the box; `solve_confinement` uses it
only as a search direction (it stops where <Pi> = target, whatever the slope's size, provided its
sign is right).""")
nb = nbf.v4.new_notebook(cells=cells, metadata={"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"}})
nbf.write(nb, pathlib.Path(__file__).resolve().parent.parent / "03_gradients.ipynb")
