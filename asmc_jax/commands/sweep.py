"""``asmc sweep``: the Monte Carlo robustness sweep in MJX (``experiments.sweep``), chunked and resumable."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax

from asmc_jax.commands import arguments as a
from asmc_jax.drivers.mjx import DTYPES, auto_chunk_size
from asmc_jax.errors import InputError
from asmc_jax.experiments import sweep
from asmc_jax.model import robot
from asmc_jax.scenario import scenarios

COMMAND = "sweep"
HELP = "Monte Carlo sweep over faults and plant perturbations (MJX, chunked, resumable)"
DESCRIPTION = """\
Runs N scenarios sampled from the seed (or the scenarios of a file) in chunks
of one compiled, vmapped MJX rollout, sharded over all visible devices. Writes
sweep.json (the configuration a --resume must match), chunks/, results.parquet
(or .npz), summary.json, report.md, resources.json and figures/. A killed sweep loses at
most the chunk in flight; --resume runs only the missing chunks (and reruns a
damaged one), with the same results as an uninterrupted sweep. Each file
records the sweep's fingerprint: a folder holding another sweep's is refused."""
EXAMPLE = "asmc sweep --n 10000 --seed 1 --profile realistic"


def add_arguments(parser) -> None:
    a.add_out(parser, COMMAND, "sweep.json, chunks/, results.<format>, summary.json, report.md, resources.json, figures/")
    parser.add_argument("--n", type=int, default=1000, help="number of sampled scenarios (not with --scenarios)")
    a.add_seed(parser, 0)
    parser.add_argument("--scenarios", default=None, metavar="paper|FILE",
                        help="scenario JSON file (or 'paper') to run instead of sampling")
    a.add_gains(parser)
    a.add_profile(parser, "sampled or file scenario")
    a.add_controller(parser)
    parser.add_argument("--chunk-size", type=int, default=None, metavar="K",
                        help="scenarios per compiled chunk (one larger than the sweep is cut to it); without it "
                             "fitted to the devices (or, with --resume, the interrupted sweep's)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    a.add_precision(parser, "float32")
    parser.add_argument("--format", choices=sweep.FORMATS, default="parquet",
                        help="results file format (npz: no pyarrow)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    a.add_sampling(parser)
    a.add_sim(parser)


def main(args) -> int:
    sim = a.sim_from_args(args)
    model_path = Path(args.model) if args.model else robot.DEFAULT_MJCF
    model = robot.load_model(model_path)
    gains = a.gains_from_args(args)
    from_file = None
    if args.scenarios is not None:
        if a.given(args, "--n"):
            raise InputError("sweep: give either --n (sampled scenarios) or --scenarios FILE, not both")
        a.refuse_with(args, COMMAND, ("--seed",) + a.SAMPLING_FLAGS, "--scenarios",
                      "these flags shape sampled scenarios only")
        from_file = a.with_profile(scenarios.load_scenarios(args.scenarios), args.profile)
        sim = a.resolve_sim(args, sim, from_file)
        n, sampling = len(from_file), None
        file_hash = sweep.file_sha256(args.scenarios) if args.scenarios != "paper" else "paper"
    else:
        n = args.n
        if n < 1:
            raise InputError(f"sweep.n: must be an integer >= 1, got {n}")
        sampling, file_hash = dataclasses.asdict(a.sampling_from_args(args, sim.horizon)), None
    chunk = args.chunk_size
    if chunk is None and args.resume:
        chunk = sweep.resumed_chunk_size(Path(args.out))
    if chunk is None:
        chunk = auto_chunk_size(n, model, sim, dtype=DTYPES[args.precision])
    n_dev = len(jax.devices())
    if chunk < 1 or chunk % n_dev:
        raise InputError(f"sweep.chunk_size: must be a positive multiple of the device count ({n_dev}), got {chunk}")
    whole = -(-n // n_dev) * n_dev  # every scenario in one chunk: a larger one would only be padding
    if chunk > whole:
        a.log(f"sweep: --chunk-size {chunk} is more than the sweep's {n} scenarios; chunks of {whole}")
        chunk = whole
    spec = sweep.SweepSpec(n=n, seed=args.seed, sampling=sampling, scenario_file_sha256=file_hash,
                           gains=gains.to_json(), sim=sim.to_json(), chunk_size=int(chunk), precision=args.precision,
                           model_sha256=robot.model_digest(model), format=args.format,
                           profile=args.profile or "ideal")
    out = Path(args.out)
    before = a.file_identity(out / "summary.json")
    summary = sweep.run_sweep(out, spec, model, gains, sim, from_file, resume=args.resume, log=a.log)
    if a.file_identity(out / "summary.json") == before:  # a complete run, returned as it is
        return 0
    figures = []
    if not args.no_figures:
        from asmc_jax.plots import sweep as sweep_plots  # deferred: matplotlib loads in ~1 s, only when a figure is drawn

        figures = sweep_plots.sweep_figures(sweep.figure_columns(out, spec.format), out / "figures")
    ep = summary["metrics"]["ep_max_after_1s"]
    tail = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in summary["counts"].items() if k != "diverged")
    if "p50" in ep:
        headline = f"ep_max_after_1s p50 {ep['p50']:.3g} m, p99 {ep['p99']:.3g} m"
    elif sim.horizon <= sim.settle_time:  # the window starts at settle_time: no value, and no figure of it
        headline = f"ep_max_after_1s undefined (it needs a horizon above {sim.settle_time:g} s, got {sim.horizon:g} s)"
    else:
        headline = "ep_max_after_1s: no run has a finite value"
    a.log(f"sweep: {summary['n']} scenarios, {summary['diverged']} diverged" + (f", {tail}" if tail else "")
          + f"; {headline}; wrote {out}/results.{spec.format}, summary.json, report.md"
          + (f", {len(figures)} figures in figures/" if figures else ""))
    return 0
