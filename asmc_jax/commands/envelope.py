"""``asmc envelope``: the fault-tolerance envelope of every controller and profile (``experiments.envelope``)."""

from __future__ import annotations

from pathlib import Path

from asmc_jax.commands import arguments as a
from asmc_jax.control.gains import LAWS
from asmc_jax.experiments import envelope
from asmc_jax.model import robot

COMMAND = "envelope"
HELP = "fault-tolerance envelope of ASMC, SMC and CTC, ideal and realistic (MJX)"
DESCRIPTION = """\
The same N sampled scenarios under every controller's default gains and every
interface profile, in MJX: one compiled rollout per controller, the profiles of
the same scenarios in one batch. Writes results.npz (one row per run),
summary.json (binned p50 / p90 of ep_max_after_1s against min(lambda), the
tail counts), report.md (per controller and profile: p50 / p90 / p99 / max of
ep_max_after_1s beside lost, not recovered, infeasible and diverged),
envelope.png and run.json (the configuration). A folder
holding another run is refused, naming the field that differs; one holding
this run is refused without --resume, and returned as it is with it."""
EXAMPLE = "asmc envelope --n 256 --controllers asmc smc ctc --profiles ideal realistic"


def add_arguments(parser) -> None:
    a.add_out(parser, COMMAND, "results.npz, summary.json, report.md, envelope.png, run.json")
    parser.add_argument("--n", type=int, default=256, help="number of sampled scenarios")
    a.add_seed(parser, 0)
    parser.add_argument("--controllers", nargs="+", choices=tuple(LAWS), default=list(LAWS),
                        metavar="NAME", help=f"controllers, each one of {', '.join(LAWS)}")
    parser.add_argument("--profiles", nargs="+", choices=a.profile_names(), default=list(a.profile_names()),
                        metavar="NAME", help=f"interface profiles, each one of {', '.join(a.profile_names())}")
    parser.add_argument("--chunk-size", type=int, default=None, metavar="K",
                        help="scenarios per compiled chunk; without it fitted to the devices")
    a.add_precision(parser, "float32")
    parser.add_argument("--resume", action="store_true",
                        help="with a complete run of the same configuration in --out, return it as it is")
    a.add_sampling(parser)
    a.add_sim(parser)


def main(args) -> int:
    a.check_min(COMMAND, args, ("n", "chunk_size"))
    names = list(dict.fromkeys(args.controllers))
    profiles = list(dict.fromkeys(args.profiles))
    sim = a.sim_from_args(args)
    model = robot.load_model(args.model)
    out = Path(args.out)
    before = a.file_identity(out / "summary.json")
    envelope.envelope(out, model, args.n, args.seed, a.sampling_from_args(args, sim.horizon), sim, names, profiles,
                      chunk_size=args.chunk_size, precision=args.precision, resume=args.resume,
                      log=a.log)
    if a.file_identity(out / "summary.json") == before:  # a complete run, returned as it is
        return 0
    from asmc_jax.plots import sweep as sweep_plots  # deferred: matplotlib loads in ~1 s, only when a figure is drawn

    sweep_plots.envelope_figure(out / "results.npz", out / "envelope.png")
    a.log(f"wrote {out}/results.npz, summary.json, report.md, envelope.png")
    return 0
