"""``asmc plot``: every per-run figure of saved time series, without simulating anything again.

Takes run files (``<name>_<engine>.npz`` of ``asmc reproduce`` or ``asmc validate --save-series``, or a
user's own npz with the keys of ``asmc_jax.plots.RUN_KEYS``) or a reproduce folder (its metrics.json
beside the series: then the whole figure set of ``asmc reproduce``, ``reproduce.draw_figures``), and
writes the figures of ``asmc_jax.plots.run_figures`` for each: torques (tau_c, tau_a, servo limits,
chattering), joint space (e, edot, s against +-h, z_hat), path, position, velocity, acceleration,
orientation, angle, adaptation, and, where the run saved what the controller measured, measured
against true joint state. With several runs, ``errors.png`` compares their e_p and e_n.
"""

from __future__ import annotations

from pathlib import Path

COMMAND = "plot"
HELP = "every per-run figure of saved time series (reproduce, validate --save-series): no re-simulation"
DESCRIPTION = """\
Draws every per-run figure of saved runs: torques with the servo limits and a
50 ms sample-by-sample window (chattering), the joint-space figure (e, edot,
the sliding variable s against the boundary layer +-h, z_hat), the path,
position, velocity, acceleration, orientation and angle (cf. the paper's Figs.
9-30), adaptation (z_hat against |tau_c| and the servo limit) and, for runs
that saved what the controller measured, measured against true joint state.
Each RUN is a <name>_<engine>.npz of asmc reproduce or asmc validate
--save-series, or a reproduce folder (all its figures). Nothing is simulated:
a run's figures take seconds. With several npz files, errors.png compares them."""
EXAMPLE = "asmc plot runs/reproduce/case3_realistic_mjx.npz --out runs/plot"


def add_arguments(parser) -> None:
    parser.add_argument("runs", nargs="+", metavar="RUN", help="a run's .npz file or a reproduce folder")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="output folder; without it figures/ beside each run (a folder's figures/ for a folder)")
    parser.set_defaults(out_kind="folder")


def plot(runs, out=None, log=print) -> list[Path]:
    """Figures of each run (module docstring); returns the paths written. ValueError (one line) for a
    missing, unreadable or foreign input, before anything is drawn."""
    from asmc_jax import plots
    from asmc_jax.experiments import reproduce

    folders, files = [], []
    for r in map(Path, runs):
        if r.is_dir():
            if not (r / "metrics.json").is_file():
                raise ValueError(f"{str(r)!r} is a folder without metrics.json: give its .npz files, or an "
                                 "asmc reproduce folder")
            folders.append(r)
        else:
            if r.suffix != ".npz":
                raise ValueError(f"{str(r)!r}: expected a .npz time series (or a reproduce folder)")
            files.append((r, plots.read_series(r)))  # every file checked before any is drawn
    paths = []
    for r in folders:
        paths += reproduce.draw_figures(r, None if out is None else Path(out) / r.name, log=log)
    for r, series in files:
        fig_dir = r.parent / "figures" if out is None else Path(out)
        new = plots.run_figures(series, r.stem, fig_dir, r.stem)
        log(f"plot: {r.name}: {len(new)} figures in {fig_dir}")
        paths += new
    if len(files) > 1:
        fig_dir = files[0][0].parent / "figures" if out is None else Path(out)
        paths.append(plots.comparison_figure({r.stem: s for r, s in files}, fig_dir / "errors.png",
                                             title="position and orientation errors"))
        log(f"plot: {fig_dir / 'errors.png'}")
    return paths


def main(args) -> int:
    from asmc_jax.commands import arguments as a
    from asmc_jax.errors import InputError

    try:
        plot(args.runs, args.out, log=a.log)
    except ValueError as exc:
        raise InputError(f"plot: {exc}") from None
    return 0
