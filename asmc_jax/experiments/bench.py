"""``asmc bench``: closed-loop throughput of MJX against the C engine, side by side in one run.

Physics steps per second, summed over the batch (one physics step = one MuJoCo step at the physics
timestep; the default RK4 with 2 substeps makes 2 per 1 ms control sample):

  mjx_closed_loop_steps_per_s           ASMC + friction + fault in MJX, ``batch`` scenarios, compiled once
  bare_mjx_step_steps_per_s             a bare ``mjx.step`` loop of the same configured model, the same
                                        batch and physics steps, under a PD law on the 3 hinges: the MJX
                                        ceiling; ``closed_over_bare`` is the closed loop's fraction of it
  mujoco_closed_loop_steps_per_s        the same controller driving C MuJoCo (host loop, one thread)
  mujoco_rollout_open_loop_steps_per_s  ``mujoco.rollout`` on all threads, open loop: the C engine's ceiling
  grad_steps_per_s                      value and gradient of a tracking loss (integral of e_p^2) with
                                        respect to the gains, through the MJX rollout (tanh saturation)

``--tuning`` measures instead one iteration of the tuning loss of a config, by gradient mode, batch
and horizon (``asmc_jax.tuning.benchmark``): seconds per iteration and scenario-seconds of gradient per
second, in ``tuning``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from asmc_jax.control import gains as gm
from asmc_jax.drivers import mujoco_c
from asmc_jax.drivers.mjx import MJXDriver, batched_rollout
from asmc_jax.io import write_json_atomic
from asmc_jax.model.robot import quiet_import
from asmc_jax.scenario import plants, scenarios
from asmc_jax.sim import physics
from asmc_jax.sim.step import SimConfig
from asmc_jax.tuning.benchmark import measure_all

with quiet_import():
    from mujoco import mjx


def _plants(mj_model, batch: int, dtype, profile: str = "ideal"):
    drawn = scenarios.sample_batch(jax.random.key(0), batch, profile=profile)
    return plants.plant_batch(mj_model, drawn, dtype)


def _timed(fn, repeats: int = 2):
    """(first-call seconds, best of ``repeats`` later calls)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return first, best


def bench_mjx(mj_model, sim, batch, profile: str = "ideal"):
    driver = MJXDriver(mj_model, sim)
    pb = _plants(mj_model, batch, np.float32, profile)
    gains = gm.paper_gains()
    first, best = _timed(lambda: driver.submit(pb, gains, batch).result()["ep_max"])
    return batch * sim.n_steps * sim.physics_substeps / best, first


#: The bare loop's PD law on the hinges (N m/rad, N m s/rad): slow against every physics step, each
#: joint's gain in proportion to its inertia about its axis, so the loop stays on a smooth, finite path.
BARE_KP = (2.0, 0.5, 0.02)
BARE_KD = (0.4, 0.1, 0.004)
BARE_TARGET = (0.5, -0.8, 0.3)  # rad


def bench_bare_mjx(mj_model, sim, batch, profile: str = "ideal"):
    """A bare ``mjx.step`` loop: the closed loop's configured model (timestep, integrator, disable flags) with
    each scenario's mass properties, ``lax.scan`` over the same number of physics steps, a PD law on the
    hinges computed from the state in each step; no controller, friction, fault, interface or metrics.
    Returns (physics steps/s, compile and first run s, whether every final state is finite)."""
    driver = MJXDriver(mj_model, sim)
    host = driver.host_plants(_plants(mj_model, batch, np.float32, profile))
    plant = driver.put_plants(host)
    with quiet_import():
        data0 = driver.replicate(mjx.make_data(driver.model, impl="jax"))
    kp, kd, target = (jnp.asarray(x, jnp.float32) for x in (BARE_KP, BARE_KD, BARE_TARGET))
    n = sim.n_steps * sim.physics_substeps

    def one(p):
        model = plants.perturb(driver.model, p)

        def body(d, _):
            return mjx.step(model, d.replace(ctrl=kp * (target - d.qpos) - kd * d.qvel)), None

        d, _ = jax.lax.scan(body, data0, None, length=n)
        return jnp.concatenate([d.qpos, d.qvel])

    fn = jax.jit(jax.vmap(one))
    first, best = _timed(lambda: fn(plant))
    finite = bool(np.all(np.isfinite(np.asarray(fn(plant)))))
    return batch * n / best, first, finite


def bench_grad(mj_model, sim, batch):
    """Value and gradient of the mean ise_p over ``batch`` scenarios with respect to the gains, through the
    driver's placement and its batched rollout with each control step checkpointed."""
    driver = MJXDriver(mj_model, sim)
    params, carry0, ref = driver.inputs(_plants(mj_model, batch, np.float32), gm.paper_gains("tanh"))

    def loss(g):
        carry, _ = batched_rollout(dataclasses.replace(params, gains=g), sim, carry0, ref, remat=True)
        return jnp.mean(carry.acc.ise_p)

    gains = params.gains
    fn = jax.jit(jax.value_and_grad(loss))
    first, best = _timed(lambda: fn(gains))
    value, grad = fn(gains)
    finite = bool(np.isfinite(float(value)) and all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(grad)))
    return batch * sim.n_steps * sim.physics_substeps / best, first, finite


def bench_mujoco_closed(mj_model, sim, batch):
    pb = _plants(mj_model, batch, np.float64)
    mujoco_c.simulate(mj_model, pb, gm.paper_gains(), SimConfig(horizon=0.01))  # compile the controller
    t0 = time.perf_counter()
    mujoco_c.simulate(mj_model, pb, gm.paper_gains(), sim)
    return batch * sim.n_steps * sim.physics_substeps / (time.perf_counter() - t0)


def bench_rollout_open(mj_model, sim, batch):
    model = physics.configure(mj_model, sim.physics_timestep, sim.integrator)
    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state0, spec)
    nstep = sim.n_steps * sim.physics_substeps
    rng = np.random.default_rng(0)
    control = rng.normal(scale=0.05, size=(batch, nstep, model.nu))
    initial = np.tile(state0, (batch, 1))
    mj_rollout.rollout(model, datas, initial, control[:, :10])  # warm the thread pool
    t0 = time.perf_counter()
    mj_rollout.rollout(model, datas, initial, control)
    return batch * nstep / (time.perf_counter() - t0), nthread


def bench(out_dir, mj_model, batch, steps: int, sim: SimConfig, c_batch: int | None = None,
          grad_batch: int | None = None, log=lambda msg: None, profile: str = "ideal", mjx_only: bool = False) -> dict:
    """Run every measurement; write the JSON record to ``out_dir/bench.json`` and return it.

    ``batch``: an MJX batch size, or a list of them: the MJX closed loop is measured at each (one
    compilation per size) and reported at the best, with every size's figure in ``mjx_by_batch``.
    ``profile``: the interface profile of the MJX closed loop, or "both" (ideal at every batch size, then
    realistic at the best, in this process, with ``realistic_cost`` = 1 - realistic / ideal steps per second).
    ``mjx_only``: measure the MJX closed loop alone (e.g. to compare XLA flags); the other fields are null.
    """
    out_path = Path(out_dir) / "bench.json"
    batches = [int(b) for b in np.atleast_1d(batch)]
    sim = SimConfig(**{**sim.__dict__, "horizon": steps * sim.control_period})
    dev = jax.devices()[0]
    log(f"bench: batch {batches} x {steps} control steps ({sim.physics_substeps} {sim.integrator} substeps) on {dev.device_kind}")
    first = "realistic" if profile == "realistic" else "ideal"
    by_batch = {}
    for b in batches:
        rate, compile_s = bench_mjx(mj_model, sim, b, first)
        by_batch[b] = {"steps_per_s": rate, "compile_and_first_run_s": compile_s}
        log(f"  mjx closed loop ({first}), batch {b}: {rate:,.0f} physics steps/s (compile + first run {compile_s:.1f} s)")
    batch = max(by_batch, key=lambda b: by_batch[b]["steps_per_s"])
    mjx_rate, mjx_compile = by_batch[batch]["steps_per_s"], by_batch[batch]["compile_and_first_run_s"]
    rates = {first: (mjx_rate, mjx_compile)}
    if profile == "both":
        rates["realistic"] = bench_mjx(mj_model, sim, batch, "realistic")
        log(f"  mjx closed loop (realistic), batch {batch}: {rates['realistic'][0]:,.0f} physics steps/s")
    c_batch = c_batch or min(batch, 16)
    grad_batch = grad_batch or min(batch, 256)
    record = {"device": f"{dev.platform}: {dev.device_kind}", "n_devices": len(jax.devices()), "batch": batch,
              "steps": steps, "physics_substeps": sim.physics_substeps, "integrator": sim.integrator,
              "control_period_s": sim.control_period, "profile": profile, "mjx_closed_loop_steps_per_s": mjx_rate,
              "mjx_compile_and_first_run_s": mjx_compile, "mjx_by_batch": {str(b): v for b, v in by_batch.items()},
              "xla_flags": os.environ.get("XLA_FLAGS", "")}
    if profile == "both":
        record["mjx_realistic_steps_per_s"] = rates["realistic"][0]
        record["realistic_cost"] = 1.0 - rates["realistic"][0] / rates["ideal"][0]
        log(f"  cost of the realistic profile: {record['realistic_cost']:.1%} fewer steps/s than ideal")
    bare_rate, bare_compile, bare_finite = bench_bare_mjx(mj_model, sim, batch, first)
    record.update(bare_mjx_step_steps_per_s=bare_rate, bare_mjx_step_compile_and_first_run_s=bare_compile,
                  bare_mjx_step_finite=bare_finite, closed_over_bare=mjx_rate / bare_rate)
    log(f"  bare mjx.step loop (PD law), batch {batch}: {bare_rate:,.0f} physics steps/s (compile + first run "
        f"{bare_compile:.1f} s); closed loop / bare {record['closed_over_bare']:.2f}")
    if mjx_only:
        record.update(mujoco_closed_loop_steps_per_s=None, mujoco_rollout_open_loop_steps_per_s=None, grad_steps_per_s=None)
        write_json_atomic(out_path, record)
        log(f"wrote {out_path}")
        return record
    grad_rate, grad_compile, grad_finite = bench_grad(mj_model, sim, grad_batch)
    log(f"  grad ({grad_batch} scenarios): {grad_rate:,.0f} physics steps/s (compile + first {grad_compile:.1f} s), finite: {grad_finite}")
    c_rate = bench_mujoco_closed(mj_model, sim, c_batch)
    log(f"  mujoco closed loop ({c_batch} scenarios, one thread): {c_rate:,.0f} physics steps/s")
    r_batch = min(batch, 256)
    r_rate, nthread = bench_rollout_open(mj_model, sim, r_batch)
    log(f"  mujoco.rollout open loop ({r_batch} scenarios, {nthread} threads): {r_rate:,.0f} physics steps/s")
    record.update({
        "mujoco_closed_loop_steps_per_s": c_rate, "mujoco_closed_loop_batch": c_batch,
        "mujoco_rollout_open_loop_steps_per_s": r_rate, "mujoco_rollout_threads": nthread, "mujoco_rollout_batch": r_batch,
        "grad_steps_per_s": grad_rate, "grad_batch": grad_batch, "grad_finite": grad_finite,
        "mjx_over_rollout_ceiling": mjx_rate / r_rate,
    })
    write_json_atomic(out_path, record)
    log(f"wrote {out_path}")
    return record


def bench_tuning(out_dir, mj_model, cfg, gradients, batches, horizon: float, config_name: str | None = None,
                 log=lambda msg: None) -> dict:
    """One iteration of the tuning loss of ``cfg`` at each gradient mode and batch size, each scenario
    ``horizon`` seconds long (``tuning.benchmark.measure_all``); writes ``out_dir/bench.json`` and returns it.
    ``config_name``: how the config was named, for the record."""
    dev = jax.devices()[0]
    log(f"bench: tuning iteration of {config_name} on {dev.device_kind}")
    records = measure_all(mj_model, cfg, gradients, batches, horizon, log=log)
    record = {"device": f"{dev.platform}: {dev.device_kind}", "config": config_name, "tuning": records}
    write_json_atomic(Path(out_dir) / "bench.json", record)
    log(f"wrote {Path(out_dir) / 'bench.json'}")
    return record
