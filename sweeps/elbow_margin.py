"""How weak may the elbow get? The paper's ASMC and the fixed-gain SMC baseline over a grid of lambda_2.

A sweep written against the library rather than the CLI: scenarios built in code, one MJX driver, the
metrics back as NumPy arrays. Every other joint keeps its full torque (lambda_1 = lambda_3 = 1) and the plant
is nominal, so the table isolates the elbow's fault. Run from anywhere once the package is installed:

    python sweeps/elbow_margin.py                     # 17 values of lambda_2 in [0.2, 1], 10 s, both profiles
    python sweeps/elbow_margin.py --n 5 --horizon 4   # a quick look

Prints, per controller and profile, ep_max after 1 s (m) at each lambda_2 and the smallest lambda_2 whose
tracking stays within --tol (default 10 mm, the "lost the path" threshold of the sweeps).
"""

from __future__ import annotations

import argparse

import numpy as np

from asmc_jax.control import gains as gm
from asmc_jax.drivers.mjx import MJXDriver
from asmc_jax.model.robot import load_model
from asmc_jax.scenario.plants import plant_batch
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim.step import SimConfig


def elbow_margin(n: int, horizon: float, controllers=("asmc", "smc"), profiles=("ideal", "realistic"), tol: float = 0.01):
    """ep_max_after_1s (m) over lambda_2 = linspace(0.2, 1, n), per (controller, profile); and the margins."""
    model = load_model()
    lam2 = np.linspace(0.2, 1.0, n)
    runs = [Scenario(name=f"{p}_lam2_{x:.3f}", lam=(1.0, float(x), 1.0), profile=p, seed=0)
            for p in profiles for x in lam2]
    delay = max(s.interface_values()["delay_steps"] for s in runs)
    driver = MJXDriver(model, SimConfig(horizon=horizon), delay_buffer=delay)
    plants = plant_batch(model, runs)
    table, margins = {}, {}
    for name in controllers:
        res = driver.submit(plants, gm.default_gains(name), len(runs)).result()
        ep = np.where(res["diverged"], np.inf, res["ep_max_after_1s"]).reshape(len(profiles), n)
        for i, p in enumerate(profiles):
            table[name, p] = ep[i]
            # the smallest lambda_2 from which every larger one tracks (None: even lambda_2 = 1 is lost)
            lost = np.flatnonzero(~(ep[i] <= tol))
            first_ok = lost[-1] + 1 if lost.size else 0
            margins[name, p] = float(lam2[first_ok]) if first_ok < n else None
    return lam2, table, margins


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=17, help="grid points in lambda_2 over [0.2, 1]")
    parser.add_argument("--horizon", type=float, default=10.0, help="simulated time, s")
    parser.add_argument("--tol", type=float, default=0.01, help="ep_max after 1 s that counts as tracking, m")
    args = parser.parse_args(argv)
    if args.n < 2 or not args.horizon > 1.0 or not args.tol > 0:
        parser.error("--n must be >= 2, --horizon > 1 s (the metric starts at 1 s), --tol > 0")
    lam2, table, margins = elbow_margin(args.n, args.horizon, tol=args.tol)
    print("lambda_2  " + "  ".join(f"{c + '/' + p:>13s}" for c, p in table))
    for j, x in enumerate(lam2):
        print(f"{x:8.3f}  " + "  ".join(f"{table[k][j]:13.3e}" for k in table))
    for (c, p), m in margins.items():
        print(f"{c} {p}: tracks within {args.tol * 1e3:g} mm for lambda_2 >= {m:.3f}" if m is not None
              else f"{c} {p}: loses the path even at lambda_2 = 1")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
