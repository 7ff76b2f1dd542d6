"""``asmc convergence``: the timestep-convergence check of the paper's cases (``experiments.convergence``)."""

from __future__ import annotations

from pathlib import Path

from asmc_jax.commands import arguments as a
from asmc_jax.experiments import convergence
from asmc_jax.model import robot

COMMAND = "convergence"
HELP = "timestep-convergence check of the paper's cases (float64 and float32)"
DESCRIPTION = """\
Runs the paper's three cases with the simulation flags and again with twice the
physics substeps (the physics timestep halved, the control period unchanged),
in float64 and in float32. Writes convergence.json and convergence.md; a
relative change of 5% or more of any metric in float64 fails the check."""
EXAMPLE = "asmc convergence --integrator rk4 --substeps 2"


def add_arguments(parser) -> None:
    a.add_out(parser, COMMAND, "convergence.json, convergence.md")
    a.add_sim(parser)


def main(args) -> int:
    sim = a.sim_from_args(args)
    model = robot.load_model(args.model)
    convergence.convergence(Path(args.out), model, sim, log=a.log)
    return 0
