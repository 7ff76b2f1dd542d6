"""``asmc validate``: any gains on any scenarios, in MJX, in standard C MuJoCo, or both side by side.

Writes ``DIR/metrics.json`` in the schema of ``asmc reproduce`` (one record per scenario and engine)
and, with both engines, a ``cross_engine`` list: per scenario ``q_maxdiff`` (max over time and joints of
|q_mjx - q_mujoco|, rad), the relative difference of every metric, |mjx - mujoco| / |mujoco|
(``metrics.relative_change``: NaN in both engines agrees), and whether the flags recovered and lost are the
same (``recovered_same``, ``lost_same``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from asmc_jax.control.gains import Gains
from asmc_jax.drivers.engines import ENGINES, run_engine
from asmc_jax.io import write_json_atomic
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import metrics as mt
from asmc_jax.sim import series as sr
from asmc_jax.sim.step import SimConfig

#: Agreement required between the engines: joint angles and relative metric differences.
Q_MAXDIFF_TOL = 1e-4
METRIC_REL_TOL = 0.05


def run_records(names, engine: str, result: dict) -> list[dict]:
    """metrics.json run records from a batch of metrics (leading axis: run)."""
    out = []
    for i, name in enumerate(names):
        rec = {"name": name, "engine": engine}
        rec.update({k: float(result[k][i]) for k in mt.ALL_METRICS if k in result})
        rec.update({k: bool(result[k][i]) for k in mt.FLAGS if k in result})
        out.append(rec)
    return out


def cross_engine(names, mjx_result, mjx_series, c_result, c_series) -> list[dict]:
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
        out.append(rec)
    return out


def evaluate(mj_model, scenarios, gains, sim, engines, precision="float64", keep_series=False, log=lambda msg: None):
    """Run ``engines``; return (records, cross_engine or None, series by engine, wall by engine)."""
    names = [s.name for s in scenarios]
    both = len(engines) == 2
    records, series, walls, results = [], {}, {}, {}
    for engine in engines:
        res, ser, wall = run_engine(engine, mj_model, scenarios, gains, sim, precision, record=both or keep_series, log=log)
        records += run_records(names, engine, res)
        results[engine], series[engine], walls[engine] = res, ser, wall
    cross = None
    if both:
        cross = cross_engine(names, results["mjx"], series["mjx"], results["mujoco"], series["mujoco"])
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


def write_series(out_dir: Path, names, engine: str, series: dict, meta: list[dict] | None = None) -> None:
    """``<name>_<engine>.npz`` per run (``asmc_jax.sim.series``): its series and ``meta[i]`` (``run_meta``)."""
    sr.save_batch(out_dir, names, engine, series, meta)


def validate(out_dir: Path, mj_model, scenarios: list[Scenario], gains: Gains, sim: SimConfig,
             engine: str = "both", precision: str = "float64", save_series: bool = False,
             log=lambda msg: None) -> dict:
    engines = ENGINES if engine == "both" else (engine,)
    records, cross, series, walls = evaluate(mj_model, scenarios, gains, sim, engines, precision, save_series, log)
    out_dir = Path(out_dir)
    content = {"gains": gains.to_json(), "sim": sim.to_json(), "precision": precision,
               "scenarios": [s.to_json() for s in scenarios], "runs": records,
               "wall_s": walls}
    if cross is not None:
        content["cross_engine"] = cross
        content["agreement"] = {"q_maxdiff_tol_rad": Q_MAXDIFF_TOL, "metric_rel_tol": METRIC_REL_TOL,
                                "all_agree": all(c["agrees"] for c in cross),
                                "worst_q_maxdiff": max(c["q_maxdiff"] for c in cross)}
    if save_series:
        for eng in engines:
            write_series(out_dir, [s.name for s in scenarios], eng, series[eng], run_meta(scenarios, gains))
    write_json_atomic(out_dir / "metrics.json", content)
    log(f"wrote {out_dir}/metrics.json ({len(records)} records)")
    if cross is not None:
        agree = content["agreement"]
        log(f"engines agree on {sum(c['agrees'] for c in cross)}/{len(cross)} scenarios; worst q_maxdiff "
            f"{agree['worst_q_maxdiff']:.3g} rad (tolerance {Q_MAXDIFF_TOL:g} rad, metrics {METRIC_REL_TOL:.0%})")
    return content
