"""``asmc plot``: every per-run figure of saved time series (``plots.saved``), nothing simulated."""

from __future__ import annotations

from asmc_jax.commands import arguments as a
from asmc_jax.errors import InputError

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
    return 0
