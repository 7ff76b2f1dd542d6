"""Tuned gains against the paper's on held-out scenarios, in standard C MuJoCo: ``run``, what
``asmc tune-report`` (``asmc_jax.commands.tune_report``) runs.

Held-out scenarios (never seen by the tuner: their own seed, noise stream 2): lambda_i ~ U[0.4, 1],
mass/com/inertia scales ~ U[0.85, 1.15], friction_scale ~ U[0.5, 2]; half of them with an abrupt fault
at fault_time ~ U[1, 8] s, the rest from t = 0; the interface profile of the tuning (``apply_profile``).
The paper's gains and the fixed-gain SMC baseline (``baselines``) always run beside the tuned sets. Every
gains set runs with both saturations, the smooth tanh (what the tuner saw) and the paper's hard
sat, through ``asmc_jax.drivers.engines.run_engine("mujoco", ...)`` (the same controller step driving mj_step).

Writes ``report.json`` (per run records), ``report.md`` (median iae_p, tau_rms, tau_tv per gains x
saturation, ratios to the paper's gains under the same saturation, the tuning targets); ``asmc tune-report``
then draws ``heldout.png`` from report.json (``asmc_jax.plots.tuning.heldout_figure``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from asmc_jax import tuning as tn
from asmc_jax.control.gains import Gains, default_gains, load_gains, paper_gains
from asmc_jax.drivers.engines import run_engine
from asmc_jax.errors import InputError
from asmc_jax.io import write_json_atomic, write_text_atomic
from asmc_jax.scenario.scenarios import SamplingConfig
from asmc_jax.sim import demand
from asmc_jax.sim import metrics as mt
from asmc_jax.sim.step import SimConfig

HELDOUT = SamplingConfig(lam_lo=0.4, scale_range=(0.85, 1.15), friction_range=(0.5, 2.0), fault_time_range=(1.0, 8.0))
METRICS = ("iae_p", "tau_rms", "tau_tv")
UNITS = {"iae_p": "m s", "tau_rms": "N m", "tau_tv": "N m"}
SATURATIONS = ("tanh", "sat")
#: Metrics whose 90th percentile the report gives beside the median (the tail a median hides).
P90_METRICS = ("iae_p", "ep_max_after_1s")


def baselines() -> dict:
    """The gains every report shows beside the paper's: the fixed-gain SMC baseline at its defaults (it cannot
    wind up: the reference a tuned adaptive law has to beat in the tail)."""
    return {"smc": default_gains("smc")}


def tail_percentile(values, diverged, q: float) -> float | None:
    """The q-th percentile over all runs with the diverged ones ranked worst (+inf): a tail statistic that
    dropped them would improve as runs diverge. None where the percentile falls on a diverged run; NaN
    where the metric is missing (its window lies beyond the horizon)."""
    values, diverged = np.asarray(values, np.float64), np.asarray(diverged, bool)
    if np.isnan(values[~diverged]).any():
        return math.nan  # a metric the horizon does not reach (ep_max_after_1s under 1 s): missing
    x = np.percentile(np.where(diverged, np.inf, values), q)
    return float(x) if np.isfinite(x) else None


def heldout_scenarios(n: int, seed: int, profile: str):
    cfg = tn.TuneConfig(seed=seed, n_train=n, n_val=1, profile=profile, sampling=HELDOUT, fault_fraction=0.5)
    return tn.profiled_batch(cfg, "heldout", n)


def run(out_dir, mj_model, tuned: dict[str, Gains], n: int = 64, seed: int = 2024, profile: str = "realistic",
        horizon: float = 10.0, log=lambda msg: None) -> dict:
    out_dir = Path(out_dir)
    sim = SimConfig(horizon=horizon)
    verdict = mt.reaches_hold_end(sim)  # a run that ends before the hold at A has no recovery verdict
    scen = heldout_scenarios(n, seed, profile)
    need = demand.demand(mj_model, scen, sim)  # the plants' own torque demand: the same for every gains set
    infeasible = ~np.asarray(need["feasible"], bool)
    sets = {"paper": paper_gains("sat"), **baselines(), **tuned}
    runs, summary = [], {}
    batches, spent = len(sets) * len(SATURATIONS), 0.0
    for label, g in sets.items():
        for sat in SATURATIONS:
            gs = dataclasses.replace(g, saturation=sat)
            log(f"tune-report: {label} gains, {sat} saturation, {n} held-out scenarios in C MuJoCo")
            res, _, wall = run_engine("mujoco", mj_model, scen, gs, sim, log=log)
            spent += wall
            left = batches - len(summary) - 1
            if left:  # every batch is the same scenarios and horizon: the time of those done so far predicts the rest
                log(f"tune-report: {len(summary) + 1} of {batches} batches done, about {spent / (len(summary) + 1) * left / 60:.1f} "
                    "min left")
            for i, s in enumerate(scen):
                runs.append({"gains": label, "saturation": sat, "name": s.name, "diverged": bool(res["diverged"][i]),
                             **{k: float(res[k][i]) for k in METRICS + ("ep_max_after_1s",)},
                             "recovered": bool(res["recovered"][i]) if verdict else None, "lost": bool(res["lost"][i]),
                             "tau_osc": float(res["tau_osc"][i]), "tau_osc_hz": float(res["tau_osc_hz"][i]),
                             "oscillating": bool(res["oscillating"][i]),
                             "demand_ratio": float(need["demand_ratio"][i]), "feasible": bool(need["feasible"][i])})
            ok = ~np.asarray(res["diverged"])
            summary[(label, sat)] = {"median": {k: float(np.median(res[k][ok])) if ok.any() else None for k in METRICS},
                                     "p90": {k: tail_percentile(res[k], ~ok, 90) for k in P90_METRICS},
                                     "n_diverged": int((~ok).sum()), "n_lost": int(np.sum(res["lost"])),
                                     "n_not_recovered": int(np.sum(~np.asarray(res["recovered"], bool))) if verdict else None,
                                     "n_oscillating": int(np.sum(res["oscillating"])),
                                     "n_infeasible": int(infeasible.sum()),
                                     "gain_values": gs.to_json(), "wall_s": wall}
    table = [{"gains": lab, "saturation": sat, **v} for (lab, sat), v in summary.items()]
    for row in table:
        ref = summary[("paper", row["saturation"])]["median"]
        row["ratio_to_paper"] = {k: (row["median"][k] / ref[k] if row["median"][k] is not None and ref[k] else None)
                                 for k in METRICS}
        row["meets_targets"], row["missed_targets"] = check_targets(row, summary, runs)
    content = {"n": n, "seed": seed, "profile": profile, "horizon_s": horizon, "sampling": dataclasses.asdict(HELDOUT),
               "fault_fraction": 0.5, "scenarios": [s.to_json() for s in scen], "table": table, "runs": runs}
    write_json_atomic(out_dir / "report.json", content)
    write_text_atomic(out_dir / "report.md", markdown(content))
    return content


def check_targets(row: dict, summary: dict, runs: list[dict]) -> tuple[bool | None, list[str]]:
    """(met, what was missed) for a tuned set's row; (None, []) for the paper's gains and the baselines.

    Medians against the paper's gains' (same saturation) as in ``TARGETS``. The paper's law (and any law but
    the bounded one): no more lost or diverged runs than the paper's gains and a p90 iae_p no larger than
    theirs. The bounded law (``basmc``): every feasible scenario tracked (none lost or diverged), every
    scenario recovered, and a p90 ep_max_after_1s no larger than the fixed-gain SMC baseline's. A p90 that
    falls on a diverged run misses."""
    q = row["ratio_to_paper"]
    law = law_of(row)
    if law is None or None in q.values():
        return None, []
    sat = row["saturation"]
    paper = summary[("paper", sat)]
    missed = []

    def ratio(key, limit):
        if q[key] > limit:
            missed.append(f"{key} {q[key]:.2f}x > {limit:g}x")

    def no_worse(key, ref, what):
        got, lim = row["p90"][key], ref["p90"][key]
        if got is None or (lim is not None and got > lim):
            missed.append(f"p90 {key} {'diverged' if got is None else format(got, '.3g')} > {what}'s "
                          f"{'diverged' if lim is None else format(lim, '.3g')}")

    for key, limit in TARGETS[law].items():
        ratio(key, limit)
    if law == "basmc":
        mine = [r for r in runs if r["gains"] == row["gains"] and r["saturation"] == sat and r["feasible"]]
        lost = sum(r["lost"] or r["diverged"] for r in mine)
        if lost:
            missed.append(f"{lost} feasible lost or diverged > 0")
        if row["n_not_recovered"]:
            missed.append(f"{row['n_not_recovered']} not recovered > 0")
        no_worse("ep_max_after_1s", summary[("smc", sat)], "SMC")
    else:
        bad, ref = row["n_lost"] + row["n_diverged"], paper["n_lost"] + paper["n_diverged"]
        if bad > ref:
            missed.append(f"lost or diverged {bad} > paper's {ref}")
        no_worse("iae_p", paper, "paper")
    if row.get("n_oscillating", 0) > paper.get("n_oscillating", 0):  # a limit cycle that the medians average away
        missed.append(f"{row['n_oscillating']} oscillating > paper's {paper.get('n_oscillating', 0)}")
    return not missed, missed


def markdown(content: dict) -> str:
    lines = [f"# Tuned against paper gains: {content['n']} held-out scenarios, C MuJoCo, {content['profile']} profile",
             "",
             f"lambda_i ~ U[0.4, 1], scales ~ U[0.85, 1.15], friction_scale ~ U[0.5, 2], half with fault_time ~ U[1, 8] s; "
             f"seed {content['seed']}, {content['horizon_s']:g} s. Medians over non-diverged runs; ratios to the paper's "
             "gains under the same saturation. Targets (the paper's law): " + _ratios(TARGETS["asmc"]) + ", "
             "no more lost or diverged runs than the paper's gains, p90 iae_p no larger; (the bounded law, basmc): "
             + _ratios(TARGETS["basmc"]) + ", no feasible scenario lost, every one recovered, p90 ep_max_after_1s "
             "no larger than SMC's. "
             "p90: 90th percentile over all runs, the diverged ranked worst ('diverged' where it falls on one). Counts over all runs: lost (ep_max_after_1s > 10 mm, "
             "not diverged), not recovered (e_p > 1 mm at the end of the hold at A or of the run; diverged runs "
             "included), infeasible (the plant's demand ratio above 1: no gains can track it), diverged, oscillating "
             "(a sustained 2-50 Hz sinusoid in tau_c after 1 s of at least 5% of some drive's rated torque; a tuned set "
             "with more oscillating runs than the paper's gains misses its targets).",
             "",
             "| gains | saturation | median iae_p (m s) | median tau_rms (N m) | median tau_tv (N m) | iae_p ratio | "
             "tau_rms ratio | tau_tv ratio | p90 iae_p (m s) | p90 ep_max_after_1s (m) | lost | not recovered | infeasible | "
             "diverged | oscillating | targets met |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda x, spec=".4g": "–" if x is None else format(x, spec)
    def tail(r, k):
        x = r.get("p90", {}).get(k, 0)
        return "diverged" if x is None else "missing" if math.isnan(x) else f(x)

    for r in content["table"]:
        m, q = r["median"], r["ratio_to_paper"]
        met = ("–" if r["meets_targets"] is None else "yes" if r["meets_targets"]
               else "no: " + "; ".join(r.get("missed_targets", [])))
        lines.append(f"| {r['gains']} | {r['saturation']} | {f(m['iae_p'])} | {f(m['tau_rms'])} | {f(m['tau_tv'])} | "
                     f"{f(q['iae_p'], '.3f')} | {f(q['tau_rms'], '.3f')} | {f(q['tau_tv'], '.3f')} | "
                     f"{tail(r, 'iae_p')} | {tail(r, 'ep_max_after_1s')} | "
                     f"{r.get('n_lost', '–')} | {f(r.get('n_not_recovered'), 'd')} | {r.get('n_infeasible', '–')} | "
                     f"{r['n_diverged']} | {r.get('n_oscillating', '–')} | {met} |")
    return "\n".join(lines) + "\n"


def summary_lines(content: dict) -> list[str]:
    """What ``asmc tune-report`` prints: a row per gains set and saturation (the ratios of the medians to the
    paper's gains, the tail, the counts, whether the targets are met), the detail in report.md."""
    rows = content["table"]
    width = max(len("gains"), *(len(r["gains"]) for r in rows))
    f = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731

    def p90_mm(r):
        x = r.get("p90", {}).get("ep_max_after_1s", 0)
        return "diverged" if x is None else "missing" if math.isnan(x) else f"{x * 1e3:.3g}"

    lines = [f"tune-report: {content['n']} held-out scenarios x {content['horizon_s']:g} s, C MuJoCo, "
             f"{content['profile']} profile; ratios of the medians to the paper's gains under the same saturation",
             f"  {'gains':{width}s}  sat   iae_p  tau_rms  tau_tv  p90 ep_max after 1 s (mm)  lost  not recov.  "
             f"diverged  oscillating  targets"]
    for r in rows:
        q = r["ratio_to_paper"]
        met = ("-" if r["meets_targets"] is None else "met" if r["meets_targets"]
               else f"missed {len(r.get('missed_targets', []))}")
        lines.append(f"  {r['gains']:{width}s}  {r['saturation']:4s}  {f(q['iae_p'], '.3f'):>5s}  "
                     f"{f(q['tau_rms'], '.3f'):>7s}  {f(q['tau_tv'], '.3f'):>6s}  {p90_mm(r):>25s}  "
                     f"{r.get('n_lost', '-')!s:>4s}  {f(r.get('n_not_recovered'), 'd'):>10s}  {r['n_diverged']!s:>8s}  "
                     f"{r.get('n_oscillating', '-')!s:>11s}  {met}")
    return lines


#: The tuning targets of a law's tuned set, as ratios of its medians to the paper's gains' (report.md); the
#: bounded law's ("basmc") better than tuned SMC's 0.46x, any other law's ("asmc") as the paper's law's.
TARGETS = {"asmc": {"iae_p": 0.6, "tau_rms": 1.0, "tau_tv": 1.0},
           "basmc": {"iae_p": 0.45, "tau_rms": 1.0, "tau_tv": 1.0}}


def law_of(row: dict) -> str | None:
    """The law whose targets (``TARGETS``) a report table row's gains set is held to: "basmc" or "asmc";
    None for the paper's gains and the baselines, which have none."""
    if row["gains"] in ("paper",) + tuple(baselines()):
        return None
    return "basmc" if row.get("gain_values", {}).get("controller") == "basmc" else "asmc"


def _ratios(targets: dict) -> str:
    return ", ".join(f"{k} ratio <= {v:g}" for k, v in targets.items())


def gains_sets(items) -> dict[str, Gains]:
    """``[LABEL=]FILE|NAME`` values to labelled gains; a repeated label, or a baseline's (``paper``, ``smc``), is
    an error."""
    out = {}
    for item in items:
        label, _, source = item.rpartition("=")
        p = Path(source)
        label = label or (p.parent.name if p.name == "gains.json" else p.stem)
        if label == "paper" or label in baselines():
            raise InputError(f"tune-report: --gains: {label!r} is a baseline, which always runs; drop it (or give "
                             "a gains file another LABEL=)")
        if label in out:
            raise InputError(f"tune-report: --gains: label {label!r} given twice; tell them apart with LABEL=")
        out[label] = load_gains(source)
    return out

