"""``asmc convergence``: does halving the physics timestep move the metrics? (float64 and float32)

Runs the paper's three cases with the given ``SimConfig`` and with twice its physics substeps (the
timestep halved, control period unchanged), first in float64, where only the time discretisation
differs, then in float32 (the GPU default), to show what single precision adds. Writes
``convergence.json`` and ``convergence.md``; a relative change of 5% or more fails the check.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from asmc_jax.control.gains import paper_gains
from asmc_jax.drivers import mjx
from asmc_jax.io import write_json_atomic, write_text_atomic
from asmc_jax.scenario import plants, scenarios
from asmc_jax.sim import metrics as mt
from asmc_jax.sim.step import SimConfig

TOLERANCE = 0.05


def _run(model, sim, precision: str):
    cases = scenarios.paper_cases()
    batch = plants.plant_batch(model, cases, np.dtype(precision))
    result, _ = mjx.simulate(model, batch, paper_gains("sat"), sim, dtype=mjx.DTYPES[precision])
    return {c.name: {k: float(result[k][i]) for k in mt.METRICS} for i, c in enumerate(cases)}


def convergence(out_dir: Path, model, sim: SimConfig, log=lambda msg: None) -> dict:
    halved = dataclasses.replace(sim, physics_substeps=2 * sim.physics_substeps)
    runs = {}
    for label in ("float64", "float32"):
        for key, cfg in (("base", sim), ("halved", halved)):
            log(f"convergence: {label}, physics timestep {cfg.physics_timestep * 1e3:g} ms ...")
            t0 = time.perf_counter()
            with jax.enable_x64(label == "float64"):
                runs[(label, key)] = _run(model, cfg, label)
            log(f"  {time.perf_counter() - t0:.1f} s")
    rows, worst = [], 0.0
    for case in runs[("float64", "base")]:
        for m in mt.METRICS:
            b64, h64 = runs[("float64", "base")][case][m], runs[("float64", "halved")][case][m]
            b32, h32 = runs[("float32", "base")][case][m], runs[("float32", "halved")][case][m]
            r64 = mt.relative_change(b64, h64, m)
            r32 = mt.relative_change(b32, h32, m)
            prec = mt.relative_change(b64, b32, m)
            worst = max(worst, r64)
            rows.append(dict(case=case, metric=m, base_f64=b64, halved_f64=h64, change_f64=r64, base_f32=b32,
                             halved_f32=h32, change_f32=r32, f32_vs_f64=prec))
    passed = worst < TOLERANCE
    content = {"sim": dataclasses.asdict(sim), "physics_timestep": sim.physics_timestep,
               "halved_timestep": halved.physics_timestep, "tolerance": TOLERANCE, "passed_float64": passed,
               "worst_change_float64": worst, "rows": rows}
    out_dir = Path(out_dir)
    write_json_atomic(out_dir / "convergence.json", content)
    write_text_atomic(out_dir / "convergence.md", markdown(content))
    log(f"convergence: worst relative change in float64 {worst:.2%} ({'pass' if passed else 'FAIL'}, "
        f"tolerance {TOLERANCE:.0%}); wrote {out_dir}/convergence.md")
    return content


def markdown(c: dict) -> str:
    lines = [
        f"# Timestep convergence: {c['sim']['integrator']}, physics {c['physics_timestep'] * 1e3:g} ms vs "
        f"{c['halved_timestep'] * 1e3:g} ms, control {c['sim']['control_period'] * 1e3:g} ms",
        "",
        f"Worst relative change in float64: {c['worst_change_float64']:.2%} "
        f"({'pass' if c['passed_float64'] else 'FAIL'} at {c['tolerance']:.0%}).",
        "",
        "| case | metric | f64 base | f64 halved | change f64 | f32 base | f32 halved | change f32 | f32 vs f64 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in c["rows"]:
        lines.append(f"| {r['case']} | {r['metric']} | {r['base_f64']:.4g} | {r['halved_f64']:.4g} | "
                     f"{r['change_f64']:.2%} | {r['base_f32']:.4g} | {r['halved_f32']:.4g} | {r['change_f32']:.2%} | "
                     f"{r['f32_vs_f64']:.2%} |")
    return "\n".join(lines) + "\n"
