"""Gradient gain tuning from a script: a packaged config, a few fields changed in code, the run, the gains.

The same loop as ``asmc tune`` (``asmc_jax.tuning.gradient.run``), driven from Python so that a study can
change the config programmatically (here: the seed, the horizon and the iterations) and use the result
directly. Run from anywhere once the package is installed:

    python tuning/tune_from_script.py                          # the 'smoke' config: under a minute on 2 CPU cores
    python tuning/tune_from_script.py --config cpu_realistic_budget_cap --out runs/my_tune

Writes gains.json and history.json into --out (as ``asmc tune`` does) and prints the tuned gains beside
the paper's.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from asmc_jax import data, tuning
from asmc_jax.control.gains import paper_gains
from asmc_jax.model.robot import load_model
from asmc_jax.tuning import gradient


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="smoke", choices=data.config_names(), help="a packaged config")
    parser.add_argument("--seed", type=int, default=1, help="seed of the scenario batches and the run")
    parser.add_argument("--iterations", type=int, default=None, help="optimiser iterations (default: the config's)")
    parser.add_argument("--horizon", type=float, default=None, help="simulated seconds per rollout (default: the config's)")
    parser.add_argument("--out", default="runs/tune_from_script", help="output folder")
    args = parser.parse_args(argv)
    cfg = tuning.load_config(data.config_path(args.config))
    changes = {"seed": args.seed}
    if args.iterations is not None:
        changes["iterations"] = args.iterations
    if args.horizon is not None:
        changes["horizon"] = args.horizon
    cfg = dataclasses.replace(cfg, **changes)  # TuneConfig validates again: a bad value fails here, one line
    record = gradient.run(cfg, load_model(), Path(args.out))
    paper = paper_gains("tanh").to_json()
    print(f"{record['outcome']} after {len(record['history'])} evaluations; gains (paper's in brackets):")
    for name in ("b", "h", "psi", "sigma"):
        tuned = ", ".join(f"{x:.4g}" for x in record["final_gains"][name])
        print(f"  {name:5s} {tuned}   [{', '.join(f'{x:g}' for x in paper[name])}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
