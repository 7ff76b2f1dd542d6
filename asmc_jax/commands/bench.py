"""``asmc bench``: MJX closed-loop throughput against the C engine, or a tuning iteration (``experiments.bench``)."""

from __future__ import annotations

from asmc_jax.commands import arguments as a
from asmc_jax.errors import InputError
from asmc_jax.experiments import bench
from asmc_jax.model import robot

COMMAND = "bench"
HELP = "throughput: MJX closed loop, C MuJoCo closed loop, mujoco.rollout, gradients"
DESCRIPTION = """\
Physics steps per second, summed over the batch, of the MJX closed loop (at
each --batch, the best reported) beside a bare mjx.step loop of the same model,
batch and steps (a PD law on the hinges; closed_over_bare is the ratio), the
same controller driving C MuJoCo, mujoco.rollout open loop (the C engine's
ceiling) and the gradient of a tracking loss through the MJX rollout. Writes
bench.json. The rollout length is --steps control steps (there is no
--horizon). --profiles ideal realistic measures the MJX closed loop ideal at
every batch size, then realistic at the best, in the same process, with
realistic_cost. --tuning measures a tuning iteration instead; the flags of one
mode are refused in the other."""
EXAMPLE = ("asmc bench --batch 1024 4096 --steps 1000 --profiles ideal realistic\n"
           "  asmc bench --tuning --config realistic --gradient forward reverse --tune-batch 256 1024")


def add_arguments(parser) -> None:
    a.add_out(parser, COMMAND, "bench.json")
    parser.add_argument("--batch", type=int, nargs="+", default=[1024], metavar="N",
                        help="MJX batch size, or several: each is measured and the best reported")
    parser.add_argument("--steps", type=int, default=1000, metavar="N", help="control steps per rollout (its length)")
    parser.add_argument("--profiles", nargs="+", choices=a.profile_names(), default=["ideal"], metavar="NAME",
                        help="interface profiles of the MJX closed loop, ideal and/or realistic (both: ideal at "
                             "every batch size, realistic at the best, with the cost of realistic against ideal)")
    parser.add_argument("--grad-batch", type=int, default=None, metavar="N",
                        help="batch of the gradient measurement; without it min(batch, 256)")
    parser.add_argument("--c-batch", type=int, default=None, metavar="N",
                        help="batch of the C MuJoCo closed loop; without it min(batch, 16)")
    parser.add_argument("--mjx-only", action="store_true",
                        help="measure only the MJX closed loop (e.g. to compare XLA flags)")
    a.add_sim(parser, horizon=False)
    g = parser.add_argument_group("tuning iteration (--tuning)")
    g.add_argument("--tuning", action="store_true",
                   help="measure only one iteration of a tuning config's loss and gradient (seconds per "
                        "iteration, scenario-seconds of gradient per second) at each --gradient and --tune-batch")
    g.add_argument("--config", default="realistic", metavar="NAME|FILE",
                   help="tuning config whose loss is measured")
    g.add_argument("--gradient", nargs="+", choices=("forward", "reverse"), default=["forward", "reverse"],
                   metavar="MODE", help="gradient modes, forward and/or reverse")
    g.add_argument("--tune-batch", type=int, nargs="+", default=[256], metavar="N",
                   help="training batch sizes")
    g.add_argument("--tune-horizon", type=float, default=None, metavar="S",
                   help="horizon of each scenario, s; without it the config's")


#: The flags of each mode: typed in the other, they would be silently ignored.
CLOSED_LOOP_FLAGS = ("--batch", "--steps", "--profiles", "--grad-batch", "--c-batch", "--mjx-only", "--control-period",
                     "--substeps", "--integrator", "--friction-integration")
TUNING_FLAGS = ("--config", "--gradient", "--tune-batch", "--tune-horizon")


def main(args) -> int:
    if args.tuning:
        a.refuse_with(args, COMMAND, CLOSED_LOOP_FLAGS, "--tuning",
                      "a tuning iteration takes its batch, horizon and physics from --config, --tune-batch and "
                      "--tune-horizon")
    else:
        a.refuse_with(args, COMMAND, TUNING_FLAGS, "the closed-loop benchmark (no --tuning)",
                      "only --tuning measures a tuning iteration")
    a.check_min(COMMAND, args, ("batch", "steps", "grad_batch", "c_batch"))
    if args.tuning:
        a.check_min(COMMAND, args, ("tune_batch",))
        model = robot.load_model(args.model)
        cfg = a.tune_config(args, COMMAND)
        horizon = cfg.horizon if args.tune_horizon is None else args.tune_horizon
        if not horizon > 0:
            raise InputError(f"bench.tune_horizon: must be > 0, got {horizon}")
        bench.bench_tuning(args.out, model, cfg, args.gradient, args.tune_batch, horizon, config_name=args.config,
                           log=a.log)
        return 0
    chosen = set(args.profiles)
    profile = "both" if chosen == {"ideal", "realistic"} else chosen.pop()
    sim = a.sim_from_args(args)
    model = robot.load_model(args.model)
    bench.bench(args.out, model, args.batch, args.steps, sim, args.c_batch, args.grad_batch, log=a.log,
                profile=profile, mjx_only=args.mjx_only)
    return 0
