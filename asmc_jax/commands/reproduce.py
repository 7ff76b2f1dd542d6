"""``asmc reproduce``: the paper's simulation study in MJX and C MuJoCo (``experiments.reproduce``)."""

from __future__ import annotations

from pathlib import Path

from asmc_jax.commands import arguments as a
from asmc_jax.experiments import reproduce
from asmc_jax.model import robot
from asmc_jax.scenario import scenarios

COMMAND = "reproduce"
HELP = "the paper's three cases (Section 5) in MJX and C MuJoCo: metrics, report, figures"
DESCRIPTION = """\
The paper's simulation study (Truc et al. 2022, Section 5) with MuJoCo MJX as
the plant: the three cases (or a scenario file) in one vmapped MJX rollout and
again in standard C MuJoCo with the same controller code. Writes metrics.json,
report.md (our metrics beside the paper's), <case>_<engine>.npz time series and
figures/. With --realistic, the cases also run under the realistic interface
profile in both engines, and the ablation (each imperfection alone, MJX)."""
EXAMPLE = "asmc reproduce --out runs/reproduce --realistic"


def add_arguments(parser) -> None:
    a.add_out(parser, COMMAND, "metrics.json, report.md, <case>_<engine>.npz, figures/")
    a.add_gains(parser)
    a.add_scenarios(parser)
    parser.add_argument("--realistic", action="store_true",
                        help="also run the cases under the realistic interface profile (both engines) beside the "
                             "ideal ones, and the ablation (each imperfection alone, MJX)")
    a.add_controller(parser)
    a.add_precision(parser, "float64", "case 1's sub-micrometre errors sit at float32 round-off, and on a CPU "
                                       "float64 costs no time (C MuJoCo is always float64)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    a.add_sim(parser)


def main(args) -> int:
    sim = a.sim_from_args(args)
    model = robot.load_model(args.model)
    cases = scenarios.load_scenarios(args.scenarios)
    gains = a.gains_from_args(args)
    sim = a.resolve_sim(args, sim, cases)
    out = Path(args.out)
    content = reproduce.reproduce(out, model, cases, gains, sim, log=a.log, precision=args.precision,
                                  profile="realistic" if args.realistic else None)
    if not args.no_figures:
        from asmc_jax.plots import reproduce as reproduce_plots  # deferred: matplotlib loads in ~1 s, only when a figure is drawn

        reproduce_plots.draw_figures(out, log=a.log)
    for line in reproduce.summary_lines(content):
        a.log(line)
    log_written(out, content, figures=not args.no_figures)
    return 0


def log_written(out: Path, content: dict, figures: bool) -> None:
    """The last line of a reproduction: what it wrote into ``out`` (``content``: its metrics.json)."""
    n_series = len(content["runs"]) + len(content.get("realistic", {}).get("runs", []))  # one file per run
    a.log(f"wrote {out}/metrics.json, report.md, {n_series} time series" + (", figures/" if figures else ""))
