"""``asmc figures``: every figure committed under docs/figures from the code, with a manifest of its inputs.

Each figure is drawn from the folder of the command that produced its data, with no further simulation:

  --from DIR         an ``asmc reproduce --realistic`` folder (without any folder given, the reproduction
                     runs first, into ``--work``): ``errors.png``, ``errors_realistic.png``,
                     ``case3_profiles.png`` (both profiles side by side: the chattering), ``case3_mjx_joints.png``,
                     ``case3_mjx_torques.png``, ``case3_realistic_mjx_torques.png`` and the clip ``case3.gif``;
  --sweep DIR        a finished ``asmc sweep``: ``sweep_envelope.png``, ``sweep_ep_distribution.png``;
  --envelope DIR     an ``asmc envelope`` folder: ``envelope_controllers.png``;
  --tune-report DIR  an ``asmc tune-report`` folder: ``tuning_heldout.png``;
  --tune DIR         an ``asmc tune`` folder: ``tuning_loss.png``;
  --compare DIR...   asmc tune and tune-cmaes folders of one config: ``tuning_cmaes_vs_gradient.png``.

``manifest.json`` beside them names, per file, the command that made its inputs, the commit, the inputs (with
their sha256) and the file's own sha256, so that a test can check a linked figure came from here; figures
drawn by an earlier call from other folders stay listed.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from pathlib import Path

from asmc_jax.experiments import sweep as sw
from asmc_jax.io import git_commit, write_json_atomic
from asmc_jax.plots import animate, reproduce
from asmc_jax.plots import sweep as sweep_plots
from asmc_jax.plots import tuning as tuning_plots
from asmc_jax.plots import worst_case as worst_case_plots
from asmc_jax.tuning import gradient

#: figures copied from the reproduce folder's figures/ (drawn by reproduce.draw_figures)
CASE = "case3"  # the case the committed figures show
REPRODUCE_FIGURES = ("errors.png", "errors_realistic.png", "case3_profiles.png", "case3_mjx_joints.png",
                     "case3_mjx_torques.png", "case3_realistic_mjx_torques.png")
CLIP = ("case3_mjx.npz", "case3.gif")
#: figures copied from a sweep's plots.sweep.sweep_figures (the fault-time figure only exists when fault times vary)
SWEEP_FIGURES = ("sweep_envelope.png", "sweep_ep_distribution.png", "sweep_fault_time.png")


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _check_reproduce_folder(run_dir: Path) -> None:
    """ValueError (one line) unless ``run_dir`` is a reproduce --realistic folder of the paper's case 3 with every
    series its figures read: checked before anything is drawn."""
    content = _record(run_dir, "metrics.json", "asmc reproduce --realistic")
    if not isinstance(content, dict) or "realistic" not in content:
        raise ValueError(f"{str(run_dir)!r} is not an asmc reproduce --realistic folder (its metrics.json has no "
                         "'realistic' runs)")
    names = [s.get("name") for s in content.get("scenarios", []) if isinstance(s, dict)]
    if CASE not in names:
        raise ValueError(f"{str(run_dir)!r}: no scenario {CASE!r} among {names[:5]} (the committed figures show the "
                         "paper's case 3: run asmc reproduce --realistic with --scenarios paper)")
    engines = sorted({r.get("engine") for r in content.get("runs", []) if isinstance(r, dict)} - {None})
    for name in names:
        for prof in ("", "_realistic"):
            for eng in engines:
                if not (run_dir / f"{name}{prof}_{eng}.npz").is_file():
                    raise ValueError(f"{str(run_dir)!r}: no {name}{prof}_{eng}.npz, a series its metrics.json lists")
    if not (run_dir / CLIP[0]).is_file():
        raise ValueError(f"{str(run_dir)!r}: no {CLIP[0]} (the clip's series: a reproduce run with the MJX engine)")


def _reproduce_figures(out_dir: Path, run_dir: Path, log) -> tuple[dict, dict]:
    """errors.png, the case 3 figures and the clip from a reproduce --realistic folder (``_check_reproduce_folder``);
    (entries, its sim)."""
    meta = run_dir / "metrics.json"
    tmp = run_dir / "figures"
    reproduce.draw_figures(run_dir, tmp, log=log)
    entries = {}
    inputs = {"metrics.json": sha256(meta)}
    for name in REPRODUCE_FIGURES:
        shutil.copyfile(tmp / name, out_dir / name)
        entries[name] = {"from": "asmc reproduce --realistic, then reproduce.draw_figures", "inputs": inputs}
    npz, gif = CLIP
    animate.animate(run_dir / npz, out_dir / gif, fps=20, speed=1.0, dpi=80, log=log)
    entries[gif] = {"from": f"asmc animate {npz} --fps 20 --speed 1 --dpi 80", "inputs": {npz: sha256(run_dir / npz)}}
    return entries, json.loads(meta.read_text())["sim"]


def _record(folder: Path, name: str, what: str) -> dict:
    path = folder / name
    if not path.is_file():
        raise ValueError(f"{str(folder)!r}: no {name} (not an {what} folder)")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{str(path)!r} cannot be read ({str(exc).splitlines()[0]})") from None


def _sweep_figures(out_dir: Path, results: Path, manifest: dict) -> dict:
    """sweep_envelope.png and sweep_ep_distribution.png from a sweep's results table and its sweep.json
    record (no simulation)."""
    cols = sw.read_table(results)
    with tempfile.TemporaryDirectory() as tmp:
        made = sweep_plots.sweep_figures(cols, Path(tmp))
        entries = {}
        for path in made:
            if path.name in SWEEP_FIGURES:
                shutil.copyfile(path, out_dir / path.name)
                entries[path.name] = {
                    "from": f"asmc sweep --n {manifest.get('n')} --seed {manifest.get('seed')} "
                            f"(profile {manifest.get('profile')}), then plots.sweep.sweep_figures",
                    "inputs": {results.name: sha256(results), "sweep_fingerprint": manifest.get("fingerprint")}}
    return entries


def figures(out_dir, run_dir=None, tune_report=None, log=lambda msg: None, sweep=None, envelope=None, tune=None,
            compare=None, worst_case=None) -> dict:
    """Draw the figures into ``out_dir`` from the folders given, without simulating, and update the manifest
    (figures drawn earlier from other folders stay listed); returns it. ``run_dir``: a reproduce --realistic
    folder; ``sweep``: a finished sweep; ``envelope``: an envelope folder; ``tune_report``: a tune-report
    folder; ``tune``: an asmc tune folder (its loss history); ``compare``: asmc tune and tune-cmaes folders of
    one config, drawn side by side; ``worst_case``: an asmc worst-case folder (worst_case.json and the re-run's
    series in validate/), drawn as worst_case_<its folder's name>.png. ValueError (one line) for a folder that lacks what a figure needs, before drawing."""
    out_dir = Path(out_dir)
    sources = {"run_dir": run_dir, "sweep": sweep, "envelope": envelope, "tune_report": tune_report, "tune": tune,
               "compare": compare, "worst_case": worst_case}
    if all(v is None for v in sources.values()):
        raise ValueError("nothing to draw: give a reproduce folder or at least one of the other folders")
    records = {}  # every folder checked before anything is drawn (or the output folder made)
    if run_dir is not None:
        _check_reproduce_folder(Path(run_dir))
    if tune is not None:
        records["tune"] = gradient.read_history(tune, "--tune")
    if compare is not None:
        names = [("cmaes.json" if (Path(d) / "cmaes.json").is_file() else "history.json") for d in compare]
        records["compare"] = [_record(Path(d), n, "asmc tune or tune-cmaes") if n == "cmaes.json"
                              else gradient.read_history(d, "--compare") for d, n in zip(compare, names)]
    if tune_report is not None:
        records["tune_report"] = _record(Path(tune_report), "report.json", "asmc tune-report")
    if worst_case is not None:
        records["worst_case"] = _record(Path(worst_case), "worst_case.json", "asmc worst-case")
        if not any(Path(worst_case, "validate").glob("worst0_*.npz")):
            raise ValueError(f"{str(worst_case)!r}: no validate/worst0_*.npz (the re-run's series: a finished "
                             "asmc worst-case folder)")
    if sweep is not None:
        tables = [Path(sweep) / f"results.{fmt}" for fmt in sw.FORMATS if (Path(sweep) / f"results.{fmt}").is_file()]
        if not tables:
            raise ValueError(f"{str(sweep)!r}: no results.parquet or results.npz (not a finished asmc sweep folder)")
        records["sweep"] = _record(Path(sweep), "sweep.json", "asmc sweep")
    if envelope is not None and not (Path(envelope) / "results.npz").is_file():
        raise ValueError(f"{str(envelope)!r}: no results.npz (not an asmc envelope folder)")
    out_dir.mkdir(parents=True, exist_ok=True)
    commit = git_commit()
    entries, sim = {}, None
    if run_dir is not None:
        made, sim = _reproduce_figures(out_dir, Path(run_dir), log)
        entries.update(made)
    if sweep is not None:
        entries.update(_sweep_figures(out_dir, tables[0], records["sweep"]))
    if envelope is not None:
        results = Path(envelope) / "results.npz"
        sweep_plots.envelope_figure(results, out_dir / "envelope_controllers.png")
        entries["envelope_controllers.png"] = {"from": "asmc envelope, then plots.sweep.envelope_figure",
                                               "inputs": {"results.npz": sha256(results)}}
    if tune_report is not None:
        tuning_plots.heldout_figure(records["tune_report"], out_dir / "tuning_heldout.png")
        entries["tuning_heldout.png"] = {"from": "asmc tune-report, then plots.tuning.heldout_figure",
                                         "inputs": {"report.json": sha256(Path(tune_report) / "report.json")}}
    if tune is not None:
        tuning_plots.loss_figure(records["tune"], out_dir / "tuning_loss.png")
        entries["tuning_loss.png"] = {"from": f"{records['tune'].get('command')}, then plots.tuning.loss_figure",
                                      "inputs": {"history.json": sha256(Path(tune) / "history.json")}}
    if compare is not None:
        labels = [f"{tuning_plots.run_curve(r)[0]}: {Path(d).name}" for r, d in zip(records["compare"], compare)]
        tuning_plots.curve_figure(records["compare"], out_dir / "tuning_cmaes_vs_gradient.png", labels)
        entries["tuning_cmaes_vs_gradient.png"] = {
            "from": "; ".join(str(r.get("command")) for r in records["compare"]) + "; then plots.tuning.curve_figure",
            "inputs": {f"{d}/{n}": sha256(Path(d) / n) for d, n in zip(compare, names)}}
    if worst_case is not None:
        name = f"worst_case_{Path(worst_case).resolve().name}.png"
        worst_case_plots.worst_case_figure(records["worst_case"], Path(worst_case) / "validate", out_dir / name)
        entries[name] = {"from": f"{records['worst_case'].get('command')}, then plots.worst_case.worst_case_figure",
                         "inputs": {"worst_case.json": sha256(Path(worst_case) / "worst_case.json")}}
    for name, e in entries.items():
        e["sha256"] = sha256(out_dir / name)
    previous = {}
    if (out_dir / "manifest.json").is_file():
        previous = json.loads((out_dir / "manifest.json").read_text())
    files = {**previous.get("files", {}), **{k: {**v, "commit": commit} for k, v in entries.items()}}
    manifest = {"command": "asmc figures", "commit": commit,
                "reproduce_folder_sim": sim if sim is not None else previous.get("reproduce_folder_sim"),
                "files": files}
    write_json_atomic(out_dir / "manifest.json", manifest)
    log(f"figures: {len(entries)} files and manifest.json in {out_dir}")
    return manifest
