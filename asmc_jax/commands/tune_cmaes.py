"""``asmc tune-cmaes``: the gradient-free baseline (``asmc_jax.tuning.cmaes``) on a tuning config."""

from __future__ import annotations

from pathlib import Path

from asmc_jax.commands import arguments as a
from asmc_jax.model import robot
from asmc_jax.io import write_text_atomic
from asmc_jax.tuning import cmaes, gradient, summary

COMMAND = "tune-cmaes"
HELP = "gradient-free baseline: CMA-ES on the same loss and training batch"
DESCRIPTION = """\
CMA-ES on the log-gains, with the config, training scenarios, normalisation and
box of asmc tune; each generation evaluates the whole population in one
compiled forward call. Writes cmaes.json (per generation: rollouts, best and
mean loss, best gains), gains.json (of the best-so-far candidates, the one with
the lowest validation loss), report.md (which candidate gains.json keeps and
why, against the initial gains' validation loss), checkpoint.npz and
loss_vs_rollouts.png (with --compare DIR, against that asmc tune run's training
loss). The files are written as the run goes and on Ctrl-C; --resume continues
a stopped run bitwise. --seed overrides the config's seed on purpose."""
EXAMPLE = "asmc tune-cmaes --config smoke --generations 20 --compare runs/tune"


def add_arguments(parser) -> None:
    a.add_config(parser)
    a.add_out(parser, COMMAND, "cmaes.json, gains.json, report.md, checkpoint.npz, loss_vs_rollouts.png")
    parser.add_argument("--generations", type=int, default=60, metavar="N", help="CMA-ES generations")
    parser.add_argument("--popsize", type=int, default=None, metavar="N",
                        help="candidates per generation; without it cma's (11 for 12 gains)")
    parser.add_argument("--sigma0", type=float, default=0.3, metavar="S", help="initial step size, in log-gain units")
    parser.add_argument("--compare", default=None, metavar="DIR",
                        help="an asmc tune output folder (same config) to plot against")
    parser.add_argument("--seed", type=int, default=None, metavar="N", help="override the config's seed")
    a.add_init(parser)
    parser.add_argument("--resume", action="store_true",
                        help="continue the stopped run in --out from its checkpoint (the same settings only)")
    parser.add_argument("--checkpoint-every", type=int, default=gradient.CHECKPOINT_EVERY, metavar="N",
                        help=f"save the state every N generations (and at least every {gradient.CHECKPOINT_SECONDS:.0f} s)")
    a.add_model(parser)


def main(args) -> int:
    cfg = a.tune_config(args, COMMAND)
    cmaes.check_settings(args.generations, args.popsize, args.sigma0)
    # a comparison that cannot be made fails now, not after the run
    grad = None if args.compare is None else gradient.read_history(args.compare, "tune-cmaes: --compare")
    a.check_min(COMMAND, args, ["checkpoint_every"])
    # a folder that cannot take this run fails now, before compiling
    model = robot.load_model(args.model)
    cmaes.folder(Path(args.out), cfg, model, args.generations, args.popsize, args.sigma0).checkpointed("cmaes.json",
                                                                                                        args.resume)
    out, compare = Path(args.out), Path(args.compare) if args.compare else None
    before = a.file_identity(out / "cmaes.json")
    record = cmaes.run(cfg, model, out, args.generations, args.popsize, args.sigma0, compare=compare, log=a.log,
                       command=a.command_line(), resume=args.resume, checkpoint_every=args.checkpoint_every)
    if a.file_identity(out / "cmaes.json") == before:  # a complete run, returned as it is
        return 0
    from asmc_jax.plots import tuning as tuning_plots  # deferred: matplotlib loads in ~1 s, only when a figure is drawn

    tuning_plots.curve_figure([record] + ([] if grad is None else [grad]), out / "loss_vs_rollouts.png")
    lines, report = summary.cmaes_summary(record)
    write_text_atomic(out / "report.md", report)
    for line in lines:
        a.log(line)
    a.log(f"wrote {out}/cmaes.json, gains.json, report.md, {gradient.CHECKPOINT}, loss_vs_rollouts.png")
    return 0
