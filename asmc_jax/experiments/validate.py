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

from asmc_jax.control.controller import Gains
from asmc_jax.drivers.engines import ENGINES, run_engine
from asmc_jax.io import write_json_atomic, write_npz_atomic
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import metrics as mt
from asmc_jax.sim.step import SimConfig

#: Agreement required between the engines: joint angles and relative metric differences.
Q_MAXDIFF_TOL = 1e-4
METRIC_REL_TOL = 0.05
SERIES_KEYS = ("t", "q", "qd", "q_des", "qd_des", "qdd_des", "p", "p_des", "tau_c", "tau_a", "z_hat",
               "qdd", "v", "v_des", "acc", "acc_des", "phi", "phi_des")
#: Saved too where the engine records them: what the controller saw (q_meas, qd_meas: measured q and the
#: estimated qdot, equal to q, qd on an ideal plant) and the command after delay and servo limit (tau_cmd).
MEASURED_KEYS = ("q_meas", "qd_meas", "tau_cmd")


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


def evaluate(mj_model, scenarios, gains, sim, engines, precision="float64", keep_series=False, log=print):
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
    """``<name>_<engine>.npz`` per run: SERIES_KEYS, MEASURED_KEYS where recorded, and ``meta[i]`` (``run_meta``)."""
    keys = SERIES_KEYS + tuple(k for k in MEASURED_KEYS if k in series)
    for i, name in enumerate(names):
        write_npz_atomic(out_dir / f"{name}_{engine}.npz", **{k: np.asarray(series[k][i]) for k in keys},
                         **(meta[i] if meta else {}))


def validate(out_dir: Path, mj_model, scenarios: list[Scenario], gains: Gains, sim: SimConfig,
             engine: str = "both", precision: str = "float64", save_series: bool = False, log=print) -> dict:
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


# ---------------------------------------------------------------------------------------------------
# The command line: ``asmc validate`` (asmc_jax.cli)

COMMAND = "validate"
HELP = "any gains on any scenarios in MJX and/or standard C MuJoCo, with their agreement"
DESCRIPTION = """\
Runs gains (the paper's, a committed set or a file) on scenarios (the paper's
three cases or a scenario file) in MJX, in standard C MuJoCo, or both side by
side. Writes metrics.json (one record per scenario and engine, the schema of
asmc reproduce) and, with both engines, their agreement per scenario: q_maxdiff
and the relative difference of every metric."""
EXAMPLE = "asmc validate --gains tuned --scenarios paper --engine both --profile realistic"


def add_arguments(parser) -> None:
    from asmc_jax.commands import arguments as a

    a.add_out(parser, COMMAND, "metrics.json (and <name>_<engine>.npz with --save-series)")
    a.add_gains(parser)
    a.add_scenarios(parser)
    parser.add_argument("--engine", choices=ENGINES + ("both",), default="both", help="plant engine(s)")
    a.add_profile(parser)
    a.add_controller(parser)
    a.add_precision(parser, "float64", "C MuJoCo is always float64")
    parser.add_argument("--save-series", action="store_true", help="also write <name>_<engine>.npz time series")
    a.add_sim(parser)


def main(args) -> int:
    from asmc_jax.commands import arguments as a
    from asmc_jax.model import robot
    from asmc_jax.scenario import scenarios

    sim = a.sim_from_args(args)
    model = robot.load_model(args.model)
    cases = a.with_profile(scenarios.load_scenarios(args.scenarios), args.profile)
    gains = a.gains_from_args(args)
    sim = a.resolve_sim(args, sim, cases)
    validate(Path(args.out), model, cases, gains, sim, engine=args.engine, precision=args.precision,
             save_series=args.save_series, log=a.log)
    return 0
