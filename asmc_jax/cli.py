"""Command line: ``asmc reproduce``, ``validate``, ``sweep``, ``envelope``, ``bench``, ``scenarios``,
``convergence``, ``tune``, ``tune-cmaes`` and ``tune-report``.

``--profile ideal|realistic`` (validate, sweep) runs every scenario under that interface profile, its own
field overrides still applying; without it each scenario keeps its own (ideal unless it names one).
``reproduce --profile realistic`` runs the cases ideal and realistic side by side, plus the ablation.
``--controller asmc|smc|ctc`` picks the controller; ``--gains paper`` then means its default gains, and a
gains file naming another controller is an error.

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
    from asmc_jax.sim.step import SimConfig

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


def _add_sampling_args(p: argparse.ArgumentParser):
    p.add_argument("--lam-lo", type=float, default=0.3, help="lambda_i ~ U[lam_lo, 1] (default 0.3)")
    p.add_argument("--scale-range", type=float, nargs=2, default=(0.8, 1.2), metavar=("LO", "HI"),
                   help="mass/com/inertia scales ~ U[LO, HI] per link (default 0.8 1.2)")
    p.add_argument("--friction-range", type=float, nargs=2, default=(0.0, 2.0), metavar=("LO", "HI"),
                   help="friction_scale ~ U[LO, HI] (default 0 2)")
    p.add_argument("--fault-time-range", type=float, nargs=2, default=(0.0, 0.0), metavar=("LO", "HI"),
                   help="fault_time ~ U[LO, HI] s (default 0 0: faults from the start)")


def _add_interface_args(p: argparse.ArgumentParser, what: str = "scenario"):
    p.add_argument("--profile", default=None,
                   help=f"interface profile ideal | realistic for every {what} (its own field overrides still apply; "
                        "default: each scenario's own profile, ideal unless it names one)")
    p.add_argument("--controller", default=None,
                   help="asmc | smc | ctc (default: the controller the gains file names, asmc for 'paper'); "
                        "with --gains paper, that controller's default gains")


def _gains_from_args(args):
    from asmc_jax.control import controller

    return controller.load_gains(args.gains, controller=args.controller)


def _with_profile(cases, profile):
    from asmc_jax.scenario import interface

    if profile is None:
        return cases
    interface.check_profile(profile, "--profile")
    return [c.with_interface(profile) for c in cases]


def _sampling_from_args(args):
    from asmc_jax.scenario import scenarios

    return scenarios.SamplingConfig(lam_lo=args.lam_lo, scale_range=tuple(args.scale_range),
                                    friction_range=tuple(args.friction_range),
                                    fault_time_range=tuple(args.fault_time_range))


def _sim_from_args(args):
    from asmc_jax.sim.step import SimConfig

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
    rep.add_argument("--profile", default=None,
                     help="'realistic': also run the cases under the realistic interface profile (both engines) beside "
                          "the ideal ones, and the ablation (each imperfection alone, MJX); default: ideal only")
    rep.add_argument("--controller", default=None, help="asmc | smc | ctc (default: the gains file's; asmc for 'paper')")
    _add_sim_args(rep)

    val = sub.add_parser("validate", help="any gains on any scenarios in MJX and/or standard C MuJoCo, with agreement")
    val.add_argument("--gains", default="paper", help="gains JSON file, or 'paper' (default)")
    val.add_argument("--scenarios", default="paper", help="scenario JSON file, or 'paper' (default: the three cases)")
    val.add_argument("--engine", choices=("mujoco", "mjx", "both"), default="both", help="plant engine(s) (default both)")
    val.add_argument("--out", required=True, help="output folder")
    val.add_argument("--precision", choices=("float64", "float32"), default="float64",
                     help="MJX precision (C MuJoCo is always float64); default float64")
    val.add_argument("--save-series", action="store_true", help="also write <name>_<engine>.npz time series")
    _add_interface_args(val)
    _add_sim_args(val)

    sw = sub.add_parser("sweep", help="Monte Carlo sweep over faults and plant perturbations (MJX, chunked, resumable)")
    sw.add_argument("--out", required=True, help="output folder")
    sw.add_argument("--n", type=int, default=None, help="number of sampled scenarios (default 1000; not with --scenarios)")
    sw.add_argument("--seed", type=int, default=0, help="PRNG seed of the sampled scenarios (default 0)")
    sw.add_argument("--scenarios", default=None, help="scenario JSON file to run instead of sampling")
    sw.add_argument("--gains", default="paper", help="gains JSON file, or 'paper' (default)")
    sw.add_argument("--chunk-size", type=int, default=None, help="scenarios per compiled chunk (default: fitted to the devices)")
    sw.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    sw.add_argument("--precision", choices=("float32", "float64"), default="float32", help="default float32")
    sw.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    sw.add_argument("--format", choices=("parquet", "npz"), default="parquet", help="results file format (default parquet)")
    _add_interface_args(sw, "sampled or file scenario")
    _add_sampling_args(sw)
    _add_sim_args(sw)

    env = sub.add_parser("envelope", help="fault-tolerance envelope of ASMC, SMC and CTC, ideal and realistic (MJX)")
    env.add_argument("--out", required=True, help="output folder")
    env.add_argument("--n", type=int, default=256, help="number of sampled scenarios (default 256)")
    env.add_argument("--seed", type=int, default=0, help="PRNG seed of the sampled scenarios (default 0)")
    env.add_argument("--controllers", default="asmc,smc,ctc", help="comma-separated (default asmc,smc,ctc)")
    env.add_argument("--profiles", default="ideal,realistic", help="comma-separated (default ideal,realistic)")
    env.add_argument("--chunk-size", type=int, default=None, help="scenarios per compiled chunk (default: fitted)")
    env.add_argument("--precision", choices=("float32", "float64"), default="float32", help="default float32")
    _add_sampling_args(env)
    _add_sim_args(env)

    bn = sub.add_parser("bench", help="throughput: MJX closed loop, C MuJoCo closed loop, mujoco.rollout, gradients")
    bn.add_argument("--batch", type=int, nargs="+", default=[1024],
                    help="MJX batch size, or several: each is measured and the best reported (default 1024)")
    bn.add_argument("--steps", type=int, default=1000, help="control steps per rollout (default 1000 = 1 s)")
    bn.add_argument("--grad-batch", type=int, default=None, help="batch of the gradient measurement (default min(batch, 256))")
    bn.add_argument("--c-batch", type=int, default=None, help="batch of the C MuJoCo closed loop (default min(batch, 16))")
    bn.add_argument("--mjx-only", action="store_true", help="measure only the MJX closed loop (e.g. to compare XLA flags)")
    bn.add_argument("--out", required=True, help="JSON file to write")
    bn.add_argument("--profile", default="ideal",
                    help="interface profile of the MJX closed loop: ideal | realistic | both (both: each measured in "
                         "the same process, with the cost of realistic against ideal; default ideal)")
    _add_sim_args(bn)

    smp = sub.add_parser("scenarios", help="write N random scenarios (seeded) to a scenario file")
    smp.add_argument("--n", type=int, required=True, help="number of scenarios")
    smp.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    smp.add_argument("--out", required=True, help="scenario JSON file to write")
    smp.add_argument("--prefix", default="s", help="scenario name prefix (default 's': s0, s1, ...)")
    _add_sampling_args(smp)

    tn = sub.add_parser("tune", help="gradient-based gain tuning through the MJX rollout (Adam on log-gains)")
    tn.add_argument("--config", default=None, help="tuning config JSON (default: tuning/configs/realistic.json)")
    tn.add_argument("--out", required=True, help="output folder: gains.json, history.json, loss.png")
    tn.add_argument("--seed", type=int, default=None, help="override the config's seed")
    tn.add_argument("--iterations", type=int, default=None, help="override the config's iterations")
    tn.add_argument("--no-figures", action="store_true", help="skip loss.png")
    tn.add_argument("--max-minutes", type=float, default=None,
                    help="wall-clock budget: stop after the iteration that spends it, keeping the gains (default none)")
    tn.add_argument("--estimate-memory", action="store_true",
                    help="only compile one train step and print XLA's memory analysis (JSON) to stdout")
    tn.add_argument("--model", default=None, help="MJCF file of the robot (default: mjcf/serpent1.xml)")

    cm = sub.add_parser("tune-cmaes", help="gradient-free baseline: CMA-ES on the same loss and training batch")
    cm.add_argument("--config", default=None, help="tuning config JSON (default: tuning/configs/realistic.json)")
    cm.add_argument("--out", required=True, help="output folder: cmaes.json, gains.json, loss_vs_rollouts.png")
    cm.add_argument("--generations", type=int, default=60, help="CMA-ES generations (default 60)")
    cm.add_argument("--popsize", type=int, default=None, help="candidates per generation (default cma's, 11 for 12 gains)")
    cm.add_argument("--sigma0", type=float, default=0.3, help="initial step size in log-gain units (default 0.3)")
    cm.add_argument("--compare", default=None, help="an 'asmc tune' output folder to plot against (same config)")
    cm.add_argument("--seed", type=int, default=None, help="override the config's seed")
    cm.add_argument("--model", default=None, help="MJCF file of the robot (default: mjcf/serpent1.xml)")

    tr = sub.add_parser("tune-report", help="tuned gains against the paper's on held-out scenarios in C MuJoCo")
    tr.add_argument("--gains", action="append", required=True, metavar="[LABEL=]FILE",
                    help="tuned gains JSON (repeatable; LABEL defaults to the file's parent folder or stem)")
    tr.add_argument("--out", required=True, help="output folder: report.md, report.json, heldout.png")
    tr.add_argument("--n", type=int, default=64, help="held-out scenarios (default 64)")
    tr.add_argument("--seed", type=int, default=2024, help="PRNG seed of the held-out scenarios (default 2024)")
    tr.add_argument("--profile", choices=("realistic", "ideal"), default="realistic", help="interface profile (default realistic)")
    tr.add_argument("--horizon", type=float, default=10.0, help="simulated time, s (default 10)")
    tr.add_argument("--model", default=None, help="MJCF file of the robot (default: mjcf/serpent1.xml)")

    conv = sub.add_parser("convergence", help="timestep-convergence check of the paper's cases (float64 and float32)")
    conv.add_argument("--out", default="runs/convergence", help="output folder (default runs/convergence)")
    _add_sim_args(conv)
    return parser


def cmd_reproduce(args) -> int:
    from asmc_jax.model import robot
    from asmc_jax.scenario import interface, scenarios

    sim = _sim_from_args(args)
    if args.profile is not None:
        interface.check_profile(args.profile, "--profile")
    model = robot.load_model(args.model)
    cases = scenarios.load_scenarios(args.scenarios)
    gains = _gains_from_args(args)
    sim = interface.resolve_sim(sim, cases)
    from asmc_jax.experiments.reproduce import reproduce

    reproduce(Path(args.out), model, cases, gains, sim, figures=not args.no_figures, log=_log,
              precision=args.precision, profile=args.profile)
    return 0


def cmd_validate(args) -> int:
    from asmc_jax.model import robot
    from asmc_jax.scenario import interface, scenarios

    sim = _sim_from_args(args)
    model = robot.load_model(args.model)
    cases = _with_profile(scenarios.load_scenarios(args.scenarios), args.profile)
    gains = _gains_from_args(args)
    sim = interface.resolve_sim(sim, cases)
    from asmc_jax.experiments.validate import validate

    validate(Path(args.out), model, cases, gains, sim, engine=args.engine, precision=args.precision,
             save_series=args.save_series, log=_log)
    return 0


def cmd_scenarios(args) -> int:
    import jax

    from asmc_jax.scenario import scenarios

    cfg = _sampling_from_args(args)
    drawn = scenarios.sample(jax.random.key(args.seed), args.n, cfg, args.prefix)
    scenarios.save_scenarios(drawn, args.out)
    _log(f"wrote {len(drawn)} scenarios to {args.out} (seed {args.seed})")
    return 0


def cmd_sweep(args) -> int:
    import dataclasses
    import json

    from asmc_jax.experiments import sweep as mc
    from asmc_jax.model import robot
    from asmc_jax.scenario import interface, scenarios

    sim = _sim_from_args(args)
    if args.profile is not None:
        interface.check_profile(args.profile, "--profile")
    model_path = Path(args.model) if args.model else robot.DEFAULT_MJCF
    model = robot.load_model(model_path)
    gains = _gains_from_args(args)
    from_file = None
    if args.scenarios is not None:
        if args.n is not None:
            raise InputError("sweep: give either --n (sampled scenarios) or --scenarios FILE, not both")
        from_file = _with_profile(scenarios.load_scenarios(args.scenarios), args.profile)
        sim = interface.resolve_sim(sim, from_file)
        n, sampling, file_hash = len(from_file), None, (mc.file_sha256(args.scenarios) if args.scenarios != "paper" else "paper")
    else:
        n = 1000 if args.n is None else args.n
        if n < 1:
            raise InputError(f"sweep.n: must be an integer >= 1, got {n}")
        sampling, file_hash = dataclasses.asdict(_sampling_from_args(args)), None
    chunk = args.chunk_size
    manifest = Path(args.out) / "sweep.json"
    if chunk is None and args.resume and manifest.exists():
        chunk = json.loads(manifest.read_text()).get("chunk_size")
    if chunk is None:
        import jax.numpy as jnp

        from asmc_jax.drivers.mjx import auto_chunk_size

        chunk = auto_chunk_size(n, model, sim, dtype=jnp.float32 if args.precision == "float32" else jnp.float64)
    import jax

    n_dev = len(jax.devices())
    if chunk < 1 or chunk % n_dev:
        raise InputError(f"sweep.chunk_size: must be a positive multiple of the device count ({n_dev}), got {chunk}")
    spec = mc.SweepSpec(n=n, seed=args.seed, sampling=sampling, scenario_file_sha256=file_hash,
                        gains=gains.to_json(), sim=sim.to_json(), chunk_size=int(chunk), precision=args.precision,
                        model_sha256=mc.file_sha256(model_path), format=args.format, profile=args.profile or "ideal")
    mc.run_sweep(Path(args.out), spec, model, gains, sim, from_file, resume=args.resume, figures=not args.no_figures,
                 log=_log)
    return 0


def cmd_bench(args) -> int:
    from asmc_jax.experiments.bench import bench
    from asmc_jax.model import robot

    for name in ("batch", "steps", "grad_batch", "c_batch"):
        value = getattr(args, name)
        for v in (value if isinstance(value, list) else [value]):
            if v is not None and v < 1:
                raise InputError(f"bench.{name}: must be an integer >= 1, got {v}")
    if args.profile not in ("ideal", "realistic", "both"):
        raise InputError(f"bench.profile: must be one of ['both', 'ideal', 'realistic'], got {args.profile!r}")
    sim = _sim_from_args(args)
    model = robot.load_model(args.model)
    bench(args.out, model, args.batch, args.steps, sim, args.c_batch, args.grad_batch, log=_log, profile=args.profile,
          mjx_only=args.mjx_only)
    return 0


def cmd_envelope(args) -> int:
    from asmc_jax.control import controller
    from asmc_jax.experiments.envelope import envelope
    from asmc_jax.model import robot
    from asmc_jax.scenario import interface

    if args.n < 1:
        raise InputError(f"envelope.n: must be an integer >= 1, got {args.n}")
    names = [c for c in args.controllers.split(",") if c]
    for c in names:
        if c not in controller.CONTROLLERS:
            raise InputError(f"envelope.controllers: each must be one of {sorted(controller.CONTROLLERS)}, got {c!r}")
    profiles = [interface.check_profile(p, "envelope.profiles") for p in args.profiles.split(",") if p]
    sim = _sim_from_args(args)
    model = robot.load_model(args.model)
    if args.chunk_size is not None and args.chunk_size < 1:
        raise InputError(f"envelope.chunk_size: must be an integer >= 1, got {args.chunk_size}")
    envelope(Path(args.out), model, args.n, args.seed, _sampling_from_args(args), sim, names, profiles,
             chunk_size=args.chunk_size, precision=args.precision, log=_log)
    return 0


def cmd_convergence(args) -> int:
    from asmc_jax.model import robot

    sim = _sim_from_args(args)
    model = robot.load_model(args.model)
    from asmc_jax.experiments.convergence import convergence

    convergence(Path(args.out), model, sim, log=_log)
    return 0


def _tune_config(args):
    import dataclasses

    from asmc_jax import tuning

    path = args.config or str(Path(__file__).resolve().parent.parent / "tuning" / "configs" / "realistic.json")
    cfg = tuning.load_config(path)
    over = {}
    if getattr(args, "seed", None) is not None:
        over["seed"] = args.seed
    if getattr(args, "iterations", None) is not None:
        over["iterations"] = args.iterations
    return dataclasses.replace(cfg, **over) if over else cfg


def cmd_tune(args) -> int:
    from asmc_jax.model import robot

    cfg = _tune_config(args)
    if args.max_minutes is not None and not args.max_minutes > 0:
        raise InputError(f"tune.max_minutes: must be > 0, got {args.max_minutes}")
    model = robot.load_model(args.model)
    from asmc_jax.tuning import gradient as tune

    if args.estimate_memory:
        import json

        print(json.dumps(tune.memory_estimate(cfg, model)))
        return 0
    tune.run(cfg, model, Path(args.out), log=_log, command=" ".join(["asmc"] + sys.argv[1:]),
             figures=not args.no_figures, max_seconds=None if args.max_minutes is None else 60 * args.max_minutes)
    return 0


def cmd_tune_cmaes(args) -> int:
    from asmc_jax.model import robot

    cfg = _tune_config(args)
    if args.generations < 1:
        raise InputError(f"tune-cmaes.generations: must be an integer >= 1, got {args.generations}")
    if args.popsize is not None and args.popsize < 2:
        raise InputError(f"tune-cmaes.popsize: must be an integer >= 2, got {args.popsize}")
    if not args.sigma0 > 0:
        raise InputError(f"tune-cmaes.sigma0: must be > 0, got {args.sigma0}")
    model = robot.load_model(args.model)
    from asmc_jax.tuning import cmaes

    cmaes.run(cfg, model, Path(args.out), args.generations, args.popsize, args.sigma0,
              compare=Path(args.compare) if args.compare else None, log=_log,
              command=" ".join(["asmc"] + sys.argv[1:]))
    return 0


def cmd_tune_report(args) -> int:
    from asmc_jax.control import controller
    from asmc_jax.model import robot

    if args.n < 1:
        raise InputError(f"tune-report.n: must be an integer >= 1, got {args.n}")
    gains = {}
    for item in args.gains:
        label, _, path = item.rpartition("=")
        p = Path(path)
        label = label or (p.parent.name if p.name == "gains.json" else p.stem)
        gains[label] = controller.load_gains(path)
    model = robot.load_model(args.model)
    from asmc_jax.tuning import report

    report.run(Path(args.out), model, gains, n=args.n, seed=args.seed, profile=args.profile, horizon=args.horizon,
               log=_log)
    return 0


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


COMMANDS = {"reproduce": cmd_reproduce, "validate": cmd_validate, "sweep": cmd_sweep, "bench": cmd_bench,
            "envelope": cmd_envelope,
            "scenarios": cmd_scenarios, "tune": cmd_tune, "tune-cmaes": cmd_tune_cmaes, "tune-report": cmd_tune_report,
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
