"""``asmc scenarios``: draw N seeded random scenarios (``scenarios.sample``) and write them to a scenario file.

The file is the input of ``asmc validate --scenarios``, ``asmc sweep --scenarios`` and
``asmc reproduce --scenarios``; scenario i is drawn from ``fold_in(key(seed), i)`` alone, as in a sweep.
"""

from __future__ import annotations

import jax

from asmc_jax.commands import arguments as a
from asmc_jax.scenario import scenarios

COMMAND = "scenarios"
HELP = "write N random scenarios (seeded) to a scenario file"
DESCRIPTION = """\
Draws N random scenarios from the seed (faults lambda_i, mass / com / inertia
scales, friction scale, fault time, each with its own noise seed) and writes
them to a scenario JSON file, named PREFIX0, PREFIX1, ... The same seed and
sampling flags give the scenarios of asmc sweep --n N. --profile realistic
writes them under the realistic interface profile (the one the recommended
gains were tuned for); without it they are ideal, as a sweep's default."""
EXAMPLE = "asmc scenarios --n 64 --seed 1 --profile realistic --out runs/s64.json"


def add_arguments(parser) -> None:
    parser.add_argument("--n", type=int, required=True, help="number of scenarios")
    parser.add_argument("--out", required=True, metavar="FILE", help="scenario JSON file to write")
    parser.set_defaults(out_kind="file")
    a.add_seed(parser, 0)
    parser.add_argument("--prefix", default="s", help="scenario name prefix: PREFIX0, PREFIX1, ...")
    a.add_sampling(parser)
    a.add_profile(parser, "drawn scenario")


def main(args) -> int:
    cfg = a.sampling_from_args(args)
    drawn = a.with_profile(scenarios.sample(jax.random.key(args.seed), args.n, cfg, args.prefix), args.profile)
    scenarios.save_scenarios(drawn, args.out)
    a.log(f"wrote {len(drawn)} scenarios to {args.out} (seed {args.seed}, {args.profile or 'ideal'} profile)")
    return 0
