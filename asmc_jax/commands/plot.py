"""``asmc plot``: every per-run figure of saved time series (``plots.saved``), nothing simulated."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from asmc_jax.commands import arguments as a
from asmc_jax.errors import InputError
from asmc_jax.sim import metrics, oscillation
from asmc_jax.sim import series as sr
from asmc_jax.sim.step import SimConfig

COMMAND = "plot"
HELP = "every per-run figure of saved time series (reproduce, validate --save-series): no re-simulation"
DESCRIPTION = """\
Draws every per-run figure of saved runs: torques with the servo limits and a
50 ms sample-by-sample window (chattering), the joint-space figure (e, edot,
the sliding variable s against the boundary layer +-h, z_hat), the path,
position, velocity, acceleration, orientation and angle (cf. the paper's Figs.
9-30), adaptation (z_hat against |tau_c| and the servo limit) and, for runs
that saved what the controller measured, measured against true joint state.
Each RUN is a <name>_<engine>.npz of asmc reproduce or asmc validate
--save-series, or a reproduce folder (all its figures). Nothing is simulated:
a run's figures take seconds. With several npz files, errors.png compares them."""
EXAMPLE = "asmc plot runs/reproduce/case3_realistic_mjx.npz --out runs/plot"


def add_arguments(parser) -> None:
    parser.add_argument("runs", nargs="+", metavar="RUN", help="a run's .npz file or a reproduce folder")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="output folder; without it figures/ beside each run (a folder's figures/ for a folder)")
    parser.set_defaults(out_kind="folder")
    parser.add_argument("--gains", default=None, metavar="paper|NAME|FILE",
                        help="the gains of runs whose file saved no b and h (a file of asmc reproduce or validate "
                             "saves its own, which win): " + a.gains_help())


def main(args) -> int:
    from asmc_jax.plots import saved  # deferred: matplotlib loads in ~1 s, only when a figure is drawn

    try:
        saved.plot(args.runs, args.out, log=a.log, gains=None if args.gains is None else a.gains_from_args(args))
    except ValueError as exc:
        raise InputError(f"plot: {exc}") from None
    for run in args.runs:
        if Path(run).suffix == ".npz":
            a.log(f"plot: {Path(run).name}: {findings(sr.load(run))}")
    return 0


def findings(run: dict) -> str:
    """What a saved run shows, in one line: its tracking and torque metrics and any oscillation, reduced from
    the series as C MuJoCo's are (``metrics.from_series``, ``oscillation.from_series``)."""
    t = np.asarray(run["t"], np.float64)
    period = float(t[1] - t[0]) if t.size > 1 else SimConfig().control_period
    sim = SimConfig(horizon=round(t.size * period, 9), control_period=period)
    m = {**metrics.from_series(run, sim), **oscillation.from_series(run, sim.settle_time)}
    after = m["ep_max_after_1s"]
    line = (f"ep_max {m['ep_max'] * 1e3:.3g} mm, after 1 s "
            + ("undefined (under 1 s)" if after != after else f"{after * 1e3:.3g} mm")
            + f", iae_p {m['iae_p']:.3g} m s, tau_rms {m['tau_rms']:.3g} N m, tau_tv {m['tau_tv']:.3g} N m")
    if m["oscillating"]:
        line += f"; oscillating: {m['tau_osc']:.2g} N m at {m['tau_osc_hz']:.3g} Hz in tau_c"
    return line
