"""Figures of one run (counterparts of Figs. 9-30 of Truc et al., Symmetry 2022) and comparisons of runs.

``run_figures(series, title, out_dir, prefix, gains=None)`` writes, for one run (``series``: the dict of
NumPy arrays of a rollout, ``asmc_jax.sim.series``), these PNG files into ``out_dir``:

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
``{prefix}_joints.png``         e, edot, the sliding variable s against the boundary   (none)
                                layer +-h, z_hat, one row per joint
``{prefix}_adaptation.png``     adaptive switching gains z_hat, one row per joint,     (none)
                                rad/s^2
``{prefix}_measurement.png``    measured against true joint state, where the run       (none)
                                saved what the controller saw and it differs
==============================  =====================================================  ==============

``comparison_figure(runs, out_path)`` overlays e_p(t) and |e_n(t)| (both log scale) of several runs;
``profile_figure(ideal, real, out_path, title)`` sets one case's torques under both interface profiles
side by side.

The sliding variable s of the joint-space figure is the controller's own (``controller.sliding_variable``)
with the run's gains: the b and h its file saved (``series.META``), or ``gains`` (a gains set of
``asmc_jax.control.gains``) for a file that saved none; with neither, panel (c) says so and draws no s.

Every PNG is written atomically (``asmc_jax.io.atomic_path``). Errors are desired minus actual.
Dotted vertical lines mark the trajectory's phases (phase 1 to 3 s, hold to 4 s, phase 2 to 10 s).
"""

from __future__ import annotations

from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from asmc_jax import style
from asmc_jax.control.controller import Reference
from asmc_jax.control.controller import sliding_variable as controller_sliding_variable
from asmc_jax.control.gains import Gains
from asmc_jax.plots.common import PHASE_TIMES, POINTS, horizon_end, log_limits, positive, save_figure, time_axis
from asmc_jax.sim import series as sr
from asmc_jax.sim.metrics import wrap_angle

#: keys that ``profile_figure`` needs per run
PROFILE_KEYS = ("t", "tau_c", "z_hat")
#: keys that ``comparison_figure`` needs per run
COMPARISON_KEYS = ("t", "p", "p_des", "phi", "phi_des")
SPIKE_SKIP_S = 0.02  # the y-range of torques and errors is set from this time on (the singular start at O)
ZOOM_S = 0.05  # the sample-by-sample window of the torque figures, s
ENVELOPE_S = 0.05  # running max of |tau_c| against the servo limit, s

JOINT_COLORS = style.JOINT_COLORS
AXIS_COLORS = style.AXIS_COLORS  # x, y: actual curves (light) and errors
DES_COLORS = (style.BLACK, style.BLACK)  # x, y: desired curves (dashed, dash-dot, drawn on top)
DES_DASHES = ("--", "-.")
DES_STYLE = style.DESIRED
ACT = style.VERMILLION
N_ARROWS = 25


# ----------------------------------------------------------------------------------------------------------------
# input
# ----------------------------------------------------------------------------------------------------------------

def _wrapped(x) -> np.ndarray:
    """``metrics.wrap_angle`` of a float64 NumPy array, as one: under x64, so no float32 round-off."""
    with jax.enable_x64(True):
        return np.asarray(wrap_angle(np.asarray(x, dtype=np.float64)))


def position_error(s: dict) -> np.ndarray:
    """e_p = |p_des - p| per sample, m."""
    return np.linalg.norm(s["p_des"] - s["p"], axis=1)


def orientation_error(s: dict) -> np.ndarray:
    """e_n = wrap(phi_des - phi) to (-pi, pi] per sample (``metrics.wrap_angle``), rad."""
    return _wrapped(s["phi_des"] - s["phi"])


def run_gains(s: dict, gains=None):
    """The gains the run's sliding surface is drawn with, or None: the b and h its file saved (``series.META``;
    psi and sigma are not saved, NaN), else ``gains`` (a gains set of ``asmc_jax.control.gains``; one without
    a sliding surface, ctc's, gives None)."""
    if "gain_b" in s and "gain_h" in s:
        nan = np.full(3, np.nan)
        return Gains(b=s["gain_b"], h=s["gain_h"], psi=nan, sigma=nan)
    return gains if hasattr(gains, "b") else None


def checked_run(series: dict, gains=None) -> dict:
    """The checked arrays of one run (``series.checked``), with under "gains" those of ``run_gains``."""
    s = sr.checked(series, sr.REQUIRED, optional=sr.MEASURED)
    s["gains"] = run_gains(s, gains)
    return s


# ----------------------------------------------------------------------------------------------------------------
# drawing helpers
# ----------------------------------------------------------------------------------------------------------------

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

    ax1.semilogy(t, positive(ep), color=ACT, linewidth=0.9, label="$e_p = |p_d - p|$")
    log_limits(ax1, ep)
    time_axis(ax1, t, "$e_p$ (m, log scale)")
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
    time_axis(ax0, t, f"${qty}$ ({unit})")
    ax0.set_title(f"(a) {'end-effector ' + {'p': 'position', 'v': 'velocity', 'a': 'acceleration'}[qty]}, "
                  "desired and actual" + ("  [y-range clipped to 99% of actual samples]" if clipped else ""))
    ax0.legend(loc="best", ncol=2, fontsize=9, framealpha=0.9)

    for i, c in enumerate("xy"):
        ax1.plot(t, err[:, i], color=AXIS_COLORS[i], linestyle=("-", "--")[i], linewidth=0.8,
                 label=f"$e_{{{qty},{c}}}$")
    ax1.axhline(0.0, color="0.3", linewidth=0.6)
    clipped_err = noisy and _robust_ylim(ax1, err, np.zeros(1))
    time_axis(ax1, t, f"error ({unit})")
    ax1.set_title("(b) tracking error, desired - actual"
                  + ("  [y-range clipped to 99% of samples; see (c) for the peaks]" if clipped_err else ""))
    ax1.legend(loc="upper right", ncol=2, fontsize=9)
    ax1.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))

    for i, c in enumerate("xy"):
        ax2.semilogy(t, positive(np.abs(err[:, i])), color=AXIS_COLORS[i], linestyle=("-", "--")[i],
                     linewidth=0.7, alpha=0.85,
                     label=f"$|e_{{{qty},{c}}}|$")
    log_limits(ax2, np.abs(err))
    _annotate_max(ax2, t, np.linalg.norm(err, axis=1), unit)
    time_axis(ax2, t, f"|error| ({unit}, log scale)")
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
    dphi = np.abs(_wrapped(np.diff(s["phi_des"])))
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
    time_axis(ax0, t, "angle (rad)")
    ax0.set_title("(a) angles of the end-effector vectors n and o, desired and actual")
    ax0.legend(loc="center right", ncol=2, fontsize=9)

    ax1.plot(t, en, color=style.PURPLE, linewidth=0.8, label="$e_n = \\mathrm{wrap}(\\varphi_d - \\varphi)$")
    ax1.axhline(0.0, color="0.3", linewidth=0.6)
    time_axis(ax1, t, "$e_n$ (rad)")
    ax1.set_title("(b) orientation error, desired - actual (same for n and o)")
    ax1.legend(loc="upper right", fontsize=9)
    ax1.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))

    ax2.semilogy(t, positive(np.abs(en)), color=style.PURPLE, linewidth=0.7, label="$|e_n|$")
    log_limits(ax2, np.abs(en))
    _annotate_max(ax2, t, np.abs(en), "rad", color=style.PURPLE)
    time_axis(ax2, t, "$|e_n|$ (rad, log scale)")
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
    time_axis(ax, s["t"], ylabel)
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


def sliding_variable(s):
    """(s, e, edot) per sample (N, 3) as the controller saw them: s = b e + edot (``controller.sliding_variable``
    with the run's gains, ``run_gains``; NaN where the run has none), e = q_des - q, from the measured q_meas,
    qd_meas where saved (the realistic profile), else the true q, qd; rad/s, rad, rad/s."""
    q = s.get("q_meas", s["q"])
    qd = s.get("qd_meas", s["qd"])
    ref = Reference(q=s["q_des"], qd=s["qd_des"], qdd=s.get("qdd_des"))
    e = ref.q - q
    gains = s.get("gains")
    if gains is None:
        return np.full_like(e, np.nan), e, ref.qd - qd
    sv, ed = controller_sliding_variable(gains, q, qd, ref)
    return np.asarray(sv, np.float64), e, np.asarray(ed, np.float64)


def _fig_joints(s, title):
    """Rows: joints. (a) e, (b) edot, (c) s against the boundary layer +-h, (d) z_hat."""
    t = s["t"]
    sv, e, ed = sliding_variable(s)
    gains = s.get("gains")
    b, h = (np.full(3, np.nan), np.full(3, np.nan)) if gains is None else (gains.b, gains.h)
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
        if gains is None:
            ax.text(0.5, 0.5, "the run's b, h not saved", transform=ax.transAxes, ha="center", va="center",
                    color="0.4")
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
    surface = (f"b = ({', '.join(f'{x:g}' for x in b)}) 1/s" if gains is not None
               else "b, h not saved with this run: s not drawn (asmc plot --gains gives them)")
    fig.suptitle(f"{title}: joint space, from the {seen}; {surface}" + _fault_note(s))
    return fig


def _running_max(x, n):
    """max over the last n samples (a causal envelope), NaN-aware."""
    x = np.abs(np.asarray(x, np.float64))
    if n <= 1:
        return x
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
        ax.semilogy(t, positive(env), color=style.JOINT_COLORS[j], linewidth=0.9, label=f"|$\\tau_{{c,{j + 1}}}$|, max over {ENVELOPE_S * 1e3:g} ms")
        arrs = [env]
        if lim is not None and np.isfinite(lim[j]):
            ax.axhline(lim[j], **style.LIMIT, label=f"servo limit {lim[j]:.3g} N·m")
            arrs.append(np.array([lim[j]]))
            use = float(np.nanmax(np.abs(s["tau_c"][t >= t[0] + SPIKE_SKIP_S, j]))) / lim[j] if np.any(
                t >= t[0] + SPIKE_SKIP_S) else np.nan
            ax.text(0.01, 0.03, f"max |τ_c| / limit = {use:.2f} (from {SPIKE_SKIP_S * 1e3:g} ms on)",
                    transform=ax.transAxes, fontsize=8, va="bottom",
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.9))
        log_limits(ax, *arrs)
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
    a = sr.checked(ideal, PROFILE_KEYS, "ideal run")
    r = sr.checked(real, PROFILE_KEYS, "realistic run")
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


def run_figure(series: dict, name: str, title: str = "run", gains=None):
    """The matplotlib Figure ``name`` (a key of ``FIGURES``) of one run, unsaved (the caller closes it);
    ``gains`` as in ``run_figures``."""
    s = checked_run(series, gains)
    builder, _ = FIGURES[name]
    with style.context():
        return builder(s, title)


def run_figures(series: dict, title: str, out_dir, prefix: str, gains=None) -> list[Path]:
    """Write the figures of one run (see the module docstring) into ``out_dir``; return their paths.

    ``series``: dict of arrays (``asmc_jax.sim.series``: those of ``REQUIRED``; ``MEASURED`` and ``META`` used
    where present), ``title`` names the run in every figure title (e.g. "case2 (mjx)"), ``prefix`` starts
    every file name; ``gains``: the run's gains set, used where its series saved no b and h (``run_gains``).
    Raises ValueError naming a missing key or a wrongly shaped array.
    """
    s = checked_run(series, gains)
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


def comparison_figure(runs: dict[str, dict], out_path, title: str = "comparison of runs",
                      styles: dict[str, dict] | None = None) -> Path:
    """Overlay e_p(t) and |e_n(t)| (log scales) of several runs, one line per run name; write ``out_path``.

    ``styles`` optionally maps a run name to matplotlib line properties (e.g. color, linestyle), so that
    runs meant to coincide (one case in two engines) can share a colour and differ in dash.
    """
    if not runs:
        raise ValueError("comparison_figure: no runs given")
    data = {name: sr.checked(r, COMPARISON_KEYS, what=f"run {name!r}") for name, r in runs.items()}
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
        t_lo, t_end = min(t_lo, t[0]), max(t_end, horizon_end(t))
        ep, en = position_error(s), np.abs(orientation_error(s))
        eps.append(ep)
        ens.append(en)
        line = {**style.series(k), "linewidth": 0.9, **((styles or {}).get(name, {}))}
        ax0.semilogy(t, positive(ep), label=f"{name} (max {np.nanmax(ep):.2e} m)", **line)
        ax1.semilogy(t, positive(en), label=f"{name} (max {np.nanmax(en):.2e} rad)", **line)
    tt = np.array([t_lo, t_end])
    for ax, arrs, lab, what in ((ax0, eps, "$e_p = |p_d - p|$ (m, log scale)", "(a) position error"),
                                (ax1, ens, "$|e_n|$ (rad, log scale)", "(b) orientation error")):
        log_limits(ax, *arrs)
        time_axis(ax, tt, lab, t_end=t_end)
        ax.set_title(what)
        ax.legend(loc="best", fontsize=9)
    ax1.set_xlabel("time t (s)")


