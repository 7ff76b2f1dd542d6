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

from asmc_jax.control import controller
from asmc_jax.drivers.mjx import MJXDriver, batched_rollout
from asmc_jax.io import write_json_atomic
from asmc_jax.scenario import plants, scenarios
from asmc_jax.sim.step import SimConfig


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
    gains = controller.paper_gains()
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
    from asmc_jax.model.robot import quiet_import

    with quiet_import():
        from mujoco import mjx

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
    params, carry0, ref = driver.inputs(_plants(mj_model, batch, np.float32), controller.paper_gains("tanh"))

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
    from asmc_jax.drivers import mujoco_c

    pb = _plants(mj_model, batch, np.float64)
    mujoco_c.simulate(mj_model, pb, controller.paper_gains(), SimConfig(horizon=0.01))  # compile the controller
    t0 = time.perf_counter()
    mujoco_c.simulate(mj_model, pb, controller.paper_gains(), sim)
    return batch * sim.n_steps * sim.physics_substeps / (time.perf_counter() - t0)


def bench_rollout_open(mj_model, sim, batch):
    from mujoco import rollout as mj_rollout

    model = plants.configure(mj_model, sim.physics_timestep, sim.integrator)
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
          grad_batch: int | None = None, log=print, profile: str = "ideal", mjx_only: bool = False) -> dict:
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


# ---------------------------------------------------------------------------------------------------
# The command line: ``asmc bench`` (asmc_jax.cli)

COMMAND = "bench"
HELP = "throughput: MJX closed loop, C MuJoCo closed loop, mujoco.rollout, gradients"
DESCRIPTION = """\
Physics steps per second, summed over the batch, of the MJX closed loop (at
each --batch, the best reported) beside a bare mjx.step loop of the same model,
batch and steps (a PD law on the hinges; closed_over_bare is the ratio), the
same controller driving C MuJoCo, mujoco.rollout open loop (the C engine's
ceiling) and the gradient of a tracking loss through the MJX rollout. Writes
bench.json. The rollout length is --steps control steps (there is no
--horizon). --profiles ideal realistic measures the MJX closed loop ideal at
every batch size, then realistic at the best, in the same process, with
realistic_cost."""
EXAMPLE = ("asmc bench --batch 1024 4096 --steps 1000 --profiles ideal realistic\n"
           "  asmc bench --tuning --config realistic --gradient forward reverse --tune-batch 256 1024")


def add_arguments(parser) -> None:
    from asmc_jax.commands import arguments as a

    a.add_out(parser, COMMAND, "bench.json")
    parser.add_argument("--batch", type=int, nargs="+", default=[1024], metavar="N",
                        help="MJX batch size, or several: each is measured and the best reported")
    parser.add_argument("--steps", type=int, default=1000, metavar="N", help="control steps per rollout (its length)")
    parser.add_argument("--profiles", nargs="+", choices=a.profile_names(), default=["ideal"], metavar="NAME",
                        help="interface profiles of the MJX closed loop, ideal and/or realistic (both: ideal at "
                             "every batch size, realistic at the best, with the cost of realistic against ideal)")
    parser.add_argument("--grad-batch", type=int, default=None, metavar="N",
                        help="batch of the gradient measurement; without it min(batch, 256)")
    parser.add_argument("--c-batch", type=int, default=None, metavar="N",
                        help="batch of the C MuJoCo closed loop; without it min(batch, 16)")
    parser.add_argument("--mjx-only", action="store_true",
                        help="measure only the MJX closed loop (e.g. to compare XLA flags)")
    a.add_sim(parser, horizon=False)
    g = parser.add_argument_group("tuning iteration (--tuning)")
    g.add_argument("--tuning", action="store_true",
                   help="measure only one iteration of a tuning config's loss and gradient (seconds per "
                        "iteration, scenario-seconds of gradient per second) at each --gradient and --tune-batch")
    g.add_argument("--config", default="realistic", metavar="NAME|FILE",
                   help="tuning config whose loss is measured")
    g.add_argument("--gradient", nargs="+", choices=("forward", "reverse"), default=["forward", "reverse"],
                   metavar="MODE", help="gradient modes, forward and/or reverse")
    g.add_argument("--tune-batch", type=int, nargs="+", default=[256], metavar="N",
                   help="training batch sizes")
    g.add_argument("--tune-horizon", type=float, default=None, metavar="S",
                   help="horizon of each scenario, s; without it the config's")


def bench_tuning(args, model) -> dict:
    from asmc_jax.commands import arguments as a
    from asmc_jax.tuning.benchmark import measure_all

    cfg = a.tune_config(args, COMMAND)
    horizon = cfg.horizon if args.tune_horizon is None else args.tune_horizon
    if not horizon > 0:
        raise a.InputError(f"bench.tune_horizon: must be > 0, got {horizon}")
    dev = jax.devices()[0]
    a.log(f"bench: tuning iteration of {args.config} on {dev.device_kind}")
    records = measure_all(model, cfg, args.gradient, args.tune_batch, horizon, log=a.log)
    record = {"device": f"{dev.platform}: {dev.device_kind}", "config": args.config, "tuning": records}
    write_json_atomic(Path(args.out) / "bench.json", record)
    a.log(f"wrote {Path(args.out) / 'bench.json'}")
    return record


def main(args) -> int:
    from asmc_jax.commands import arguments as a
    from asmc_jax.model import robot

    a.check_min(COMMAND, args, ("batch", "steps", "grad_batch", "c_batch"))
    if args.tuning:
        a.check_min(COMMAND, args, ("tune_batch",))
        bench_tuning(args, robot.load_model(args.model))
        return 0
    chosen = set(args.profiles)
    profile = "both" if chosen == {"ideal", "realistic"} else chosen.pop()
    sim = a.sim_from_args(args)
    model = robot.load_model(args.model)
    bench(args.out, model, args.batch, args.steps, sim, args.c_batch, args.grad_batch, log=a.log, profile=profile,
          mjx_only=args.mjx_only)
    return 0
