"""Figures of one run (counterparts of Figs. 9-30 of Truc et al., Symmetry 2022) and a comparison figure.

``run_figures(series, title, out_dir, prefix)`` writes, for one run (``series``: the dict of NumPy
arrays of a rollout, see ``SERIES_KEYS``), these PNG files into ``out_dir``:

==============================  =====================================================  ==============
file                            shows                                                  paper figures
==============================  =====================================================  ==============
``{prefix}_torques.png``        (a) control torque tau_c, (b) actuator torque tau_a    9, 13, 14
                                (after the fault), one row per joint, N m
``{prefix}_path.png``           (a) end-effector path in the x0-y0 plane, desired vs   10-12
                                actual, points O, A, B, inset: zoom (mm) around the
                                largest e_p; (b) e_p = |p_d - p|, log, m
``{prefix}_position.png``       (a) p_x, p_y desired and actual, m; (b) errors         15-17
                                e_x, e_y = desired - actual, m; (c) |e_x|, |e_y|, log
``{prefix}_velocity.png``       same for the end-effector velocity, m/s                18-20
``{prefix}_acceleration.png``   same for the end-effector acceleration, m/s^2          21-23
                                (desired drawn on top of the possibly chattering
                                actual curve; y-range clipped to 99 % of the actual
                                samples when spikes would flatten the rest)
``{prefix}_orientation.png``    vectors n and o of the end effector drawn as arrows    24-27
                                along the path (~25, spaced by path length + turning),
                                desired vs actual, (a) n, (b) o; (a'), (b') phase 1
                                (O to A, where phi turns) enlarged
``{prefix}_angle.png``          (a) angles of n (phi = q1+q2+q3) and of o (phi+pi/2),  28-30
                                desired and actual, rad; (b) e_n = wrap(phi_d - phi),
                                rad; (c) |e_n|, log
``{prefix}_adaptation.png``     adaptive switching gains z_hat, one row per joint,     (none)
                                rad/s^2
==============================  =====================================================  ==============

``comparison_figure(runs, out_path)`` overlays e_p(t) and |e_n(t)| (both log scale) of several runs.

Every PNG is written atomically (``asmc_jax.io.atomic_path``). Errors are desired minus actual.
Dotted vertical lines mark the trajectory's phases (phase 1 to 3 s, hold to 4 s, phase 2 to 10 s).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from asmc_jax.io import atomic_path  # noqa: E402

DPI = 120

#: key -> number of columns (None: a 1-D array), all of length N
SERIES_KEYS: dict[str, int | None] = {
    "t": None,
    "q": 3, "q_des": 3, "qd": 3, "qd_des": 3, "qdd": 3, "qdd_des": 3,
    "p": 2, "p_des": 2, "v": 2, "v_des": 2, "acc": 2, "acc_des": 2,
    "phi": None, "phi_des": None,
    "tau_c": 3, "tau_a": 3, "z_hat": 3,
}
#: keys that ``run_figures`` draws
RUN_KEYS = ("t", "p", "p_des", "v", "v_des", "acc", "acc_des", "phi", "phi_des", "tau_c", "tau_a", "z_hat")
#: keys that ``comparison_figure`` needs per run
COMPARISON_KEYS = ("t", "p", "p_des", "phi", "phi_des")

#: the trajectory's points (base frame, m) and phase boundaries (s)
POINTS = {"O": (0.4, 0.0), "A": (0.36, 0.0), "B": (0.0, 0.36)}
PHASE_TIMES = (3.0, 4.0)

JOINT_COLORS = ("tab:blue", "tab:orange", "tab:green")
AXIS_COLORS = ("tab:blue", "tab:red")  # x, y: actual curves (light) and errors
DES_COLORS = ("navy", "darkred")  # x, y: desired curves (dark, dashed, drawn on top)
DES_STYLE = dict(color="black", linestyle="--", linewidth=1.2)
N_ARROWS = 25
LOG_FLOOR_DECADES = 6  # a log panel shows at most this many decades below its maximum


# ----------------------------------------------------------------------------------------------------------------
# input
# ----------------------------------------------------------------------------------------------------------------

def _validated(series: dict, keys, what: str = "series") -> dict[str, np.ndarray]:
    """Float arrays of ``keys`` from ``series``; ValueError naming a missing key or a bad shape."""
    if not hasattr(series, "keys"):
        raise ValueError(f"{what}: expected a dict of arrays, got {type(series).__name__}")
    missing = [k for k in keys if k not in series]
    if missing:
        raise ValueError(f"{what}: missing key(s) {', '.join(repr(k) for k in missing)}")
    out = {k: np.asarray(series[k], dtype=np.float64) for k in keys}
    n = out["t"].shape[0] if out["t"].ndim == 1 else None
    if n is None or n < 2:
        raise ValueError(f"{what}: key 't' must be a 1-D array of at least 2 samples, got shape {out['t'].shape}")
    for k in keys:
        cols = SERIES_KEYS.get(k)
        want = (n,) if cols is None else (n, cols)
        if out[k].shape != want:
            raise ValueError(f"{what}: key {k!r} has shape {out[k].shape}, expected {want}")
    return out


def wrap_angle(x):
    """Wrap to (-pi, pi]."""
    x = np.asarray(x, dtype=np.float64)
    return np.pi - np.mod(np.pi - x, 2.0 * np.pi)


def position_error(s: dict) -> np.ndarray:
    """e_p = |p_des - p| per sample, m."""
    return np.linalg.norm(s["p_des"] - s["p"], axis=1)


def orientation_error(s: dict) -> np.ndarray:
    """e_n = wrap(phi_des - phi) to (-pi, pi] per sample, rad."""
    return wrap_angle(s["phi_des"] - s["phi"])


# ----------------------------------------------------------------------------------------------------------------
# drawing helpers
# ----------------------------------------------------------------------------------------------------------------

def save_figure(fig, path: Path) -> Path:
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png", dpi=DPI)
    finally:
        plt.close(fig)
    return path


def _phases(ax, t):
    for tp in PHASE_TIMES:
        if t[0] < tp < t[-1]:
            ax.axvline(tp, color="0.55", linestyle=":", linewidth=0.9, zorder=0)


def _t_end(t) -> float:
    """End of the horizon: samples are t_k = t_0 + k dt, k < N, so N dt (10 s, not 9.999 s)."""
    end = t[0] + len(t) * (t[-1] - t[0]) / max(len(t) - 1, 1)
    return float(np.round(end, 6))  # rounded: float32 times give 9.9999995


def _time_axis(ax, t, ylabel: str, t_end: float | None = None):
    ax.set_xlim(t[0], _t_end(t) if t_end is None else t_end)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.35)
    ax.grid(True, which="minor", alpha=0.12)
    _phases(ax, t)


def _positive(x):
    """x with non-positive and non-finite values masked (for log axes)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(np.isfinite(x) & (x > 0), x, np.nan)


def _log_limits(ax, *arrays):
    """Log y-limits covering the data, at most LOG_FLOOR_DECADES decades below the maximum."""
    vals = np.concatenate([np.ravel(_positive(a)) for a in arrays])
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        ax.set_ylim(1e-12, 1.0)
        ax.text(0.5, 0.5, "error identically zero", transform=ax.transAxes, ha="center", va="center", color="0.4")
        return
    hi = vals.max()
    lo = max(vals.min(), hi * 10.0 ** -LOG_FLOOR_DECADES)
    if hi <= lo * 1.0001:
        lo, hi = hi / 10.0, hi * 10.0
    ax.set_ylim(lo / 1.5, hi * 2.0)


def _annotate_max(ax, t, y, unit: str, color="black", fmt="{:.2e}"):
    """Mark the maximum of y (an error magnitude) with a dot and its value."""
    y = np.asarray(y, dtype=np.float64)
    if not np.isfinite(y).any():
        return
    i = int(np.nanargmax(y))
    if not y[i] > 0:
        return
    ax.plot(t[i], y[i], "o", color=color, markersize=4, zorder=5)
    right = (t[i] - t[0]) > 0.7 * (t[-1] - t[0])  # near the right edge: put the label on the left
    ax.annotate(f"max {fmt.format(y[i])} {unit}\nat t = {t[i]:.2f} s", (t[i], y[i]), xytext=(-8 if right else 8, -4),
                textcoords="offset points", fontsize=8, va="top", ha="right" if right else "left", color=color,
                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.85))


def _robust_ylim(ax, actual, desired, q=0.5):
    """Clip the y-range to the bulk of a noisy actual signal (percentiles q, 100-q) and the whole desired one.

    Returns True if some actual samples fall outside (they are then off the plot)."""
    a = np.asarray(actual)[np.isfinite(actual)]
    d = np.asarray(desired)[np.isfinite(desired)]
    if a.size == 0 or d.size == 0:
        return False
    lo = min(np.percentile(a, q), d.min())
    hi = max(np.percentile(a, 100 - q), d.max())
    pad = 0.08 * (hi - lo if hi > lo else max(abs(hi), 1e-12))
    lo, hi = lo - pad, hi + pad
    if a.min() >= lo and a.max() <= hi:
        return False
    ax.set_ylim(lo, hi)
    return True


# ----------------------------------------------------------------------------------------------------------------
# per-run figures
# ----------------------------------------------------------------------------------------------------------------

def _fig_torques(s, title, path):
    t = s["t"]
    fig, axes = plt.subplots(3, 2, figsize=(12, 8), sharex=True, sharey="row", layout="constrained")
    for col, (key, name) in enumerate((("tau_c", "(a) control torque $\\tau_c$"),
                                       ("tau_a", "(b) actuator torque $\\tau_a$ (after fault)"))):
        for j in range(3):
            ax = axes[j, col]
            ax.plot(t, s[key][:, j], color=JOINT_COLORS[j], linewidth=0.9, label=f"joint {j + 1}")
            _time_axis(ax, t, f"$\\tau_{{{j + 1}}}$ (N·m)")
            ax.legend(loc="upper right", fontsize=8)
            if j == 0:
                ax.set_title(name)
        axes[2, col].set_xlabel("time t (s)")
    for j in range(3):
        axes[j, 1].tick_params(labelleft=True)
    fig.suptitle(f"{title}: joint torques (cf. Figs. 9, 13, 14)")
    return save_figure(fig, path)


def _draw_points(ax):
    for name, (x, y) in POINTS.items():
        ax.plot(x, y, "o", color="black", markersize=5, zorder=6)
        off = {"O": (6, 6), "A": (-14, 6), "B": (6, 4)}[name]
        ax.annotate(name, (x, y), xytext=off, textcoords="offset points", fontsize=11, fontweight="bold")


def _path_limits(ax, s, margin=0.05):
    pts = np.vstack([s["p"], s["p_des"], np.array(list(POINTS.values()))])
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])


def _path_zoom(ax0, s, t, ep):
    """Inset (upper right of the path panel): the paths around the sample of largest e_p, in mm."""
    if not np.isfinite(ep).any() or not np.nanmax(ep) > 0:
        return
    i = int(np.nanargmax(ep))
    c = s["p_des"][i]
    half = 2.5 * ep[i] * 1e3  # mm
    axins = ax0.inset_axes([0.56, 0.50, 0.42, 0.42])
    near = np.abs(t - t[i]) <= 1.5  # a window in time keeps other passes through the same place out
    d_act = (s["p"][near] - c) * 1e3
    d_des = (s["p_des"][near] - c) * 1e3
    axins.plot(d_act[:, 0], d_act[:, 1], color="tab:red", linewidth=2.0, alpha=0.75)
    axins.plot(d_des[:, 0], d_des[:, 1], **DES_STYLE)
    da = (s["p"][i] - c) * 1e3
    axins.plot([0.0, da[0]], [0.0, da[1]], color="tab:purple", linewidth=1.2)
    axins.plot([0.0], [0.0], "o", color="black", markersize=3)
    axins.plot([da[0]], [da[1]], "o", color="tab:red", markersize=3)
    axins.set_xlim(-half, half)
    axins.set_ylim(-half, half)
    axins.set_aspect("equal", adjustable="box")
    axins.grid(True, alpha=0.3)
    axins.tick_params(labelsize=7)
    axins.set_xlabel("$\\Delta x_0$ (mm)", fontsize=8, labelpad=1)
    axins.set_ylabel("$\\Delta y_0$ (mm)", fontsize=8, labelpad=1)
    axins.set_title(f"zoom at max $e_p$ (t = {t[i]:.2f} s), mm", fontsize=8)


def _fig_path(s, title, path):
    t = s["t"]
    ep = position_error(s)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 5.8), width_ratios=[1, 1.35], layout="constrained")
    ax0.plot(s["p"][:, 0], s["p"][:, 1], color="tab:red", linewidth=2.6, alpha=0.75, label="actual")
    ax0.plot(s["p_des"][:, 0], s["p_des"][:, 1], **DES_STYLE, label="desired")
    _draw_points(ax0)
    _path_limits(ax0, s)
    ax0.set_aspect("equal", adjustable="box")
    ax0.set_xlabel("$x_0$ (m)")
    ax0.set_ylabel("$y_0$ (m)")
    ax0.set_title("(a) end-effector path")
    ax0.grid(True, alpha=0.35)
    ax0.legend(loc="lower left")
    _path_zoom(ax0, s, t, ep)

    ax1.semilogy(t, _positive(ep), color="tab:red", linewidth=0.9, label="$e_p = |p_d - p|$")
    _log_limits(ax1, ep)
    _time_axis(ax1, t, "$e_p$ (m, log scale)")
    _annotate_max(ax1, t, ep, "m", color="tab:red")
    ax1.set_xlabel("time t (s)")
    ax1.set_title("(b) position error magnitude")
    ax1.legend(loc="lower right")
    fig.suptitle(f"{title}: end-effector path (cf. Figs. 10-12)")
    return save_figure(fig, path)


def _fig_cartesian(s, title, path, key, qty, unit, figs, noisy=False):
    """Three panels: values desired/actual, signed errors, |errors| on a log scale."""
    t = s["t"]
    act, des = s[key], s[key + "_des"]
    err = des - act
    fig, (ax0, ax1, ax2) = plt.subplots(3, 1, figsize=(11, 10), sharex=True, height_ratios=[1.2, 1, 1],
                                        layout="constrained")
    clipped = False
    for i, c in enumerate("xy"):
        col = AXIS_COLORS[i]
        lw, alpha = (0.7, 0.55) if noisy else (2.2, 0.6)
        ax0.plot(t, act[:, i], color=col, linewidth=lw, alpha=alpha, label=f"${qty}_{c}$ actual")
    for i, c in enumerate("xy"):
        ax0.plot(t, des[:, i], color=DES_COLORS[i], linestyle="--", linewidth=1.4, zorder=4,
                 label=f"${qty}_{c}$ desired")
    if noisy:
        clipped = _robust_ylim(ax0, act, des)
    _time_axis(ax0, t, f"${qty}$ ({unit})")
    ax0.set_title(f"(a) {'end-effector ' + {'p': 'position', 'v': 'velocity', 'a': 'acceleration'}[qty]}, "
                  "desired and actual" + ("  [y-range clipped to 99% of actual samples]" if clipped else ""))
    ax0.legend(loc="best", ncol=2, fontsize=9, framealpha=0.9)

    for i, c in enumerate("xy"):
        ax1.plot(t, err[:, i], color=AXIS_COLORS[i], linewidth=0.8, label=f"$e_{{{qty},{c}}}$")
    ax1.axhline(0.0, color="0.3", linewidth=0.6)
    clipped_err = noisy and _robust_ylim(ax1, err, np.zeros(1))
    _time_axis(ax1, t, f"error ({unit})")
    ax1.set_title("(b) tracking error, desired - actual"
                  + ("  [y-range clipped to 99% of samples; see (c) for the peaks]" if clipped_err else ""))
    ax1.legend(loc="upper right", ncol=2, fontsize=9)
    ax1.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))

    for i, c in enumerate("xy"):
        ax2.semilogy(t, _positive(np.abs(err[:, i])), color=AXIS_COLORS[i], linewidth=0.7, alpha=0.85,
                     label=f"$|e_{{{qty},{c}}}|$")
    _log_limits(ax2, np.abs(err))
    _annotate_max(ax2, t, np.linalg.norm(err, axis=1), unit)
    _time_axis(ax2, t, f"|error| ({unit}, log scale)")
    ax2.set_title("(c) tracking error magnitude (log scale; dot: max of the norm)")
    ax2.legend(loc="lower right", ncol=2, fontsize=9)
    ax2.set_xlabel("time t (s)")
    fig.suptitle(f"{title}: end-effector {path.stem.rsplit('_', 1)[-1]} (cf. Figs. {figs})")
    return save_figure(fig, path)


def _subsample(s, length: float, k: int = N_ARROWS) -> np.ndarray:
    """About k sample indices evenly spaced in a measure of progress: path length plus turning.

    Evenly in time would stack arrows at A (hold phase) and on the short segment OA; the turning term
    (2 arrow lengths per radian of phi_des) keeps several arrows where the end effector turns in place."""
    dp = np.linalg.norm(np.diff(s["p_des"], axis=0), axis=1)
    dphi = np.abs(wrap_angle(np.diff(s["phi_des"])))
    prog = np.concatenate([[0.0], np.cumsum(np.nan_to_num(dp + 2.0 * length * dphi))])
    if not prog[-1] > 0:
        return np.unique(np.linspace(0, len(prog) - 1, k).round().astype(int))
    idx = np.searchsorted(prog, np.linspace(0.0, prog[-1], k))
    return np.unique(np.clip(idx, 0, len(prog) - 1))


def _quiver_pair(ax, s, idx, off, length, name, width, label=True):
    """Desired (wide, grey) and actual (thin, red) arrows of the vector at angle phi + off."""
    kw = dict(angles="xy", scale_units="xy", scale=1.0 / length)
    p, pd = s["p"][idx], s["p_des"][idx]
    phi, phid = s["phi"][idx], s["phi_des"][idx]
    ax.quiver(pd[:, 0], pd[:, 1], np.cos(phid + off), np.sin(phid + off), color="black", width=2 * width,
              alpha=0.35, zorder=2, label=f"${name}$ desired" if label else None, **kw)
    ax.quiver(p[:, 0], p[:, 1], np.cos(phi + off), np.sin(phi + off), color="tab:red", width=width,
              zorder=3, label=f"${name}$ actual" if label else None, **kw)


def _bounds(pts, pad):
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    return pts.min(axis=0) - pad, pts.max(axis=0) + pad


def _arrow_tips(s, idx, length):
    """Bases and tips of the n and o arrows (desired and actual) at samples idx."""
    out = [s["p"][idx], s["p_des"][idx]]
    for off in (0.0, np.pi / 2):
        for pk, fk in (("p", "phi"), ("p_des", "phi_des")):
            ang = s[fk][idx] + off
            out.append(s[pk][idx] + length * np.stack([np.cos(ang), np.sin(ang)], axis=1))
    return np.vstack(out)


def _fig_orientation(s, title, path):
    t = s["t"]
    pts = np.vstack([s["p"], s["p_des"]])
    pts = pts[np.isfinite(pts).all(axis=1)]
    span = float(np.ptp(pts, axis=0).max()) if len(pts) else 0.4
    length = 0.07 * max(span, 0.05)  # arrow length, m
    idx = _subsample(s, length)
    lo, hi = _bounds(np.vstack([pts, _arrow_tips(s, idx, length)]), 0.4 * length)
    ratio_main = (hi[1] - lo[1]) / (hi[0] - lo[0])

    phase1 = np.flatnonzero(t <= PHASE_TIMES[0])  # the turn near O-A, enlarged in a lower row
    zoom = len(phase1) >= 2
    col_w = 6.0  # inches per panel column
    if zoom:
        sub = phase1[np.unique(np.linspace(0, len(phase1) - 1, 12).round().astype(int))]
        small = length / 3.0
        zlo, zhi = _bounds(np.vstack([s["p"][phase1], s["p_des"][phase1], _arrow_tips(s, sub, small)]),
                           0.3 * small)
        ratio_zoom = float(np.clip((zhi[1] - zlo[1]) / (zhi[0] - zlo[0]), 0.2, 1.5))
        fig, axes = plt.subplots(2, 2, figsize=(2 * col_w + 1.2, col_w * (ratio_main + ratio_zoom) + 2.6),
                                 height_ratios=[ratio_main, ratio_zoom], layout="constrained")
        main, lower = axes[0], axes[1]
    else:
        fig, main = plt.subplots(1, 2, figsize=(2 * col_w + 1.2, col_w * ratio_main + 1.6), layout="constrained")
    for k, (name, off, tag) in enumerate((("n", 0.0, "a"), ("o", np.pi / 2, "b"))):
        ax = main[k]
        ax.plot(s["p_des"][:, 0], s["p_des"][:, 1], color="0.6", linewidth=1.0, zorder=1, label="desired path")
        _quiver_pair(ax, s, idx, off, length, name, 0.0035)
        _draw_points(ax)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("$x_0$ (m)")
        ax.set_ylabel("$y_0$ (m)")
        ax.grid(True, alpha=0.35)
        ax.legend(loc="upper right", fontsize=9)
        ang = "$\\varphi$" if name == "n" else "$\\varphi + \\pi/2$"
        ax.set_title(f"({tag}) vector ${name}$ (angle {ang}), {len(idx)} samples along the path, "
                     f"arrows {length * 100:.1f} cm", fontsize=10)
        if zoom:
            axz = lower[k]
            axz.plot(s["p_des"][phase1, 0], s["p_des"][phase1, 1], color="0.6", linewidth=1.0, zorder=1)
            axz.plot(s["p"][phase1, 0], s["p"][phase1, 1], color="tab:red", linewidth=0.8, alpha=0.6, zorder=1,
                     label="actual path")
            _quiver_pair(axz, s, sub, off, small, name, 0.004, label=False)
            axz.set_xlim(zlo[0], zhi[0])
            axz.set_ylim(zlo[1], zhi[1])
            axz.set_aspect("equal", adjustable="box")
            axz.grid(True, alpha=0.3)
            axz.set_xlabel("$x_0$ (m)")
            axz.set_ylabel("$y_0$ (m)")
            axz.legend(loc="lower left", fontsize=8)
            axz.set_title(f"({tag}') phase 1 (0-{PHASE_TIMES[0]:g} s, O to A) enlarged, {len(sub)} samples "
                          f"evenly in time, arrows {small * 100:.1f} cm", fontsize=10)
    fig.suptitle(f"{title}: end-effector orientation vectors n, o along the path (cf. Figs. 24-27)")
    return save_figure(fig, path)


def _fig_angle(s, title, path):
    t = s["t"]
    en = orientation_error(s)
    fig, (ax0, ax1, ax2) = plt.subplots(3, 1, figsize=(11, 10), sharex=True, height_ratios=[1.2, 1, 1],
                                        layout="constrained")
    for name, off, col in (("n", 0.0, "tab:blue"), ("o", np.pi / 2, "tab:red")):
        sym = "\\varphi" if name == "n" else "\\varphi + \\pi/2"
        ax0.plot(t, s["phi"] + off, color=col, linewidth=2.2, alpha=0.6, label=f"angle of ${name}$ (${sym}$) actual")
        ax0.plot(t, s["phi_des"] + off, color=col, linestyle="--", linewidth=1.3, zorder=4,
                 label=f"angle of ${name}$ desired")
    _time_axis(ax0, t, "angle (rad)")
    ax0.set_title("(a) angles of the end-effector vectors n and o, desired and actual")
    ax0.legend(loc="center right", ncol=2, fontsize=9)

    ax1.plot(t, en, color="tab:purple", linewidth=0.8, label="$e_n = \\mathrm{wrap}(\\varphi_d - \\varphi)$")
    ax1.axhline(0.0, color="0.3", linewidth=0.6)
    _time_axis(ax1, t, "$e_n$ (rad)")
    ax1.set_title("(b) orientation error, desired - actual (same for n and o)")
    ax1.legend(loc="upper right", fontsize=9)
    ax1.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))

    ax2.semilogy(t, _positive(np.abs(en)), color="tab:purple", linewidth=0.7, label="$|e_n|$")
    _log_limits(ax2, np.abs(en))
    _annotate_max(ax2, t, np.abs(en), "rad", color="tab:purple")
    _time_axis(ax2, t, "$|e_n|$ (rad, log scale)")
    ax2.set_title("(c) orientation error magnitude (log scale)")
    ax2.legend(loc="lower right", fontsize=9)
    ax2.set_xlabel("time t (s)")
    fig.suptitle(f"{title}: end-effector orientation angle (cf. Figs. 28-30)")
    return save_figure(fig, path)


def _fig_adaptation(s, title, path):
    t = s["t"]
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True, layout="constrained")
    for j, ax in enumerate(axes):
        ax.plot(t, s["z_hat"][:, j], color=JOINT_COLORS[j], linewidth=1.0, label=f"$\\hat z_{{{j + 1}}}$ (joint {j + 1})")
        _time_axis(ax, t, f"$\\hat z_{{{j + 1}}}$ (rad/s²)")
        ax.legend(loc="lower right", fontsize=9)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
    axes[-1].set_xlabel("time t (s)")
    axes[0].set_title("adaptive switching gains $\\hat z$ per joint")
    fig.suptitle(f"{title}: gain adaptation (not in the paper)")
    return save_figure(fig, path)


def run_figures(series: dict, title: str, out_dir, prefix: str) -> list[Path]:
    """Write the figures of one run (see the module docstring) into ``out_dir``; return their paths.

    ``series``: dict of arrays (``SERIES_KEYS``; those of ``RUN_KEYS`` are required), ``title`` names the run
    in every figure title (e.g. "case2 (mjx)"), ``prefix`` starts every file name.
    Raises ValueError naming a missing key or a wrongly shaped array.
    """
    s = _validated(series, RUN_KEYS)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    f = lambda name: out / f"{prefix}_{name}.png"  # noqa: E731
    return [
        _fig_torques(s, title, f("torques")),
        _fig_path(s, title, f("path")),
        _fig_cartesian(s, title, f("position"), "p", "p", "m", "15-17"),
        _fig_cartesian(s, title, f("velocity"), "v", "v", "m/s", "18-20"),
        _fig_cartesian(s, title, f("acceleration"), "acc", "a", "m/s²", "21-23", noisy=True),
        _fig_orientation(s, title, f("orientation")),
        _fig_angle(s, title, f("angle")),
        _fig_adaptation(s, title, f("adaptation")),
    ]


# ----------------------------------------------------------------------------------------------------------------
# comparison
# ----------------------------------------------------------------------------------------------------------------

def comparison_figure(runs: dict[str, dict], out_path, title: str = "comparison of runs",
                      styles: dict[str, dict] | None = None) -> Path:
    """Overlay e_p(t) and |e_n(t)| (log scales) of several runs, one line per run name; write ``out_path``.

    ``styles`` optionally maps a run name to matplotlib line properties (e.g. color, linestyle), so that
    runs meant to coincide (one case in two engines) can share a colour and differ in dash.
    """
    if not runs:
        raise ValueError("comparison_figure: no runs given")
    data = {name: _validated(r, COMPARISON_KEYS, what=f"run {name!r}") for name, r in runs.items()}
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(11, 8), sharex=True, layout="constrained")
    cmap = plt.get_cmap("tab10")
    eps, ens = [], []
    t_lo, t_end = np.inf, -np.inf
    for k, (name, s) in enumerate(data.items()):
        t = s["t"]
        t_lo, t_end = min(t_lo, t[0]), max(t_end, _t_end(t))
        ep, en = position_error(s), np.abs(orientation_error(s))
        eps.append(ep)
        ens.append(en)
        style = {"color": cmap(k % 10), "linewidth": 0.9, **((styles or {}).get(name, {}))}
        ax0.semilogy(t, _positive(ep), label=f"{name} (max {np.nanmax(ep):.2e} m)", **style)
        ax1.semilogy(t, _positive(en), label=f"{name} (max {np.nanmax(en):.2e} rad)", **style)
    tt = np.array([t_lo, t_end])
    for ax, arrs, lab, what in ((ax0, eps, "$e_p = |p_d - p|$ (m, log scale)", "(a) position error"),
                                (ax1, ens, "$|e_n|$ (rad, log scale)", "(b) orientation error")):
        _log_limits(ax, *arrs)
        _time_axis(ax, tt, lab, t_end=t_end)
        ax.set_title(what)
        ax.legend(loc="best", fontsize=9)
    ax1.set_xlabel("time t (s)")
    fig.suptitle(title)
    return save_figure(fig, Path(out_path))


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


def sweep_figures(cols: dict, out_dir) -> list[Path]:
    """Figures of a Monte Carlo sweep (``cols``: the columns of results.parquet).

    ``sweep_ep_distribution.png``: histogram of ep_max_after_1s (log bins) with p50, p90, p99.
    ``sweep_envelope.png``: (a) median ep_max_after_1s over a (lambda1, lambda2) grid; (b) ep_max_after_1s
    against min(lambda) with per-bin p50, p90 and max: the fault-tolerance envelope.
    ``sweep_fault_time.png``: ep_max_after_1s and iae_p against fault_time (when fault times vary).
    Diverged scenarios are left out of the plots and counted in the titles.
    """
    out_dir = Path(out_dir)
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
    ax.hist(ep, bins=bins, color="C0", alpha=0.8)
    if hi > lo * 1.01:
        ax.set_xscale("log")
    for p, ls in zip((50, 90, 99), ("-", "--", ":")):
        v = np.percentile(ep, p)
        ax.axvline(v, color="black", linestyle=ls, linewidth=1, label=f"p{p} = {v:.3g} m")
    ax.set_xlabel("ep_max_after_1s: max position error from 1 s on (m)")
    ax.set_ylabel("scenarios")
    ax.set_title(f"distribution of the position error ({tag})")
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(save_figure(fig, out_dir / "sweep_ep_distribution.png"))

    lam = np.stack([np.asarray(cols[f"lambda{j}"])[ok] for j in (1, 2, 3)], axis=1)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(13, 5.2), layout="constrained")
    edges = np.linspace(lam.min(), 1.0, 13)
    grid = np.full((len(edges) - 1, len(edges) - 1), np.nan)
    i1 = np.clip(np.digitize(lam[:, 0], edges) - 1, 0, len(edges) - 2)
    i2 = np.clip(np.digitize(lam[:, 1], edges) - 1, 0, len(edges) - 2)
    for a in range(len(edges) - 1):
        for b in range(len(edges) - 1):
            v = ep[(i1 == a) & (i2 == b)]
            if v.size:
                grid[b, a] = np.median(v)
    from matplotlib.colors import LogNorm

    finite = grid[np.isfinite(grid)]
    norm = LogNorm(vmin=max(finite.min(), 1e-12), vmax=max(finite.max(), 1e-12) * 1.0001) if finite.size else None
    im = a0.pcolormesh(edges, edges, grid, norm=norm, cmap="viridis", shading="flat")
    fig.colorbar(im, ax=a0, label="median ep_max_after_1s (m)")
    a0.set_xlabel(r"$\lambda_1$ (joint 1 torque fraction)")
    a0.set_ylabel(r"$\lambda_2$ (joint 2 torque fraction)")
    a0.set_title(r"(a) median error over ($\lambda_1$, $\lambda_2$), other inputs marginalised")
    lmin = lam.min(axis=1)
    a1.scatter(lmin, ep, s=4, alpha=0.25, color="C0", label="scenarios", rasterized=True)
    e = np.linspace(lmin.min(), 1.0, 15)
    stats = _binned(lmin, ep, e)
    mid = 0.5 * (e[1:] + e[:-1])
    for row, name, ls in zip(stats, ("p50", "p90", "max"), ("-", "--", ":")):
        a1.plot(mid, row, color="black", linestyle=ls, label=name)
    a1.set_yscale("log")
    a1.set_xlabel(r"min$_i\ \lambda_i$ (weakest actuator's torque fraction)")
    a1.set_ylabel("ep_max_after_1s (m)")
    a1.set_title("(b) fault-tolerance envelope")
    a1.legend()
    for ax in (a0, a1):
        ax.grid(alpha=0.3)
    fig.suptitle(f"ASMC under torque degradation ({tag})")
    paths.append(save_figure(fig, out_dir / "sweep_envelope.png"))

    ft = np.asarray(cols["fault_time"])[ok]
    if np.ptp(ft) > 0:
        fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), layout="constrained")
        for ax, key, unit in zip(axes, ("ep_max_after_1s", "iae_p"), ("m", "m s")):
            y = np.asarray(cols[key])[ok]
            ax.scatter(ft, y, s=4, alpha=0.3, c=lmin, cmap="plasma", rasterized=True)
            eb = np.linspace(ft.min(), ft.max(), 15)
            st = _binned(ft, y, eb)
            ax.plot(0.5 * (eb[1:] + eb[:-1]), st[0], color="black", label="p50")
            ax.plot(0.5 * (eb[1:] + eb[:-1]), st[1], color="black", linestyle="--", label="p90")
            ax.set_yscale("log")
            ax.set_xlabel("fault_time (s): when the torque loss starts")
            ax.set_ylabel(f"{key} ({unit})")
            ax.grid(alpha=0.3)
            ax.legend()
        sm = plt.cm.ScalarMappable(cmap="plasma", norm=plt.Normalize(lmin.min(), lmin.max()))
        fig.colorbar(sm, ax=axes, label=r"min$_i\ \lambda_i$")
        fig.suptitle(f"abrupt faults: metrics against the fault time ({tag})")
        paths.append(save_figure(fig, out_dir / "sweep_fault_time.png"))
    return paths


def envelope_comparison_figure(curves: dict, out_path, title: str = "fault-tolerance envelope") -> Path:
    """ep_max_after_1s against min(lambda), one curve per (controller, profile): binned p50 (solid; basmc
    dash-dot) and p90 (dashed; basmc dotted), ideal in one panel and realistic in the other.

    ``curves``: {(controller, profile): {"lam_min": (n,), "ep_max_after_1s": (n,), "diverged": (n,)}}.
    Diverged scenarios are left out and counted in the legend.
    """
    profiles = sorted({p for _, p in curves}, key=lambda p: (p != "ideal", p))
    fig, axes = plt.subplots(1, len(profiles), figsize=(6.5 * len(profiles), 5), layout="constrained", squeeze=False,
                             sharey=True)
    lmins = np.concatenate([np.asarray(c["lam_min"]) for c in curves.values()])
    edges = np.linspace(lmins.min(), 1.0, 11) if lmins.size and lmins.min() < 1.0 else np.array([0.0, 1.0])
    mid = 0.5 * (edges[1:] + edges[:-1])
    # Per controller: colour and the p50 / p90 line styles; basmc in Okabe-Ito reddish purple (colour-blind
    # safe beside C0-C2) with dash-dot / dotted lines, so it reads apart from asmc without colour.
    styles = {"asmc": ("C0", "-", "--"), "basmc": ("#CC79A7", "-.", ":"), "smc": ("C1", "-", "--"),
              "ctc": ("C2", "-", "--")}
    for ax, prof in zip(axes[0], profiles):
        for (ctrl, p), c in curves.items():
            if p != prof:
                continue
            ok = ~np.asarray(c["diverged"], bool) & np.isfinite(c["ep_max_after_1s"])
            x, y = np.asarray(c["lam_min"])[ok], np.asarray(c["ep_max_after_1s"])[ok]
            color, p50_style, p90_style = styles.get(ctrl, (None, "-", "--"))
            n_div = int((~ok).sum())
            if x.size:
                ax.scatter(x, y, s=3, alpha=0.15, color=color, rasterized=True)
                st = _binned(x, y, edges)
                label = ctrl.upper() + (f" ({n_div} diverged)" if n_div else "")
                ax.plot(mid, st[0], color=color, linestyle=p50_style, linewidth=2, label=f"{label} p50")
                ax.plot(mid, st[1], color=color, linestyle=p90_style, linewidth=1.2, label=f"{ctrl.upper()} p90")
        if any(np.any(np.asarray(c["ep_max_after_1s"]) > 0) for (_, p), c in curves.items() if p == prof):
            ax.set_yscale("log")
        ax.set_xlabel(r"min$_i\ \lambda_i$ (weakest actuator's torque fraction)")
        ax.set_title(f"{prof} interface profile")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("ep_max_after_1s (m)")
    fig.suptitle(title)
    return save_figure(fig, Path(out_path))
