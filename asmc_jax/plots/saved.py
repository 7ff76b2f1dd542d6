"""``asmc plot``: every per-run figure of saved time series, without simulating anything again.

Takes run files (``<name>_<engine>.npz`` of ``asmc reproduce`` or ``asmc validate --save-series``, or a
user's own npz with the keys of ``asmc_jax.sim.series.REQUIRED``) or a reproduce folder (its metrics.json
beside the series: then the whole figure set of ``asmc reproduce``, ``reproduce.draw_figures``), and
writes the figures of ``run.run_figures`` for each: torques (tau_c, tau_a, servo limits,
chattering), joint space (e, edot, s against +-h, z_hat), path, position, velocity, acceleration,
orientation, angle, adaptation, and, where the run saved what the controller measured, measured
against true joint state. With several runs, ``errors.png`` compares their e_p and e_n. The sliding
variable s is drawn with each run's own b and h, saved in its file; ``gains`` stands in for a file that
saved none (a user's own npz).
"""

from __future__ import annotations

from pathlib import Path

from asmc_jax.plots import reproduce
from asmc_jax.plots import run as run_plots
from asmc_jax.sim import series as sr


def plot(runs, out=None, log=lambda msg: None, gains=None) -> list[Path]:
    """Figures of each run (module docstring); returns the paths written. ``gains``: a gains set, for the
    runs whose file saved no b and h. ValueError (one line) for a missing, unreadable or foreign input,
    before anything is drawn."""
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
            files.append((r, sr.load(r)))  # every file checked before any is drawn
    paths = []
    for r in folders:
        paths += reproduce.draw_figures(r, None if out is None else Path(out) / r.name, log=log)
    for r, series in files:
        fig_dir = r.parent / "figures" if out is None else Path(out)
        new = run_plots.run_figures(series, r.stem, fig_dir, r.stem, gains=gains)
        log(f"plot: {r.name}: {len(new)} figures in {fig_dir}")
        paths += new
    if len(files) > 1:
        fig_dir = files[0][0].parent / "figures" if out is None else Path(out)
        paths.append(run_plots.comparison_figure({r.stem: s for r, s in files}, fig_dir / "errors.png",
                                                 title="position and orientation errors"))
        log(f"plot: {fig_dir / 'errors.png'}")
    return paths
