"""``asmc accuracy``: integrators and physics timesteps against a converged reference (``experiments.accuracy``)."""

from __future__ import annotations

from pathlib import Path

from asmc_jax.commands import arguments as a
from asmc_jax.experiments import accuracy
from asmc_jax.model import robot
from asmc_jax.sim.step import SimConfig

COMMAND = "accuracy"
HELP = "integrators and physics timesteps against a converged reference, on the sweep's statistics"
DESCRIPTION = """\
Samples --n scenarios from the sweep's distribution under each --profiles and
runs every --settings (INTEGRATOR:SUBSTEPS:FRICTION) in MJX at --precision
against the --reference setting in float64. Compares p50, p90, p99 of
ep_max_after_1s, iae_p, tau_rms, tau_tv and the lost and diverged counts with
the reference's, and names the cheapest setting (measured run seconds) within
2% on all of them, leaving out those that the reference setting itself (when
it is among --settings) does not reproduce within 2% at --precision. Writes accuracy.json, accuracy.md, metrics.npz and parts/
(--resume reuses the finished runs there and runs a damaged one again). A
part made with another --n, --seed, sampling, simulation or gains is refused,
naming the field, and a folder holding a run is refused without --resume."""
EXAMPLE = "asmc accuracy --n 256 --horizon 10 --out runs/accuracy"


def add_arguments(parser) -> None:
    a.add_out(parser, COMMAND, "accuracy.json, accuracy.md, metrics.npz, parts/")
    parser.add_argument("--n", type=int, default=256, help="number of sampled scenarios")
    a.add_seed(parser, 0)
    a.add_gains(parser)
    parser.add_argument("--profiles", nargs="+", choices=a.profile_names(), default=["ideal", "realistic"],
                        metavar="NAME", help="interface profiles of the scenarios")
    parser.add_argument("--settings", nargs="+", default=list(accuracy.DEFAULT_SETTINGS), metavar="I:S:F",
                        help="candidate settings, INTEGRATOR:SUBSTEPS:FRICTION")
    parser.add_argument("--reference", default=accuracy.DEFAULT_REFERENCE, metavar="I:S:F",
                        help="the converged reference setting (run in float64)")
    a.add_precision(parser, "float32", "of the candidates")
    parser.add_argument("--resume", action="store_true",
                        help="reuse the finished runs in --out/parts (of the same configuration only)")
    a.add_sampling(parser)
    g = parser.add_argument_group("simulation")
    a.add_model(g)
    d = SimConfig()
    g.add_argument("--horizon", type=float, default=d.horizon, metavar="S", help="simulated time, s")
    g.add_argument("--control-period", type=float, default=d.control_period, metavar="S",
                   help="controller sample period, s")


def main(args) -> int:
    a.check_min(COMMAND, args, ("n",))
    SimConfig.check_steps(args.horizon, args.control_period)
    base = SimConfig(horizon=args.horizon, control_period=args.control_period)
    sampling = a.sampling_from_args(args, base.horizon)
    gains = a.gains_from_args(args)
    for s in [args.reference] + args.settings:
        accuracy.Setting.parse(s)
    model = robot.load_model(args.model)
    accuracy.accuracy(Path(args.out), model, base, gains, n=args.n, seed=args.seed, sampling=sampling,
                      profiles=tuple(dict.fromkeys(args.profiles)), settings=tuple(dict.fromkeys(args.settings)),
                      reference=args.reference, precision=args.precision, resume=args.resume,
                      command=a.command_line(), log=a.log)
    return 0
