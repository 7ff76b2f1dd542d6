"""Benchmark of ``asmc identify``: logs from C MuJoCo under the realistic profile, each identified from what a
real controller records, scored against the truth the log never shows the fit.

  python sweeps/identify_benchmark.py --n 64 --out runs/identify_bench

Plants are drawn as the sweep draws them (lambda_i in [0.3, 1], mass, centre-of-mass and inertia scales in
[0.8, 1.2], friction scale in [0, 2]); every other run has an abrupt fault at a time drawn in [0.5, 1.5] s, the
rest a fault from the start; each log holds 2 s of data after the onset. Targets: |lambda_i error| <= 0.03 on
every joint in >= 95% of runs, the onset within 20 ms, the friction scale within 10%, the 95% intervals covering
the truth in >= 90% of cases, one run in under 30 s on 2 CPU cores. Writes benchmark.json (per run, and the
figures over every run and over each half) atomically and prints the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from asmc_jax import compile_cache
from asmc_jax.control.gains import paper_gains
from asmc_jax.drivers import engines
from asmc_jax.experiments import identify as idn
from asmc_jax.io import write_json_atomic
from asmc_jax.model import robot
from asmc_jax.scenario import scenarios as scn
from asmc_jax.sim.step import SimConfig


def scores(runs: list[dict]) -> dict:
    """The targets' figures over ``runs`` (shares of runs; lambda errors over every joint of every run)."""
    if not runs:
        return {"runs": 0}
    err = np.abs([r["lambda_error"] for r in runs])
    return {
        "runs": len(runs),
        "all_lambda_within_0.03": float(np.mean(np.all(err <= 0.03, axis=1))),
        "lambda_error_p50_p90_max": [float(np.percentile(err, 50)), float(np.percentile(err, 90)), float(err.max())],
        "onset_within_20ms": float(np.mean([abs(r["onset_error_s"]) <= 0.02 for r in runs])),
        "friction_within_10pct": float(np.mean([abs(r["friction_error_rel"]) <= 0.1 for r in runs])),
        "interval_coverage": float(np.mean([c for r in runs for c in r["lambda_covered"] + [r["friction_covered"]]])),
        "lambda_half_width_p50_p90": [float(np.percentile([h for r in runs for h in r["lambda_half_width"]], q))
                                      for q in (50, 90)],
        "wall_s_median": float(np.median([r["wall_s"] for r in runs])),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=64, help="runs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plant-tolerance", type=float, default=idn.IdentifySpec().plant_tolerance,
                   help="the plant's declared tolerance (0: the nominal plant taken as exact)")
    p.add_argument("--runs", default=None, metavar="A:B",
                   help="identify only runs A to B-1 of those drawn (shards of one benchmark, merged with --merge)")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="score the runs of these benchmark.json files together (shards), writing --out")
    p.add_argument("--out", default="runs/identify_bench")
    args = p.parse_args()
    out = Path(args.out)
    if args.merge:
        parts = [json.loads(Path(f).read_text()) for f in args.merge]
        return finish([r for part in parts for r in part["runs"]], out, parts[0]["plant_tolerance"])
    compile_cache.set_cpu_flags()  # as the command line does, before anything compiles
    compile_cache.enable()  # as the command line does: logs of one padded length share the windows' program
    model = robot.load_model()
    drawn = scn.sample(jax.random.key(args.seed), args.n, scn.SamplingConfig(), prefix="id", profile="realistic")
    rng = np.random.default_rng(args.seed)
    cases = [s if i % 2 else dataclasses.replace(s, fault_time=float(rng.uniform(0.5, 1.5)))
             for i, s in enumerate(drawn)]
    horizon = 3.5
    _, series, _ = engines.run_engine("mujoco", model, cases, paper_gains(), SimConfig(horizon=horizon), record=True)
    runs = []
    out.mkdir(parents=True, exist_ok=True)
    first, last = (int(x) for x in args.runs.split(":")) if args.runs else (0, len(cases))
    for i, sc in enumerate(cases[first:last], start=first):
        log = idn.check_log(series["t"][i], series["q_meas"][i], series["tau_c"][i],
                            scn.Scenario(name=sc.name, profile="realistic"), sc.name)
        log = log.cut(0.0, sc.fault_time + 2.0)
        start = time.perf_counter()
        with jax.enable_x64(True):
            got = idn.identify(model, log, idn.IdentifySpec(plant_tolerance=args.plant_tolerance))
        wall = time.perf_counter() - start
        est = got["estimates"]
        lam = np.array([est[f"lambda{j}"]["value"] for j in (1, 2, 3)])
        cover = [est[f"lambda{j}"]["interval"][0] <= sc.lam[j - 1] <= est[f"lambda{j}"]["interval"][1] for j in (1, 2, 3)]
        half = [est[f"lambda{j}"]["half_width"] for j in (1, 2, 3)]
        fs = est["friction_scale"]
        runs.append({"name": sc.name, "truth": sc.to_json(), "lambda": lam.tolist(),
                     "lambda_error": (lam - np.array(sc.lam)).tolist(), "onset_s": got["onset_s"],
                     "onset_error_s": got["onset_s"] - sc.fault_time, "friction_scale": fs["value"],
                     "friction_error_rel": (fs["value"] - sc.friction_scale) / max(sc.friction_scale, 1e-9),
                     "friction_covered": fs["interval"][0] <= sc.friction_scale <= fs["interval"][1],
                     "lambda_covered": cover, "lambda_half_width": half, "wall_s": wall,
                     "residual_rms_rad": got["residual_rms_rad"]})
        r = runs[-1]
        write_json_atomic(out / "benchmark.json", {"runs": runs, "plant_tolerance": args.plant_tolerance})  # so far
        print(f"{sc.name}: lambda error {np.round(r['lambda_error'], 3).tolist()}, onset error "
              f"{r['onset_error_s'] * 1e3:.0f} ms, friction {r['friction_error_rel'] * 100:+.0f}%, {wall:.0f} s", flush=True)
    return finish(runs, out, args.plant_tolerance)


def finish(runs: list[dict], out: Path, plant_tolerance: float) -> int:
    """Score ``runs`` overall and by half, write ``out``/benchmark.json atomically and print the figures."""
    figures = scores(runs)
    # the two halves fail differently (docs/identify.md): abrupt faults through their onset, faults from the
    # start through the plant errors the model does not fit
    figures["abrupt"] = scores([r for r in runs if r["truth"].get("fault_time", 0.0) > 0])
    figures["from_start"] = scores([r for r in runs if not r["truth"].get("fault_time", 0.0) > 0])
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "benchmark.json", {"figures": figures, "runs": runs, "plant_tolerance": plant_tolerance})
    print(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
