"""Command line: ``asmc reproduce``, ``asmc validate``, ``asmc scenarios``, ``asmc convergence``.

Bad input (a missing or malformed model, scenario or gains file, a value out of range) ends the command
with a one-line ``asmc: error: ...`` naming the field and the allowed range, exit code 2, before
anything is compiled.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from asmc_jax.errors import InputError


def _add_sim_args(p: argparse.ArgumentParser):
    from asmc_jax.rollout import SimConfig

    d = SimConfig()
    p.add_argument("--model", default=None, help="MJCF file of the robot (default: mjcf/serpent1.xml)")
    p.add_argument("--horizon", type=float, default=d.horizon, help=f"simulated time, s (default {d.horizon:g})")
    p.add_argument("--control-period", type=float, default=d.control_period,
                   help=f"controller sample period, s (default {d.control_period:g})")
    p.add_argument("--substeps", type=int, default=d.physics_substeps,
                   help=f"physics steps per control period (default {d.physics_substeps})")
    p.add_argument("--integrator", default=d.integrator, help=f"rk4 | euler | implicitfast (default {d.integrator})")
    p.add_argument("--friction-integration", default=d.friction,
                   help=f"explicit | implicit (euler/implicitfast only; default {d.friction})")


def _sim_from_args(args):
    from asmc_jax.rollout import SimConfig

    return SimConfig(horizon=args.horizon, control_period=args.control_period, physics_substeps=args.substeps,
                     integrator=args.integrator, friction=args.friction_integration)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="asmc", description="ASMC under actuator torque degradation, on MuJoCo MJX.")
    sub = parser.add_subparsers(dest="command", required=True)

    rep = sub.add_parser("reproduce", help="the paper's three cases (Section 5) in MJX: metrics, report, figures")
    rep.add_argument("--out", default="runs/paper", help="output folder (default runs/paper)")
    rep.add_argument("--gains", default="paper", help="gains JSON file, or 'paper' (default)")
    rep.add_argument("--scenarios", default="paper", help="scenario JSON file, or 'paper' (default: the three cases)")
    rep.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    rep.add_argument("--precision", choices=("float64", "float32"), default="float64",
                     help="float64 (default: case 1's sub-micrometre errors sit at float32 round-off, and on a "
                          "CPU it costs no time) or float32 (the GPU default)")
    _add_sim_args(rep)

    val = sub.add_parser("validate", help="any gains on any scenarios in MJX and/or standard C MuJoCo, with agreement")
    val.add_argument("--gains", default="paper", help="gains JSON file, or 'paper' (default)")
    val.add_argument("--scenarios", default="paper", help="scenario JSON file, or 'paper' (default: the three cases)")
    val.add_argument("--engine", choices=("mujoco", "mjx", "both"), default="both", help="plant engine(s) (default both)")
    val.add_argument("--out", required=True, help="output folder")
    val.add_argument("--precision", choices=("float64", "float32"), default="float64",
                     help="MJX precision (C MuJoCo is always float64); default float64")
    val.add_argument("--save-series", action="store_true", help="also write <name>_<engine>.npz time series")
    _add_sim_args(val)

    smp = sub.add_parser("scenarios", help="write N random scenarios (seeded) to a scenario file")
    smp.add_argument("--n", type=int, required=True, help="number of scenarios")
    smp.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    smp.add_argument("--out", required=True, help="scenario JSON file to write")
    smp.add_argument("--prefix", default="s", help="scenario name prefix (default 's': s0, s1, ...)")
    smp.add_argument("--lam-lo", type=float, default=0.3, help="lambda_i ~ U[lam_lo, 1] (default 0.3)")
    smp.add_argument("--scale-range", type=float, nargs=2, default=(0.8, 1.2), metavar=("LO", "HI"),
                     help="mass/com/inertia scales ~ U[LO, HI] per link (default 0.8 1.2)")
    smp.add_argument("--friction-range", type=float, nargs=2, default=(0.0, 2.0), metavar=("LO", "HI"),
                     help="friction_scale ~ U[LO, HI] (default 0 2)")
    smp.add_argument("--fault-time-range", type=float, nargs=2, default=(0.0, 0.0), metavar=("LO", "HI"),
                     help="fault_time ~ U[LO, HI] s (default 0 0: faults from the start)")

    conv = sub.add_parser("convergence", help="timestep-convergence check of the paper's cases (float64 and float32)")
    conv.add_argument("--out", default="runs/convergence", help="output folder (default runs/convergence)")
    _add_sim_args(conv)
    return parser


def cmd_reproduce(args) -> int:
    from asmc_jax import controller, robot, scenarios

    sim = _sim_from_args(args)
    model = robot.load_model(args.model)
    cases = scenarios.load_scenarios(args.scenarios)
    gains = controller.load_gains(args.gains)
    from sweeps.paper import reproduce

    reproduce(Path(args.out), model, cases, gains, sim, figures=not args.no_figures, log=_log,
              precision=args.precision)
    return 0


def cmd_validate(args) -> int:
    from asmc_jax import controller, robot, scenarios

    sim = _sim_from_args(args)
    model = robot.load_model(args.model)
    cases = scenarios.load_scenarios(args.scenarios)
    gains = controller.load_gains(args.gains)
    from sweeps.validate import validate

    validate(Path(args.out), model, cases, gains, sim, engine=args.engine, precision=args.precision,
             save_series=args.save_series, log=_log)
    return 0


def cmd_scenarios(args) -> int:
    import jax

    from asmc_jax import scenarios

    cfg = scenarios.SamplingConfig(lam_lo=args.lam_lo, scale_range=tuple(args.scale_range),
                                   friction_range=tuple(args.friction_range),
                                   fault_time_range=tuple(args.fault_time_range))
    drawn = scenarios.sample(jax.random.key(args.seed), args.n, cfg, args.prefix)
    scenarios.save_scenarios(drawn, args.out)
    _log(f"wrote {len(drawn)} scenarios to {args.out} (seed {args.seed})")
    return 0


def cmd_convergence(args) -> int:
    from asmc_jax import robot

    sim = _sim_from_args(args)
    model = robot.load_model(args.model)
    from sweeps.convergence import convergence

    convergence(Path(args.out), model, sim, log=_log)
    return 0


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


COMMANDS = {"reproduce": cmd_reproduce, "validate": cmd_validate, "scenarios": cmd_scenarios,
            "convergence": cmd_convergence}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except InputError as exc:  # ModelError, ScenarioError and config errors: one line, no traceback
        print(f"asmc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("asmc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
