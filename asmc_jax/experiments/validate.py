"""``asmc validate``: any gains on any scenarios, in MJX, in standard C MuJoCo, or both side by side.

Writes ``DIR/metrics.json`` in the schema of ``asmc reproduce`` (one record per scenario and engine)
and, with both engines, a ``cross_engine`` list: per scenario ``q_maxdiff`` (max over time and joints of
|q_mjx - q_mujoco|, rad), the relative difference of every metric, |mjx - mujoco| / |mujoco|
(``metrics.relative_change``: NaN in both engines agrees), whether the flags recovered and lost are the
same (``recovered_same``, ``lost_same``) and, where the engines part, when and why (``parting``). Beside it,
``DIR/report.md``: the per-scenario table of what a user compares (``markdown``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from asmc_jax.control.gains import Gains
from asmc_jax.drivers.engines import ENGINES, run_engine
from asmc_jax.io import write_json_atomic, write_text_atomic
from asmc_jax.run_folder import refuse_foreign
from asmc_jax.scenario import interface as itf
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import metrics as mt
from asmc_jax.sim import oscillation as osc
from asmc_jax.sim import series as sr
from asmc_jax.sim.step import SimConfig

#: Agreement required between the engines: joint angles and relative metric differences.
Q_MAXDIFF_TOL = 1e-4
METRIC_REL_TOL = 0.05
#: Chattering, for ``parting``: tau_c changes sign on at least this fraction of the control samples of the
#: window before the engines part (a sliding mode switching at the sample rate flips on about half of them).
CHATTER_FRACTION = 0.25
#: That window, s.
CHATTER_WINDOW = 0.1


def run_records(names, engine: str, result: dict, sim: SimConfig | None = None) -> list[dict]:
    """metrics.json run records from a batch of metrics (leading axis: run). ``recovered`` is None (no verdict)
    where ``sim``'s horizon ends before the hold at A does (``metrics.reaches_hold_end``)."""
    out = []
    for i, name in enumerate(names):
        rec = {"name": name, "engine": engine}
        rec.update({k: float(result[k][i]) for k in mt.ALL_METRICS + osc.SERIES_METRICS if k in result})
        rec.update({k: bool(result[k][i]) for k in mt.FLAGS + ("oscillating",) if k in result})
        if sim is not None and not mt.reaches_hold_end(sim):
            rec["recovered"] = None
        out.append(rec)
    return out


def parting(mjx_run: dict, c_run: dict, mjx_diverged: bool, c_diverged: bool, encoder_step: float,
            tol: float = Q_MAXDIFF_TOL) -> dict:
    """When and why two engines' runs of one scenario part (the series of ``asmc_jax.sim.series``, one run
    each): ``t_part`` (s, the first sample where max_j |q_mjx - q_mujoco| > ``tol``; None: never) and
    ``reason``, the first that applies of
      - "diverged in <engine> only" / "diverged in both";
      - "an encoder count flip at t = ... s (joint j)": the controllers' readings differ by a count (of
        ``encoder_step`` rad) at or before ``t_part``, while the true angles were still within ``tol``;
      - "chattering: tau_c of joint j changes sign on N% of the samples in the 0.1 s before": round-off
        amplified by a sliding mode switching near the sample rate;
      - "round-off grows to ... rad by t = ... s": the closed loop amplifies round-off with no switching;
      - "" where q never parts by more than ``tol``.
    """
    if mjx_diverged or c_diverged:
        which = "both" if mjx_diverged and c_diverged else ("mjx" if mjx_diverged else "mujoco") + " only"
        return {"t_part": None, "reason": f"diverged in {which}"}
    t = np.asarray(c_run["t"], np.float64)
    diff = np.abs(np.asarray(mjx_run["q"], np.float64) - np.asarray(c_run["q"], np.float64))
    over = np.flatnonzero(np.nanmax(diff, axis=-1) > tol)
    if not over.size:
        return {"t_part": None, "reason": ""}
    k = int(over[0])
    joint = int(np.argmax(diff[k]))
    if encoder_step > 0 and "q_meas" in mjx_run and "q_meas" in c_run:
        read = np.abs(np.asarray(mjx_run["q_meas"], np.float64) - np.asarray(c_run["q_meas"], np.float64))
        # a count apart where the true angles are not (a position within round-off of a count boundary)
        flip = (read[: k + 1] >= 0.5 * encoder_step) & (diff[: k + 1] < 0.5 * encoder_step)
        flips = np.flatnonzero(flip.any(axis=-1))
        if flips.size:
            f = int(flips[0])
            return {"t_part": float(t[k]), "reason": f"an encoder count flip at t = {t[f]:.3f} s "
                                                     f"(joint {int(np.argmax(flip[f])) + 1})"}
    n = max(2, int(round(CHATTER_WINDOW / max(t[1] - t[0], 1e-12))) if t.size > 1 else 2)
    tau = np.asarray(c_run["tau_c"], np.float64)[max(0, k - n): k + 1]
    flips = np.mean(np.signbit(tau[1:]) != np.signbit(tau[:-1]), axis=0) if len(tau) > 1 else np.zeros(3)
    j = int(np.argmax(flips))
    if flips[j] >= CHATTER_FRACTION:
        return {"t_part": float(t[k]), "reason": f"chattering: tau_c of joint {j + 1} changes sign on "
                                                 f"{flips[j]:.0%} of the samples in the {CHATTER_WINDOW:g} s before"}
    return {"t_part": float(t[k]), "reason": f"round-off grows to {np.nanmax(diff):.2g} rad by t = "
                                             f"{t[int(np.nanargmax(np.nanmax(diff, axis=-1)))]:.2f} s "
                                             f"(first above {tol:g} rad at {t[k]:.2f} s, joint {joint + 1})"}


def cross_engine(names, mjx_result, mjx_series, c_result, c_series, encoder_steps=None) -> list[dict]:
    """Per scenario, the agreement record (module doc). ``encoder_steps``: (N,) each scenario's encoder count,
    rad (0: exact positions), for ``parting``'s reasons."""
    out = []
    for i, name in enumerate(names):
        diff = np.abs(np.asarray(mjx_series["q"][i], np.float64) - c_series["q"][i])
        rec = {"name": name, "q_maxdiff": float(np.nanmax(diff)) if np.isfinite(diff).any() else float("nan")}
        for k in mt.ALL_METRICS:  # NaN in both (a missing ep_end_hold) agrees, in one does not
            a, b = float(mjx_result[k][i]), float(c_result[k][i])
            rec[f"{k}_rel_diff"] = mt.relative_change(b, a, k)
        for k in ("recovered", "lost"):  # flags compare exactly
            rec[f"{k}_same"] = bool(mjx_result[k][i]) == bool(c_result[k][i])
        rec["agrees"] = bool(rec["q_maxdiff"] <= Q_MAXDIFF_TOL
                             and all(rec[f"{k}_rel_diff"] <= METRIC_REL_TOL for k in mt.ALL_METRICS)
                             and rec["recovered_same"] and rec["lost_same"])
        step = 0.0 if encoder_steps is None else float(encoder_steps[i])
        rec.update(parting(sr.run_of(mjx_series, i), sr.run_of(c_series, i), bool(mjx_result["diverged"][i]),
                           bool(c_result["diverged"][i]), step))
        if not rec["agrees"] and not rec["reason"]:  # q within tolerance: a metric or a flag parts
            worst = max(mt.ALL_METRICS, key=lambda k: rec[f"{k}_rel_diff"])
            rec["reason"] = (f"{worst} differs by {rec[f'{worst}_rel_diff']:.1%}" if rec[f"{worst}_rel_diff"] > METRIC_REL_TOL
                             else "the lost or recovered flag differs")
        if rec["reason"] and c_result.get("oscillating") is not None and bool(c_result["oscillating"][i]):
            # a limit cycle amplifies round-off as switching does (oscillation.from_series)
            rec["reason"] += f"; the loop oscillates ({float(c_result['tau_osc_hz'][i]):.3g} Hz)"
        out.append(rec)
    return out


def encoder_steps(scenarios: list[Scenario]) -> np.ndarray:
    """(N,) each scenario's encoder count, rad (0: exact positions)."""
    return np.array([itf.encoder_step(s.interface_values()) for s in scenarios])


def evaluate(mj_model, scenarios, gains, sim, engines, precision="float64", keep_series=False, log=lambda msg: None):
    """Run ``engines``; return (records, cross_engine or None, series by engine, wall by engine)."""
    names = [s.name for s in scenarios]
    both = len(engines) == 2
    records, series, walls, results = [], {}, {}, {}
    for engine in engines:
        res, ser, wall = run_engine(engine, mj_model, scenarios, gains, sim, precision, record=both or keep_series, log=log)
        records += run_records(names, engine, res, sim)
        results[engine], series[engine], walls[engine] = res, ser, wall
    cross = None
    if both:
        cross = cross_engine(names, results["mjx"], series["mjx"], results["mujoco"], series["mujoco"],
                             encoder_steps(scenarios))
    return records, cross, series, walls


def run_meta(scenarios: list[Scenario], gains: Gains) -> list[dict]:
    """Per run, what its figures need beside the series (``asmc plot``): the gains' b (1/s) and h (rad/s)
    that define s = B e + edot and its boundary layer, the fault (lam, fault_time, s), the servo limit
    (N m, inf: none) and the profile's name. Controllers without a sliding surface (ctc): b, h NaN."""
    b, h = (np.asarray(getattr(gains, k, np.full(3, np.nan)), np.float64) for k in ("b", "h"))
    out = []
    for s in scenarios:
        lim = s.interface_values()["torque_limit"]
        out.append({"gain_b": b, "gain_h": h,
                    "lam": np.asarray(s.lam, np.float64), "fault_time": np.float64(s.fault_time),
                    "torque_limit": np.full(3, np.inf) if lim is None else np.broadcast_to(np.asarray(lim, np.float64), (3,)),
                    "profile": np.str_(s.profile), "controller": np.str_(gains.controller)})
    return out


def write_series(out_dir: Path, names, engine: str, series: dict, meta: list[dict] | None = None) -> list[Path]:
    """``<name>_<engine>.npz`` per run (``asmc_jax.sim.series``): its series and ``meta[i]`` (``run_meta``); the
    paths."""
    return sr.save_batch(out_dir, names, engine, series, meta)


def validate(out_dir: Path, mj_model, scenarios: list[Scenario], gains: Gains, sim: SimConfig,
             engine: str = "both", precision: str = "float64", save_series: bool = False,
             log=lambda msg: None) -> dict:
    refuse_foreign(out_dir, "validate")  # before the runs: their metrics.json would replace another command's
    engines = ENGINES if engine == "both" else (engine,)
    records, cross, series, walls = evaluate(mj_model, scenarios, gains, sim, engines, precision, save_series, log)
    out_dir = Path(out_dir)
    content = {"command": "validate", "gains": gains.to_json(), "sim": sim.to_json(), "precision": precision,
               "scenarios": [s.to_json() for s in scenarios], "runs": records,
               "wall_s": walls}
    if cross is not None:
        content["cross_engine"] = cross
        content["agreement"] = {"q_maxdiff_tol_rad": Q_MAXDIFF_TOL, "metric_rel_tol": METRIC_REL_TOL,
                                "all_agree": all(c["agrees"] for c in cross),
                                "worst_q_maxdiff": max(c["q_maxdiff"] for c in cross)}
    saved = []
    if save_series:
        for eng in engines:
            saved += write_series(out_dir, [s.name for s in scenarios], eng, series[eng], run_meta(scenarios, gains))
    write_json_atomic(out_dir / "metrics.json", content)
    write_text_atomic(out_dir / "report.md", markdown(content))
    for line in summary_lines(content):
        log(line)
    series_note = f", {len(saved)} time series ({saved[0].name}, ...)" if saved else ""
    log(f"wrote {out_dir}/metrics.json ({len(records)} records), report.md{series_note}")
    return content


#: The per-run columns of the report: (metric, header, scale to the unit shown, format).
COLUMNS = (("ep_max", "ep_max (mm)", 1e3, ".3g"), ("ep_max_after_1s", "ep_max after 1 s (mm)", 1e3, ".3g"),
           ("iae_p", "iae_p (m s)", 1.0, ".3g"), ("tau_rms", "tau_rms (N m)", 1.0, ".3g"),
           ("tau_tv", "tau_tv (N m)", 1.0, ".3g"), ("sat_frac", "sat_frac", 1.0, ".2f"),
           ("tau_osc", "tau_osc (N m)", 1.0, ".2g"), ("tau_osc_hz", "at (Hz)", 1.0, ".3g"))


def _cell(value: float, scale: float, fmt: str) -> str:
    return "–" if value is None or value != value else format(value * scale, fmt)  # NaN: the window is not reached


def _flag(rec: dict, key: str) -> str:
    if rec.get(key) is None:
        return "–"  # oscillating: the run recorded no series; recovered: the run ends before the hold at A
    return "**yes**" if key in ("lost", "diverged", "oscillating") and rec[key] else "yes" if rec[key] else "no"


def counts(records: list[dict]) -> dict[str, dict[str, int]]:
    """Per engine: runs, lost, not recovered (diverged runs included; None where no run has a verdict), diverged
    and oscillating."""
    out = {}
    for r in records:
        c = out.setdefault(r["engine"], {"runs": 0, "lost": 0, "not recovered": 0, "diverged": 0, "oscillating": 0})
        c["runs"] += 1
        c["oscillating"] += bool(r.get("oscillating"))
        c["lost"] += bool(r["lost"])
        if r["recovered"] is None:
            c["not recovered"] = None
        elif c["not recovered"] is not None:
            c["not recovered"] += not r["recovered"]
        c["diverged"] += bool(r["diverged"])
    return out


def _count_line(engine: str, c: dict) -> str:
    rec = ("no recovery verdict (the runs end before the hold at A)" if c["not recovered"] is None
           else f"{c['not recovered']} not recovered")
    return f"{engine}: {c['lost']} lost, {rec}, {c['diverged']} diverged, {c['oscillating']} oscillating of {c['runs']}"


def markdown(content: dict) -> str:
    """report.md: every run's metrics and flags, the counts per engine and, with both engines, their agreement
    per scenario with when and why they part."""
    gains, sim, records = content["gains"], content["sim"], content["runs"]
    profiles = sorted({s["profile"] for s in content["scenarios"]})
    lines = ["# asmc validate", "",
             f"Gains: `{gains}`. {len(content['scenarios'])} scenarios ({', '.join(profiles)} profile), horizon "
             f"{sim['horizon']:g} s; MJX in {content['precision']}, C MuJoCo in float64. Wall time: "
             + ", ".join(f"{e} {w:.1f} s" for e, w in content["wall_s"].items()) + " (compilation included).", "",
             "Lost: e_p above 10 mm after the first second without diverging. Recovered: e_p at most 1 mm at the end "
             "of the hold at A and at the end of the run (no verdict, –, for a run that ends before the hold does; "
             "a lost run can recover). tau_osc: the amplitude of the strongest 2-50 Hz sinusoid in "
             "tau_c after 1 s, on the joint where it is largest against the drive's rated torque; oscillating: at "
             f"least {osc.OSC_TOL:.0%} of that torque. –: the run ends before the metric's window (or, for "
             "tau_osc, recorded no series).", "",
             "## Runs", "", "| scenario | engine | " + " | ".join(h for _, h, _, _ in COLUMNS)
             + " | lost | recovered | diverged | oscillating |", "|---|---|" + "---|" * (len(COLUMNS) + 4)]
    for r in records:
        lines.append(f"| {r['name']} | {r['engine']} | " + " | ".join(_cell(r.get(k), sc, f) for k, _, sc, f in COLUMNS)
                     + " | " + " | ".join(_flag(r, k) for k in ("lost", "recovered", "diverged", "oscillating")) + " |")
    lines += [""] + [f"- {_count_line(e, c)}" for e, c in counts(records).items()]
    cross = content.get("cross_engine")
    if cross:
        lines += ["", "## MJX against C MuJoCo", "",
                  f"Required: q_maxdiff <= {Q_MAXDIFF_TOL:g} rad (max over time and joints of |q_mjx - q_mujoco|), "
                  f"every metric within {METRIC_REL_TOL:.0%} and the same lost and recovered flags. Parts at: the "
                  "first sample beyond the q tolerance.", "",
                  "| scenario | q_maxdiff (rad) | parts at (s) | worst metric | its relative difference | agrees | why they part |",
                  "|---|---|---|---|---|---|---|"]
        for c in cross:
            worst = max(mt.ALL_METRICS, key=lambda k: c[f"{k}_rel_diff"])
            at = "–" if c["t_part"] is None else f"{c['t_part']:.3f}"
            lines.append(f"| {c['name']} | {c['q_maxdiff']:.2g} | {at} | {worst} | {c[f'{worst}_rel_diff']:.2g} | "
                         f"{'yes' if c['agrees'] else '**no**'} | {c['reason'] or '–'} |")
    return "\n".join(lines) + "\n"


#: Runs listed in the terminal (all of them are in report.md).
TERMINAL_ROWS = 20


def summary_lines(content: dict) -> list[str]:
    """What the command prints: the counts per engine, one line per scenario (C MuJoCo's metrics where it ran,
    with the engines' agreement), then the agreement overall."""
    records, cross = content["runs"], content.get("cross_engine")
    lines = [f"validate: {_count_line(e, c)}" for e, c in counts(records).items()]
    engine = "mujoco" if any(r["engine"] == "mujoco" for r in records) else "mjx"
    rows = [r for r in records if r["engine"] == engine]
    agree = {c["name"]: c for c in cross or []}
    width = max(len(r["name"]) for r in rows)
    lines.append(f"  {'scenario':{width}s}  ep_max after 1 s (mm)  iae_p (m s)  tau_rms (N m)  flags ({engine})"
                 + ("  engines" if cross else ""))
    for r in rows[:TERMINAL_ROWS]:
        flags = ", ".join(k for k in ("lost", "diverged") if r[k]) or {True: "recovered", False: "not recovered",
                                                                       None: "tracking"}[r["recovered"]]
        if r.get("oscillating"):
            flags += f", oscillating ({r['tau_osc']:.2g} N m at {r['tau_osc_hz']:.3g} Hz)"
        line = (f"  {r['name']:{width}s}  {_cell(r['ep_max_after_1s'], 1e3, '.3g'):>21s}  {r['iae_p']:>11.3g}  "
                f"{r['tau_rms']:>13.3g}  {flags}")
        if cross:
            c = agree[r["name"]]
            line += f"  {'agree' if c['agrees'] else 'part: ' + c['reason']} (q_maxdiff {c['q_maxdiff']:.2g} rad)"
        lines.append(line)
    if len(rows) > TERMINAL_ROWS:
        lines.append(f"  ... {len(rows) - TERMINAL_ROWS} more in report.md")
    if cross:
        a = content["agreement"]
        lines.append(f"validate: engines agree on {sum(c['agrees'] for c in cross)}/{len(cross)} scenarios; worst "
                     f"q_maxdiff {a['worst_q_maxdiff']:.3g} rad (tolerance {Q_MAXDIFF_TOL:g} rad, metrics "
                     f"{METRIC_REL_TOL:.0%})")
    return lines
