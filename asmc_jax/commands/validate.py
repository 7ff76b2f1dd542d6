"""``asmc validate``: any gains on any scenarios in MJX and/or C MuJoCo (``experiments.validate``)."""

from __future__ import annotations

from pathlib import Path

from asmc_jax.commands import arguments as a
from asmc_jax.drivers.engines import ENGINES
from asmc_jax.experiments import validate
from asmc_jax.model import robot
from asmc_jax.scenario import scenarios

COMMAND = "validate"
HELP = "any gains on any scenarios in MJX and/or standard C MuJoCo, with their agreement"
DESCRIPTION = """\
Runs gains (the paper's, a committed set or a file) on scenarios (the paper's
three cases or a scenario file) in MJX, in standard C MuJoCo, or both side by
side. Prints and writes to report.md a row per scenario (tracking, torque,
lost / recovered / diverged) and, with both engines, their agreement: q_maxdiff,
the worst metric's relative difference and, where they part, when and why (an
encoder count flip, chattering, round-off growth, divergence). metrics.json
holds every record (the schema of asmc reproduce)."""
EXAMPLE = "asmc validate --gains basmc_hybrid --scenarios paper --engine both --profile realistic"


def add_arguments(parser) -> None:
    a.add_out(parser, COMMAND, "metrics.json, report.md (and <name>_<engine>.npz with --save-series)")
    a.add_gains(parser)
    a.add_scenarios(parser)
    parser.add_argument("--engine", choices=ENGINES + ("both",), default="both", help="plant engine(s)")
    a.add_profile(parser)
    a.add_controller(parser)
    a.add_precision(parser, "float64", "C MuJoCo is always float64")
    parser.add_argument("--save-series", action="store_true", help="also write <name>_<engine>.npz time series")
    a.add_sim(parser)


def main(args) -> int:
    sim = a.sim_from_args(args)
    model = robot.load_model(args.model)
    cases = a.with_profile(scenarios.load_scenarios(args.scenarios), args.profile)
    gains = a.gains_from_args(args)
    sim = a.resolve_sim(args, sim, cases)
    validate.validate(Path(args.out), model, cases, gains, sim, engine=args.engine, precision=args.precision,
                      save_series=args.save_series, log=a.log)
    return 0
