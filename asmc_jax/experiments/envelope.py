"""``asmc envelope``: the fault-tolerance envelope of ASMC, SMC and CTC side by side, ideal and realistic.

The same ``n`` sampled scenarios (``scenarios.sample`` from the seed, each with its own noise seed) run
under every controller's default gains (``gains.default_gains``) and every interface profile, in
MJX through the driver (``MJXDriver.submit``): one compiled rollout per controller, the profiles of the same scenarios in
one batch (ideal rows run the interface's identity stages). Output folder:

  results.npz        per run: controller, profile, index, lambda1..3, lam_min, every metric, diverged
  summary.json       per (controller, profile): binned p50 / p90 of ep_max_after_1s against min(lambda),
                     overall p50 / p90 / max, the divergence count
  run.json           the run's fingerprint (``folder``), written first: a folder holding another run, or
                     another command's, is refused, naming the field; one holding this run is refused
                     without ``resume``, and returned as it is with it once complete

``asmc envelope`` then draws envelope.png from results.npz (``asmc_jax.plots.sweep.envelope_figure``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from asmc_jax.control import gains as gm
from asmc_jax.drivers.mjx import DTYPES, MJXDriver, auto_chunk_size
from asmc_jax.io import write_json_atomic, write_npz_atomic, write_text_atomic
from asmc_jax.model.robot import model_digest
from asmc_jax.progress import progress
from asmc_jax.run_folder import RECORD, Record, Run
from asmc_jax.scenario import plants
from asmc_jax.scenario.interface import PROFILES
from asmc_jax.scenario.scenarios import sample
from asmc_jax.sim import demand
from asmc_jax.sim import metrics as mt

N_BINS = 10


def binned_envelope(lam_min, ep, diverged, lo: float, n_bins: int = N_BINS) -> dict:
    """Per-bin p50 and p90 of ``ep`` over ``lam_min`` in [lo, 1] (non-diverged runs; None where empty)."""
    edges = np.linspace(lo, 1.0, n_bins + 1)
    ok = ~np.asarray(diverged, bool) & np.isfinite(ep)
    idx = np.clip(np.digitize(lam_min, edges) - 1, 0, n_bins - 1)
    p50, p90, count = [], [], []
    for b in range(n_bins):
        v = np.asarray(ep)[ok & (idx == b)]
        count.append(int(v.size))
        p50.append(float(np.percentile(v, 50)) if v.size else None)
        p90.append(float(np.percentile(v, 90)) if v.size else None)
    return {"edges": edges.tolist(), "p50": p50, "p90": p90, "count": count}


def folder(out_dir, mj_model, n: int, seed: int, sampling, sim, controllers, profiles, chunk_size=None,
           precision: str = "float32") -> Run:
    """The run folder of an envelope: what its results depend on, the robot (its content hash) included."""
    return Run(out_dir, "envelope", {
        "model_sha256": model_digest(mj_model), "n": n, "seed": seed, "sampling": dataclasses.asdict(sampling),
        "sim": sim.to_json(),
        "controllers": list(controllers), "profiles": list(profiles), "chunk_size": chunk_size, "precision": precision,
        "gains": {name: gm.default_gains(name).to_json() for name in controllers},
        "results_version": mt.RESULTS_VERSION})


def envelope(out_dir: Path, mj_model, n: int, seed: int, sampling, sim, controllers, profiles, chunk_size=None,
             precision: str = "float32", resume: bool = False, log=lambda msg: None) -> dict:
    """Run every controller on the same scenarios under every profile; write results.npz and summary.json
    into ``out_dir``; return the summary. ``resume``: a complete run of the same fingerprint
    (``folder``) in ``out_dir`` is returned as it is (an incomplete one is run again)."""
    out_dir = Path(out_dir)
    run_folder = folder(out_dir, mj_model, n, seed, sampling, sim, controllers, profiles, chunk_size, precision)
    record = run_folder.read_record()  # written first; the results only show that a run is there
    results = [out_dir / name for name in ("summary.json", "results.npz") if (out_dir / name).exists()]
    if run_folder.check([Record(p, marker=True) for p in results], resume, unheld=[record] if record else []):
        if record is None:
            raise run_folder.nothing_to_resume(results[0].name, RECORD)
        if len(results) == 2:
            run_folder.finished("summary.json, results.npz", log)
            return json.loads((out_dir / "summary.json").read_text())
    run_folder.clean(log=log)
    run_folder.write_record()
    drawn = sample(jax.random.key(seed), n, sampling)
    runs = [dataclasses.replace(s, profile=p) for p in profiles for s in drawn]
    total = len(runs)
    dtype = DTYPES[precision]
    k = chunk_size or auto_chunk_size(total, mj_model, sim, dtype=dtype)
    n_dev = len(jax.devices())
    k = int(np.ceil(min(k, total) / n_dev) * n_dev)  # a chunk beyond the runs would only be padding
    delay = max(PROFILES[p]["delay_steps"] for p in profiles)
    lam = np.array([s.lam for s in runs])
    cols = {key: [] for key in ("controller", "profile", "index")}
    results = {key: [] for key in mt.ALL_METRICS + mt.FLAGS}
    log(f"envelope: {n} scenarios x {len(profiles)} profiles x {len(controllers)} controllers, {sim.horizon:g} s "
        f"each, chunks of {k}")
    with jax.enable_x64(precision == "float64"), progress(total * len(controllers), "envelope", "run") as bar:
        driver = MJXDriver(mj_model, sim, dtype=dtype, delay_buffer=delay)
        for name in controllers:
            gains = gm.default_gains(name)
            for start in range(0, total, k):
                chunk = runs[start:start + k]
                res = driver.submit(plants.plant_batch(mj_model, chunk, np.dtype(precision)), gains, k).result()
                for key in results:
                    results[key].append(np.asarray(res[key]))
                bar.update(len(chunk))
            cols["controller"] += [name] * total
            cols["profile"] += [s.profile for s in runs]
            cols["index"] += [i % n for i in range(total)]
    table = {key: np.concatenate(v) for key, v in results.items()}
    table.update({key: np.asarray(v) for key, v in cols.items()})
    lam_all = np.tile(lam, (len(controllers), 1))
    for j in range(3):
        table[f"lambda{j + 1}"] = lam_all[:, j]
    table["lam_min"] = lam_all.min(axis=1)
    need = demand.demand(mj_model, runs, sim)  # the plants' torque demand, before any controller
    table["demand_ratio"] = np.tile(need["demand_ratio"], len(controllers))
    table["feasible"] = np.tile(need["feasible"], len(controllers))
    write_npz_atomic(out_dir / "results.npz", **table)
    summary = {"n": n, "seed": seed, "sampling": dataclasses.asdict(sampling), "controllers": {}, "precision": precision,
               "horizon_s": sim.horizon}
    lo = float(min(sampling.lam_lo, table["lam_min"].min()))
    for name in controllers:
        summary["controllers"][name] = {"gains": gm.default_gains(name).to_json(), "profiles": {}}
        for prof in profiles:
            sel = (table["controller"] == name) & (table["profile"] == prof)
            ep, div = table["ep_max_after_1s"][sel], table["diverged"][sel]
            ok = ~div & np.isfinite(ep)
            entry = {"diverged": int(div.sum()), "lost": int(table["lost"][sel].sum()),
                     # None: the runs end before the hold at A, so they have no recovery verdict
                     "not_recovered": int((~table["recovered"][sel]).sum()) if mt.reaches_hold_end(sim) else None,
                     "infeasible": int((~table["feasible"][sel]).sum()),
                     "binned_ep_max_after_1s": binned_envelope(table["lam_min"][sel], ep, div, lo)}
            if ok.any():
                entry.update({f"p{p}": float(np.percentile(ep[ok], p)) for p in (50, 90, 99)}, max=float(ep[ok].max()))
            summary["controllers"][name]["profiles"][prof] = entry
            head = (f"ep_max_after_1s p50 {entry['p50']:.3g} m, p90 {entry['p90']:.3g} m" if "p50" in entry else
                    "ep_max_after_1s undefined (the runs end before 1 s)" if not mt.window_reached(sim, sim.settle_time)
                    else "ep_max_after_1s: no finite value")
            rec = ("no recovery verdict" if entry["not_recovered"] is None else f"{entry['not_recovered']} not recovered")
            log(f"  {name:4s} {prof:9s}: {head}, {entry['lost']} lost, {rec}, {entry['infeasible']} infeasible, "
                f"{entry['diverged']} diverged")
    write_text_atomic(out_dir / "report.md", markdown(summary))
    write_json_atomic(out_dir / "summary.json", summary)
    return summary


def markdown(summary: dict) -> str:
    """report.md of an envelope: per controller and profile, ep_max after 1 s (p50 / p90 / p99 / max over the
    runs that did not diverge) beside the counts of lost, not recovered, infeasible and diverged runs."""
    lines = ["# asmc envelope", "",
             f"{summary['n']} sampled plants (seed {summary['seed']}) x {summary['horizon_s']:g} s per controller and "
             f"profile, MJX in {summary['precision']}. Lost: ep_max after 1 s above 10 mm without diverging; not "
             "recovered: e_p above 1 mm at the end of the hold at A or of the run (diverged runs included; – where the "
             "runs end before the hold does); infeasible: the plant's demand ratio above 1.", "",
             "| controller | profile | p50 ep_max after 1 s (mm) | p90 | p99 | max | lost | not recovered | infeasible | "
             "diverged |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, c in summary["controllers"].items():
        for prof, e in c["profiles"].items():
            pct = " | ".join(f"{e[k] * 1e3:.3g}" if k in e else "–" for k in ("p50", "p90", "p99", "max"))
            nr = "–" if e["not_recovered"] is None else e["not_recovered"]
            lines.append(f"| {name} | {prof} | {pct} | {e['lost']} | {nr} | {e['infeasible']} | {e['diverged']} |")
    return "\n".join(lines) + "\n"
