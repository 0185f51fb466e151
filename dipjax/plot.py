"""Figures of the paper from dipjax.observables results (matplotlib, imported only when a function runs).

Every function returns a `matplotlib.figure.Figure` built without pyplot (no global state, no
display needed); save it with `fig.savefig(path)`. Inputs are numpy or JAX arrays.

    pair_distribution_map   g(sgn(x) r, z) heat maps (paper Fig. 5)
    normal_stresses         Sigma^p_xx, _yy and _zz against phi per contribution (Figs. 7, 10)
    pressure                Pi against phi, one curve per series (Figs. 8, 11)
    msd                     MSD in z and x on log-log axes (Fig. 1)
    velocity_autocorrelation C_uu in z and x (Fig. 2)
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def _figure(ncols, width=3.4, height=3.0):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width * ncols, height), layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, list(axes)


def _series(data, name):
    """A mapping label -> value, from a mapping or a single value (label '')."""
    if isinstance(data, Mapping):
        if not data:
            raise ValueError(f"{name} is empty")
        return dict(data)
    return {"": data}


def pair_distribution_map(distributions, labels=None, *, vmax=None, cmap="viridis", contact=2.0):
    """Heat maps of g(sgn(x) r, z) with the excluded volume left white (paper Fig. 5).

    distributions: one `observables.Distribution` from `pair_distribution` (or a sequence of them,
    one panel each, e.g. per volume fraction); labels: panel titles. Axes in units of a; a dashed
    circle marks contact |R| = contact.
    """
    if hasattr(distributions, "g"):
        distributions = [distributions]
    distributions = list(distributions)
    if not distributions:
        raise ValueError("give at least one Distribution")
    if labels is not None and len(labels) != len(distributions):
        raise ValueError(f"{len(labels)} labels for {len(distributions)} distributions")
    fig, axes = _figure(len(distributions), width=3.2, height=3.0)
    finite = [np.asarray(d.g)[np.isfinite(np.asarray(d.g))] for d in distributions]
    top = vmax if vmax is not None else max(float(f.max()) if f.size else 1.0 for f in finite)
    for k, (ax, d) in enumerate(zip(axes, distributions)):
        if len(d.edges) != 2 or np.asarray(d.g).ndim != 2:
            raise ValueError("pair_distribution_map needs the 2-D (sgn(x) r, z) distribution")
        s_edges, z_edges = (np.asarray(e) for e in d.edges)
        g = np.ma.masked_invalid(np.where(np.asarray(d.valid), np.asarray(d.g), np.nan))
        mesh = ax.pcolormesh(s_edges, z_edges, g.T, cmap=cmap, vmin=0.0, vmax=top, shading="flat")
        theta = np.linspace(0, 2 * np.pi, 200)
        ax.plot(contact * np.cos(theta), contact * np.sin(theta), "w--", lw=0.8)
        ax.set_aspect("equal")
        ax.set_xlabel(r"$\mathrm{sgn}(x)\,r/a$")
        if k == 0:
            ax.set_ylabel(r"$z/a$")
        if labels is not None:
            ax.set_title(str(labels[k]))
    fig.colorbar(mesh, ax=axes, label=r"$g$", shrink=0.85)
    return fig


def normal_stresses(phi, stresses, errors=None):
    """Particle normal stresses against volume fraction (paper Figs. 7 and 10).

    phi (n,); stresses: label -> Sigma^p (n, 3, 3) in eps E0^2 (e.g. {"ICEP": ..., "H": ...}); errors:
    the same labels -> error bars (n, 3, 3), optional. Panel (a): xx and yy; panel (b): zz.
    """
    phi = np.asarray(phi, float)
    stresses = _series(stresses, "stresses")
    errors = {} if errors is None else _series(errors, "errors")
    fig, (ax_t, ax_z) = _figure(2)
    for label, sigma in stresses.items():
        sigma = np.asarray(sigma, float)
        if sigma.shape != (phi.size, 3, 3):
            raise ValueError(f"stresses[{label!r}] must have shape ({phi.size}, 3, 3), got {sigma.shape}")
        err = errors.get(label)
        err = None if err is None else np.asarray(err, float)
        tag = f"{label} " if label else ""
        for ax, i, marker in ((ax_t, 0, "o"), (ax_t, 1, "s"), (ax_z, 2, "o")):
            name = "xyz"[i] * 2
            ax.errorbar(phi, sigma[:, i, i], yerr=None if err is None else err[:, i, i], marker=marker,
                        ms=4, capsize=2, label=tag + rf"$\Sigma^p_{{{name}}}$")
    for ax, title in ((ax_t, "(a) transverse"), (ax_z, "(b) field")):
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_xlabel(r"$\phi$")
        ax.set_title(title)
        ax.legend(fontsize=7)
    ax_t.set_ylabel(r"$\Sigma^p / \varepsilon E_0^2$")
    return fig


def pressure(phi, pi, error=None):
    """Particle pressure Pi against volume fraction (paper Figs. 8 and 11).

    phi (n,); pi (n,) or label -> (n,) (e.g. {"periodic": ..., "confined": ...}) in eps E0^2;
    error: matching error bars, optional.
    """
    phi = np.asarray(phi, float)
    pis = _series(pi, "pi")
    errs = {} if error is None else _series(error, "error")
    fig, (ax,) = _figure(1, width=4.0, height=3.2)
    for label, p in pis.items():
        p = np.asarray(p, float)
        if p.shape != phi.shape:
            raise ValueError(f"pi[{label!r}] must have the shape of phi {phi.shape}, got {p.shape}")
        e = errs.get(label)
        ax.errorbar(phi, p, yerr=None if e is None else np.asarray(e, float), marker="o", ms=4, capsize=2,
                    label=label or None)
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set_xlabel(r"$\phi$")
    ax.set_ylabel(r"$\Pi / \varepsilon E_0^2$")
    if any(pis):
        ax.legend(fontsize=8)
    return fig


def _curves(curves, name):
    curves = _series(curves, name)
    out = {}
    for label, tc in curves.items():
        if len(tc) != 2:
            raise ValueError(f"{name}[{label!r}] must be a pair (t, values (L, 3))")
        t, v = np.asarray(tc[0], float), np.asarray(tc[1], float)
        if v.shape != (t.size, 3):
            raise ValueError(f"{name}[{label!r}]: values must have shape ({t.size}, 3), got {v.shape}")
        out[label] = (t, v)
    return out


def msd(curves):
    """Mean-square displacement in z (field) and x (transverse) on log-log axes (paper Fig. 1).

    curves: label -> (t (L,), msd (L, 3)) as returned by observables.msd (e.g. one per phi).
    Dotted guides show slopes 2 (ballistic) and 1 (diffusive).
    """
    curves = _curves(curves, "curves")
    fig, axes = _figure(2)
    for ax, i, title in ((axes[0], 2, "(a) z (field)"), (axes[1], 0, "(b) x (transverse)")):
        for label, (t, m) in curves.items():
            ok = (t > 0) & (m[:, i] > 0)
            ax.loglog(t[ok], m[ok, i], label=label or None)
        t_all = np.concatenate([t[t > 0] for t, _ in curves.values()])
        if t_all.size:
            t0, t1 = t_all.min(), t_all.max()
            m0 = min(np.nanmin(m[(t > 0) & (m[:, i] > 0), i]) for t, m in curves.values())
            tt = np.geomspace(t0, t1, 20)
            ax.loglog(tt, m0 * (tt / t0) ** 2, "k:", lw=0.8)
            ax.loglog(tt, m0 * (tt / t0), "k-.", lw=0.8)
        ax.set_xlabel(r"$t\,\varepsilon E_0^2/\eta$")
        ax.set_title(title)
    axes[0].set_ylabel(r"MSD$/a^2$")
    if any(curves):
        axes[0].legend(fontsize=7)
    return fig


def velocity_autocorrelation(curves, relaxation_times=None):
    """Velocity autocorrelation C_uu in z (field) and x (transverse) (paper Fig. 2).

    curves: label -> (t (L,), c (L, 3)) as returned by observables.velocity_autocorrelation;
    relaxation_times: label -> (tau_x, tau_y, tau_z), optional, marked with vertical lines.
    """
    curves = _curves(curves, "curves")
    taus = {} if relaxation_times is None else dict(relaxation_times)
    fig, axes = _figure(2)
    for ax, i, title in ((axes[0], 2, "(a) z (field)"), (axes[1], 0, "(b) x (transverse)")):
        for label, (t, c) in curves.items():
            line, = ax.plot(t, c[:, i], label=label or None)
            if label in taus and np.isfinite(taus[label][i]):
                ax.axvline(float(taus[label][i]), color=line.get_color(), ls=":", lw=0.8)
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_xlabel(r"$t\,\varepsilon E_0^2/\eta$")
        ax.set_title(title)
    axes[0].set_ylabel(r"$C_{uu}$")
    if any(curves):
        axes[0].legend(fontsize=7)
    return fig
