"""Writes the paper-reproduction notebooks 02, 04, 05 and 06, or those named
(python notebooks/src/make_paper_notebooks.py [02_dynamics ...]).

Each runs small by default (CI) and larger with DIPJAX_SIZE=medium or DIPJAX_SIZE=paper; runs are
cached in notebooks/.cache by notebooks/paper_runs.py and shared between the notebooks."""
import nbformat as nbf

SETUP = """%matplotlib inline
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import matplotlib.pyplot as plt
import dipjax
from dipjax import plot as dplot
import paper_runs as pr
from IPython.display import display

S = pr.settings()
print("size:", S["size"], {k: S[k] for k in ("n", "steps", "dt", "phis")}, "transient dropped:", pr.skip_steps(), "steps")"""

SIZE_NOTE = ("Sizes: `DIPJAX_SIZE=small` (CI, default), `medium` (N = 200, t = 10) or `paper` (the paper's\n"
             "L = 20 box, t = 50: 48 min of periodic and 88 min of walled runs on one core of a 2-core VM). The committed outputs\n"
             "state their size in the first printed line. Error bars are block errors with the integrated correlation\n"
             "time; where a run is too short for them, dipjax marks the observable unconverged and the error is a\n"
             "lower bound (printed).")


def notebook(title, intro, cells):
    out = [nbf.v4.new_markdown_cell(f"# {title}\n\n{intro}\n\n{SIZE_NOTE}"), nbf.v4.new_code_cell(SETUP)]
    for kind, text in cells:
        out.append(nbf.v4.new_markdown_cell(text) if kind == "md" else nbf.v4.new_code_cell(text))
    return nbf.v4.new_notebook(cells=out, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                                   "language": "python"}})


DYNAMICS = notebook(
    "Suspension dynamics: MSD, velocity autocorrelation, relaxation time, mean gap (paper Figs. 1-4)",
    "Periodic suspensions at several volume fractions, DEP + ICEP with the near field (the paper's method).",
    [("code", """res = {phi: pr.analyze(phi, observables=("msd", "vacf", "relaxation_time", "crossover_time", "mean_gap"))
       for phi in S["phis"]}
fig = dplot.msd({f"phi={phi:g}": (r["msd"]["time"], r["msd"]["value"]) for phi, r in res.items()})
fig2 = dplot.velocity_autocorrelation({f"phi={phi:g}": (r["vacf"]["time"], r["vacf"]["value"]) for phi, r in res.items()})
display(fig, fig2)"""),
     ("md", "Relaxation time (first global minimum of C_uu) and mean interparticle gap against phi (paper Figs. 3, 4)."),
     ("code", """phis = np.array(S["phis"])
tau = np.array([res[p]["relaxation_time"]["value"] for p in phis])
gap = np.array([pr.value(res[p], "mean_gap")[0] for p in phis])
gap_err = np.array([pr.value(res[p], "mean_gap")[1] for p in phis])
fig3, (a1, a2) = plt.subplots(1, 2, figsize=(8, 3.2))
a1.loglog(phis, tau[:, 0], "o-", label="x"); a1.loglog(phis, tau[:, 1], "s-", label="z")
a1.set_xlabel("phi"); a1.set_ylabel("relaxation time"); a1.legend()
a2.errorbar(phis, gap, yerr=gap_err, marker="o"); a2.set_xscale("log"); a2.set_yscale("log")
a2.set_xlabel("phi"); a2.set_ylabel("mean gap h / a")
fig3.tight_layout()
for p, t, g, e in zip(phis, tau, gap, gap_err):
    print(f"phi={p:5.3f}  tau_x={t[0]:.3g}  tau_z={t[1]:.3g}  mean gap={g:.4g} +- {e:.2g}  "
          f"(gap converged: {res[p]['mean_gap']['converged']})")
pr.save("dynamics", dict(phi=phis, relaxation_time_xz=tau, mean_gap=gap, mean_gap_error=gap_err), fig3)"""),
     ("md", "Crossover time t_c = 2D/<u^2>, where the MSD's ballistic and diffusive asymptotes meet (the paper's\n"
            "\"relaxation time (also known as crossover time)\"; `crossover_time`). The runs above are too short for it\n"
            "at low phi (C_uu is still 0.2-0.3 at t = 20 at phi = 0.1), so one longer run per phi gives it (the size's\n"
            "`long_factors`: at the paper's size 24x, t = 1200, at phi 0.05-0.2 and 0.35-0.4, 12x, t = 600, at 0.3 and\n"
            "0.45-0.5;\n"
            "`python notebooks/paper_runs.py crossover PHI ... --factor F` makes them), over every lag it holds; open\n"
            "markers: the runs above, where their lags reach the diffusive regime. NaN: not reached."),
     ("code", """long_phis = np.array(S["long_phis"])
cross = {f"phi{p:g}": pr.crossover(p, f) for p, f in zip(long_phis, S["long_factors"])}
rows = [cross[f"phi{p:g}"] for p in long_phis]
tr, tr_err, tz = (np.array([r[k] for r in rows]) for k in ("transverse", "transverse_error", "field"))
tc = np.array([res[p]["crossover_time"]["value"] for p in phis])       # (x, y, z) of the runs above
t_long = np.array([r["steps"] for r in rows]) * S["dt"]   # each long run's length
t_short = S["steps"] * S["dt"]
long_label = "t = " + "-".join(f"{t:g}" for t in sorted({t_long.min(), t_long.max()}))
fig4, ax = plt.subplots(figsize=(4.8, 3.4))
ax.errorbar(long_phis, tr, yerr=tr_err, marker="o", label=f"transverse (x, y), {long_label}")
ax.plot(long_phis, tz, "s-", label=f"field (z), {long_label}")
ax.plot(phis, tc[:, :2].mean(axis=1), "o", mfc="none", color="C0", label=f"transverse, t = {t_short:g}")
ax.plot(phis, tc[:, 2], "s", mfc="none", color="C1", label=f"field, t = {t_short:g}")
ok = np.isfinite(tr)
if ok.sum() >= 2:   # the paper's semi-dilute slope, through the first finite point, for the eye
    ref = np.array([long_phis[ok][0], 0.35])
    ax.plot(ref, tr[ok][0] * (ref / ref[0]) ** -1.0, "k:", lw=1, label="slope -1 (paper, 0.05-0.35)")
if np.any(np.isfinite(np.concatenate([tr, tz, tc.ravel()]))):
    ax.set_xscale("log"); ax.set_yscale("log")
else:   # small runs: none reaches the diffusive regime
    ax.text(0.5, 0.5, "no run reaches the diffusive regime", transform=ax.transAxes, ha="center")
ax.set_xlabel("phi"); ax.set_ylabel("crossover time 2D/<u^2>"); ax.legend(fontsize=7)
fig4.tight_layout()
for p, r in zip(long_phis, rows):
    print(f"phi={p:5.3f}  t = {r['steps'] * S['dt']:g}  t_c transverse={r['transverse']:.3g} +- {r['transverse_error']:.2g} (x, y: "
          f"{r['crossover_time'][0]:.3g}, {r['crossover_time'][1]:.3g})  field={r['field']:.3g}  "
          f"first minimum of C_uu x={r['relaxation_time'][0]:.3g} z={r['relaxation_time'][1]:.3g}  "
          f"(lags to {r['lag_max']:g}; C_xx at t = 5, 10, 20, 40: {r['vacf_at']})")
for name, v in (("transverse", tr), ("field", tz)):
    good = np.isfinite(v)
    if good.sum() >= 2:
        print(f"local slopes d ln t_c / d ln phi, {name}:",
              np.round(np.diff(np.log(v[good])) / np.diff(np.log(long_phis[good])), 2).tolist())
pr.save("crossover", cross, fig4)"""),
     ("md", "Does t_c converge? The same long runs fitted over fixed windows [T, 2T] in time units (`fixed_windows` of\n"
            "`paper_runs.crossover`, `observables.crossover_time_blocks`): each window is fitted in up to 8 disjoint\n"
            "blocks of at least 4T, and the error is the blocks' standard error. A t_c that stops moving from one window\n"
            "to the next (twice as late) is converged; one that keeps rising has a slow tail of C_uu left beyond it."),
     ("code", """fig5, axes = plt.subplots(1, 2, figsize=(8.4, 3.2), sharey=True)
for ax, (name, key) in zip(axes, (("transverse (x, y)", "transverse"), ("field (z)", "field"))):
    for i, (p, r) in enumerate(zip(long_phis, rows)):   # one colour per phi in both panels
        w = [f for f in r["fixed_windows"] if np.isfinite(f[key])]
        if w:
            ax.errorbar([f["window"][0] for f in w], [f[key] for f in w], yerr=[f[key + "_error"] for f in w],
                        marker="o", capsize=2, color=f"C{i}", label=f"phi = {p:g}")
    ax.set_xscale("log"); ax.set_yscale("log"); ax.set_xlabel("fit window start T (window [T, 2T])")
    starts = [w[0] for w in pr.CROSSOVER_WINDOWS]
    ax.set_xticks(starts, [f"{t:g}" for t in starts]); ax.minorticks_off()
    ax.set_title(name, fontsize=9)
axes[0].set_ylabel("crossover time 2D/<u^2>")
if axes[0].get_legend_handles_labels()[0]:
    axes[0].legend(fontsize=7, ncol=2)
else:   # small runs: no window is diffusive and held by two blocks
    axes[0].text(0.5, 0.5, "no window resolved", transform=axes[0].transAxes, ha="center")
fig5.tight_layout()
for p, r in zip(long_phis, rows):
    print(f"phi={p:5.3f}", "  ".join(f"[{f['window'][0]:g},{f['window'][1]:g}] ({f['blocks']} blocks): "
                                     f"{f['transverse']:.3g} +- {f['transverse_error']:.2g} / {f['field']:.3g} +- {f['field_error']:.2g}"
                                     for f in r["fixed_windows"] if np.isfinite(f["transverse"]) or np.isfinite(f["field"])))
pr.save("crossover_windows", {f"phi{p:g}": r["fixed_windows"] for p, r in zip(long_phis, rows)}, fig5)"""),
     ("md", "The paper reports tau ~ phi^-0.5 (dilute), ~phi^-1 (semi-dilute), a rise between phi = 0.35 and 0.475, and\n"
            "h ~ phi^-1/3 in the dilute regime. Compare with the printed numbers: they are what dipjax measured.")])

MICRO = notebook(
    "Microstructure: pair distribution maps and entropy (paper Figs. 5-6)",
    "g(sgn(x) r, z) of periodic suspensions, and the normalised entropy deviation 1 - S/S_max.",
    [("code", """res = {phi: pr.analyze(phi, observables=("pair_distribution", "entropy")) for phi in S["phis"]}
from dipjax.observables import Distribution
dists = []
for phi, r in res.items():
    g = np.asarray(r["pair_distribution"]["value"])
    dists.append(Distribution(g=g, valid=np.isfinite(g), edges=tuple(r["pair_distribution"]["edges"])))
fig = dplot.pair_distribution_map(dists, labels=[f"phi={p:g}" for p in res], vmax=3.0)
display(fig)
pr.save("pair_distribution", dict(phi=np.array(S["phis"])), fig)"""),
     ("code", """phis = np.array(S["phis"])
ent = np.array([float(res[p]["entropy"]["value"]) for p in phis])
fig2, ax = plt.subplots(figsize=(4, 3.2))
ax.loglog(phis, ent, "o-"); ax.set_xlabel("phi"); ax.set_ylabel("1 - S/S_max")
def g_maximum(r):
    # the bin of the map (40 x 40 bins of 0.5 a) where g is largest: its g, |R| and |cos th| (th from the field)
    g = np.asarray(r["pair_distribution"]["value"])
    s, z = (0.5 * (np.asarray(e)[1:] + np.asarray(e)[:-1]) for e in r["pair_distribution"]["edges"])
    S_, Z_ = np.meshgrid(s, z, indexing="ij")
    k = np.nanargmax(g)
    rho = np.hypot(S_, Z_).flat[k]
    return g.flat[k], rho, abs(Z_.flat[k]) / rho
peaks = np.array([g_maximum(res[p]) for p in phis])
for p, e, (gmax, rmax, cmax) in zip(phis, ent, peaks):
    print(f"phi={p:5.3f}  1 - S/S_max = {e:.4g}   maximum g = {gmax:.2f} at |R| = {rmax:.2f}, |cos th| = {cmax:.2f} "
          f"({'pole' if cmax > 0.7 else 'equator' if cmax < 0.5 else 'between'})")
pr.save("microstructure", dict(phi=phis, entropy_deviation=ent, g_maximum_value_r_cos_theta=peaks), fig2)"""),
     ("md", "The paper: the maximum of g sits at the poles at phi = 0.1-0.2 and moves to the equator above phi ~ 0.3;\n"
            "1 - S/S_max falls as phi^-0.75 up to phi = 0.2 and rises after.")])

STRESS = notebook(
    "Particle stress and pressure against volume fraction (paper Figs. 7-8), with the contact and exact stresslets",
    "Normal stresses from the paper's eqs. 11-12 (ICEP and hydrodynamic parts), the paper's pressure\n"
    "Pi = -tr(Sigma^ICEP + Sigma^H)/3, the contact pressure -tr(Sigma^P)/3 beside it (never mixed in), and the\n"
    "pressure from the exact two-sphere stresslets (R < 4) beside the paper's far-field formulas.",
    [("code", """names = ("stress_icep", "stress_h", "stress_p", "pressure", "pressure_contact", "pressure_exact", "stress_exact")
res = {phi: pr.analyze(phi, observables=names) for phi in S["phis"]}
phis = np.array(S["phis"])
def stack(name):
    v = np.array([pr.value(res[p], name)[0] for p in phis]); e = np.array([pr.value(res[p], name)[1] for p in phis])
    return v, e
(si, sie), (sh, she) = stack("stress_icep"), stack("stress_h")
fig = dplot.normal_stresses(phis, {"ICEP": si, "H": sh}, {"ICEP": sie, "H": she})
display(fig)
pr.save("normal_stresses", dict(phi=phis), fig)"""),
     ("code", """(pi, pie), (pc, pce), (px, pxe) = stack("pressure"), stack("pressure_contact"), stack("pressure_exact")
fig2 = dplot.pressure(phis, {"Pi (paper, eqs. 11-12)": pi}, {"Pi (paper, eqs. 11-12)": pie})
fig2b = dplot.pressure(phis, {"Pi (paper, eqs. 11-12)": pi, "Pi exact stresslets": px, "contact -tr Sigma^P/3": pc},
                       {"Pi (paper, eqs. 11-12)": pie, "Pi exact stresslets": pxe, "contact -tr Sigma^P/3": pce})
fig2b.axes[0].set_yscale("symlog", linthresh=1e-4)
display(fig2, fig2b)
pr.save("pressure_comparison", dict(phi=phis), fig2b)
for k, p in enumerate(phis):
    conv = res[p]["pressure"]["converged"]
    print(f"phi={p:5.3f}  Pi = {pi[k]:+.3e} +- {pie[k]:.1e}{'' if conv else ' (unconverged: lower bound)'}  "
          f"Pi_exact = {px[k]:+.3e} +- {pxe[k]:.1e}  contact = {pc[k]:+.3e} +- {pce[k]:.1e}  "
          f"S^H_xx = {sh[k,0,0]:+.2e}  S^H_zz = {sh[k,2,2]:+.2e}  S^ICEP_zz = {si[k,2,2]:+.2e}")
pr.save("stress_pressure", dict(phi=phis, pressure=pi, pressure_error=pie, pressure_contact=pc,
                                pressure_contact_error=pce, pressure_exact=px, pressure_exact_error=pxe,
                                stress_icep=si, stress_icep_error=sie, stress_h=sh, stress_h_error=she), fig2)"""),
     ("md", "The paper: S^H_xx > 0 and S^H_zz, S^ICEP_zz < 0 in dilute suspensions, sign changes near phi = 0.325,\n"
            "Pi > 0 below phi ~ 0.3 and < 0 above, minimum at 0.45, and a contact stress of at most O(1e-4).\n"
            "docs/contact_stress.md measures the contact stress and explains why dipjax's is far larger."),
     ("md", ("## Exact two-sphere stresslets against the paper's eqs. 11-12\n\n"
            "`stress_exact` sums, per pair, the exact two-sphere stresslets (icep + h: the same two mechanisms as the\n"
            "paper's Sigma^p) for R < 4 and their exact O(R^-3) far field beyond. The far-field coefficients differ\n"
            "from the paper's: eq. 11 is 1/(8 pi) of the exact slip stresslet with a spurious trace, eq. 12 is\n"
            "3/(16 pi) of the traceless Faxen stresslet and lacks the pressure moment, so the leading-order pressure\n"
            "is -8 pi times the paper's (tests/test_stresslets.py). Approximations kept: pairwise additivity, the\n"
            "R^-3 far field beyond R = 4, stresslets held at their R = 2.001 values below a gap of 1e-3.\n"
            "Both on the same axes (paper: ICEP + H; error bars of the sum added in quadrature, indicative):")),
     ("code", """sx, sxe = stack("stress_exact")
fig4 = dplot.normal_stresses(phis, {"paper eqs. 11-12": si + sh, "exact stresslets": sx},
                             {"paper eqs. 11-12": np.hypot(sie, she), "exact stresslets": sxe})
for ax in fig4.axes:
    ax.set_yscale("symlog", linthresh=1e-4)
fig5 = dplot.pressure(phis, {"Pi paper eqs. 11-12": pi, "Pi exact stresslets": px},
                      {"Pi paper eqs. 11-12": pie, "Pi exact stresslets": pxe})
fig5.axes[0].set_yscale("symlog", linthresh=1e-4)
display(fig4, fig5)
for k, p in enumerate(phis):
    print(f"phi={p:5.3f}  paper: Sigma_xx={si[k,0,0]+sh[k,0,0]:+.2e} Sigma_zz={si[k,2,2]+sh[k,2,2]:+.2e} Pi={pi[k]:+.2e}   "
          f"exact: Sigma_xx={sx[k,0,0]:+.2e} Sigma_zz={sx[k,2,2]:+.2e} Pi={px[k]:+.2e}")
pr.save("exact_vs_paper", dict(phi=phis, stress_paper=si + sh, stress_exact=sx, stress_exact_error=sxe,
                               pressure_paper=pi, pressure_paper_error=pie, pressure_exact=px,
                               pressure_exact_error=pxe), fig5)"""),
     ("md", ("Where the difference comes from: each pair's contribution to Pi, binned by its gap h = |R| - 2 and\n"
            "averaged over 20 frames after the transient (`observables.exact.pressure_by_gap`; the bins sum to the\n"
            "per-frame totals; the last bin runs to the cutoff min(box)/2). Paper: eqs. 11-12 at every separation; exact: the two-sphere stresslets; DEP: the Maxwell and\n"
            "DEP-motion stresslets, which the paper leaves out (shown apart, not in Pi).")),
     ("code", """import h5py
from dipjax.observables import exact

# gaps below 1e-3 use the stresslets held at R = 2.001 (the tables' end): their share is printed
EDGES = (0.0, 1e-3, 0.01, 0.03, 0.1, 0.3, 1.0, 2.0)

def by_gap(phi, frames=20):
    scene = pr.scene_for(phi)
    with h5py.File(pr.run(phi), "r") as f:
        steps = f["particles/all/position/step"][()]
        pos = f["particles/all/position/value"][np.nonzero(steps >= pr.skip_steps())[0]]
    rows = [exact.pressure_by_gap(x, np.asarray(scene.box), np.asarray(scene.field), edges=EDGES)
            for x in pos[np.unique(np.linspace(0, len(pos) - 1, frames).astype(int))]]
    return rows[0]["edges"], {k: np.mean([r[k] for r in rows], axis=0) for k in ("pairs", "paper", "exact", "dep")}

gap_phis = [p for p in phis if p in (0.1, 0.3, 0.5)] or list(phis)
gaps = {p: by_gap(p) for p in gap_phis}
fig6, axs = plt.subplots(1, len(gap_phis), figsize=(4.2 * len(gap_phis), 3.4), squeeze=False)
for ax, p in zip(axs[0], gap_phis):
    edges, g = gaps[p]
    k = np.arange(len(edges) - 1)
    for off, name in ((-0.27, "paper"), (0.0, "exact"), (0.27, "dep")):
        ax.bar(k + off, g[name], 0.27, label={"paper": "paper eqs. 11-12", "exact": "exact (icep + h)", "dep": "DEP"}[name])
    ax.set_xticks(k, [f"{lo:g}-{hi:.2g}" for lo, hi in zip(edges[:-1], edges[1:])], rotation=45, fontsize=7)
    ax.set_yscale("symlog", linthresh=1e-5); ax.axhline(0, color="0.6", lw=0.5)
    ax.set_xlabel("gap |R| - 2"); ax.set_title(f"phi = {p:g}"); ax.set_ylabel("share of Pi  [eps E0^2]")
axs[0][0].legend(fontsize=7)
fig6.tight_layout()
display(fig6)
for p in gap_phis:
    edges, g = gaps[p]
    print(f"phi={p:g}")
    for lo, hi, n_, a, b, d in zip(edges[:-1], edges[1:], g["pairs"], g["paper"], g["exact"], g["dep"]):
        print(f"  gap {lo:6.3g}-{hi:<6.3g} pairs/particle {n_:6.2f}  paper {a:+.2e}  exact {b:+.2e}  DEP {d:+.2e}")
    print(f"  totals: paper {sum(g['paper']):+.3e}  exact {sum(g['exact']):+.3e}  "
          f"share of the exact Pi from gaps < 0.1: {sum(g['exact'][:4]) / sum(g['exact']):.2f}, "
          f"from gaps < 1e-3 (held at R = 2.001): {g['exact'][0] / sum(g['exact']):.2f}")
pr.save("pressure_by_gap", {f"phi{p:g}": dict(edges=gaps[p][0], **gaps[p][1]) for p in gap_phis}, fig6)"""),
     ("md", ("The printed shares say which gaps carry each pressure: the paper's pair terms follow its R^-3 law at\n"
            "every gap, the exact ones the two-sphere solutions (tests/test_stresslets.py checks them against the\n"
            "method of reflections, the isolated-sphere limit and truncation convergence). Read the first bin with care:\n"
            "pairs the contact projection holds at a gap below 1e-3 get the stresslets held at R = 2.001, where the\n"
            "ICEP functions' contact limit is not resolved (twosphere.py). Where that bin is large and of the other\n"
            "sign than the rest, the exact Pi rests on that approximation, and is not determined by these runs."))])

CONFINE = notebook(
    "Confinement: walls at z = 0 and Lz = 2a/chi (paper Figs. 10-12)",
    "Normal stresses and Pi of confined (chi = 0.1) against periodic suspensions over phi, normal stresses against\n"
    "chi at phi = 0.1, and Pi against chi for phi <= 0.25. Long-range hydrodynamics stay periodic, as in the paper;\n"
    "contact acts between spheres and with the walls. The wall contact forces are not part of Sigma^P here\n"
    "(dipjax's Sigma^P sums sphere-sphere contacts).",
    [("code", """names = ("stress_icep", "stress_h", "pressure", "pressure_contact")
phis = np.array(S["phis"])
per = {p: pr.analyze(p, observables=names) for p in phis}
con = {p: pr.analyze(p, chi=0.1, observables=names) for p in phis}
def stack(res, keys, name):
    return (np.array([pr.value(res[k], name)[0] for k in keys]), np.array([pr.value(res[k], name)[1] for k in keys]))
tot = lambda res, keys: tuple(a + b for a, b in zip(stack(res, keys, "stress_icep"), stack(res, keys, "stress_h")))
(tp, tpe), (tc, tce) = tot(per, phis), tot(con, phis)
fig = dplot.normal_stresses(phis, {"periodic": tp, "chi=0.1": tc}, {"periodic": tpe, "chi=0.1": tce})
pp, ppe = stack(per, phis, "pressure"); pc, pce = stack(con, phis, "pressure")
fig2 = dplot.pressure(phis, {"periodic": pp, "chi = 0.1": pc}, {"periodic": ppe, "chi = 0.1": pce})
display(fig, fig2)
pr.save("confined_vs_periodic", dict(phi=phis), fig2)
for k, p in enumerate(phis):
    print(f"phi={p:5.3f}  Pi periodic = {pp[k]:+.3e} +- {ppe[k]:.1e}   Pi chi=0.1 = {pc[k]:+.3e} +- {pce[k]:.1e}")"""),
     ("code", """chis = np.array(S["chis"])
res_chi = {(p, c): pr.analyze(p, chi=c, observables=names) for p in S["chi_phis"] for c in chis}
p0 = S["chi_phis"][0] if 0.1 not in S["chi_phis"] else 0.1
(sig, sige) = tot(res_chi, [(p0, c) for c in chis])
fig3, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
for i, lab in ((0, "xx"), (1, "yy"), (2, "zz")):
    a1.errorbar(chis, sig[:, i, i], yerr=sige[:, i, i], marker="o", capsize=2, label=f"Sigma^p_{lab}")
a1.set_xlabel("chi"); a1.set_title(f"normal stresses, phi = {p0:g}"); a1.legend(fontsize=7); a1.axhline(0, color="0.6", lw=0.5)
table = {}
for p in S["chi_phis"]:
    v, e = stack(res_chi, [(p, c) for c in chis], "pressure")
    a2.errorbar(chis, v, yerr=e, marker="o", capsize=2, label=f"phi = {p:g}")
    table[p] = (v, e)
a2.axhline(0, color="0.6", lw=0.5); a2.set_xlabel("chi"); a2.set_ylabel("Pi"); a2.legend(fontsize=7)
fig3.tight_layout()
for p, (v, e) in table.items():
    print(f"phi={p:g}: " + "  ".join(f"chi={c:g}: {x:+.2e}+-{s:.1e}" for c, x, s in zip(chis, v, e)))
pr.save("confinement", dict(phi=phis, pressure_periodic=pp, pressure_periodic_error=ppe, pressure_chi01=pc,
                            pressure_chi01_error=pce, chis=chis,
                            pressure_vs_chi={str(p): dict(value=v, error=e) for p, (v, e) in table.items()},
                            stress_vs_chi=sig, stress_vs_chi_error=sige), fig3)"""),
     ("md", "The paper: with walls Sigma_zz rises and Pi falls, turning negative earlier (phi ~ 0.2 at chi = 0.1), and\n"
            "Pi(chi) falls and turns negative for every phi <= 0.25. Compare with the printed numbers.")])

NOTEBOOKS = {"02_dynamics": DYNAMICS, "04_microstructure": MICRO, "05_stress_pressure": STRESS,
             "06_confinement": CONFINE}

if __name__ == "__main__":
    import sys

    for name in sys.argv[1:] or NOTEBOOKS:  # default: all four
        nbf.write(NOTEBOOKS[name], f"notebooks/{name}.ipynb")
