"""Argument groups shared by the commands, and their conversion into the library's objects.

Each command module (``asmc_jax.cli.COMMAND_MODULES``) declares its own arguments with these groups:
the simulation flags (``add_sim``), the sampling flags (``add_sampling``), the interface profile and the
controller (``add_profile``, ``add_controller``), the gains (``add_gains``) and the output folder
(``add_out``: ``runs/<command>`` by default). Imports run one way: cli -> command modules -> this module
-> the library. The rules on the values (step limits, seed ranges, config names) belong to the library's
objects, which give the same one-line errors to a caller from Python; here they are only applied to the
flags. Defaults are shown by the help formatter, never written into the help texts.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from asmc_jax import data, run_folder, tuning
from asmc_jax.control import gains as gm
from asmc_jax.errors import InputError
from asmc_jax.scenario import interface, scenarios
from asmc_jax.sim import physics
from asmc_jax.sim.step import SimConfig


def log(msg: str) -> None:
    """The commands' log: one line to stderr (stdout stays clean for output such as JSON)."""
    print(msg, file=sys.stderr, flush=True)


def given(args, flag: str) -> bool:
    """Whether the user typed ``flag`` (e.g. ``"--n"``) on the command line, rather than taking its default.

    ``asmc_jax.cli.main`` records the typed flags in ``args.given_flags``; a namespace without them
    (built by hand) counts as having none typed.
    """
    return flag in getattr(args, "given_flags", ())


def refuse_with(args, command: str, flags, other: str, reason: str) -> None:
    """One-line error when any of ``flags`` was typed together with ``other``, which would leave them
    silently ignored (``reason``)."""
    typed = [f for f in flags if given(args, f)]
    if typed:
        raise InputError(f"{command}: {', '.join(typed)} not with {other}: {reason}; drop "
                         + ("it" if len(typed) == 1 else "them"))


def check_min(command: str, args, names, minimum: int = 1) -> None:
    """Each integer option in ``names`` (attribute names; None: not given) is at least ``minimum``."""
    for name in names:
        value = getattr(args, name)
        for v in value if isinstance(value, (list, tuple)) else [value]:
            if v is not None and v < minimum:
                raise InputError(f"{command}.{name}: must be an integer >= {minimum}, got {v}")


# ---------------------------------------------------------------------------------------------------
# Argument groups


def add_out(p: argparse.ArgumentParser, command: str, contents: str = "") -> None:
    """``--out``: the output folder, ``runs/<command>`` unless given."""
    p.add_argument("--out", default=f"runs/{command}", metavar="DIR",
                   help="output folder" + (f": {contents}" if contents else ""))
    p.set_defaults(out_kind="folder", out_results=True)


def check_out(args, command: str) -> None:
    """``--out`` can be written, checked before anything runs (``asmc_jax.cli.main``): a folder (``add_out``)
    must not be a file, a file (``out_kind`` "file") must not be a folder or a symbolic link (the atomic write
    would replace the link, not write through it), no part of it may be a symbolic link to nothing (creating
    it fails only at the end), and the nearest existing folder above it must be a writable folder. A results
    folder (``add_out``) must not hold another command's results (``run_folder.refuse_foreign``). Nothing is
    created here, so a later bad input leaves no folder."""
    kind, out = getattr(args, "out_kind", None), getattr(args, "out", None)
    if kind is None or out is None:
        return
    path = Path(out)
    if kind == "folder" and path.exists() and not path.is_dir():
        raise InputError(f"{command} --out: {out!r} is a file; give a folder")
    if kind == "file" and path.is_dir():
        raise InputError(f"{command} --out: {out!r} is a folder; give a file name")
    if kind == "file" and path.is_symlink():
        raise InputError(f"{command} --out: {out!r} is a symbolic link (to {os.readlink(path)!r}); give the file "
                         "itself, or a new name")
    probe = path.absolute()
    while not probe.exists():
        if probe.is_symlink():  # a link to nothing: mkdir would fail with "File exists" after the whole run
            raise InputError(f"{command} --out: cannot create {out!r}: {str(probe)!r} is a symbolic link to "
                             f"{os.readlink(probe)!r}, which does not exist")
        probe = probe.parent
    if kind == "file" and probe == path.absolute():
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{command} --out: cannot create {out!r}: {str(probe)!r} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{command} --out: cannot create {out!r}: {str(probe)!r} is not writable")
    if getattr(args, "out_results", False):
        run_folder.refuse_foreign(path, command)


def seed_value(text: str) -> int:
    """``type=`` of ``--seed``: an integer in [0, 2^32) (``scenarios.seed_error``), else argparse's one-line
    error."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^32), got {text!r}") from None
    error = scenarios.seed_error(value)
    if error is not None:
        raise argparse.ArgumentTypeError(error)
    return value


def add_seed(p, default: int, help: str = "PRNG seed of the sampled scenarios") -> None:
    """``--seed``: an integer in [0, 2^32) (``seed_value``)."""
    p.add_argument("--seed", type=seed_value, default=default, metavar="N", help=help + ", in [0, 2^32)")


def add_model(p) -> None:
    p.add_argument("--model", default=None, metavar="FILE",
                   help="MJCF file of the robot; without it the packaged mjcf/serpent1.xml")


def add_sim(p: argparse.ArgumentParser, horizon: bool = True) -> None:
    """The simulation flags (``SimConfig``), with ``--model``; ``horizon=False`` leaves out ``--horizon``."""
    d = SimConfig()
    g = p.add_argument_group("simulation")
    add_model(g)
    if horizon:
        g.add_argument("--horizon", type=float, default=d.horizon, metavar="S", help="simulated time, s")
    g.add_argument("--control-period", type=float, default=d.control_period, metavar="S",
                   help="controller sample period, s")
    g.add_argument("--substeps", type=int, default=d.physics_substeps, metavar="N",
                   help="physics steps per control period")
    g.add_argument("--integrator", choices=tuple(physics.INTEGRATORS), default=d.integrator, help="MuJoCo integrator")
    g.add_argument("--friction-integration", choices=physics.FRICTION_MODES, default=d.friction,
                   help="how the joint friction enters each physics step (implicit: euler or implicitfast only)")


def add_sampling(p: argparse.ArgumentParser) -> None:
    """The distribution of sampled scenarios (``SamplingConfig``)."""
    d = scenarios.SamplingConfig()
    g = p.add_argument_group("sampled scenarios")
    g.add_argument("--lam-lo", type=float, default=d.lam_lo, metavar="LO", help="lambda_i ~ U[LO, 1] per joint")
    g.add_argument("--scale-range", type=float, nargs=2, default=d.scale_range, metavar=("LO", "HI"),
                   help="mass, com and inertia scales ~ U[LO, HI] per link")
    g.add_argument("--friction-range", type=float, nargs=2, default=d.friction_range, metavar=("LO", "HI"),
                   help="friction_scale ~ U[LO, HI]")
    g.add_argument("--fault-time-range", type=float, nargs=2, default=d.fault_time_range, metavar=("LO", "HI"),
                   help="fault_time ~ U[LO, HI] s (0 0: faults from the start)")


SAMPLING_FLAGS = ("--lam-lo", "--scale-range", "--friction-range", "--fault-time-range")


def profile_names() -> tuple[str, ...]:
    return tuple(interface.PROFILES)


def add_profile(p, what: str = "scenario") -> None:
    """``--profile``: the interface profile of every scenario (one meaning wherever it appears)."""
    p.add_argument("--profile", choices=profile_names(), default=None,
                   help=f"interface profile of every {what} (its own field overrides still apply); without it "
                        "each scenario keeps its own, ideal unless it names one")


def add_controller(p) -> None:
    p.add_argument("--controller", choices=tuple(gm.LAWS), default=None,
                   help="the controller; without it the one the gains file names (asmc for paper); with "
                        "--gains paper, that controller's standard gains")


def gains_help() -> str:
    return ("'paper' (the paper's gains), the name of a committed gains file in tuning/gains/ (one of "
            f"{', '.join(data.gains_names())}), or a gains JSON file")


def add_scenarios(p) -> None:
    p.add_argument("--scenarios", default="paper", metavar="paper|FILE",
                   help="scenario JSON file, or 'paper' (the paper's three cases)")


def add_gains(p) -> None:
    p.add_argument("--gains", default="paper", metavar="paper|NAME|FILE", help="gains: " + gains_help())


def add_precision(p, default: str, help: str = "") -> None:
    p.add_argument("--precision", choices=("float64", "float32"), default=default,
                   help="floating point precision of MJX" + (f": {help}" if help else ""))


def add_config(p) -> None:
    p.add_argument("--config", default=None, metavar="NAME|FILE",
                   help="tuning config, required: a config JSON file, or the name of a canonical config in "
                        f"tuning/configs/ (one of {', '.join(data.config_names())})")


# ---------------------------------------------------------------------------------------------------
# Conversion into library objects


def sim_from_args(args):
    """The ``SimConfig`` of the simulation flags (``--horizon`` where the command has it)."""
    over = {"horizon": args.horizon} if hasattr(args, "horizon") else {}
    return SimConfig(control_period=args.control_period, physics_substeps=args.substeps, integrator=args.integrator,
                     friction=args.friction_integration, **over)


def resolve_sim(args, sim, cases):
    """``interface.resolve_sim``: the scenarios' control period where they name one; a typed
    ``--control-period`` that differs from it is an error, not silently replaced."""
    out = interface.resolve_sim(sim, cases)
    if out is not sim and given(args, "--control-period"):
        raise InputError(f"--control-period {sim.control_period:g} s conflicts with the scenarios' field "
                         f"'control_period' {out.control_period:g} s; give one of them")
    scenarios.check_fault_times(out.horizon, cases)
    return out


def sampling_from_args(args, horizon: float | None = None):
    """The ``SamplingConfig`` of the sampling flags, with ``--seed`` (where the command has one) checked:
    the seed they are drawn from; with the runs' ``horizon``, a ``--fault-time-range`` that reaches it is
    refused (``scenarios.check_fault_times``)."""
    if getattr(args, "seed", None) is not None:
        scenarios.check_seed(args.seed, "--seed")
    out = scenarios.SamplingConfig(lam_lo=args.lam_lo, scale_range=tuple(args.scale_range),
                                   friction_range=tuple(args.friction_range),
                                   fault_time_range=tuple(args.fault_time_range))
    if horizon is not None:
        scenarios.check_fault_times(horizon, fault_time_range=out.fault_time_range, where="--fault-time-range")
    return out


def gains_from_args(args):
    """``--gains`` (and ``--controller`` where the command has it) through ``gains.load_gains``."""
    return gm.load_gains(args.gains, controller=getattr(args, "controller", None))


def with_profile(cases, profile):
    """The scenarios under ``profile`` (``--profile``), or unchanged without one."""
    if profile is None:
        return cases
    interface.check_profile(profile, "--profile")
    return [c.with_interface(profile) for c in cases]


def tune_config(args, command: str):
    """The tuning config of ``--config NAME|FILE``, with ``--seed``, ``--iterations``, ``--method``,
    ``--worst-case-every`` and ``--init`` (where the command has them) overriding the config's on purpose."""
    if args.config is None:
        raise InputError(f"{command}: --config is required: a config file, or one of {', '.join(data.config_names())}")
    cfg = tuning.load_config(args.config, f"{command}: --config")
    over = {}
    if getattr(args, "seed", None) is not None:
        over["seed"] = args.seed
    if getattr(args, "iterations", None) is not None:
        over["iterations"] = args.iterations
    if getattr(args, "method", None) is not None:
        over["method"] = args.method
    if getattr(args, "worst_case_every", None) is not None:
        over["worst_case_every"] = args.worst_case_every
    if getattr(args, "init", None) is not None:
        # a run folder (of tune or tune-cmaes) starts from the gains it kept
        source = Path(args.init)
        over["initial_gains"] = str(source / "gains.json") if source.is_dir() else args.init
    return dataclasses.replace(cfg, **over) if over else cfg


def add_init(parser) -> None:
    parser.add_argument("--init", default=None, metavar="GAINS|FOLDER",
                        help="start from these gains instead of the config's initial_gains: a gains source (paper, "
                             "a committed name or a gains file) or a tuning run's folder (its gains.json, e.g. a "
                             "short tune-cmaes run: a hybrid of the global search and the gradient)")


def command_line() -> str:
    """The command as typed, for the records of tuning runs."""
    return " ".join(["asmc"] + sys.argv[1:])


def file_identity(path):
    """The identity of the file at ``path`` (None where there is none). Every result file is written atomically,
    so a call that writes it gives it a new identity: a command draws the figures and says what it wrote only for
    results its own call wrote, not after a ``--resume`` that found the run complete and wrote nothing."""
    try:
        st = Path(path).stat()
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino, st.st_mtime_ns
