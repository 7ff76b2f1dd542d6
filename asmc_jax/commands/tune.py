"""``asmc tune``: gradient-based gain tuning (``asmc_jax.tuning.gradient``) of a tuning config."""

from __future__ import annotations

import json
from pathlib import Path

from asmc_jax.commands import arguments as a
from asmc_jax.errors import InputError
from asmc_jax.model import robot
from asmc_jax.io import write_text_atomic
from asmc_jax.tuning import gradient, summary

COMMAND = "tune"
HELP = "gradient-based gain tuning through the MJX rollout (trust region or Adam on log-gains)"
DESCRIPTION = """\
Tunes the gains by gradient through the differentiable MJX rollout, on the
training scenarios of a tuning config, with a validation batch. The default
method, trust-region, takes checked steps: a model of the loss from each
scenario's forward-mode Jacobian, minimised in a region that grows and
shrinks, every candidate scored on the training batch and refused if the loss
rises or a kept training scenario is lost; "adam" is plain Adam. Writes
gains.json (the tuned gains, for --gains of the other commands), report.md
(which iterate gains.json keeps and why, its training and validation loss
against the initial gains' and the last iterate's), history.json
(per iteration: loss, gradient norm, gains, validation loss, and for the trust
region its radius and every candidate tried; the outcome and checks),
last_gains.json, checkpoint.npz and loss.png. gains.json holds the gains of
the iteration with the lowest validation loss, last_gains.json the last ones. The files are written as the
run goes and on Ctrl-C; --resume continues a stopped run bitwise. --seed,
--iterations, --method, --worst-case-every and --init override the config's
values on purpose.

Min-max tuning (--worst-case-every N): before every N iterations, a search of
the current gains' worst feasible plants in the sampling box (as asmc
worst-case does: worst_case_starts x worst_case_steps ascent steps, constant
faults) replaces the first worst_case_count training scenarios, so the gains
are tuned against what breaks them; each search's rollouts are counted in the
history, which records what it found."""
EXAMPLE = "asmc tune --config smoke --out runs/tune"


def add_arguments(parser) -> None:
    a.add_config(parser)
    a.add_out(parser, COMMAND, "gains.json, last_gains.json, history.json, report.md, checkpoint.npz, loss.png")
    parser.add_argument("--seed", type=int, default=None, metavar="N", help="override the config's seed")
    parser.add_argument("--iterations", type=int, default=None, metavar="N", help="override the config's iterations")
    parser.add_argument("--method", default=None, choices=("trust-region", "adam"), help="override the config's method")
    parser.add_argument("--worst-case-every", type=int, default=None, metavar="N",
                        help="min-max tuning: search the current gains' worst cases before every N iterations and "
                             "train on them (0: off; overrides the config's worst_case_every)")
    a.add_init(parser)
    parser.add_argument("--max-minutes", type=float, default=None, metavar="MIN",
                        help="wall-clock budget: stop after the iteration that spends it, keeping the gains; "
                             "without it, no budget")
    parser.add_argument("--resume", action="store_true",
                        help="continue the stopped run in --out from its checkpoint (the same config only)")
    parser.add_argument("--checkpoint-every", type=int, default=gradient.CHECKPOINT_EVERY, metavar="N",
                        help=f"save the state every N iterations (and at least every {gradient.CHECKPOINT_SECONDS:.0f} s)")
    parser.add_argument("--estimate-memory", action="store_true",
                        help="only compile one train step and print XLA's memory analysis (JSON) to stdout")
    parser.add_argument("--no-figures", action="store_true", help="skip loss.png")
    a.add_model(parser)


def main(args) -> int:
    cfg = a.tune_config(args, COMMAND)
    if args.max_minutes is not None and not args.max_minutes > 0:
        raise InputError(f"tune.max_minutes: must be > 0, got {args.max_minutes}")
    a.check_min(COMMAND, args, ["checkpoint_every"])
    model = robot.load_model(args.model)
    if not args.estimate_memory:  # a folder that cannot take this run fails now, before compiling
        gradient.folder(Path(args.out), cfg, model).checkpointed("history.json", args.resume)
    if args.estimate_memory:
        print(json.dumps(gradient.memory_estimate(cfg, model)))
        return 0
    out = Path(args.out)
    before = a.file_identity(out / "history.json")
    record = gradient.run(cfg, model, out, log=a.log, command=a.command_line(),
                          max_seconds=None if args.max_minutes is None else 60 * args.max_minutes,
                          resume=args.resume, checkpoint_every=args.checkpoint_every)
    if a.file_identity(out / "history.json") == before:  # a complete run, returned as it is
        return 0
    if not args.no_figures:
        from asmc_jax.plots import tuning as tuning_plots  # deferred: matplotlib loads in ~1 s, only when a figure is drawn

        tuning_plots.loss_figure(record, out / "loss.png")
    lines, report = summary.tune_summary(record)
    write_text_atomic(out / "report.md", report)
    for line in lines:
        a.log(line)
    a.log(f"wrote {out}/gains.json, last_gains.json, history.json, report.md, {gradient.CHECKPOINT}"
          + ("" if args.no_figures else ", loss.png"))
    return 0
