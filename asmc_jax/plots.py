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

from asmc_jax import style  # noqa: E402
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
SERIES_KEYS.update({"q_meas": 3, "qd_meas": 3, "tau_cmd": 3})
#: keys that ``run_figures`` needs
RUN_KEYS = ("t", "q", "q_des", "qd", "qd_des", "p", "p_des", "v", "v_des", "acc", "acc_des", "phi", "phi_des",
            "tau_c", "tau_a", "z_hat")
#: series drawn where present: what the controller saw, and its command after delay and limit
OPTIONAL_KEYS = ("q_meas", "qd_meas", "tau_cmd")
#: per-run values beside the series (asmc_jax.experiments.validate.run_meta): key -> shape ("str": a name)
META_KEYS = {"gain_b": (3,), "gain_h": (3,), "lam": (3,), "fault_time": (), "torque_limit": (3,),
             "profile": "str", "controller": "str"}
#: keys that ``profile_figure`` needs per run
PROFILE_KEYS = ("t", "tau_c", "z_hat")
#: the paper's b (1/s) and h (rad/s), assumed for s where a run did not save its gains
PAPER_B, PAPER_H = 15.0, 0.1
SPIKE_SKIP_S = 0.02  # the y-range of torques and errors is set from this time on (the singular start at O)
ZOOM_S = 0.05  # the sample-by-sample window of the torque figures, s
ENVELOPE_S = 0.05  # running max of |tau_c| against the servo limit, s
#: keys that ``comparison_figure`` needs per run
COMPARISON_KEYS = ("t", "p", "p_des", "phi", "phi_des")

#: the trajectory's points (base frame, m) and phase boundaries (s)
POINTS = {"O": (0.4, 0.0), "A": (0.36, 0.0), "B": (0.0, 0.36)}
PHASE_TIMES = (3.0, 4.0)

JOINT_COLORS = style.JOINT_COLORS
AXIS_COLORS = style.AXIS_COLORS  # x, y: actual curves (light) and errors
DES_COLORS = (style.BLACK, style.BLACK)  # x, y: desired curves (dashed, dash-dot, drawn on top)
DES_DASHES = ("--", "-.")
DES_STYLE = style.DESIRED
ACT = style.VERMILLION
N_ARROWS = 25
LOG_FLOOR_DECADES = 6  # a log panel shows at most this many decades below its maximum


# ----------------------------------------------------------------------------------------------------------------
# input
# ----------------------------------------------------------------------------------------------------------------

def _validated(series: dict, keys, what: str = "series", optional=()) -> dict[str, np.ndarray]:
    """Float arrays of ``keys`` (and of those ``optional`` keys present) from ``series``, plus the run's
    ``META_KEYS`` where present; ValueError naming a missing key or a bad shape."""
    if not hasattr(series, "keys"):
        raise ValueError(f"{what}: expected a dict of arrays, got {type(series).__name__}")
    missing = [k for k in keys if k not in series]
    if missing:
        raise ValueError(f"{what}: missing key(s) {', '.join(repr(k) for k in missing)}")
    present = list(keys) + [k for k in optional if k in series and k not in keys]
    try:
        out = {k: np.asarray(series[k], dtype=np.float64) for k in present}
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: a series is not numeric ({exc})") from None
    n = out["t"].shape[0] if out["t"].ndim == 1 else None
    if n is None or n < 2:
        raise ValueError(f"{what}: key 't' must be a 1-D array of at least 2 samples, got shape {out['t'].shape}")
    for k in present:
        cols = SERIES_KEYS.get(k)
        want = (n,) if cols is None else (n, cols)
        if out[k].shape != want:
            raise ValueError(f"{what}: key {k!r} has shape {out[k].shape}, expected {want}")
    for k, shape in META_KEYS.items():
        if k not in series:
            continue
        v = np.asarray(series[k])
        if shape == "str":
            out[k] = str(v)
            continue
        v = np.asarray(v, dtype=np.float64)
        if v.shape != shape:
            raise ValueError(f"{what}: key {k!r} has shape {v.shape}, expected {shape}")
        out[k] = v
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
            ax.axvline(tp, **style.PHASE, zorder=0)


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
    axins.plot(d_act[:, 0], d_act[:, 1], color=ACT, linewidth=2.0, alpha=0.75)
    axins.plot(d_des[:, 0], d_des[:, 1], **DES_STYLE)
    da = (s["p"][i] - c) * 1e3
    axins.plot([0.0, da[0]], [0.0, da[1]], color=style.PURPLE, linewidth=1.2)
    axins.plot([0.0], [0.0], "o", color="black", markersize=3)
    axins.plot([da[0]], [da[1]], "o", color=ACT, markersize=3)
    axins.set_xlim(-half, half)
    axins.set_ylim(-half, half)
    axins.set_aspect("equal", adjustable="box")
    axins.grid(True, alpha=0.3)
    axins.tick_params(labelsize=7)
    axins.set_xlabel("$\\Delta x_0$ (mm)", fontsize=8, labelpad=1)
    axins.set_ylabel("$\\Delta y_0$ (mm)", fontsize=8, labelpad=1)
    axins.set_title(f"zoom at max $e_p$ (t = {t[i]:.2f} s), mm", fontsize=8)


def _fig_path(s, title):
    t = s["t"]
    ep = position_error(s)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 5.8), width_ratios=[1, 1.35], layout="constrained")
    ax0.plot(s["p"][:, 0], s["p"][:, 1], color=ACT, linewidth=2.6, alpha=0.75, label="actual")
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

    ax1.semilogy(t, _positive(ep), color=ACT, linewidth=0.9, label="$e_p = |p_d - p|$")
    _log_limits(ax1, ep)
    _time_axis(ax1, t, "$e_p$ (m, log scale)")
    _annotate_max(ax1, t, ep, "m", color=ACT)
    ax1.set_xlabel("time t (s)")
    ax1.set_title("(b) position error magnitude")
    ax1.legend(loc="lower right")
    fig.suptitle(f"{title}: end-effector path (cf. Figs. 10-12)")
    return fig


def _fig_cartesian(s, title, key, qty, unit, figs, noisy=False):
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
        ax0.plot(t, act[:, i], color=col, linestyle=("-", "--")[i] if noisy else "-", linewidth=lw, alpha=alpha,
                 label=f"${qty}_{c}$ actual")
    for i, c in enumerate("xy"):
        ax0.plot(t, des[:, i], color=DES_COLORS[i], linestyle=DES_DASHES[i], linewidth=1.4, zorder=4,
                 label=f"${qty}_{c}$ desired")
    if noisy:
        clipped = _robust_ylim(ax0, act, des)
    _time_axis(ax0, t, f"${qty}$ ({unit})")
    ax0.set_title(f"(a) {'end-effector ' + {'p': 'position', 'v': 'velocity', 'a': 'acceleration'}[qty]}, "
                  "desired and actual" + ("  [y-range clipped to 99% of actual samples]" if clipped else ""))
    ax0.legend(loc="best", ncol=2, fontsize=9, framealpha=0.9)

    for i, c in enumerate("xy"):
        ax1.plot(t, err[:, i], color=AXIS_COLORS[i], linestyle=("-", "--")[i], linewidth=0.8,
                 label=f"$e_{{{qty},{c}}}$")
    ax1.axhline(0.0, color="0.3", linewidth=0.6)
    clipped_err = noisy and _robust_ylim(ax1, err, np.zeros(1))
    _time_axis(ax1, t, f"error ({unit})")
    ax1.set_title("(b) tracking error, desired - actual"
                  + ("  [y-range clipped to 99% of samples; see (c) for the peaks]" if clipped_err else ""))
    ax1.legend(loc="upper right", ncol=2, fontsize=9)
    ax1.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))

    for i, c in enumerate("xy"):
        ax2.semilogy(t, _positive(np.abs(err[:, i])), color=AXIS_COLORS[i], linestyle=("-", "--")[i],
                     linewidth=0.7, alpha=0.85,
                     label=f"$|e_{{{qty},{c}}}|$")
    _log_limits(ax2, np.abs(err))
    _annotate_max(ax2, t, np.linalg.norm(err, axis=1), unit)
    _time_axis(ax2, t, f"|error| ({unit}, log scale)")
    ax2.set_title("(c) tracking error magnitude (log scale; dot: max of the norm)")
    ax2.legend(loc="lower right", ncol=2, fontsize=9)
    ax2.set_xlabel("time t (s)")
    what = {"p": "position", "v": "velocity", "a": "acceleration"}[qty]
    fig.suptitle(f"{title}: end-effector {what} (cf. Figs. {figs})")
    return fig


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
    ax.quiver(p[:, 0], p[:, 1], np.cos(phi + off), np.sin(phi + off), color=ACT, width=width,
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


def _fig_orientation(s, title):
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
            axz.plot(s["p"][phase1, 0], s["p"][phase1, 1], color=ACT, linewidth=0.8, alpha=0.6, zorder=1,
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
    return fig


def _fig_angle(s, title):
    t = s["t"]
    en = orientation_error(s)
    fig, (ax0, ax1, ax2) = plt.subplots(3, 1, figsize=(11, 10), sharex=True, height_ratios=[1.2, 1, 1],
                                        layout="constrained")
    for name, off, col in (("n", 0.0, style.BLUE), ("o", np.pi / 2, style.VERMILLION)):
        sym = "\\varphi" if name == "n" else "\\varphi + \\pi/2"
        ax0.plot(t, s["phi"] + off, color=col, linewidth=2.2, alpha=0.6, label=f"angle of ${name}$ (${sym}$) actual")
        ax0.plot(t, s["phi_des"] + off, color=col, linestyle="--", linewidth=1.3, zorder=4,
                 label=f"angle of ${name}$ desired")
    _time_axis(ax0, t, "angle (rad)")
    ax0.set_title("(a) angles of the end-effector vectors n and o, desired and actual")
    ax0.legend(loc="center right", ncol=2, fontsize=9)

    ax1.plot(t, en, color=style.PURPLE, linewidth=0.8, label="$e_n = \\mathrm{wrap}(\\varphi_d - \\varphi)$")
    ax1.axhline(0.0, color="0.3", linewidth=0.6)
    _time_axis(ax1, t, "$e_n$ (rad)")
    ax1.set_title("(b) orientation error, desired - actual (same for n and o)")
    ax1.legend(loc="upper right", fontsize=9)
    ax1.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))

    ax2.semilogy(t, _positive(np.abs(en)), color=style.PURPLE, linewidth=0.7, label="$|e_n|$")
    _log_limits(ax2, np.abs(en))
    _annotate_max(ax2, t, np.abs(en), "rad", color=style.PURPLE)
    _time_axis(ax2, t, "$|e_n|$ (rad, log scale)")
    ax2.set_title("(c) orientation error magnitude (log scale)")
    ax2.legend(loc="lower right", fontsize=9)
    ax2.set_xlabel("time t (s)")
    fig.suptitle(f"{title}: end-effector orientation angle (cf. Figs. 28-30)")
    return fig


def _mark_fault(ax, s):
    """The fault's onset (vertical line), where it starts inside the run."""
    ft = s.get("fault_time")
    t = s["t"]
    if ft is not None and t[0] < float(ft) < t[-1]:
        ax.axvline(float(ft), **style.FAULT, zorder=1)


def _run_axis(ax, s, ylabel):
    _time_axis(ax, s["t"], ylabel)
    _mark_fault(ax, s)


def _fault_note(s) -> str:
    ft, lam = s.get("fault_time"), s.get("lam")
    if lam is None:
        return ""
    lam_txt = ", ".join(f"{x:g}" for x in np.asarray(lam))
    if ft is not None and float(ft) > s["t"][0]:
        return f"; fault λ = ({lam_txt}) from t = {float(ft):g} s (dash-dot)"
    return f"; λ = ({lam_txt}) from t = 0"


def _limits(s):
    """Servo torque limits (3,), N m, or None (an ideal run, or one saved without them)."""
    lim = s.get("torque_limit")
    if lim is None or not np.isfinite(lim).any():
        return None
    return np.asarray(lim, dtype=np.float64)


def _scaled_past_spikes(ax, t, ys, unit, q=0.05, skip_s=SPIKE_SKIP_S):
    """y-limits from the bulk of ``ys`` (percentiles q, 100-q after the first ``skip_s`` s) so that a lone
    spike does not set the range; the largest sample left off the plot is named on it. Returns that
    sample's (t, y) or None."""
    t = np.asarray(t)
    arr = np.stack([np.asarray(y, np.float64) for y in ys])
    late = arr[:, t >= t[0] + skip_s] if np.any(t >= t[0] + skip_s) else arr
    v = late[np.isfinite(late)]
    if v.size == 0:
        return None
    lo, hi = np.percentile(v, q), np.percentile(v, 100 - q)
    span = hi - lo if hi > lo else max(abs(hi), 1e-9)
    # brief peaks within half the bulk's span past it stay in view; only outliers beyond are cut
    lo, hi = max(v.min(), lo - 0.5 * span), min(v.max(), hi + 0.5 * span)
    pad = 0.08 * (hi - lo) if hi > lo else max(abs(hi), 1e-9) * 0.5
    lo, hi = lo - pad, hi + pad
    finite = np.where(np.isfinite(arr), arr, np.nan)
    out_mask = (finite < lo) | (finite > hi)
    if not np.any(out_mask):
        return None
    ax.set_ylim(lo, hi)
    dev = np.where(out_mask, np.abs(finite - 0.5 * (lo + hi)), -np.inf)
    r, k = np.unravel_index(int(np.argmax(dev)), dev.shape)
    tk, yk = float(t[k]), float(arr[r, k])
    why = " (singular start at O)" if tk - t[0] < skip_s else ""
    n_off = int(np.sum(np.any(out_mask, axis=0)))
    ax.annotate(f"off scale: {yk:.3g} {unit} at t = {tk:.3f} s{why}"
                + (f"; {n_off} samples off scale" if n_off > 1 else ""),
                xy=(0.01, 0.97 if yk > hi else 0.03), xycoords="axes fraction", fontsize=7.5,
                va="top" if yk > hi else "bottom", ha="left", color="0.15",
                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.9))
    return tk, yk


def _draw_limit(ax, lim, j):
    """The servo limit +-lim[j] (black dotted); named on the panel when outside its y-range."""
    if lim is None or not np.isfinite(lim[j]):
        return
    lo, hi = ax.get_ylim()
    span = hi - lo
    if hi < lim[j] <= hi + 0.25 * span:  # a limit just past the data's range: widen it to show the line
        hi = lim[j] + 0.05 * span
    if lo > -lim[j] >= lo - 0.25 * span:
        lo = -lim[j] - 0.05 * span
    off = lim[j] > hi or -lim[j] < lo
    for sign in (1.0, -1.0):
        ax.axhline(sign * lim[j], **style.LIMIT, zorder=3,
                   label=(f"servo limit ±{lim[j]:.3g} N·m" + (" (off scale)" if off else "")) if sign > 0 else None)
    ax.set_ylim(lo, hi)


def _zoom_window(t, width=ZOOM_S):
    """A window of ``width`` s (at least 10 samples) in phase 2 (7 s), or in the middle of a shorter run."""
    width = max(width, 10 * float(np.median(np.diff(t))))
    centre = 7.0 if t[0] + width < 7.0 < t[-1] - width else 0.5 * (t[0] + t[-1])
    return (t >= centre - width / 2) & (t <= centre + width / 2)


def _fig_torques(s, title):
    """Rows: joints. (a) tau_c with the servo limits, (b) tau_a, both scaled past the t = 0 spike;
    (c) tau_c over 50 ms, sample by sample: the chattering."""
    t = s["t"]
    lim = _limits(s)
    fig, axes = plt.subplots(3, 3, figsize=(15, 8.5), width_ratios=[1, 1, 0.55], layout="constrained")
    win = _zoom_window(t)
    for j in range(3):
        for col, key in enumerate(("tau_c", "tau_a")):
            ax = axes[j, col]
            ax.plot(t, s[key][:, j], color=style.JOINT_COLORS[j], linewidth=0.8, label=f"joint {j + 1}")
            _scaled_past_spikes(ax, t, [s[key][:, j]], "N·m")
            _draw_limit(ax, lim, j)
            _run_axis(ax, s, f"$\\tau_{{{j + 1}}}$ (N·m)")
            ax.legend(loc="upper right", fontsize=8)
        ax = axes[j, 2]
        ax.plot(t[win], s["tau_c"][win, j], color=style.JOINT_COLORS[j], marker=".", markersize=3, linewidth=0.7)
        if "tau_cmd" in s and not np.array_equal(s["tau_cmd"], s["tau_c"]):
            ax.plot(t[win], s["tau_cmd"][win, j], color=style.GREY, linestyle=":", linewidth=0.9,
                    label="after delay, limit")
            ax.legend(loc="upper right", fontsize=7)
        ax.grid(True, alpha=0.35)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
        if np.any(win):
            ax.set_xlim(t[win][0], t[win][-1])
    axes[0, 0].set_title("(a) control torque $\\tau_c$" + (" (dotted: servo limit)" if lim is not None else ""))
    axes[0, 1].set_title("(b) actuator torque $\\tau_a$ (after the fault)")
    w = t[win]
    axes[0, 2].set_title(f"(c) $\\tau_c$ per sample, {np.ptp(w) * 1e3:.0f} ms" + (f" at {w.mean():.0f} s" if w.size else ""))
    for ax in axes[2]:
        ax.set_xlabel("time t (s)")
    prof = s.get("profile")
    fig.suptitle(f"{title}: joint torques (cf. Figs. 9, 13, 14)" + (f", {prof} profile" if prof else "")
                 + _fault_note(s))
    return fig


def _gains_bh(s):
    """(b, h, note): the run's sliding-surface slope and boundary layer, or the paper's where not saved."""
    b, h = s.get("gain_b"), s.get("gain_h")
    if b is None or h is None:
        return np.full(3, PAPER_B), np.full(3, PAPER_H), f"b, h not saved: the paper's {PAPER_B:g} 1/s, {PAPER_H:g} rad/s"
    return b, h, ""


def sliding_variable(s):
    """(s, e, edot) per sample (N, 3) as the controller saw them: s = b e + edot, e = q_des - q, from the
    measured q_meas, qd_meas where saved (the realistic profile), else the true q, qd; rad/s, rad, rad/s."""
    b, _, _ = _gains_bh(s)
    q = s.get("q_meas", s["q"])
    qd = s.get("qd_meas", s["qd"])
    e = s["q_des"] - q
    ed = s["qd_des"] - qd
    return b * e + ed, e, ed


def _fig_joints(s, title):
    """Rows: joints. (a) e, (b) edot, (c) s against the boundary layer +-h, (d) z_hat."""
    t = s["t"]
    sv, e, ed = sliding_variable(s)
    b, h, note = _gains_bh(s)
    fig, axes = plt.subplots(3, 4, figsize=(17, 8.5), sharex=True, layout="constrained")
    after = t >= t[0] + 1.0
    for j in range(3):
        kw = dict(color=style.JOINT_COLORS[j], linewidth=0.8)
        for col, (y, lab, unit) in enumerate(((e[:, j], "e", "rad"), (ed[:, j], "\\dot e", "rad/s"))):
            ax = axes[j, col]
            ax.plot(t, y, **kw)
            ax.axhline(0.0, color="0.3", linewidth=0.5)
            _scaled_past_spikes(ax, t, [y], unit)
            _run_axis(ax, s, f"${lab}_{{{j + 1}}}$ ({unit})")
            ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
        ax = axes[j, 2]
        if np.isfinite(h[j]):
            ax.axhspan(-h[j], h[j], **style.BAND, label=f"±h = ±{h[j]:.3g}")
        ax.plot(t, sv[:, j], **kw)
        _scaled_past_spikes(ax, t, [sv[:, j], np.full_like(t, h[j]), np.full_like(t, -h[j])], "rad/s")
        _run_axis(ax, s, f"$s_{{{j + 1}}}$ (rad/s)")
        if np.isfinite(h[j]) and after.any():
            inside = float(np.mean(np.abs(sv[after, j]) <= h[j]))
            ax.text(0.99, 0.03, f"|s| ≤ h {inside:.0%} of t ≥ {t[0] + 1:g} s", transform=ax.transAxes, ha="right",
                    va="bottom", fontsize=8, bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.9))
        if np.isfinite(h[j]):
            ax.legend(loc="best", fontsize=7.5)
        ax = axes[j, 3]
        ax.plot(t, s["z_hat"][:, j], **kw)
        _run_axis(ax, s, f"$\\hat z_{{{j + 1}}}$ (rad/s²)")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
    for ax, name in zip(axes[0], ("(a) joint error $e = q_d - q$", "(b) $\\dot e = \\dot q_d - \\dot q$",
                                  "(c) sliding variable $s = b\\,e + \\dot e$, band $\\pm h$",
                                  "(d) adaptive gain $\\hat z$")):
        ax.set_title(name, fontsize=10)
    for ax in axes[2]:
        ax.set_xlabel("time t (s)")
    seen = "measured q, q̇ (what the controller saw)" if "qd_meas" in s else "true q, q̇"
    fig.suptitle(f"{title}: joint space, from the {seen}; b = ({', '.join(f'{x:g}' for x in b)}) 1/s"
                 + (f" [{note}]" if note else "") + _fault_note(s))
    return fig


def _running_max(x, n):
    """max over the last n samples (a causal envelope), NaN-aware."""
    x = np.abs(np.asarray(x, np.float64))
    if n <= 1:
        return x
    from numpy.lib.stride_tricks import sliding_window_view

    pad = np.concatenate([np.full(n - 1, np.nan), x])
    with np.errstate(all="ignore"):
        return np.nanmax(sliding_window_view(pad, n), axis=-1)


def _fig_adaptation(s, title):
    """Rows: joints. (a) z_hat; (b) its effect: |tau_c| (50 ms envelope) against the servo limit, log."""
    t = s["t"]
    lim = _limits(s)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1e-3
    n = max(1, int(round(ENVELOPE_S / dt)))
    fig, axes = plt.subplots(3, 2, figsize=(14, 8.5), sharex=True, layout="constrained")
    for j in range(3):
        ax = axes[j, 0]
        ax.plot(t, s["z_hat"][:, j], color=style.JOINT_COLORS[j], linewidth=1.0, label=f"$\\hat z_{{{j + 1}}}$ (joint {j + 1})")
        _run_axis(ax, s, f"$\\hat z_{{{j + 1}}}$ (rad/s²)")
        ax.legend(loc="lower right", fontsize=9)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
        ax = axes[j, 1]
        env = _running_max(s["tau_c"][:, j], n)
        ax.semilogy(t, _positive(env), color=style.JOINT_COLORS[j], linewidth=0.9, label=f"|$\\tau_{{c,{j + 1}}}$|, max over {ENVELOPE_S * 1e3:g} ms")
        arrs = [env]
        if lim is not None and np.isfinite(lim[j]):
            ax.axhline(lim[j], **style.LIMIT, label=f"servo limit {lim[j]:.3g} N·m")
            arrs.append(np.array([lim[j]]))
            use = float(np.nanmax(np.abs(s["tau_c"][t >= t[0] + SPIKE_SKIP_S, j]))) / lim[j] if np.any(
                t >= t[0] + SPIKE_SKIP_S) else np.nan
            ax.text(0.01, 0.03, f"max |τ_c| / limit = {use:.2f} (from {SPIKE_SKIP_S * 1e3:g} ms on)",
                    transform=ax.transAxes, fontsize=8, va="bottom",
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.9))
        _log_limits(ax, *arrs)
        _run_axis(ax, s, f"|$\\tau_{{c,{j + 1}}}$| (N·m, log)")
        ax.legend(loc="upper right", fontsize=8)
    axes[0, 0].set_title("(a) adaptive switching gains $\\hat z$ per joint")
    axes[0, 1].set_title("(b) what $\\hat z$ does to the command: |$\\tau_c$| against the servo limit")
    for ax in axes[2]:
        ax.set_xlabel("time t (s)")
    fig.suptitle(f"{title}: gain adaptation (not in the paper)" + _fault_note(s))
    return fig


def has_measurement(s) -> bool:
    """True where the run saved what the controller saw and it differs from the true state (a profile
    with encoders or a velocity estimate)."""
    return "qd_meas" in s and "q_meas" in s and not (np.array_equal(s["qd_meas"], s["qd"])
                                                   and np.array_equal(s["q_meas"], s["q"]))


def _fig_measurement(s, title):
    """Rows: joints. (a) true and measured qdot, (b) their difference, (c) q_meas - q (encoder + noise)."""
    t = s["t"]
    fig, axes = plt.subplots(3, 3, figsize=(16, 8.5), sharex=True, width_ratios=[1.2, 1, 1], layout="constrained")
    for j in range(3):
        ax = axes[j, 0]
        ax.plot(t, s["qd_meas"][:, j], **style.MEASURED, linewidth=0.6, label="measured (controller's)")
        ax.plot(t, s["qd"][:, j], color=style.BLACK, linestyle="--", linewidth=1.0, label="true")
        _scaled_past_spikes(ax, t, [s["qd"][:, j]], "rad/s")
        _run_axis(ax, s, f"$\\dot q_{{{j + 1}}}$ (rad/s)")
        ax.legend(loc="upper right", fontsize=8)
        for col, (y, lab) in enumerate(((s["qd_meas"][:, j] - s["qd"][:, j], "\\dot q_{meas} - \\dot q"),
                                        (s["q_meas"][:, j] - s["q"][:, j], "q_{meas} - q")), start=1):
            ax = axes[j, col]
            ax.plot(t, y, color=style.JOINT_COLORS[j], linewidth=0.6)
            _scaled_past_spikes(ax, t, [y], "rad/s" if col == 1 else "rad")
            _run_axis(ax, s, f"${lab}$ (rad{'/s' if col == 1 else ''})")
            ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
            late = y[t >= t[0] + 1.0]
            if late.size:
                ax.text(0.99, 0.03, f"rms {np.sqrt(np.nanmean(late ** 2)):.2e} from 1 s", transform=ax.transAxes,
                        ha="right", va="bottom", fontsize=8,
                        bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.9))
    axes[0, 0].set_title("(a) joint velocity: true and as the controller measured it")
    axes[0, 1].set_title("(b) velocity estimation error")
    axes[0, 2].set_title("(c) position measurement error (encoder, noise)")
    for ax in axes[2]:
        ax.set_xlabel("time t (s)")
    fig.suptitle(f"{title}: measured against true joint state" + (f", {s['profile']} profile" if "profile" in s else ""))
    return fig


def profile_figure(ideal: dict, real: dict, out_path, title: str) -> Path:
    """One case under both interface profiles, side by side; rows: joints. (a) tau_c ideal, (b) tau_c
    realistic (the same y-range per joint, servo limits dotted), (c) 50 ms of both, sample by sample: the
    chattering the profile adds; (d) z_hat of both. Writes ``out_path``."""
    a = _validated(ideal, PROFILE_KEYS, "ideal run")
    r = _validated(real, PROFILE_KEYS, "realistic run")
    lim = _limits(r)
    with style.context():
        fig, axes = plt.subplots(3, 4, figsize=(18, 8.5), width_ratios=[1, 1, 0.6, 0.8], layout="constrained")
        for j in range(3):
            axa, axr, axz, axg = axes[j]
            for ax, run, name in ((axa, a, "ideal"), (axr, r, "realistic")):
                ax.plot(run["t"], run["tau_c"][:, j], color=style.JOINT_COLORS[j], linewidth=0.6, label=f"joint {j + 1}, {name}")
                _run_axis(ax, run, f"$\\tau_{{c,{j + 1}}}$ (N·m)")
            _scaled_past_spikes(axr, r["t"], [r["tau_c"][:, j], a["tau_c"][:, j]], "N·m")
            _scaled_past_spikes(axa, a["t"], [a["tau_c"][:, j]], "N·m")
            axa.set_ylim(axr.get_ylim())
            for ax in (axa, axr):
                _draw_limit(ax, lim, j)
                ax.legend(loc="upper right", fontsize=7.5)
            tv = {name: float(np.nansum(np.abs(np.diff(run["tau_c"][:, j])))) for name, run in (("ideal", a), ("realistic", r))}
            axr.text(0.01, 0.03, f"total variation {tv['realistic']:.3g} N·m against {tv['ideal']:.3g} ideal "
                     f"({tv['realistic'] / max(tv['ideal'], 1e-30):.0f}×)", transform=axr.transAxes, fontsize=8,
                     bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.9))
            win = _zoom_window(r["t"])
            wa = _zoom_window(a["t"])
            axz.plot(a["t"][wa], a["tau_c"][wa, j], color=style.BLACK, linestyle="--", linewidth=1.2, label="ideal")
            axz.plot(r["t"][win], r["tau_c"][win, j], color=style.VERMILLION, linestyle="-", marker=".", markersize=3,
                     linewidth=0.7, label="realistic")
            axz.grid(True, alpha=0.35)
            axz.legend(loc="upper right", fontsize=7.5)
            axg.plot(a["t"], a["z_hat"][:, j], color=style.BLACK, linestyle="--", linewidth=1.1, label="ideal")
            axg.plot(r["t"], r["z_hat"][:, j], color=style.VERMILLION, linestyle="-", linewidth=1.1, label="realistic")
            _run_axis(axg, r, f"$\\hat z_{{{j + 1}}}$ (rad/s²)")
            axg.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
            axg.legend(loc="lower right", fontsize=7.5)
        axes[0, 0].set_title("(a) $\\tau_c$, ideal profile")
        axes[0, 1].set_title("(b) $\\tau_c$, realistic profile (dotted: servo limit)")
        axes[0, 2].set_title("(c) 50 ms, sample by sample")
        axes[0, 3].set_title("(d) adaptive gain $\\hat z$")
        for ax in axes[2]:
            ax.set_xlabel("time t (s)")
        fig.suptitle(title)
    return save_figure(fig, Path(out_path))


#: per-run figures: file suffix -> (builder, whether it applies to a run)
FIGURES = {
    "torques": (_fig_torques, None),
    "joints": (_fig_joints, None),
    "path": (_fig_path, None),
    "position": (lambda s, title: _fig_cartesian(s, title, "p", "p", "m", "15-17"), None),
    "velocity": (lambda s, title: _fig_cartesian(s, title, "v", "v", "m/s", "18-20"), None),
    "acceleration": (lambda s, title: _fig_cartesian(s, title, "acc", "a", "m/s²", "21-23", noisy=True), None),
    "orientation": (_fig_orientation, None),
    "angle": (_fig_angle, None),
    "adaptation": (_fig_adaptation, None),
    "measurement": (_fig_measurement, has_measurement),
}


def run_figure(series: dict, name: str, title: str = "run"):
    """The matplotlib Figure ``name`` (a key of ``FIGURES``) of one run, unsaved (the caller closes it)."""
    s = _validated(series, RUN_KEYS, optional=OPTIONAL_KEYS)
    builder, _ = FIGURES[name]
    with style.context():
        return builder(s, title)


def run_figures(series: dict, title: str, out_dir, prefix: str) -> list[Path]:
    """Write the figures of one run (see the module docstring) into ``out_dir``; return their paths.

    ``series``: dict of arrays (``SERIES_KEYS``; those of ``RUN_KEYS`` are required, ``OPTIONAL_KEYS`` and
    ``META_KEYS`` used where present), ``title`` names the run in every figure title (e.g. "case2 (mjx)"),
    ``prefix`` starts every file name. Raises ValueError naming a missing key or a wrongly shaped array.
    """
    s = _validated(series, RUN_KEYS, optional=OPTIONAL_KEYS)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, (builder, applies) in FIGURES.items():
        if applies is not None and not applies(s):
            continue
        with style.context():
            fig = builder(s, title)
        paths.append(save_figure(fig, out / f"{prefix}_{name}.png"))
    return paths


def read_series(path) -> dict:
    """The arrays of a saved run (``<name>_<engine>.npz`` of asmc reproduce / validate --save-series, or any
    npz with ``RUN_KEYS``), checked; ValueError in one line for a missing, unreadable or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{str(path)!r}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile.BadZipFile, OSError, ValueError (pickled objects)
        raise ValueError(f"{str(path)!r} is not a readable .npz of arrays ({type(exc).__name__}: {exc})") from None
    missing = [k for k in RUN_KEYS if k not in raw]
    if missing:
        raise ValueError(f"{str(path)!r} is not a saved run: missing key(s) {', '.join(missing)} (a run's npz from "
                         "asmc reproduce or asmc validate --save-series has them)")
    _validated(raw, RUN_KEYS, what=repr(str(path)), optional=OPTIONAL_KEYS)
    return raw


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
    with style.context():
        fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(11, 8), sharex=True, layout="constrained")
        _comparison_axes(fig, ax0, ax1, data, styles)
    fig.suptitle(title)
    return save_figure(fig, Path(out_path))


def _comparison_axes(fig, ax0, ax1, data, styles):
    eps, ens = [], []
    t_lo, t_end = np.inf, -np.inf
    for k, (name, s) in enumerate(data.items()):
        t = s["t"]
        t_lo, t_end = min(t_lo, t[0]), max(t_end, _t_end(t))
        ep, en = position_error(s), np.abs(orientation_error(s))
        eps.append(ep)
        ens.append(en)
        line = {**style.series(k), "linewidth": 0.9, **((styles or {}).get(name, {}))}
        ax0.semilogy(t, _positive(ep), label=f"{name} (max {np.nanmax(ep):.2e} m)", **line)
        ax1.semilogy(t, _positive(en), label=f"{name} (max {np.nanmax(en):.2e} rad)", **line)
    tt = np.array([t_lo, t_end])
    for ax, arrs, lab, what in ((ax0, eps, "$e_p = |p_d - p|$ (m, log scale)", "(a) position error"),
                                (ax1, ens, "$|e_n|$ (rad, log scale)", "(b) orientation error")):
        _log_limits(ax, *arrs)
        _time_axis(ax, tt, lab, t_end=t_end)
        ax.set_title(what)
        ax.legend(loc="best", fontsize=9)
    ax1.set_xlabel("time t (s)")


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
    import matplotlib.patheffects as pe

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
    from matplotlib.colors import LogNorm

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
