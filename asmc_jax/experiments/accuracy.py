"""``asmc accuracy``: which integrator and physics timestep a sweep can afford, by measured accuracy.

Samples scenarios from the sweep's own distribution (``scenarios.sample``, the sweep's seed rule), under
each interface profile, and runs every candidate setting (integrator, physics substeps under the control
period, friction integration) in MJX in float32, the sweep's precision, against a converged reference
(by default RK4 at 0.125 ms in float64). For each setting and profile it compares the sweep's own
statistics, p50, p90 and p99 of ``STAT_METRICS`` over the runs that did not diverge and the counts of
lost and diverged runs, with the reference's: signed relative differences, each against at least the
metric's round-off floor (``metrics.ROUNDOFF_FLOOR``) and a count against at least 1. The reference
setting is also run at the candidates' precision: a statistic it does not reproduce within ``TOLERANCE``
there cannot be judged at that precision and is left out (``unreproducible``). A setting passes where
every other statistic of every profile is within ``TOLERANCE``; the cheapest passing setting by measured
run time (compilation excluded, both profiles summed) is the recommendation. Where none passes, the
statistic that fails most often is named.

Writes ``accuracy.json``, ``accuracy.md`` and ``metrics.npz`` (every run's per-scenario metrics);
``parts/`` keeps each finished run, so ``--resume`` of a killed run redoes only the missing ones (and a
damaged one); as in every run folder (``asmc_jax.run_folder``), a part of another configuration (another n,
seed, sampling, simulation or gains) is refused, naming the field, with or without ``--resume``, and a
folder holding a run is refused without it.
"""

from __future__ import annotations

import dataclasses
import json
import time
import zipfile
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.drivers.mjx import MJXDriver
from asmc_jax.errors import InputError
from asmc_jax.io import git_commit, write_json_atomic, write_npz_atomic, write_text_atomic
from asmc_jax.model.robot import model_digest
from asmc_jax.run_folder import Record, Run
from asmc_jax.scenario import plants
from asmc_jax.scenario.interface import PROFILES
from asmc_jax.scenario.scenarios import SamplingConfig, sample_batch
from asmc_jax.sim import metrics as mt
from asmc_jax.sim.step import SimConfig

#: The metrics whose percentiles are compared (the sweep's headline metrics).
STAT_METRICS = ("ep_max_after_1s", "iae_p", "tau_rms", "tau_tv")
PERCENTILES = (50, 90, 99)
COUNTS = ("lost", "diverged")
TOLERANCE = 0.02


@dataclasses.dataclass(frozen=True)
class Setting:
    """A candidate physics setting: integrator, physics substeps per control period, friction integration."""

    integrator: str
    substeps: int
    friction: str

    @classmethod
    def parse(cls, text: str) -> "Setting":
        """``INTEGRATOR:SUBSTEPS:FRICTION``, e.g. ``euler:4:implicit``; checked by ``SimConfig``."""
        parts = text.split(":")
        if len(parts) != 3 or not parts[1].isdigit():
            raise InputError(f"accuracy: a setting is INTEGRATOR:SUBSTEPS:FRICTION (e.g. euler:4:implicit), got {text!r}")
        setting = cls(parts[0], int(parts[1]), parts[2])
        setting.sim(SimConfig())  # the integrator, substeps and friction checks of SimConfig
        return setting

    def sim(self, base: SimConfig) -> SimConfig:
        return dataclasses.replace(base, integrator=self.integrator, physics_substeps=self.substeps,
                                   friction=self.friction)

    def key(self) -> str:
        return f"{self.integrator}:{self.substeps}:{self.friction}"

    def label(self, control_period: float) -> str:
        return f"{self.integrator} {control_period / self.substeps * 1e3:g} ms {self.friction}"

    def force_evaluations(self) -> int:
        """Evaluations of the dynamics per control period (RK4: 4 per physics step)."""
        return self.substeps * (4 if self.integrator == "rk4" else 1)


#: The candidates at the 1 ms control period: RK4 at 0.5 ms (split friction: RK4 has no implicit damping),
#: Euler and implicitfast at 0.5 and 0.25 ms, each with split and implicit friction, and last the reference
#: setting itself at the candidates' precision, which tells what that precision alone moves
#: (``unreproducible``).
DEFAULT_SETTINGS = ("rk4:2:split", "euler:2:split", "euler:2:implicit", "euler:4:split", "euler:4:implicit",
                    "implicitfast:2:split", "implicitfast:2:implicit", "implicitfast:4:split",
                    "implicitfast:4:implicit", "rk4:8:split")
DEFAULT_REFERENCE = "rk4:8:split"


def draw_plants(mj_model, n: int, seed: int, sampling, profile: str, np_dtype):
    """The sweep's scenarios 0..n-1 of ``seed`` under ``profile``, as a plant batch."""
    return plants.plant_batch(mj_model, sample_batch(jax.random.key(seed), n, sampling, profile=profile), np_dtype)


def run_setting(mj_model, sim: SimConfig, gains, n: int, seed: int, sampling, profile: str, precision: str) -> dict:
    """One batch of the sweep's scenarios under ``sim`` in MJX: per-scenario metrics and flags (NumPy),
    with the seconds of compilation and of the run (compiled ahead, so the run excludes it)."""
    f64 = precision == "float64"
    with jax.enable_x64(f64):
        plant_batch = draw_plants(mj_model, n, seed, sampling, profile, np.float64 if f64 else np.float32)
        driver = MJXDriver(mj_model, sim, dtype=jnp.float64 if f64 else jnp.float32,
                           delay_buffer=PROFILES[profile]["delay_steps"])
        args = driver.inputs(plant_batch, gains)
        t0 = time.perf_counter()
        compiled = driver.program().lower(*args).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out, _ = compiled(*args)
        jax.block_until_ready(out)
        run_s = time.perf_counter() - t0
    result = {k: np.asarray(v)[:n] for k, v in out.items()}
    return {"metrics": result, "compile_s": compile_s, "run_s": run_s}


def statistics(result: dict) -> dict:
    """p50, p90, p99 of ``STAT_METRICS`` over the runs that did not diverge (NaN where none is finite), and
    the counts of ``COUNTS``; the sweep's summary rules (``sweep.summarize``)."""
    ok = ~np.asarray(result["diverged"], bool)
    out = {}
    for m in STAT_METRICS:
        vals = np.asarray(result[m], np.float64)
        vals = vals[ok & np.isfinite(vals)]
        for p in PERCENTILES:
            out[f"{m}_p{p}"] = float(np.percentile(vals, p)) if vals.size else float("nan")
    for c in COUNTS:
        out[c] = int(np.sum(np.asarray(result[c], bool)))
    return out


def stat_keys() -> list[str]:
    return [f"{m}_p{p}" for m in STAT_METRICS for p in PERCENTILES] + list(COUNTS)


def relative_differences(stats: dict, ref: dict) -> dict:
    """Signed (value - reference) / max(|reference|, floor) of every statistic: a metric's floor is its
    ``metrics.ROUNDOFF_FLOOR``, a count's is 1. NaN on both sides: 0; on one side: inf."""
    out = {}
    for key in stat_keys():
        value, reference = stats[key], ref[key]
        if np.isnan(value) or np.isnan(reference):
            out[key] = 0.0 if np.isnan(value) and np.isnan(reference) else float("inf")
            continue
        floor = 1.0 if key in COUNTS else mt.ROUNDOFF_FLOOR[key.rsplit("_p", 1)[0]]
        out[key] = (value - reference) / max(abs(reference), floor)
    return out


def unreproducible(rows: list[dict], reference: str, tolerance: float = TOLERANCE) -> dict[str, list[str]]:
    """Per profile, the statistics that the reference setting itself, run at the candidates' precision
    (its row among ``rows``, where there is one), does not reproduce within ``tolerance``: no candidate at
    that precision can be judged on them (float32 round-off, amplified where runs are chaotic, such as those
    that leave the path, moves them more than the tolerance), so ``assess`` leaves them out."""
    out = {}
    for r in rows:
        if r["setting"] == reference:
            out[r["profile"]] = [k for k, v in r["rel"].items() if abs(v) > tolerance]
    return out


def assess(rows: list[dict], tolerance: float = TOLERANCE, excluded: dict | None = None,
           floor: str | None = None) -> dict:
    """The recommendation from the table rows (one per setting and profile, with ``rel`` and ``run_s``):
    each setting passes where every ``|rel|`` of every profile is within ``tolerance``, leaving out the
    statistics ``excluded`` names for a profile (``unreproducible``); the cheapest passing one (least run
    seconds over its profiles) is chosen, never ``floor`` (the reference setting at the candidates'
    precision, which passes by construction where ``excluded`` comes from it). Where none passes,
    ``deciding`` names the statistic that fails in the most candidates (ties: the larger worst deviation)."""
    excluded = excluded or {}
    by_setting: dict[str, dict] = {}
    for r in rows:
        s = by_setting.setdefault(r["setting"], {"setting": r["setting"], "label": r["label"], "run_s": 0.0,
                                                 "worst": 0.0, "worst_stat": None, "failing": set()})
        s["run_s"] += r["run_s"]
        for key, rel in r["rel"].items():
            if key in excluded.get(r["profile"], ()):
                continue
            name = f"{r['profile']} {key}"
            if abs(rel) > tolerance:
                s["failing"].add(name)
            if abs(rel) > s["worst"] or s["worst_stat"] is None:
                s["worst"], s["worst_stat"] = abs(rel), name
    settings = []
    for s in by_setting.values():
        settings.append({**s, "passed": not s["failing"], "failing": sorted(s["failing"])})
    candidates = [s for s in settings if s["setting"] != floor]
    passing = sorted((s for s in candidates if s["passed"]), key=lambda s: s["run_s"])
    out = {"tolerance": tolerance, "settings": settings, "chosen": passing[0]["setting"] if passing else None,
           "deciding": None, "excluded": {p: list(k) for p, k in excluded.items()}, "floor": floor}
    if candidates and not passing:
        fails = Counter(k for s in candidates for k in s["failing"])
        worst = {k: max(abs(r["rel"][k.split(" ", 1)[1]]) for r in rows if r["profile"] == k.split(" ", 1)[0])
                 for k in fails}
        out["deciding"] = max(fails, key=lambda k: (fails[k], worst[k]))
    return out


def _part_path(out_dir: Path, profile: str, setting: Setting, precision: str) -> Path:
    return out_dir / "parts" / f"{profile}_{setting.key().replace(':', '_')}_{precision}.npz"


#: The fields of a part's spec that its file name says (``_part_path``); the others are the run's fingerprint.
PART_KEYS = ("profile", "setting", "precision")


def _load_part(path: Path, spec: dict):
    """(what a finished run saved in ``parts/`` records, as a run folder ``Record``: the fields of its spec
    that the whole run shares; its run, or None). One that cannot be read, or whose file name does not say
    its spec's profile, setting and precision, is damaged: run again on ``--resume``."""
    try:
        with np.load(path) as z:
            saved = json.loads(str(z["spec"][()]))
            if not isinstance(saved, dict):
                raise ValueError("its spec is not a JSON object")
            got = {"metrics": {k[2:]: z[k] for k in z.files if k.startswith("m_")},
                   "compile_s": float(z["compile_s"]), "run_s": float(z["run_s"])}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        return Record(path, damaged=(str(exc).splitlines() or [type(exc).__name__])[0][:120], remade=True), None
    if spec is not None and any(saved.get(k) != spec.get(k) for k in PART_KEYS):
        return Record(path, damaged=f"it holds the run of {', '.join(str(saved.get(k)) for k in PART_KEYS)}",
                      remade=True), None
    return Record(path, fields={k: v for k, v in saved.items() if k not in PART_KEYS}), got


def accuracy(out_dir: Path, mj_model, base: SimConfig, gains, n: int = 256, seed: int = 0, sampling=None,
             profiles=("ideal", "realistic"), settings=DEFAULT_SETTINGS, reference: str = DEFAULT_REFERENCE,
             reference_precision: str = "float64", precision: str = "float32", resume: bool = False,
             command: str | None = None, log=lambda msg: None) -> dict:
    """Run the reference and every setting under every profile; write accuracy.json, accuracy.md and
    metrics.npz into ``out_dir``; return the record."""
    commit = git_commit()  # of the code that runs, read before it does
    sampling = sampling or SamplingConfig()
    out_dir = Path(out_dir)
    ref_setting = Setting.parse(reference)
    cands = [Setting.parse(s) for s in settings]
    spec_base = {"n": n, "seed": seed, "sampling": dataclasses.asdict(sampling), "sim": dataclasses.asdict(base),
                 "gains": gains.to_json(), "model_sha256": model_digest(mj_model)}
    spec_base = json.loads(json.dumps(spec_base))
    runs, arrays = {}, {}
    plan = [(p, ref_setting, reference_precision) for p in profiles] + [(p, s, precision) for p in profiles for s in cands]
    specs = [{**spec_base, "profile": profile, "setting": setting.key(), "precision": prec}
             for profile, setting, prec in plan]
    paths = [_part_path(out_dir, profile, setting, prec) for profile, setting, prec in plan]
    # every part there must be of this run (another setting's too: parts of one run are kept across a
    # --resume with other --settings); accuracy.json only shows that a run is there
    run_folder = Run(out_dir, "accuracy", spec_base)
    by_path = dict(zip(paths, specs))
    parts = {p: _load_part(p, by_path.get(p)) for p in sorted((out_dir / "parts").glob("*.npz"))}
    records = [record for record, _ in parts.values()]
    records += [Record(out_dir / "accuracy.json", marker=True)] if (out_dir / "accuracy.json").exists() else []
    done = sum(parts.get(p, (None, None))[1] is not None for p in paths)
    run_folder.check(records, resume, what=f"{done} of {len(plan)} runs in parts/", log=log)
    run_folder.clean("parts", log=log)
    for i, ((profile, setting, prec), spec, part) in enumerate(zip(plan, specs, paths)):
        sim = setting.sim(base)
        got = parts.get(part, (None, None))[1]
        if got is None:
            log(f"accuracy [{i + 1}/{len(plan)}]: {profile}, {setting.label(base.control_period)}, {prec}, "
                f"{n} scenarios x {base.horizon:g} s ...")
            got = run_setting(mj_model, sim, gains, n, seed, sampling, profile, prec)
            write_npz_atomic(part, spec=np.array(json.dumps(spec)), compile_s=got["compile_s"], run_s=got["run_s"],
                             **{f"m_{k}": v for k, v in got["metrics"].items()})
            log(f"  compiled in {got['compile_s']:.1f} s, ran in {got['run_s']:.1f} s")
        else:
            log(f"accuracy [{i + 1}/{len(plan)}]: {profile}, {setting.label(base.control_period)}: from {part}")
        runs[(profile, setting.key(), prec)] = got
        for k in STAT_METRICS + COUNTS:
            arrays[f"{profile}/{setting.key()}/{prec}/{k}"] = np.asarray(got["metrics"][k])
    rows, reference_rows = [], []
    for profile in profiles:
        ref_run = runs[(profile, ref_setting.key(), reference_precision)]
        ref_stats = statistics(ref_run["metrics"])
        reference_rows.append({"profile": profile, "setting": ref_setting.key(),
                               "label": ref_setting.label(base.control_period), "precision": reference_precision,
                               "stats": ref_stats, "physics_steps_per_control_step": ref_setting.substeps,
                               "force_evaluations_per_control_step": ref_setting.force_evaluations(),
                               "run_s": ref_run["run_s"], "compile_s": ref_run["compile_s"]})
        for s in cands:
            run = runs[(profile, s.key(), precision)]
            stats = statistics(run["metrics"])
            rows.append({"profile": profile, "setting": s.key(), "label": s.label(base.control_period),
                         "precision": precision, "stats": stats, "rel": relative_differences(stats, ref_stats),
                         "physics_steps_per_control_step": s.substeps,
                         "force_evaluations_per_control_step": s.force_evaluations(),
                         "run_s": run["run_s"], "compile_s": run["compile_s"]})
    twin = precision != reference_precision and ref_setting in cands  # the reference at the candidates' precision
    verdict = assess(rows, excluded=unreproducible(rows, ref_setting.key()) if twin else {},
                     floor=ref_setting.key() if twin else None)
    current = Setting(SimConfig.integrator, SimConfig.physics_substeps, SimConfig.friction).key()
    content = {"command": command, "commit": commit, "n": n, "seed": seed, "horizon": base.horizon,
               "control_period": base.control_period, "sampling": dataclasses.asdict(sampling),
               "profiles": list(profiles), "precision": precision, "reference": reference_rows, "rows": rows,
               **verdict, "current_default": current}
    write_npz_atomic(out_dir / "metrics.npz", **arrays)
    write_json_atomic(out_dir / "accuracy.json", content)
    write_text_atomic(out_dir / "accuracy.md", markdown(content))
    chosen = verdict["chosen"]
    log(f"accuracy: {'cheapest within ' + format(TOLERANCE, '.0%') + ': ' + chosen if chosen else 'no setting within ' + format(TOLERANCE, '.0%') + ' (deciding: ' + str(verdict['deciding']) + ')'}"
        f"; current default {current}; wrote {out_dir}/accuracy.md")
    return content


def _pct(x: float) -> str:
    return "inf" if not np.isfinite(x) else f"{x:+.2%}"


def markdown(c: dict) -> str:
    period = c["control_period"]
    lines = [
        f"# Sweep accuracy: {c['n']} sampled scenarios x {c['horizon']:g} s, seed {c['seed']}, control period "
        f"{period * 1e3:g} ms",
        "",
        f"Command: `{c['command']}`  ",
        f"Commit: `{c['commit']}`",
        "",
        f"Reference: {c['reference'][0]['label']} in {c['reference'][0]['precision']}; candidates in "
        f"{c['precision']}. Each cell is the candidate's statistic relative to the reference's (p50, p90, p99 "
        "over the runs that did not diverge; counts against at least 1). Cost: physics steps (and force "
        "evaluations) per control step, seconds of the batch's run on this machine (compilation excluded).",
        "",
        "Reference statistics:",
        "",
        "| profile | " + " | ".join(stat_keys()) + " | run s |",
        "|---|" + "---|" * (len(stat_keys()) + 1),
    ]
    for r in c["reference"]:
        cells = [f"{r['stats'][k]:.4g}" if k not in COUNTS else str(r["stats"][k]) for k in stat_keys()]
        lines.append(f"| {r['profile']} | " + " | ".join(cells) + f" | {r['run_s']:.3g} |")
    lines += ["", "| setting | profile | steps (evals) / control step | run s | " + " | ".join(stat_keys()) + " |",
              "|---|---|---|---|" + "---|" * len(stat_keys())]
    excluded = c.get("excluded", {})
    for r in c["rows"]:
        cells = [_pct(r["rel"][k]) + (f" ({r['stats'][k]})" if k in COUNTS else "") for k in stat_keys()]
        cells = [f"[{x}]" if k in excluded.get(r["profile"], ()) else x for k, x in zip(stat_keys(), cells)]
        lines.append(f"| {r['label']} | {r['profile']} | {r['physics_steps_per_control_step']} "
                     f"({r['force_evaluations_per_control_step']}) | {r['run_s']:.3g} | " + " | ".join(cells) + " |")
    if any(excluded.values()):
        ref_label = c["reference"][0]["label"]
        lines += ["", f"[In brackets]: statistics that the reference setting itself ({ref_label}) does not reproduce "
                  f"within {c['tolerance']:.0%} in {c['precision']}, so no {c['precision']} setting is judged on them: "
                  + "; ".join(f"{p}: {', '.join(k) if k else 'none'}" for p, k in excluded.items()) + "."]
    lines += ["", f"Within {c['tolerance']:.0%} of the reference on every statistic judged, every profile:", ""]
    for s in sorted(c["settings"], key=lambda s: s["run_s"]):
        why = "yes" if s["passed"] else f"no ({len(s['failing'])} outside: {', '.join(s['failing'])})"
        if s["setting"] == c.get("floor"):
            why = "the reference at this precision: the floor, not a candidate"
        lines.append(f"- {s['label']} (run {s['run_s']:.1f} s): {why}; largest |difference| {s['worst']:.2%} "
                     f"({s['worst_stat']})")
    lines.append("")
    if c["chosen"] is None and c["deciding"] is None:
        lines.append("No candidate besides the reference's own setting was run.")
    elif c["chosen"]:
        label = next(s["label"] for s in c["settings"] if s["setting"] == c["chosen"])
        lines.append(f"Cheapest within {c['tolerance']:.0%}: **{label}** (`{c['chosen']}`); the sweep's default "
                     f"before this run: `{c['current_default']}`.")
    else:
        lines.append(f"No setting is within {c['tolerance']:.0%}; the statistic that decides is "
                     f"**{c['deciding']}** (outside in the most settings). The sweep's default: "
                     f"`{c['current_default']}`.")
    return "\n".join(lines) + "\n"
