"""The command line ``asmc``: one subcommand per command module.

Each module in ``COMMAND_MODULES`` declares its command: ``COMMAND`` (the name), ``HELP`` (one line),
``DESCRIPTION`` (a paragraph), ``EXAMPLE`` (one command line), ``add_arguments(parser)`` and
``main(args) -> int``; the argument groups they share (simulation, sampling, profile, controller, gains,
``--out``) are in ``asmc_jax.commands.arguments``. Imports run one way: cli -> command modules ->
arguments -> the library.

Bad input (an unknown flag or choice, a missing or malformed model, scenario, gains or config file, a
value out of range, flags that contradict each other) ends the command with one line
``asmc: error: ...`` naming the flag or field and the allowed values, exit code 2, before anything is
compiled.

Ctrl-C (SIGINT) or SIGTERM stops a command within a few seconds whatever it is doing, with exit code 130 or
143 (128 + the signal): it is raised at the command's next Python line (a tuner saves its checkpoint first);
a process still inside XLA (a compilation or a computation, which Python cannot interrupt) ``STOP_GRACE``
seconds later ends there, its folder as a kill leaves it (every result file is written atomically:
resumable). Called with no ``argv`` (the command line), ``main`` owns the process: it ends it with
``os._exit`` after an interrupt, skipping the interpreter's teardown, where XLA's threads still running
crash it; called with ``argv`` (from Python) it returns the code.
"""

from __future__ import annotations

import argparse
import os
import sys

from asmc_jax import __version__, compile_cache
from asmc_jax.commands import arguments
from asmc_jax.commands import (
    accuracy,
    animate,
    bench,
    convergence,
    envelope,
    figures,
    identify,
    plot,
    reproduce,
    scenarios,
    sweep,
    tune,
    tune_cmaes,
    tune_report,
    validate,
    worst_case,
)
from asmc_jax.errors import InputError
from asmc_jax.run_folder import exit_code, stop_on_signals

#: The commands, in the order ``asmc --help`` lists them.
COMMAND_MODULES = (reproduce, validate, plot, animate, figures, sweep, envelope, bench, convergence, accuracy, scenarios,
                   worst_case, identify, tune, tune_cmaes, tune_report)


#: Seconds a command has, after Ctrl-C or SIGTERM, to stop by itself (a tuner writes its checkpoint) before
#: the process ends where it is.
STOP_GRACE = 3.0


def _interrupted(signum=None) -> None:
    print("asmc: interrupted", file=sys.stderr, flush=True)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown by the formatter (lists space-separated, as they are typed; none shown for flags
    without a value or without a default), descriptions and examples kept as written."""

    def __init__(self, prog, indent_increment=2, max_help_position=30, width=None):
        super().__init__(prog, indent_increment, max_help_position, width)

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if ("%(default)" in text or not action.option_strings or default is argparse.SUPPRESS or default is None
                or isinstance(default, bool)):
            return text
        shown = " ".join(map(str, default)) if isinstance(default, (list, tuple)) else str(default)
        return f"{text} (default: {shown.replace('%', '%%')})"


class ArgumentParser(argparse.ArgumentParser):
    """Usage errors in one line, ``asmc: error: ...``, exit code 2."""

    def error(self, message):
        self.exit(2, f"asmc: error: {message}; see '{self.prog} --help'\n")


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="asmc", description="ASMC under actuator torque degradation, on MuJoCo MJX.",
                            epilog="Run 'asmc COMMAND --help' for a command's options and an example.\n\n"
                                   "Compiled XLA programs are kept in a persistent cache, so a second run of a\n"
                                   "command skips most compilation: $ASMC_COMPILE_CACHE if set ('off' turns it\n"
                                   "off), else ~/.cache/asmc-jax/xla (under $XDG_CACHE_HOME if set). Entries are\n"
                                   "keyed on the program, the jax/XLA version and the backend; stale ones are\n"
                                   "harmless, and the folder can be deleted at any time.",
                            formatter_class=HelpFormatter, allow_abbrev=False)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--no-compile-cache", dest="compile_cache", action="store_false",
                        help="compile every program afresh: neither read nor write the persistent "
                             "compilation cache (as ASMC_COMPILE_CACHE=off)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    parser.command_parsers = {}
    for module in COMMAND_MODULES:
        p = sub.add_parser(module.COMMAND, help=module.HELP, description=module.DESCRIPTION,
                           epilog="example:\n  " + module.EXAMPLE, formatter_class=HelpFormatter, allow_abbrev=False)
        module.add_arguments(p)
        parser.command_parsers[module.COMMAND] = p
    return parser


def _typed_flags(argv) -> frozenset[str]:
    """The long flags on the command line (``--flag`` or ``--flag=value``), for ``arguments.given``."""
    return frozenset(tok.split("=", 1)[0] for tok in argv if tok.startswith("--"))


def main(argv=None) -> int:
    owns_process = argv is None  # the command line: an interrupt ends the process (module doc)
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:  # named by the command's parser, whose --help lists what it takes
            parser.command_parsers[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as exc:  # --help and --version (0), usage errors (2, their line already written)
        return exc.code if isinstance(exc.code, int) else 2
    args.given_flags = _typed_flags(argv)
    compile_cache.set_cpu_flags()  # before anything compiles
    if args.compile_cache:  # before the command compiles anything; a folder it cannot write only warns
        compile_cache.enable()
    commands = {module.COMMAND: module for module in COMMAND_MODULES}
    try:
        with stop_on_signals(STOP_GRACE if owns_process else None, _interrupted):
            arguments.check_out(args, args.command)  # an unwritable --out fails now, not after the whole job
            return commands[args.command].main(args)
    except InputError as exc:  # ModelError, ScenarioError and config errors: one line, no traceback
        print(f"asmc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        _interrupted()
        if owns_process:
            sys.stdout.flush()
            os._exit(exit_code(exc))
        return exit_code(exc)


if __name__ == "__main__":
    sys.exit(main())
