"""The figure set of an ``asmc reproduce`` folder (``draw_figures``), from its saved series: nothing is simulated
again. ``asmc reproduce`` draws it after its runs, ``asmc plot`` for a folder, ``asmc figures`` for the docs.
"""

from __future__ import annotations

import json
from pathlib import Path

from asmc_jax import style
from asmc_jax.plots import run as run_plots
from asmc_jax.progress import progress
from asmc_jax.sim import series as sr


def _case_style(i: int) -> dict:
    """Case i of the error figures by colour and marker (readable without colour); the engine or the profile
    is then told by width and dash."""
    return {"color": style.series(i)["color"], "marker": style.MARKERS[i % len(style.MARKERS)],
            "markevery": (0.02 * i, 0.1), "markersize": 5}


def draw_figures(run_dir, fig_dir=None, log=lambda msg: None) -> list[Path]:
    """Every figure of a reproduce folder from its saved series (nothing is simulated again), into
    ``fig_dir`` (default ``run_dir/figures``); returns the paths written.

    Per case: the per-run figures of its MJX run (``run.run_figures``: torques, joints, path, ...) and, with
    the realistic profile, of its realistic MJX run (``<case>_realistic_mjx_*.png``, with the measurement
    figure) and both profiles side by side (``<case>_profiles.png``). ``errors.png``: e_p and e_n of every
    ideal run in both engines; ``errors_realistic.png`` the same for the realistic runs;
    ``errors_profiles.png`` the MJX runs of both profiles. The C MuJoCo runs match MJX to round-off, so
    only their errors are drawn. Raises ValueError (one line) for a folder without metrics.json or a series.
    """
    run_dir = Path(run_dir)
    fig_dir = run_dir / "figures" if fig_dir is None else Path(fig_dir)
    meta_path = run_dir / "metrics.json"
    if not meta_path.is_file():
        raise ValueError(f"{str(run_dir)!r}: no metrics.json (not an asmc reproduce folder)")
    content = json.loads(meta_path.read_text())
    names = [s["name"] for s in content["scenarios"]]
    engines = sorted({r["engine"] for r in content["runs"]}, key=lambda e: (e != "mjx", e))
    profiles = ["ideal"] + (["realistic"] if "realistic" in content else [])
    load = lambda name, prof, eng: sr.load(  # noqa: E731
        run_dir / f"{name}{'' if prof == 'ideal' else '_' + prof}_{eng}.npz")
    cases = [(n, p) for p in profiles for n in names]
    paths = []
    with progress(len(cases) + len(profiles) + len(names) * (len(profiles) - 1), "figures", "figure set",
                  leave=False) as bar:
        runs = {p: {} for p in profiles}
        for name, prof in cases:
            tag = name if prof == "ideal" else f"{name}_{prof}"
            one = load(name, prof, "mjx") if "mjx" in engines else load(name, prof, engines[0])
            eng = "mjx" if "mjx" in engines else engines[0]
            paths += run_plots.run_figures(one, f"{tag} ({eng})", fig_dir, f"{tag}_{eng}")
            runs[prof][name] = {e: (one if e == eng else load(name, prof, e)) for e in engines}
            bar.update(1)
        for prof in profiles:
            both, styles = {}, {}
            for i, name in enumerate(names):
                case = _case_style(i)
                for e in engines:
                    both[f"{name} ({e})"] = runs[prof][name][e]
                    styles[f"{name} ({e})"] = ({**case, "linestyle": "-", "linewidth": 2.2, "alpha": 0.45}
                                               if e == "mjx" else {**case, "linewidth": 0.9, "linestyle": "--",
                                                                   "mfc": "none"})
            file = "errors.png" if prof == "ideal" else f"errors_{prof}.png"
            what = "" if prof == "ideal" else f", {prof} interface profile"
            title = ("position and orientation errors" + what + ": MJX (wide, light) and C MuJoCo (dashed)"
                     if len(engines) == 2 else f"position and orientation errors{what} ({engines[0]})")
            paths.append(run_plots.comparison_figure(both, fig_dir / file, styles=styles, title=title))
            bar.update(1)
        if len(profiles) == 2:
            eng = engines[0]
            mixed, styles = {}, {}
            for i, name in enumerate(names):
                paths.append(run_plots.profile_figure(
                    runs["ideal"][name][eng], runs["realistic"][name][eng], fig_dir / f"{name}_profiles.png",
                    f"{name} ({eng}): control torque under the ideal and the realistic interface profile"))
                bar.update(1)
                for prof, kw in (("ideal", {"linestyle": "-", "linewidth": 1.8, "alpha": 0.55}),
                                 ("realistic", {"linestyle": "--", "linewidth": 0.9})):
                    mixed[f"{name} {prof}"] = runs[prof][name][eng]
                    styles[f"{name} {prof}"] = {**_case_style(i), **kw}
            paths.append(run_plots.comparison_figure(mixed, fig_dir / "errors_profiles.png", styles=styles,
                                                     title=f"errors under the ideal (solid) and the realistic "
                                                           f"(dashed) interface profile ({eng})"))
    log(f"figures: {len(paths)} files in {fig_dir}")
    return paths
