"""The figure of ``asmc worst-case``: what the search did and what it found.

(a) each start's ep_max after 1 s per ascent step (the worst start bold; the Monte Carlo rival's worst, where
run, as a line); (b) the worst start's path through the box, each varied value as a fraction of its range;
(c) the worst run's Cartesian error in both engines against the 10 mm line of a lost run; (d) its commanded
torques against the servo limit (C MuJoCo where it ran).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from asmc_jax import style
from asmc_jax.plots.common import log_limits, save_figure, time_axis
from asmc_jax.sim import series as sr
from asmc_jax.sim.metrics import LOST_TOL
from asmc_jax.tuning.worst_case import SIZES, ranked

#: How each varied value is labelled in panel (b), one per entry.
_LABELS = {"lam": "lambda", "mass_scale": "mass", "com_scale": "com", "inertia_scale": "inertia",
           "friction_scale": "friction"}


def _labels(vary) -> list[str]:
    return [f"{_LABELS[v]}{'' if SIZES[v] == 1 else k + 1}" for v in vary for k in range(SIZES[v])]


def worst_case_figure(content: dict, validate_dir: Path, path: Path) -> Path:
    """``content``: worst_case.json's; ``validate_dir``: the re-run's folder (its saved series)."""
    spec, trace = content["spec"], content["trace"]
    eps = np.array([t["ep_max_after_1s"] for t in trace], np.float64) * 1e3  # (steps + 1, starts), mm
    steps = [t["step"] for t in trace]
    order = ranked(content)
    worst = order[0]
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), constrained_layout=True)
    ax = axes[0, 0]
    for i in range(eps.shape[1]):
        bold = i == worst["start"]
        ax.plot(steps, eps[:, i], "-o", ms=3, lw=2.2 if bold else 0.9, color=style.VERMILLION if bold else style.GREY,
                label=f"start {i} (worst)" if bold else ("other starts" if i == (1 if worst["start"] == 0 else 0) else None))
    mc = content.get("monte_carlo")
    if mc and mc.get("worst"):
        ax.axhline(mc["worst"]["ep_max_after_1s"] * 1e3, color=style.BLUE, ls="--", lw=1.2,
                   label=f"Monte Carlo worst of {mc['n']:,}")
    ax.axhline(LOST_TOL * 1e3, **style.LIMIT, label="lost (10 mm)")
    ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("ascent step")
    ax.set_ylabel("ep_max after 1 s (mm)")
    ax.set_title(f"(a) {eps.shape[1]} starts, {content['rollout_equivalents']:,} rollout-equivalents", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.35)

    ax = axes[0, 1]
    lo = np.array([t["point"][worst["start"]] for t in trace], np.float64)
    box = dict((k, tuple(v)) for k, v in spec["box"].items())
    lo_hi = np.array([box[v] for v in spec["vary"] for _ in range(SIZES[v])], np.float64)
    frac = (lo - lo_hi[:, 0]) / (lo_hi[:, 1] - lo_hi[:, 0])
    for k, label in enumerate(_labels(spec["vary"])):
        ax.plot(steps, frac[:, k], color=style.PALETTE[k % len(style.PALETTE)],
                ls=style.DASHES[(k // len(style.PALETTE)) % len(style.DASHES)], marker=style.MARKERS[k % 7], ms=3,
                label=label)
    ax.axvline(worst["step"], color="k", lw=0.8, ls=":")
    ax.set_ylim(-0.05, 1.05)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("ascent step")
    ax.set_ylabel("position in its range (0: low end, 1: high end)")
    ax.set_title(f"(b) start {worst['start']} through the box (worst at step {worst['step']}, demand ratio "
                 f"{worst['demand_ratio']:.2f})", fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, alpha=0.35)

    runs = {}
    for engine in ("mujoco", "mjx"):
        f = sr.path(validate_dir, "worst0", engine)
        if f.is_file():
            runs[engine] = sr.load(f)
    ax = axes[1, 0]
    names = {"mujoco": "C MuJoCo", "mjx": "MJX"}
    for engine, run in runs.items():
        e = np.linalg.norm(run["p"] - run["p_des"], axis=1) * 1e3
        ax.plot(run["t"], e, lw=1.0, color=style.VERMILLION if engine == "mujoco" else style.BLUE,
                ls="-" if engine == "mujoco" else "--", label=names[engine])
    if runs:
        t = next(iter(runs.values()))["t"]
        ax.axhline(LOST_TOL * 1e3, **style.LIMIT, label="10 mm")
        ax.set_yscale("log")
        log_limits(ax, *(np.linalg.norm(r["p"] - r["p_des"], axis=1) * 1e3 for r in runs.values()))
        time_axis(ax, t, "e_p (mm)")
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=8)
    ax.set_title("(c) the worst plant (worst0): Cartesian error", fontsize=10)

    ax = axes[1, 1]
    run = runs.get("mujoco") or runs.get("mjx")
    if run is not None:
        tau = run.get("tau_cmd", run["tau_c"])
        for j in range(3):
            ax.plot(run["t"], tau[:, j], lw=0.8, color=style.JOINT_COLORS[j], ls=style.JOINT_DASHES[j],
                    label=f"joint {j + 1}")
        if "torque_limit" in run:
            for j, lim in enumerate(np.asarray(run["torque_limit"], np.float64).ravel()):
                if np.isfinite(lim):
                    ax.axhline(lim, color=style.JOINT_COLORS[j], ls=":", lw=0.8)
                    ax.axhline(-lim, color=style.JOINT_COLORS[j], ls=":", lw=0.8)
        time_axis(ax, run["t"], "commanded torque (N m)")
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=8)
    ax.set_title("(d) the worst plant: commanded torque (servo limits dotted)"
                 + (" in C MuJoCo" if "mujoco" in runs else ""), fontsize=10)
    fig.suptitle(f"asmc worst-case: worst feasible ep_max after 1 s {worst['ep_max_after_1s'] * 1e3:.3g} mm "
                 f"({spec['profile']} profile, {content['sim']['horizon']:g} s)", fontsize=11)
    return save_figure(fig, path)
