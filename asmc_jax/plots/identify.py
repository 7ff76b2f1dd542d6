"""The figure of ``asmc identify``: each joint's measured angles against the re-simulated ones, and the gap."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from asmc_jax import style
from asmc_jax.plots.common import save_figure


def identify_figure(series: dict, result: dict, path: Path) -> Path:
    """Top row: measured (dots) and re-simulated (line) angle of each joint, rad, over the fitted windows (each
    restarts from its own fitted state: the line breaks there); bottom row: the gap, mrad. The onset is marked."""
    t, meas, sim = (np.asarray(series[k], np.float64) for k in ("t", "q_meas", "q_sim"))
    per = len(t) // max(result["windows"], 1)
    breaks = np.zeros(len(t), bool)
    breaks[::per] = True
    fig, axes = plt.subplots(2, 3, figsize=(13, 6), sharex=True, constrained_layout=True)
    onset = None if result["onset"]["from_start"] else t[0] + result["onset"]["value_s"]
    for j in range(3):
        line = sim[:, j].copy()
        line[breaks] = np.nan  # one line per window
        top, bottom = axes[0, j], axes[1, j]
        top.plot(t, meas[:, j], ".", ms=1.5, color=style.GREY, label="measured")
        top.plot(t, line, "-", lw=1.0, color=style.BLUE, label="re-simulated")
        gap = (sim[:, j] - meas[:, j]) * 1e3
        gap[breaks] = np.nan
        bottom.plot(t, gap, "-", lw=0.8, color=style.VERMILLION)
        est = result["estimates"][f"lambda{j + 1}"]
        top.set_title(f"joint {j + 1}: lambda = {est['value']:.3f} +- {est['half_width']:.3f}"
                      + ("" if est["identifiable"] else " (not identifiable)"), fontsize=10)
        top.set_ylabel("q (rad)")
        bottom.set_ylabel("re-simulated - measured (mrad)")
        bottom.set_xlabel("t (s)")
        for ax in (top, bottom):
            ax.grid(True, alpha=0.35)
            if onset is not None:
                ax.axvline(onset, color="k", ls="--", lw=0.8, label="onset" if ax is top else None)
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(f"asmc identify: residual RMS {result['residual_rms_rad'] * 1e3:.3g} mrad, "
                 f"friction scale {result['estimates']['friction_scale']['value']:.3f}", fontsize=11)
    return save_figure(fig, path)
