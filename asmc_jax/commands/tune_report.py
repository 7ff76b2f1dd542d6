"""``asmc tune-report``: tuned gains against the paper's on held-out scenarios (``asmc_jax.tuning.report``)."""

from __future__ import annotations

import math
from pathlib import Path

from asmc_jax import data
from asmc_jax.commands import arguments as a
from asmc_jax.errors import InputError
from asmc_jax.model import robot
from asmc_jax.scenario.scenarios import check_seed
from asmc_jax.sim.step import SimConfig
from asmc_jax.tuning import report

COMMAND = "tune-report"
HELP = "tuned gains against the paper's on held-out scenarios in C MuJoCo"
DESCRIPTION = """\
Runs each gains set, and the baselines (the paper's gains and the fixed-gain
SMC at its defaults), with both saturations (tanh, what the tuner saw, and the
paper's sat) on N held-out scenarios (their own seed, never seen by the tuner)
in standard C MuJoCo. Writes report.json, report.md (medians and p90 of
iae_p, tau_rms, tau_tv, ratios to the paper's gains, lost / not recovered /
infeasible / diverged counts, the tuning targets) and heldout.png. Each --gains value is
[LABEL=]FILE|NAME; the label defaults to the file's folder (for
.../gains.json), its stem, or the name."""
EXAMPLE = "asmc tune-report --gains basmc_hybrid mine=runs/tune/gains.json --n 64"


def add_arguments(parser) -> None:
    parser.add_argument("--gains", nargs="+", required=True, metavar="[LABEL=]FILE|NAME",
                        help="the gains sets to compare with the paper's, space-separated: each a gains JSON file or "
                             "the name of a committed gains file in tuning/gains/ (one of "
                             f"{', '.join(data.gains_names())}), with an optional LABEL=")
    a.add_out(parser, COMMAND, "report.md, report.json, heldout.png")
    parser.add_argument("--n", type=int, default=64, help="held-out scenarios")
    parser.add_argument("--seed", type=int, default=2024, metavar="N", help="PRNG seed of the held-out scenarios")
    parser.add_argument("--profile", choices=a.profile_names(), default="realistic",
                        help="interface profile of every held-out scenario")
    parser.add_argument("--horizon", type=float, default=10.0, metavar="S", help="simulated time, s")
    a.add_model(parser)


def main(args) -> int:
    if args.n < 1:
        raise InputError(f"tune-report.n: must be an integer >= 1, got {args.n}")
    check_seed(args.seed, "tune-report.seed")
    if not (math.isfinite(args.horizon) and args.horizon > 0):
        raise InputError(f"tune-report.horizon: must be a finite number > 0, got {args.horizon}")
    SimConfig.check_steps(args.horizon, SimConfig.control_period, "tune-report")
    gains = report.gains_sets(args.gains)
    model = robot.load_model(args.model)
    out = Path(args.out)
    content = report.run(out, model, gains, n=args.n, seed=args.seed, profile=args.profile, horizon=args.horizon,
                         log=a.log)
    from asmc_jax.plots import tuning as tuning_plots  # deferred: matplotlib loads in ~1 s, only when a figure is drawn

    tuning_plots.heldout_figure(content, out / "heldout.png")
    for line in report.summary_lines(content):
        a.log(line)
    a.log(f"wrote {out}/report.md (the targets each set missed), report.json, heldout.png")
    return 0
