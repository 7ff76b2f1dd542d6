"""Closed-loop rollout: controller (ASMC or a baseline) + interface profile + MJX plant, one pure step
scanned over time.

``control_step(params, carry, x) -> (carry, record)`` is the single step function: the controller
samples the plant at t_k = k T_c, its torque is held for ``physics_substeps`` MJX steps (zero-order
hold), and the run's metrics are reduced on the fly (``asmc_jax.sim.metrics``). ``rollout`` is a
``jax.lax.scan`` of it; nothing here is jit-compiled or vmapped: that happens at the call site (see
``simulate``, the host-side driver, which vmaps over scenarios, jit-compiles, and scans in time chunks
so it can show progress).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax.control import controller
from asmc_jax.control.controller import ControllerState, Gains, Reference, init_state
from asmc_jax.control.trajectory import TrajectoryConfig, reference_table
from asmc_jax.errors import InputError
from asmc_jax.model import dynamics
from asmc_jax.model.robot import RobotParams, quiet_import
from asmc_jax.scenario import interface as itf
from asmc_jax.scenario import plants
from asmc_jax.sim import metrics

with quiet_import():
    from mujoco import mjx


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Time grid and physics of a rollout (static: changing it recompiles).

    Attributes:
      horizon: simulated time, s.
      control_period: controller sample period T_c, s (zero-order hold).
      physics_substeps: physics steps per control period; the physics timestep is T_c / substeps.
      integrator: MuJoCo integrator, "rk4", "euler" (semi-implicit, implicit in damping) or
        "implicitfast".
      friction: how the joint friction enters each physics step (``asmc_jax.scenario.plants``):
        "split" (default): the engine's step of the rigid body, then a linearly implicit Euler step of
        the friction alone; stable for any timestep, so the tangent dynamics (and gradients) stay
        bounded at stick. "explicit": -tau_f(qdot) held over the step as an applied force; linearly
        unstable at stick above 0.2 ms (max eig(M^-1 D) ~ 1e4 /s), where it turns into a small numerical
        limit cycle whose gradients explode. "implicit": through dof_damping (euler, implicitfast only).

    Defaults from the timestep-convergence check (``asmc convergence``, README): RK4 with 2 substeps
    (0.5 ms) under a 1 ms control period, split friction. Halving the physics timestep moves every metric
    of the paper's three cases by at most 3.1% in float64. Euler at 1 ms leaves case 1's errors ~15x
    too large (first order); at 1 ms the split friction's first-order error moves tau_tv and ea_rms by
    28% and 60%.
      max_joint_angle: |q| beyond this (rad) counts as diverged.
      max_joint_speed: |qdot| beyond this (rad/s) counts as diverged.
      settle_time: start of the ep_max_after_1s window, s.
      phase2_window: (start, end) of the en_max_phase2 window (line AB of the default trajectory), s.
    """

    horizon: float = 10.0
    control_period: float = 1e-3
    physics_substeps: int = 2
    integrator: str = "rk4"
    friction: str = "split"
    max_joint_angle: float = 100.0
    max_joint_speed: float = 100.0
    settle_time: float = 1.0
    phase2_window: tuple[float, float] = (4.0, 10.0)

    #: The most control samples one run may take (horizon / control period): 10^6 is 1,000 s at the 1 ms
    #: default, 100 times the paper's run. The reference table and the recorded series grow with it, so a
    #: larger run (a typo such as horizon 1e12 or control_period 1e-300) is refused before allocating.
    #: (A class constant, not a field: it has no annotation.)
    MAX_CONTROL_STEPS = 1_000_000

    @staticmethod
    def check_steps(horizon, control_period, where: str = "sim") -> None:
        """horizon / control_period at most ``MAX_CONTROL_STEPS``, else a one-line error naming ``where``;
        values that are not positive finite numbers are left to the other checks."""
        ok = all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
                 for x in (horizon, control_period))
        if ok and horizon / control_period > SimConfig.MAX_CONTROL_STEPS * (1 + 1e-9):
            raise InputError(f"{where}: horizon {horizon:g} s / control_period {control_period:g} s = "
                             f"{horizon / control_period:.3g} control steps; at most {SimConfig.MAX_CONTROL_STEPS:,} "
                             "(MAX_CONTROL_STEPS) per run")

    def __post_init__(self):
        for name in ("horizon", "control_period", "max_joint_angle", "max_joint_speed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise InputError(f"sim.{name}: must be a finite number > 0, got {value!r}")
        self.check_steps(self.horizon, self.control_period)
        if isinstance(self.physics_substeps, bool) or not isinstance(self.physics_substeps, int) or self.physics_substeps < 1:
            raise InputError(f"sim.physics_substeps: must be an integer >= 1, got {self.physics_substeps!r}")
        if not isinstance(self.integrator, str) or self.integrator not in plants.INTEGRATORS:
            raise InputError(f"sim.integrator: must be one of {sorted(plants.INTEGRATORS)}, got {self.integrator!r}")
        if not isinstance(self.friction, str) or self.friction not in plants.FRICTION_MODES:
            raise InputError(f"sim.friction: must be one of {list(plants.FRICTION_MODES)}, got {self.friction!r}")
        if self.friction == "implicit" and self.integrator == "rk4":
            raise InputError("sim.friction: 'implicit' needs integrator 'euler' or 'implicitfast' (rk4 treats damping explicitly)")
        steps = self.horizon / self.control_period
        if steps < 1 - 1e-6:  # n_steps would round to 0: an empty scan, NaN metrics
            raise InputError(f"sim.horizon: must be at least one control period ({self.control_period} s), "
                             f"got {self.horizon}")
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise InputError(f"sim.horizon: must be a whole number of control periods ({self.control_period} s), got {self.horizon}")

    @property
    def n_steps(self) -> int:
        """Number of control samples."""
        return int(round(self.horizon / self.control_period))

    @property
    def physics_timestep(self) -> float:
        return self.control_period / self.physics_substeps

    def times(self) -> np.ndarray:
        return np.arange(self.n_steps) * self.control_period

    def to_json(self) -> dict:
        """The fields, plus the derived physics timestep (s), as written into results files."""
        d = dataclasses.asdict(self)
        d["physics_timestep"] = self.physics_timestep
        return d


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RefSample:
    """Desired trajectory at one control sample (rows of the reference table)."""

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    qdd: jax.Array
    p: jax.Array
    v: jax.Array
    acc: jax.Array
    phi: jax.Array


def make_reference(traj: TrajectoryConfig, sim: SimConfig, dtype=jnp.float32) -> RefSample:
    """The reference table on the control grid, shape (n_steps, ...), built in float64 then cast."""
    times = sim.times()
    table = reference_table(traj, times)
    return RefSample(
        t=jnp.asarray(times, dtype), q=jnp.asarray(table["q_des"], dtype), qd=jnp.asarray(table["qd_des"], dtype),
        qdd=jnp.asarray(table["qdd_des"], dtype), p=jnp.asarray(table["p_des"], dtype),
        v=jnp.asarray(table["v_des"], dtype), acc=jnp.asarray(table["acc_des"], dtype),
        phi=jnp.asarray(table["phi_des"], dtype),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Everything a rollout reads (traced): plant model and parameters, gains, nominal model."""

    model: Any  # mjx.Model, unbatched
    plant: plants.PlantParams
    gains: Gains
    nominal: RobotParams


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Carry:
    """data: mjx.Data; ctrl: controller state; acc: metrics; iface: interface state, None for ideal plants."""

    data: Any  # mjx.Data
    ctrl: ControllerState
    acc: metrics.Accumulator
    iface: itf.InterfaceState | None = None


def ee_kinematics(nominal: RobotParams, q, qd, qdd):
    """End-effector position (m), velocity (m/s) and acceleration (m/s^2) in the plane, each (2,).

    The plant's geometry is the nominal one (scenarios perturb mass properties only).
    """
    pos = lambda qq: dynamics.end_effector(nominal, qq)
    vel_fn = lambda qq, qqd: jax.jvp(pos, (qq,), (qqd,))
    (p, v), (_, a) = jax.jvp(vel_fn, (q, qd), (qd, qdd))
    return p, v, a


def controller_sample(gains, nominal: RobotParams, iface: itf.InterfaceParams, istate: itf.InterfaceState,
                      ctrl: ControllerState, q, qd, ref: Reference, period):
    """The controller's side of one sample with an interface profile (the same in MJX and C MuJoCo).

    Measure q (encoder, noise), estimate qdot, run the controller on what it sees, delay and limit its
    torque. Returns (tau_c, tau_cmd, ctrl, istate, q_meas, qd_seen); the lag (``interface.lag_substep``)
    and the fault act per physics substep.
    """
    q_meas, qd_seen, istate = itf.controller_inputs(iface, istate, q, qd, period)
    tau_c, ctrl = controller.step(gains, nominal, ctrl, q_meas, qd_seen, ref, period)
    tau_cmd, istate = itf.command(iface, istate, tau_c)
    return tau_c, tau_cmd, ctrl, istate, q_meas, qd_seen


def control_step(params: Params, sim: SimConfig, carry: Carry, x: RefSample, record: bool = False):
    """One control period: measure, command, hold for the physics substeps, reduce metrics.

    Ideal plants (``params.plant.interface`` None): the controller sees the true q, qdot and its torque
    reaches the plant at once. Otherwise the stages of ``asmc_jax.scenario.interface`` run in between; the metrics
    are always those of the true motion.
    """
    data = carry.data
    q, qd = data.qpos, data.qvel
    ref = Reference(q=x.q, qd=x.qd, qdd=x.qdd)
    iface = params.plant.interface
    istate = carry.iface
    if iface is None:
        tau_c, ctrl = controller.step(params.gains, params.nominal, carry.ctrl, q, qd, ref, sim.control_period)
        tau_a = plants.actuator_torque(params.plant.lam, params.plant.fault_time, tau_c, x.t)

        def substep(d, _):
            return plants.mjx_substep(params.model, params.plant.friction, d, tau_a, sim.friction), None

        data_next, _ = jax.lax.scan(substep, data, None, length=sim.physics_substeps)
        q_meas, qd_seen, tau_cmd = q, qd, tau_c
        saturated = jnp.zeros((), bool)  # no torque limit
    else:
        if istate is None:
            raise ValueError("control_step: a plant with an interface profile needs init_carry(model, dtype, plant)")
        tau_c, tau_cmd, ctrl, istate, q_meas, qd_seen = controller_sample(
            params.gains, params.nominal, iface, istate, carry.ctrl, q, qd, ref, sim.control_period)
        beta, gamma = itf.lag_coefficients(iface.time_constant, sim.physics_timestep)

        def substep(c, _):
            d, tau_m, total = c
            mean, end = itf.lag_substep(tau_m, tau_cmd, beta, gamma)
            applied = plants.actuator_torque(params.plant.lam, params.plant.fault_time, mean, x.t)
            d = plants.mjx_substep(params.model, params.plant.friction, d, applied, sim.friction)
            return (d, end, total + applied), None

        (data_next, tau_m, total), _ = jax.lax.scan(substep, (data, istate.tau_m, jnp.zeros_like(tau_c)), None,
                                                    length=sim.physics_substeps)
        tau_a = total / sim.physics_substeps
        istate = dataclasses.replace(istate, tau_m=tau_m)
        saturated = itf.at_limit(iface, tau_cmd)
    qdd_mean = (data_next.qvel - qd) / sim.control_period
    p, v, a = ee_kinematics(params.nominal, q, qd, qdd_mean)
    sample = metrics.Sample(t=x.t, q=q, qd=qd, tau_c=tau_c, p=p, v=v, a=a, phi=jnp.sum(q), z_hat=carry.ctrl.z_hat,
                            saturated=saturated)
    acc = metrics.update(carry.acc, sample, x, sim)
    out = None
    if record:
        out = dict(t=x.t, q=q, qd=qd, qdd=qdd_mean, q_des=x.q, qd_des=x.qd, qdd_des=x.qdd, p=p, p_des=x.p, v=v,
                   v_des=x.v, acc=a, acc_des=x.acc, phi=jnp.sum(q), phi_des=x.phi, tau_c=tau_c, tau_a=tau_a,
                   z_hat=carry.ctrl.z_hat, q_meas=q_meas, qd_meas=qd_seen, tau_cmd=tau_cmd)
    return Carry(data=data_next, ctrl=ctrl, acc=acc, iface=istate), out


def init_carry(model: mjx.Model, dtype=jnp.float32, plant: plants.PlantParams | None = None,
               min_buffer: int = 0) -> Carry:
    """Rest at q = qdot = 0 (point O), z_hat = 0, empty metrics.

    ``plant`` (host arrays, batched or not): where it has an interface profile, the carry gets its state,
    with a delay buffer as long as the plant's (batch's) largest ``delay_steps``, and at least
    ``min_buffer`` (so that chunks with smaller delays keep the same shapes).
    """
    with quiet_import():
        data = mjx.make_data(model, impl="jax")
    iface = None
    if plant is not None and plant.interface is not None:
        iface = itf.init_state(max(min_buffer, itf.buffer_length(plant.interface)), dtype)
    return Carry(data=data, ctrl=init_state(dtype), acc=metrics.init(dtype), iface=iface)


def put_configured(mj_model: mujoco.MjModel, sim: SimConfig) -> mjx.Model:
    """MJX model with the timestep and integrator of ``sim``."""
    return plants.put_model(plants.configure(mj_model, sim.physics_timestep, sim.integrator))
