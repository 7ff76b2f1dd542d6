"""What the figures share: the PNG writer, time axes marked with the trajectory's phases, and log scales that
survive zeros and NaN."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from asmc_jax import style  # noqa: E402
from asmc_jax.control.trajectory import TrajectoryConfig  # noqa: E402
from asmc_jax.io import atomic_path  # noqa: E402

DPI = 120
LOG_FLOOR_DECADES = 6  # a log panel shows at most this many decades below its maximum

_TRAJECTORY = TrajectoryConfig()
#: the trajectory's points (base frame, m) and phase boundaries (end of phase 1, start of phase 2, s)
POINTS = {"O": _TRAJECTORY.point_o, "A": _TRAJECTORY.point_a, "B": _TRAJECTORY.point_b}
PHASE_TIMES = (_TRAJECTORY.phase1_end, _TRAJECTORY.phase2_start)


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` (atomically, ``asmc_jax.io.atomic_path``), close it; the path."""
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


def horizon_end(t) -> float:
    """End of the horizon: samples are t_k = t_0 + k dt, k < N, so N dt (10 s, not 9.999 s)."""
    end = t[0] + len(t) * (t[-1] - t[0]) / max(len(t) - 1, 1)
    return float(np.round(end, 6))  # rounded: float32 times give 9.9999995


def time_axis(ax, t, ylabel: str, t_end: float | None = None):
    """x from the first sample to the horizon's end, ``ylabel``, grids and the phase boundaries (dotted)."""
    ax.set_xlim(t[0], horizon_end(t) if t_end is None else t_end)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.35)
    ax.grid(True, which="minor", alpha=0.12)
    _phases(ax, t)


def positive(x):
    """x with non-positive and non-finite values masked (for log axes)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(np.isfinite(x) & (x > 0), x, np.nan)


def log_limits(ax, *arrays):
    """Log y-limits covering the data, at most LOG_FLOOR_DECADES decades below the maximum."""
    vals = np.concatenate([np.ravel(positive(a)) for a in arrays])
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

