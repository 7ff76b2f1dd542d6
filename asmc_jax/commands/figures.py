"""``asmc figures``: the committed figures of docs/figures from the runs behind them (``plots.docs_figures``)."""

from __future__ import annotations

from pathlib import Path

from asmc_jax.commands import arguments as a
from asmc_jax.commands.reproduce import log_written
from asmc_jax.control.gains import paper_gains
from asmc_jax.errors import InputError
from asmc_jax.experiments import reproduce
from asmc_jax.model import robot
from asmc_jax.scenario import scenarios
from asmc_jax.sim.step import SimConfig

COMMAND = "figures"
HELP = "regenerate the committed figures in docs/figures from the runs behind them, with a manifest"
DESCRIPTION = """\
Regenerates the figures committed under docs/figures from the folders of the
runs behind them, without simulating: errors.png and the case 3 figures (the
clip case3.gif too) from an asmc reproduce --realistic folder (--from DIR;
with no folder at all the reproduction runs first, about two minutes on 2 CPU
cores), the sweep's envelope and distribution (--sweep), the three
controllers' envelope (--envelope), the held-out tuning figure
(--tune-report), the tuning loss (--tune), tuners side by side on one
config (--compare: tune and tune-cmaes folders) and a worst-case search
(--worst-case: worst_case_<folder>.png). Writes manifest.json beside them: per file the command
behind its inputs, the commit and the sha256 of its inputs."""
EXAMPLE = "asmc figures --out docs/figures --from runs/reproduce --sweep runs/sweep --envelope runs/envelope"


def add_arguments(parser) -> None:
    a.add_out(parser, COMMAND, "the figures and manifest.json (docs/figures for the committed ones)")
    parser.add_argument("--from", dest="source", default=None, metavar="DIR",
                        help="an asmc reproduce --realistic folder to draw from; without it the reproduction runs "
                             "first, into --work")
    parser.add_argument("--work", default="runs/figures-reproduce", metavar="DIR",
                        help="where the reproduction runs when --from is not given")
    parser.add_argument("--tune-report", default=None, metavar="DIR",
                        help="an asmc tune-report folder: also draw tuning_heldout.png from its report.json")
    parser.add_argument("--sweep", default=None, metavar="DIR",
                        help="a finished asmc sweep folder: also draw sweep_envelope.png, sweep_ep_distribution.png")
    parser.add_argument("--envelope", default=None, metavar="DIR",
                        help="an asmc envelope folder: also draw envelope_controllers.png")
    parser.add_argument("--tune", default=None, metavar="DIR",
                        help="an asmc tune folder: also draw tuning_loss.png (training and validation loss)")
    parser.add_argument("--worst-case", default=None, metavar="DIR",
                        help="an asmc worst-case folder: also draw worst_case_<its name>.png")
    parser.add_argument("--compare", default=None, nargs="+", metavar="DIR",
                        help="asmc tune and tune-cmaes folders of one config: also draw tuning_cmaes_vs_gradient.png "
                             "(their training and validation loss against rollouts and wall time)")


def main(args) -> int:
    source = args.source
    others = {"sweep": args.sweep, "envelope": args.envelope, "tune_report": args.tune_report, "tune": args.tune,
              "compare": args.compare, "worst_case": args.worst_case}
    if source is None and all(v is None for v in others.values()):
        a.log(f"figures: no --from; running asmc reproduce --realistic into {args.work}")
        content = reproduce.reproduce(Path(args.work), robot.load_model(), scenarios.load_scenarios("paper"),
                                      paper_gains("sat"), SimConfig(), log=a.log, profile="realistic")
        log_written(Path(args.work), content, figures=False)
        source = args.work
    from asmc_jax.plots import docs_figures  # deferred: matplotlib loads in ~1 s, only when a figure is drawn

    try:
        docs_figures.figures(Path(args.out), None if source is None else Path(source), log=a.log, **others)
    except ValueError as exc:
        raise InputError(f"figures: {exc}") from None
    return 0
