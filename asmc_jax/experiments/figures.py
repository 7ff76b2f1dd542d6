"""``asmc figures``: every figure committed under docs/figures from the code, with a manifest of its inputs.

From an ``asmc reproduce --realistic`` folder (``--from DIR``; without it the reproduction runs first, into
``--work``), it draws, with no further simulation: ``errors.png`` (the README's and docs/paper-cases.md's),
``errors_realistic.png``, ``case3_profiles.png`` (both profiles side by side: the chattering),
``case3_mjx_joints.png``, ``case3_mjx_torques.png``, ``case3_realistic_mjx_torques.png`` and the clip
``case3.gif``. With ``--tune-report DIR`` (an ``asmc tune-report`` folder) also ``tuning_heldout.png`` from
its report.json. ``manifest.json`` beside them names, per file, the command, the commit, the inputs (with
their sha256) and the file's own sha256, so that a test can check a linked figure came from here.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

COMMAND = "figures"
HELP = "regenerate the committed figures in docs/figures from a reproduce run, with a manifest"
DESCRIPTION = """\
Regenerates the figures committed under docs/figures: errors.png and the case 3
figures (joint space, torques, both profiles side by side, the clip case3.gif)
from an asmc reproduce --realistic folder (--from DIR; without it the
reproduction runs first, about two minutes on 2 CPU cores), and, with
--tune-report DIR, tuning_heldout.png from that report. Writes manifest.json
beside them: per file the command, the commit and the sha256 of its inputs."""
EXAMPLE = "asmc figures --out docs/figures --from runs/reproduce"

#: figures copied from the reproduce folder's figures/ (drawn by reproduce.draw_figures)
REPRODUCE_FIGURES = ("errors.png", "errors_realistic.png", "case3_profiles.png", "case3_mjx_joints.png",
                     "case3_mjx_torques.png", "case3_realistic_mjx_torques.png")
CLIP = ("case3_mjx.npz", "case3.gif")


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def figures(out_dir, run_dir, tune_report=None, log=print) -> dict:
    """Draw the figures into ``out_dir`` from ``run_dir`` (a reproduce --realistic folder) and write the
    manifest; returns it. ValueError (one line) for a folder that lacks what a figure needs."""
    from asmc_jax.experiments import animate, reproduce
    from asmc_jax.io import write_json_atomic

    out_dir, run_dir = Path(out_dir), Path(run_dir)
    meta = run_dir / "metrics.json"
    if not meta.is_file() or "realistic" not in json.loads(meta.read_text()):
        raise ValueError(f"{str(run_dir)!r} is not an asmc reproduce --realistic folder (its metrics.json has no "
                         "'realistic' runs)")
    tmp = run_dir / "figures"
    reproduce.draw_figures(run_dir, tmp, log=log)
    out_dir.mkdir(parents=True, exist_ok=True)
    commit = git_commit()
    entries = {}
    inputs = {"metrics.json": sha256(meta)}
    for name in REPRODUCE_FIGURES:
        shutil.copyfile(tmp / name, out_dir / name)
        entries[name] = {"from": "asmc reproduce --realistic, then reproduce.draw_figures", "inputs": inputs}
    npz, gif = CLIP
    animate.animate(run_dir / npz, out_dir / gif, fps=20, speed=1.0, dpi=80, log=log)
    entries[gif] = {"from": f"asmc animate {npz} --fps 20 --speed 1 --dpi 80", "inputs": {npz: sha256(run_dir / npz)}}
    if tune_report is not None:
        from asmc_jax.tuning import report

        rj = Path(tune_report) / "report.json"
        if not rj.is_file():
            raise ValueError(f"--tune-report {str(tune_report)!r}: no report.json (not an asmc tune-report folder)")
        report.figure(json.loads(rj.read_text()), out_dir / "tuning_heldout.png")
        entries["tuning_heldout.png"] = {"from": "asmc tune-report, then tuning.report.figure",
                                         "inputs": {"report.json": sha256(rj)}}
    for name, e in entries.items():
        e["sha256"] = sha256(out_dir / name)
    previous = {}
    if (out_dir / "manifest.json").is_file():  # figures drawn by an earlier call with other inputs stay listed
        previous = json.loads((out_dir / "manifest.json").read_text()).get("files", {})
    manifest = {"command": "asmc figures", "commit": commit, "reproduce_folder_sim": json.loads(meta.read_text())["sim"],
                "files": {**previous, **{k: {**v, "commit": commit} for k, v in entries.items()}}}
    write_json_atomic(out_dir / "manifest.json", manifest)
    log(f"figures: {len(entries)} files and manifest.json in {out_dir}")
    return manifest


def add_arguments(parser) -> None:
    from asmc_jax import arguments as a

    a.add_out(parser, COMMAND, "the figures and manifest.json (docs/figures for the committed ones)")
    parser.add_argument("--from", dest="source", default=None, metavar="DIR",
                        help="an asmc reproduce --realistic folder to draw from; without it the reproduction runs "
                             "first, into --work")
    parser.add_argument("--work", default="runs/figures-reproduce", metavar="DIR",
                        help="where the reproduction runs when --from is not given")
    parser.add_argument("--tune-report", default=None, metavar="DIR",
                        help="an asmc tune-report folder: also draw tuning_heldout.png from its report.json")


def main(args) -> int:
    from asmc_jax import arguments as a
    from asmc_jax.errors import InputError

    source = args.source
    if source is None:
        from asmc_jax.control.controller import paper_gains
        from asmc_jax.experiments import reproduce
        from asmc_jax.model import robot
        from asmc_jax.scenario import scenarios
        from asmc_jax.sim.step import SimConfig

        a.log(f"figures: no --from; running asmc reproduce --realistic into {args.work}")
        reproduce.reproduce(Path(args.work), robot.load_model(), scenarios.load_scenarios("paper"), paper_gains("sat"),
                            SimConfig(), figures=False, log=a.log, profile="realistic")
        source = args.work
    try:
        figures(Path(args.out), Path(source), args.tune_report, log=a.log)
    except ValueError as exc:
        raise InputError(f"figures: {exc}") from None
    return 0
