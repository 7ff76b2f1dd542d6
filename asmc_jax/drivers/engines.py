"""Run scenarios in either engine: MJX (``asmc_jax.drivers.mjx``) or C MuJoCo (``asmc_jax.drivers.mujoco_c``).

The one place where a command chooses its plant engine: validate, reproduce and the held-out tuning
report call ``run_engine``, with a progress bar over control steps.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from asmc_jax.control.gains import Gains
from asmc_jax.drivers import mjx, mujoco_c
from asmc_jax.progress import progress
from asmc_jax.scenario import plants
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import oscillation
from asmc_jax.sim import series as sr
from asmc_jax.sim.step import SimConfig

ENGINES = ("mjx", "mujoco")


def run_engine(engine: str, mj_model, scenarios: list[Scenario], gains: Gains, sim: SimConfig,
               precision: str = "float64", record: bool = False, log=lambda msg: None):
    """(metrics, series, wall seconds) of the scenarios in one engine, with a progress bar. The metrics include
    ``oscillation``'s wherever the series exist: always in C MuJoCo, in MJX where ``record``."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}")
    n = len(scenarios)
    start = time.perf_counter()
    if engine == "mjx":
        dtype = mjx.DTYPES[precision]
        # float64 here: the driver casts to the run's precision; each value must fit it (checked before the
        # rollout is traced, as the driver checks every batch)
        batch = plants.plant_batch(mj_model, scenarios, np.float64)
        mjx.check_representable(batch, np.dtype(precision), "plants")
        mjx.check_representable(gains, np.dtype(precision), "gains")
        log(f"mjx ({precision}): {n} runs x {sim.horizon:g} s, one vmapped rollout; compiling...")
        with jax.enable_x64(precision == "float64"), progress(sim.n_steps, "mjx", "step", leave=False) as bar:
            result, series = mjx.simulate(mj_model, batch, gains, sim, record=record, progress=bar.update,
                                              dtype=dtype)
        if series is not None:  # what the C engine reduces from its series, so that the records compare
            per_run = [oscillation.from_series(sr.run_of(series, i), sim.settle_time) for i in range(n)]
            result = {**result, **{k: np.asarray([r[k] for r in per_run]) for k in per_run[0]}}
    else:
        batch = plants.plant_batch(mj_model, scenarios, np.float64)
        log(f"mujoco (C, float64): {n} runs x {sim.horizon:g} s in lockstep")
        with progress(sim.n_steps, "mujoco", "step", leave=False) as bar:
            result, series = mujoco_c.simulate(mj_model, batch, gains, sim, record=record, progress=bar.update)
    wall = time.perf_counter() - start
    log(f"{engine}: {n} runs in {wall:.1f} s ({n * sim.n_steps * sim.physics_substeps / wall:,.0f} physics steps/s)")
    return result, series, wall
