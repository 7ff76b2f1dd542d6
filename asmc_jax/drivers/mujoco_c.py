"""Standard C MuJoCo as the plant (``mujoco.MjModel`` / ``MjData`` / ``mj_step``), same controller code.

The host loop below drives C MuJoCo with the stages of the MJX step (``asmc_jax.sim.step``): one
jit-compiled call per control sample runs ``step.controller_sample`` (measure -> control -> actuate: for
plants with an interface profile the encoder, noise from the same keys, velocity estimate, delay and
torque limit; for ideal plants the controller alone), then per physics substep ``step.drive`` (the
current-loop lag and the fault) in NumPy; the friction is ``physics.friction_forces`` with NumPy as the
array module; the reference table, the model perturbation (``plants.plant_params``), the series
(``asmc_jax.sim.series``) and the metrics definitions are shared. Metrics are reduced from the recorded
time series by ``metrics.from_series`` (tested equal to the MJX on-the-fly reduction; sat_frac from the
recorded ``tau_cmd`` against each scenario's torque limit).

C MuJoCo computes in float64; the controller is compiled in float64 too (``jax.enable_x64``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax.control.controller import ControllerState, Reference
from asmc_jax.control.gains import Gains
from asmc_jax.control.trajectory import TrajectoryConfig, reference_table
from asmc_jax.model.robot import NOMINAL, RobotParams
from asmc_jax.scenario import interface as itf
from asmc_jax.scenario import plants
from asmc_jax.sim import metrics, oscillation, physics, series, step


def _sample(gains, nominal, iface, istate, z_hat, q, qd, ref_row, dt):
    ref = Reference(q=ref_row[0], qd=ref_row[1], qdd=ref_row[2])
    tau_c, tau_cmd, _, ctrl, istate, q_meas, qd_seen = step.controller_sample(
        gains, nominal, iface, istate, ControllerState(z_hat=z_hat), q, qd, ref, dt)
    return tau_c, tau_cmd, ctrl.z_hat, istate, q_meas, qd_seen


@functools.cache
def _batch_sample():
    """The controller sample for a whole batch, jit-compiled on first use, once per process (per shapes,
    dtypes and whether the plants have an interface profile: ``iface`` None traces none of its stages)."""
    return jax.jit(jax.vmap(_sample, in_axes=(None, None, 0, 0, 0, 0, 0, None, None)))


def simulate(
    mj_model: mujoco.MjModel,
    plant_batch: plants.PlantParams,
    gains: Gains,
    sim,
    traj: TrajectoryConfig | None = None,
    nominal: RobotParams | None = None,
    record: bool = False,
    progress=None,
):
    """Run a batch of plants (leading axis of ``plant_batch``) in C MuJoCo, in lockstep.

    Same arguments and return value as ``asmc_jax.drivers.mjx.simulate``: (metrics, series), metrics a dict
    of NumPy arrays with a leading batch axis, series None or a dict of (batch, n_steps, ...) arrays.
    Every control sample makes one jit-compiled, vmapped controller call for the whole batch (the
    per-call overhead of JAX, ~0.2 ms, is paid once per sample, not once per scenario), then steps each
    scenario's own ``MjData``. ``progress`` is called with the number of control steps just done.
    A scenario whose state MuJoCo finds non-finite (it would reset it) is marked diverged, its series
    filled with NaN from there on, and no longer stepped.
    """
    traj = traj or TrajectoryConfig()
    table = reference_table(traj, sim.times())
    batch = np.asarray(plant_batch.lam).shape[0]
    plant_list = [jax.tree_util.tree_map(lambda x: np.asarray(x)[i], plant_batch) for i in range(batch)]
    models = [physics.configure(plants.perturb_mujoco(mj_model, p), sim.physics_timestep, sim.integrator)
              for p in plant_list]
    datas = [mujoco.MjData(m) for m in models]
    friction = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), plant_batch.friction)  # (batch, 3) each
    n, dt = sim.n_steps, sim.control_period
    times = sim.times()
    ref_rows = np.stack([table["q_des"], table["qd_des"], table["qdd_des"]], axis=1)  # (n, 3, 3)
    shape = (batch, n, 3)
    q_s, qd_s, tau_c_s, tau_a_s, z_s, qd_next, qm_s, qdm_s, tcmd_s = (np.full(shape, np.nan) for _ in range(9))
    alive = np.ones(batch, bool)
    # BADCTRL: MuJoCo zeroes a control above 1e10 (and goes on with a finite, meaningless run); MJX has no
    # such guard, so both engines count it as diverged (metrics.MAX_CONTROL)
    bad = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC,
           mujoco.mjtWarning.mjWARN_BADCTRL)
    lam = np.asarray(plant_batch.lam, np.float64)
    fault_time = np.asarray(plant_batch.fault_time, np.float64)
    with jax.enable_x64(True):
        nominal64 = (nominal or NOMINAL).astype(jnp.float64)
        gains64 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), gains)
        z_hat = jnp.zeros((batch, 3), jnp.float64)
        iface, istate, lag = plant_batch.interface, None, None
        if iface is not None:
            iface = plants.cast_floats(iface, jnp.float64)
            istate = jax.vmap(lambda _: itf.init_state(itf.buffer_length(plant_batch.interface), jnp.float64))(
                jnp.arange(batch))
            lag = tuple(np.asarray(x)[:, None] for x in itf.lag_coefficients(iface.time_constant, sim.physics_timestep))
        tau_m = np.zeros((batch, 3))
        for k in range(n):
            q = np.stack([d.qpos for d in datas])
            qd = np.stack([d.qvel for d in datas])
            tau_c, tau_cmd, z_next, istate, q_meas, qd_seen = _batch_sample()(
                gains64, nominal64, iface, istate, z_hat, q, qd, ref_rows[k], dt)
            tau_cmd_np, total = np.asarray(tau_cmd), np.zeros((batch, 3))
            for _ in range(sim.physics_substeps):  # as the MJX substep stage
                applied, tau_m = step.drive(lam, fault_time, lag, times[k], tau_cmd_np, tau_m, xp=np)
                total += applied
                for i in np.flatnonzero(alive):
                    datas[i].ctrl[:] = applied[i]
                if sim.friction == "split":
                    if alive.any():
                        physics.mujoco_split_step(models, datas, friction, alive)
                    continue
                qvel = np.stack([d.qvel for d in datas])
                qfrc, damping = physics.friction_forces(friction, qvel, sim.friction, xp=np)
                for i in np.flatnonzero(alive):
                    datas[i].qfrc_applied[:] = qfrc[i]
                    if sim.friction == "implicit":
                        models[i].dof_damping[:] = damping[i]
                    mujoco.mj_step(models[i], datas[i])
            tau_a = applied if lag is None else total / sim.physics_substeps
            for i in np.flatnonzero(alive):
                if any(datas[i].warning[w].number for w in bad):
                    alive[i] = False  # MuJoCo reset this state; keep NaN from here on
            q_s[alive, k], qd_s[alive, k] = q[alive], qd[alive]
            tau_c_s[alive, k], tau_a_s[alive, k] = np.asarray(tau_c)[alive], tau_a[alive]
            qm_s[alive, k], qdm_s[alive, k] = np.asarray(q_meas)[alive], np.asarray(qd_seen)[alive]
            tcmd_s[alive, k] = np.asarray(tau_cmd)[alive]
            z_s[alive, k] = np.asarray(z_hat)[alive]
            qd_next[alive, k] = np.stack([d.qvel for d in datas])[alive]
            z_hat = z_next
            if progress is not None:
                progress(1)
        qdd = (qd_next - qd_s) / dt
        ee = jax.vmap(jax.vmap(lambda a, b, c: step.ee_kinematics(nominal64, a, b, c)))
        p, v, a = (np.asarray(x) for x in ee(jnp.asarray(q_s), jnp.asarray(qd_s), jnp.asarray(qdd)))
    tile = lambda x: np.broadcast_to(x, (batch,) + x.shape)
    recorded = series.of(t=tile(times), q=q_s, qd=qd_s, qdd=qdd, q_des=tile(table["q_des"]), qd_des=tile(table["qd_des"]),
                         qdd_des=tile(table["qdd_des"]), p=p, p_des=tile(table["p_des"]), v=v, v_des=tile(table["v_des"]),
                         acc=a, acc_des=tile(table["acc_des"]), phi=q_s.sum(axis=-1), phi_des=tile(table["phi_des"]),
                         tau_c=tau_c_s, tau_a=tau_a_s, z_hat=z_s, q_meas=qm_s, qd_meas=qdm_s, tau_cmd=tcmd_s)
    limits = None if plant_batch.interface is None else np.asarray(plant_batch.interface.torque_limit, np.float64)
    results = []
    for i in range(batch):
        one = {key: val[i] for key, val in recorded.items()}
        m = metrics.from_series(one, sim, torque_limit=None if limits is None else limits[i])
        m.update(oscillation.from_series(one, sim.settle_time))
        m["diverged"] = _diverged(one, sim)
        m.update(metrics.flags(m, sim, xp=np))
        results.append(m)
    out = {key: np.asarray([r[key] for r in results]) for key in results[0]}
    return out, (recorded if record else None)


def _diverged(run: dict, sim) -> bool:
    finite = all(np.all(np.isfinite(run[k])) for k in ("q", "qd", "tau_c"))
    bounded = (np.all(np.abs(run["q"]) <= sim.max_joint_angle) and np.all(np.abs(run["qd"]) <= sim.max_joint_speed)
               and np.all(np.abs(run["tau_c"]) <= metrics.MAX_CONTROL))
    return bool(not (finite and bounded))
