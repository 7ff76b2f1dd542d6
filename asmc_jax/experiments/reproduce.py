"""``asmc reproduce``: the paper's simulation study (Section 5) with MuJoCo MJX as the plant.

Runs the scenarios (default: the paper's three cases) in one vmapped, jit-compiled MJX rollout, and
again in standard C MuJoCo with the same controller code, and writes, into the output folder:
  metrics.json            gains, simulation settings and one record per run and engine
  <name>_<engine>.npz     the time series of each run
  report.md               our metrics beside the paper's, with their ratio
The command then draws figures/*.png from the saved series (``asmc_jax.plots.reproduce.draw_figures``;
``asmc plot`` draws the same): counterparts of the paper's Figs. 9-30 for each run (MJX), its joint-space
figure, and errors.png (e_p and e_n of every run in both engines).
With ``profile="realistic"`` (``asmc reproduce --realistic``) the cases run again under the
realistic interface profile in both engines (``<name>_realistic_<engine>.npz``), beside the ideal ones in
report.md, and an ablation runs in MJX: each imperfection of the profile alone on each case, in one
vmapped rollout, with its cost against the ideal run in ep_max_after_1s, iae_p and tau_tv (the figures
then show the realistic runs too, and each case both profiles side by side).
Every file is written atomically.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from asmc_jax.control.gains import Gains, paper_gains
from asmc_jax.drivers import mjx
from asmc_jax.errors import InputError
from asmc_jax.experiments import validate as va
from asmc_jax.io import write_json_atomic, write_text_atomic
from asmc_jax.run_folder import refuse_foreign
from asmc_jax.scenario import interface, plants
from asmc_jax.scenario.scenarios import Scenario, paper_cases
from asmc_jax.sim import metrics as mt
from asmc_jax.sim import series as sr
from asmc_jax.sim.step import SimConfig

#: The paper's reported numbers (Section 5.1, 5.3). None: not reported.
PAPER = {
    "case1": {"ep_max": 1.1e-5, "ep_max_after_1s": None, "en_max": 4.1e-5, "en_max_phase2": None},
    "case2": {"ep_max": 6.6e-4, "ep_max_after_1s": 4.6e-4, "en_max": 0.095, "en_max_phase2": 0.0026},
    "case3": {"ep_max": 2.8e-3, "ep_max_after_1s": 4.2e-4, "en_max": 0.106, "en_max_phase2": 0.0032},
}
#: Reproduction target: each reproduced number at most this multiple of the paper's.
TARGET_RATIO = 3.0
NOT_PAPER = ("Only the paper's cases as it ran them are compared (their plant and fault, the paper's gains, a 1 ms "
             "control period and a 10 s horizon).")

#: The ablation of the realistic profile: each imperfection alone (name, the overrides on the ideal profile).
_R = interface.PROFILES["realistic"]
ABLATION = (
    ("quantisation", dict(encoder_counts=_R["encoder_counts"])),
    ("noise", dict(noise_std=interface.ONE_COUNT_NOISE)),  # the realistic profile has none: one count (std)
    ("velocity filter", dict(velocity_cutoff_hz=_R["velocity_cutoff_hz"])),
    ("delay", dict(delay_steps=_R["delay_steps"])),
    ("torque limit", dict(torque_limit=_R["torque_limit"])),
    ("lag", dict(actuator_time_constant=_R["actuator_time_constant"])),
)
ABLATION_METRICS = ("ep_max_after_1s", "iae_p", "tau_tv")


def paper_runs(scenarios: list[Scenario], gains: Gains, sim: SimConfig) -> list[str]:
    """The names of ``scenarios`` that are the paper's cases as the paper ran them: a case of ``PAPER`` with
    the plant, fault and interface of ``scenarios.paper_cases()``, under the paper's gains, its 1 ms control
    period and its 10 s horizon. Only these are set against the paper's numbers: another plant, other gains or
    another horizon under a case's name would be compared with numbers it never produced."""
    paper = {s.name: s.to_json() for s in paper_cases()}
    default = SimConfig()
    if (gains.to_json() != paper_gains().to_json() or sim.horizon != default.horizon
            or sim.control_period != default.control_period):
        return []
    return [s.name for s in scenarios if s.name in PAPER and s.to_json() == paper.get(s.name)]


def ablation_cases(scenarios: list[Scenario]) -> list[Scenario]:
    """Each imperfection alone on each scenario (ideal profile plus one override), named ``<case>+<name>``."""
    return [dataclasses.replace(s, name=f"{s.name}+{name.replace(' ', '_')}", profile="ideal", overrides=over)
            for name, over in ABLATION for s in scenarios]


def torque_usage(series: dict, scenarios: list[Scenario]) -> list[float]:
    """max over time and joints of |tau_c| / tau_max per run (inf limit: 0); > 1 means the limit clipped."""
    out = []
    for i, s in enumerate(scenarios):
        lim = s.interface_values()["torque_limit"]
        peak = np.nanmax(np.abs(np.asarray(series["tau_c"][i])), axis=0)
        out.append(0.0 if lim is None else float(np.max(peak / np.asarray(lim))))
    return out


def profile_markdown(ideal: list[dict], real: list[dict], usage: list[float], ablation: dict | None) -> list[str]:
    keys = ("ep_max", "ep_max_after_1s", "en_max", "iae_p", "tau_rms", "tau_tv")
    r = interface.PROFILES["realistic"]
    lines = ["", "## Ideal against realistic interface profile", "",
             f"Realistic: delay {r['delay_steps']} sample, {r['encoder_counts']} counts/rev, noise std "
             f"{r['noise_std']:.3g} rad (the ablation's noise run: one count, {interface.ONE_COUNT_NOISE:.3g} rad), velocity low-pass {r['velocity_cutoff_hz']:g} Hz, torque limit "
             f"{list(r['torque_limit'])} N m, current-loop lag {r['actuator_time_constant'] * 1e3:g} ms. "
             "torque use: max over time and joints of |tau_c| / limit (<= 1: the limit never clipped).", "",
             "| run | profile | engine | " + " | ".join(f"{k} ({mt.METRIC_UNITS[k]})" for k in keys)
             + " | torque use | diverged |", "|---" * (len(keys) + 5) + "|"]
    n = len(usage)
    for prof, recs in (("ideal", ideal), ("realistic", real)):
        for j, rec in enumerate(recs):
            use = f"{usage[j % n]:.2f}" if prof == "realistic" else "-"
            lines.append(f"| {rec['name']} | {prof} | {rec['engine']} | " + " | ".join(f"{rec[k]:.3g}" for k in keys)
                         + f" | {use} | {rec['diverged']} |")
    if ablation:
        lines += ["", "## Ablation: each imperfection alone (MJX)", "",
                  "Cost = metric with that imperfection alone / metric of the ideal run (1: no cost).", "",
                  "| run | imperfection | " + " | ".join(f"{k} ({mt.METRIC_UNITS[k]})" for k in ABLATION_METRICS)
                  + " | " + " | ".join(f"cost {k}" for k in ABLATION_METRICS) + " | diverged |",
                  "|---" * (2 * len(ABLATION_METRICS) + 3) + "|"]
        base = {rec["name"]: rec for rec in ideal if rec["engine"] == "mjx"}
        for name, rec, imp in ablation["rows"]:
            b = base[name]
            lines.append(f"| {name} | {imp} | " + " | ".join(f"{rec[k]:.3g}" for k in ABLATION_METRICS) + " | "
                         + " | ".join(f"{rec[k] / max(b[k], mt.ROUNDOFF_FLOOR[k]):.3g}" for k in ABLATION_METRICS)
                         + f" | {rec['diverged']} |")
    return lines


def report_markdown(records: list[dict], gains: Gains, sim: SimConfig, walls: dict,
                    precision: str = "float64", cross: list[dict] | None = None, extra: list[str] | None = None,
                    paper_names=()) -> str:
    """report.md: our metrics beside the paper's, with ratios and the factor-3 target, for the runs named in
    ``paper_names`` (``paper_runs``: the paper's cases as the paper ran them)."""
    gj = gains.to_json()
    desc = (f"Controller `{gj['controller']}`: " + ", ".join(f"{k} = {v}" for k, v in gj.items()
                                                           if k not in ("controller", "saturation"))
            + (f", saturation `{gj['saturation']}`." if "saturation" in gj else "."))
    lines = [
        "# Paper reproduction: Truc et al. 2022, Section 5, with MuJoCo MJX as the plant",
        "",
        desc,
        f"Control period {sim.control_period * 1e3:g} ms (zero-order hold), physics {sim.integrator} at "
        f"{sim.physics_timestep * 1e3:g} ms, horizon {sim.horizon:g} s; MJX in {precision}, C MuJoCo in float64. "
        "Wall time: " + ", ".join(f"{e} {w:.1f} s" for e, w in walls.items()) + " (compilation included).",
        "",
        "## Against the paper",
        "",
        f"Ratio = ours / paper; the target is ratio <= {TARGET_RATIO:g}. " + NOT_PAPER,
        "",
        "| run | engine | metric | ours | paper | ratio | within target |",
        "|---|---|---|---|---|---|---|",
    ]
    for rec in records:
        ref = PAPER.get(rec["name"]) if rec["name"] in paper_names else None
        if ref is None:
            continue
        for key, paper_value in ref.items():
            if paper_value is None:
                continue
            ours = rec[key]
            ratio = ours / paper_value
            verdict = ("missing: the run ends before the metric's window" if ours != ours  # NaN
                       else "yes" if ratio <= TARGET_RATIO else "**no**")
            lines.append(f"| {rec['name']} | {rec['engine']} | {key} ({mt.METRIC_UNITS[key]}) | {ours:.3g} | "
                         f"{paper_value:.3g} | {ratio:.2f} | {verdict} |")
    lines += ["", "## All metrics", "", "| run | engine | " + " | ".join(f"{k} ({mt.METRIC_UNITS[k]})" for k in mt.METRICS)
              + " | diverged |", "|---" * (len(mt.METRICS) + 3) + "|"]
    for rec in records:
        lines.append(f"| {rec['name']} | {rec['engine']} | " + " | ".join(f"{rec[k]:.3g}" for k in mt.METRICS)
                     + f" | {rec['diverged']} |")
    if cross:
        lines += ["", "## MJX against C MuJoCo", "",
                  "q_maxdiff: max over time and joints of |q_mjx - q_mujoco|; then the largest relative difference "
                  "of any metric. Required: q_maxdiff <= 1e-4 rad and every metric within 5%.", "",
                  "| run | q_maxdiff (rad) | worst metric | its relative difference | agrees | why they part |",
                  "|---|---|---|---|---|---|"]
        for c in cross:
            worst = max(mt.METRICS, key=lambda k: c[f"{k}_rel_diff"])
            lines.append(f"| {c['name']} | {c['q_maxdiff']:.3g} | {worst} | {c[f'{worst}_rel_diff']:.2e} | "
                         f"{'yes' if c['agrees'] else '**no**'} | {c.get('reason') or '–'} |")
    lines += extra or []
    lines += ["", NOTES]
    return "\n".join(lines) + "\n"


def summary_lines(content: dict) -> list[str]:
    """What ``asmc reproduce`` prints: per case (C MuJoCo's run where it ran) each metric the paper reports,
    ours against the paper's with the ratio and whether it is within the factor-3 target, then the engines'
    agreement."""
    records, paper_names = content["runs"], content.get("paper_cases", ())
    engine = "mujoco" if any(r["engine"] == "mujoco" for r in records) else "mjx"
    lines = [f"reproduce: ours against the paper's (Section 5; {engine}; target: within {TARGET_RATIO:g}x)"]
    if not paper_names:
        lines.append("  no run to compare: " + NOT_PAPER)
    for rec in (r for r in records if r["engine"] == engine):
        ref = PAPER.get(rec["name"]) if rec["name"] in paper_names else None
        if ref is None:
            continue
        cells = []
        for key, paper_value in ref.items():
            if paper_value is None:
                continue
            ours = rec[key]
            if ours is None or ours != ours:
                cells.append(f"{key} – (the run ends before its window)")
            else:
                ratio = ours / paper_value
                cells.append(f"{key} {ours:.2g} {mt.METRIC_UNITS[key]} ({ratio:.2f}x{'' if ratio <= TARGET_RATIO else ', outside'})")
        lines.append(f"  {rec['name']}: " + ", ".join(cells))
    cross = content.get("cross_engine")
    if cross:
        worst = max(c["q_maxdiff"] for c in cross)
        lines.append(f"reproduce: engines agree on {sum(c['agrees'] for c in cross)}/{len(cross)} cases; worst q_maxdiff "
                     f"{worst:.2g} rad")
    return lines


NOTES = """## Reading the comparison

* **Case 1 is far below the paper.** With the nominal plant and no friction, the controller's
  computed-torque part cancels the dynamics exactly; what is left is the error of sampling the
  controller every 1 ms (zero-order hold), about 6e-7 m. The paper's 1.1e-5 m comes from its
  Simscape set-up (solver and sampling we cannot see).
* **The first second is friction.** In cases 2 and 3 the largest e_p sits near 0.3-0.4 s: the robot
  starts at rest and the required joint torques are of the order of the Table 2 breakaway torques
  (10-30 mN m), so joints 2 and 3 stick until the adaptive gains z_hat have grown. Without friction,
  case 2's ep_max drops more than tenfold (to about 1.6e-4 m). This start-up stiction is why case 2's
  ep_max lands at about 3.1x the paper's, just outside the factor-3 target; the model is not adjusted to
  hit it. From 1 s on, the errors match the paper closely (case 2: 4.5e-4 m against 4.6e-4 m).
* **Choices the paper leaves open** (all in `asmc_jax.control.trajectory.TrajectoryConfig` and
  `asmc_jax.scenario.scenarios`): the jerk fraction of the trapezoidal acceleration (1/3), phase 2 split in thirds
  (2 s each), the elbow branch (q2 >= 0), +10% on masses, centre-of-mass offsets (measured from each
  link's joint axis) and inertias in cases 2 and 3.
"""


def reproduce(
    out_dir: Path,
    mj_model,
    scenarios: list[Scenario],
    gains: Gains,
    sim: SimConfig,
    log=lambda msg: None,
    precision: str = "float64",
    engines=("mjx", "mujoco"),
    profile: str | None = None,
) -> dict:
    """Run the scenarios in MJX and C MuJoCo, write every result file, return the metrics.json content.

    ``profile="realistic"``: also the realistic runs and the ablation (module docstring).
    """
    out_dir = Path(out_dir)
    refuse_foreign(out_dir, "reproduce")  # before the runs: their files would mix with another command's
    names = [s.name for s in scenarios]
    saved = [(n, f"scenario {n!r}") for n in names]
    if profile == "realistic":
        saved += [(f"{n}_realistic", f"scenario {n!r} under the realistic profile") for n in names]
    clash = sr.clashes(saved)
    if clash:  # one run's series would silently replace the other's
        file, first, second = clash[0]
        raise InputError(f"reproduce: {first} and {second} would both be saved as {file}_<engine>.npz; rename one")
    records, cross, series, walls = va.evaluate(mj_model, scenarios, gains, sim, engines, precision, True, log)
    for engine in engines:
        va.write_series(out_dir, names, engine, series[engine], va.run_meta(scenarios, gains))
    content = {"command": "reproduce", "gains": gains.to_json(), "sim": sim.to_json(), "precision": precision,
               "scenarios": [s.to_json() for s in scenarios], "runs": records, "wall_s": walls,
               "paper_cases": paper_runs(scenarios, gains, sim)}
    if cross is not None:
        content["cross_engine"] = cross
    extra = None
    if profile == "realistic":
        extra = _realistic(out_dir, mj_model, scenarios, gains, sim, engines, precision, log, content, records)
    write_json_atomic(out_dir / "metrics.json", content)
    write_text_atomic(out_dir / "report.md", report_markdown(records, gains, sim, walls, precision, cross, extra,
                                                            content["paper_cases"]))
    return content


def _realistic(out_dir, mj_model, scenarios, gains, sim, engines, precision, log, content, ideal_records):
    """The realistic runs (both engines) and the ablation (MJX); fills ``content``, returns report lines."""
    real = [s.with_interface("realistic") for s in scenarios]
    log("realistic interface profile:")
    records, cross, series, walls = va.evaluate(mj_model, real, gains, sim, engines, precision, True, log)
    for engine in engines:
        va.write_series(out_dir, [f"{s.name}_realistic" for s in real], engine, series[engine], va.run_meta(real, gains))
    for rec in records:
        rec["profile"] = "realistic"
    usage = torque_usage(series["mjx"], real)
    abl = ablation_cases(scenarios)
    log(f"ablation: {len(abl)} runs (each imperfection alone) in one vmapped MJX rollout; compiling...")
    dtype = mjx.DTYPES[precision]
    start = time.perf_counter()
    with jax.enable_x64(precision == "float64"):
        res, _ = mjx.simulate(mj_model, plants.plant_batch(mj_model, abl, np.dtype(precision)), gains, sim,
                                  dtype=dtype)
    abl_wall = time.perf_counter() - start
    abl_records = va.run_records([s.name for s in abl], "mjx", res)
    n = len(scenarios)
    rows = [(scenarios[i % n].name, rec, ABLATION[i // n][0]) for i, rec in enumerate(abl_records)]
    content["realistic"] = {
        "profile": {k: v for k, v in interface.PROFILES["realistic"].items()},
        "scenarios": [s.to_json() for s in real], "runs": records, "cross_engine": cross, "wall_s": walls,
        "torque_use": dict(zip([s.name for s in real], usage)),
        "targets": {"none_diverged": not any(r["diverged"] for r in records), "no_limit_exceeded": max(usage) <= 1.0},
    }
    content["ablation"] = {"scenarios": [s.to_json() for s in abl],
                           "runs": [dict(rec, imperfection=imp, case=name) for name, rec, imp in rows],
                           "wall_s": abl_wall}
    lines = profile_markdown([r for r in ideal_records], records, usage, {"rows": rows})
    if cross:
        lines += ["", "MJX against C MuJoCo, realistic profile (same seeds, same noise): "
                  + ", ".join(f"{c['name']} q_maxdiff {c['q_maxdiff']:.2g} rad" for c in cross) + "."]
    t = content["realistic"]["targets"]
    lines += ["", f"Targets (paper's gains, realistic profile): none diverged: {'yes' if t['none_diverged'] else '**no**'}; "
              f"no torque limit exceeded: {'yes' if t['no_limit_exceeded'] else '**no**'} (largest use {max(usage):.2f})."]
    return lines
