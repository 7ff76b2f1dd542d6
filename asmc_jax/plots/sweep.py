"""Figures of many runs: a Monte Carlo sweep (``sweep_figures``) and the controllers' fault-tolerance envelope
(``envelope_comparison_figure``, ``envelope_figure`` from an envelope's results.npz).

Every PNG is written atomically (``asmc_jax.io.atomic_path``). Diverged scenarios are left out of the
plots and counted in the titles or legends.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.patheffects as pe
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm

from asmc_jax import style
from asmc_jax.plots.common import save_figure

# ----------------------------------------------------------------------------------------------------------------
# Monte Carlo sweeps
# ----------------------------------------------------------------------------------------------------------------

def _finite_ok(cols):
    return ~np.asarray(cols["diverged"], bool) & np.isfinite(cols["ep_max_after_1s"])


def _binned(x, y, edges):
    """Per-bin p50, p90 and max of y over x; NaN where a bin is empty."""
    idx = np.digitize(x, edges) - 1
    out = np.full((3, len(edges) - 1), np.nan)
    for b in range(len(edges) - 1):
        v = y[idx == b]
        if v.size:
            out[:, b] = np.percentile(v, 50), np.percentile(v, 90), v.max()
    return out


#: above this many points a cloud is drawn as a density (hexbin of counts), not as dots
DENSITY_MIN_POINTS = 2000


def _cloud(ax, x, y, logy=True, label="scenarios", color=None):
    """Scenarios as dots, or as a hexbin density where they number in the thousands; returns the
    mappable of a density (for a colour bar) or None."""
    if x.size >= DENSITY_MIN_POINTS:
        ok = np.isfinite(x) & np.isfinite(y) & ((y > 0) if logy else True)
        return ax.hexbin(x[ok], y[ok], gridsize=(45, 30), yscale="log" if logy else "linear", bins="log", mincnt=1,
                         cmap=style.DENSITY_CMAP, linewidths=0.0, rasterized=True)
    ax.scatter(x, y, s=5, alpha=0.35, color=color or style.BLUE, label=label, rasterized=True, linewidths=0)
    return None


#: percentile lines drawn over a cloud: name -> line properties (white-edged so they read on a density)
_STAT_LINES = (("p50", dict(color=style.VERMILLION, linestyle="-", linewidth=2.0)),
               ("p90", dict(color=style.BLACK, linestyle="--", linewidth=1.6)),
               ("max", dict(color=style.BLACK, linestyle=":", linewidth=1.4)))


def _stat_lines(ax, mid, stats, names=("p50", "p90", "max")):
    for row, (name, kw) in zip(stats, _STAT_LINES):
        if name in names:
            ax.plot(mid, row, label=name, path_effects=[pe.Stroke(linewidth=kw["linewidth"] + 2, foreground="white"),
                                                        pe.Normal()], **kw)


def sweep_figures(cols: dict, out_dir) -> list[Path]:
    """Figures of a Monte Carlo sweep (``cols``: the columns of results.parquet).

    ``sweep_ep_distribution.png``: histogram of ep_max_after_1s (log bins) with p50, p90, p99.
    ``sweep_envelope.png``: (a) median ep_max_after_1s over a (lambda1, lambda2) grid; (b) ep_max_after_1s
    against min(lambda) (a density where scenarios number in the thousands) with per-bin p50, p90 and
    max: the fault-tolerance envelope.
    ``sweep_fault_time.png``: ep_max_after_1s and iae_p against fault_time (when fault times vary).
    Diverged scenarios are left out of the plots and counted in the titles.
    """
    with style.context():
        return _sweep_figures(cols, Path(out_dir))


def _sweep_figures(cols, out_dir):
    ok = _finite_ok(cols)
    n_div = int((~np.asarray(cols["diverged"], bool)).size - ok.sum())
    ep = np.asarray(cols["ep_max_after_1s"])[ok]
    paths = []
    if ep.size == 0:
        return paths
    tag = f"{ok.sum()} scenarios" + (f", {n_div} diverged or non-finite (not shown)" if n_div else "")

    fig, ax = plt.subplots(figsize=(9, 5), layout="constrained")
    lo, hi = max(ep.min(), 1e-12), max(ep.max(), 1e-12) * 1.0001
    bins = np.geomspace(lo, hi, 60) if hi > lo * 1.01 else 30
    ax.hist(ep, bins=bins, color=style.SKY, edgecolor=style.BLUE, linewidth=0.3)
    if hi > lo * 1.01:
        ax.set_xscale("log")
    for p, ls in zip((50, 90, 99), ("-", "--", ":")):
        v = np.percentile(ep, p)
        ax.axvline(v, color=style.BLACK, linestyle=ls, linewidth=1.3, label=f"p{p} = {v:.3g} m")
    ax.set_xlabel("ep_max_after_1s: max position error from 1 s on (m)")
    ax.set_ylabel("scenarios")
    ax.set_title(f"distribution of the position error ({tag})", fontsize=10)
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(save_figure(fig, out_dir / "sweep_ep_distribution.png"))

    lam = np.stack([np.asarray(cols[f"lambda{j}"])[ok] for j in (1, 2, 3)], axis=1)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(14, 5.6), layout="constrained")
    edges = np.linspace(lam.min(), 1.0, 13)
    grid = np.full((len(edges) - 1, len(edges) - 1), np.nan)
    i1 = np.clip(np.digitize(lam[:, 0], edges) - 1, 0, len(edges) - 2)
    i2 = np.clip(np.digitize(lam[:, 1], edges) - 1, 0, len(edges) - 2)
    for a in range(len(edges) - 1):
        for b in range(len(edges) - 1):
            v = ep[(i1 == a) & (i2 == b)]
            if v.size:
                grid[b, a] = np.median(v)
    finite = grid[np.isfinite(grid)]
    norm = LogNorm(vmin=max(finite.min(), 1e-12), vmax=max(finite.max(), 1e-12) * 1.0001) if finite.size else None
    im = a0.pcolormesh(edges, edges, grid, norm=norm, cmap=style.SEQUENTIAL_CMAP, shading="flat")
    fig.colorbar(im, ax=a0, label="median ep_max_after_1s (m)")
    a0.set_xlabel(r"$\lambda_1$ (joint 1 torque fraction)")
    a0.set_ylabel(r"$\lambda_2$ (joint 2 torque fraction)")
    a0.set_title("(a) median error over ($\\lambda_1$, $\\lambda_2$),\nthe other inputs marginalised", fontsize=10)
    lmin = lam.min(axis=1)
    dens = _cloud(a1, lmin, ep)
    if dens is not None:
        fig.colorbar(dens, ax=a1, label="scenarios per cell (log)")
    e = np.linspace(lmin.min(), 1.0, 15)
    _stat_lines(a1, 0.5 * (e[1:] + e[:-1]), _binned(lmin, ep, e))
    a1.set_yscale("log")
    a1.set_xlabel(r"min$_i\ \lambda_i$ (weakest actuator's torque fraction)")
    a1.set_ylabel("ep_max_after_1s (m)")
    a1.set_title("(b) fault-tolerance envelope: per-bin p50, p90, max", fontsize=10)
    a1.legend(loc="upper right", fontsize=9)
    for ax in (a0, a1):
        ax.grid(alpha=0.3)
    fig.suptitle(f"ASMC under torque degradation ({tag})")
    paths.append(save_figure(fig, out_dir / "sweep_envelope.png"))

    ft = np.asarray(cols["fault_time"])[ok]
    if np.ptp(ft) > 0:
        fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), layout="constrained")
        dense = ft.size >= DENSITY_MIN_POINTS
        for ax, key, unit in zip(axes, ("ep_max_after_1s", "iae_p"), ("m", "m s")):
            y = np.asarray(cols[key])[ok]
            if dense:
                _cloud(ax, ft, y)
            else:
                ax.scatter(ft, y, s=5, alpha=0.5, c=lmin, cmap=style.SEQUENTIAL_CMAP, rasterized=True, linewidths=0)
            eb = np.linspace(ft.min(), ft.max(), 15)
            _stat_lines(ax, 0.5 * (eb[1:] + eb[:-1]), _binned(ft, y, eb), names=("p50", "p90"))
            ax.set_yscale("log")
            ax.set_xlabel("fault_time (s): when the torque loss starts")
            ax.set_ylabel(f"{key} ({unit})")
            ax.grid(alpha=0.3)
            ax.legend()
        if dense:
            fig.colorbar(axes[-1].collections[0], ax=axes, label="scenarios per cell (log)")
        else:
            sm = plt.cm.ScalarMappable(cmap=style.SEQUENTIAL_CMAP, norm=plt.Normalize(lmin.min(), lmin.max()))
            fig.colorbar(sm, ax=axes, label=r"min$_i\ \lambda_i$")
        fig.suptitle(f"abrupt faults: metrics against the fault time ({tag})")
        paths.append(save_figure(fig, out_dir / "sweep_fault_time.png"))
    return paths


# ----------------------------------------------------------------------------------------------------------------
# the controllers' envelope
# ----------------------------------------------------------------------------------------------------------------

#: per controller: colour, the p50 and p90 line styles and a marker, so that each reads apart without colour
CONTROLLER_STYLES = {"asmc": (style.BLUE, "-", "--", "o"), "smc": (style.VERMILLION, (0, (6, 2)), ":", "s"),
                     "ctc": (style.GREEN, "-.", (0, (1, 1)), "^"), "basmc": (style.PURPLE, (0, (3, 1, 1, 1, 1, 1)), ":", "D")}


def envelope_comparison_figure(curves: dict, out_path, title: str = "fault-tolerance envelope") -> Path:
    """ep_max_after_1s against min(lambda), one curve per (controller, profile): binned p50 (thick, filled
    markers) and p90 (thin, open markers), each controller its own colour, dash and marker
    (``CONTROLLER_STYLES``); ideal in one panel and realistic in the other.

    ``curves``: {(controller, profile): {"lam_min": (n,), "ep_max_after_1s": (n,), "diverged": (n,)}}.
    Diverged scenarios are left out and counted in the legend.
    """
    with style.context():
        return _envelope_comparison(curves, out_path, title)


def _envelope_comparison(curves, out_path, title):
    profiles = sorted({p for _, p in curves}, key=lambda p: (p != "ideal", p))
    fig, axes = plt.subplots(1, len(profiles), figsize=(6.5 * len(profiles), 5), layout="constrained", squeeze=False,
                             sharey=True)
    lmins = np.concatenate([np.asarray(c["lam_min"]) for c in curves.values()])
    edges = np.linspace(lmins.min(), 1.0, 11) if lmins.size and lmins.min() < 1.0 else np.array([0.0, 1.0])
    mid = 0.5 * (edges[1:] + edges[:-1])
    for ax, prof in zip(axes[0], profiles):
        for k, ((ctrl, p), c) in enumerate(curves.items()):
            if p != prof:
                continue
            ok = ~np.asarray(c["diverged"], bool) & np.isfinite(c["ep_max_after_1s"])
            x, y = np.asarray(c["lam_min"])[ok], np.asarray(c["ep_max_after_1s"])[ok]
            sk = style.series(k)
            color, p50_style, p90_style, marker = CONTROLLER_STYLES.get(ctrl, (sk["color"], sk["linestyle"], ":", "x"))
            n_div = int((~ok).sum())
            if x.size:
                ax.scatter(x, y, s=3, alpha=0.12, color=color, rasterized=True, linewidths=0)
                st = _binned(x, y, edges)
                label = ctrl.upper() + (f" ({n_div} diverged)" if n_div else "")
                ax.plot(mid, st[0], color=color, linestyle=p50_style, linewidth=2, marker=marker, markersize=5,
                        label=f"{label} p50")
                ax.plot(mid, st[1], color=color, linestyle=p90_style, linewidth=1.2, marker=marker, markersize=5,
                        markerfacecolor="white", label=f"{ctrl.upper()} p90")
        if any(np.any(np.asarray(c["ep_max_after_1s"]) > 0) for (_, p), c in curves.items() if p == prof):
            ax.set_yscale("log")
        ax.set_xlabel(r"min$_i\ \lambda_i$ (weakest actuator's torque fraction)")
        ax.set_title(f"{prof} interface profile")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=2)
    axes[0][0].set_ylabel("ep_max_after_1s (m)")
    fig.suptitle(title)
    return save_figure(fig, Path(out_path))


def envelope_figure(results_npz, out_path) -> Path:
    """``envelope.png`` from an envelope's results.npz (``asmc envelope``), without simulating: ep_max_after_1s
    against min(lambda), one curve per controller, one panel per profile. ValueError (one line) for another file."""
    try:
        with np.load(results_npz) as z:
            table = {k: z[k] for k in ("controller", "profile", "index", "lam_min", "ep_max_after_1s", "diverged")}
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{str(results_npz)!r} is not an asmc envelope results.npz ({str(exc).splitlines()[0]})") from None
    curves = {}
    for name in dict.fromkeys(table["controller"].tolist()):
        for prof in dict.fromkeys(table["profile"].tolist()):
            sel = (table["controller"] == name) & (table["profile"] == prof)
            if sel.any():
                curves[(name, prof)] = {"lam_min": table["lam_min"][sel], "ep_max_after_1s": table["ep_max_after_1s"][sel],
                                        "diverged": table["diverged"][sel]}
    n = len(np.unique(table["index"]))
    return envelope_comparison_figure(
        curves, Path(out_path), title=f"fault-tolerance envelope, {n} sampled plants, default gains of each controller")
