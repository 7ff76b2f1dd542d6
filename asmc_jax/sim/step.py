"""The closed-loop step: controller (ASMC or a baseline) + interface profile + MJX plant, one pure function
of one control period.

``control_step(params, sim, carry, x) -> (carry, row)`` runs the period's stages in order:
  measure   what the controller sees of q, qdot (the interface's encoder, noise, velocity estimate)
  control   the controller's torque on it (``asmc_jax.control.controller.step``)
  actuate   the command the drives receive (the interface's delay and torque limit)
  substep   the physics substeps under the held command (current-loop lag, fault, ``asmc_jax.sim.physics``)
  record    the metrics reduced on the fly (``asmc_jax.sim.metrics``) and the period's row of the series
            (``asmc_jax.sim.series``)
Ideal plants skip the interface's stages. The C MuJoCo driver runs the same measure -> control -> actuate
(``controller_sample``) and ``drive``. ``asmc_jax.sim.scan.rollout`` scans the step over time; nothing here
is jit-compiled or vmapped: the driver (``asmc_jax.drivers.mjx.MJXDriver``) does that.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax.control import controller
from asmc_jax.control.controller import ControllerState, Reference, init_state
from asmc_jax.control.gains import Gains
from asmc_jax.control.trajectory import TrajectoryConfig, reference_table
from asmc_jax.errors import InputError
from asmc_jax.model import dynamics
from asmc_jax.model.robot import RobotParams, quiet_import
from asmc_jax.scenario import interface as itf
from asmc_jax.scenario import plants
from asmc_jax.sim import metrics, physics, series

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
      friction: how the joint friction enters each physics step (``asmc_jax.sim.physics``):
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
    #: The most physics steps one run may take (control steps x physics substeps): 10^7 is the longest run
    #: at 10 substeps, or the paper's 10 s at 1 us, 500 times its default 2 x 10^4. Every engine's time grows
    #: with it (C MuJoCo's lockstep loop takes a few thousand split-friction steps a second: about an hour
    #: here), so a typo such as --substeps 100000000 is refused instead of running for weeks with no output.
    MAX_PHYSICS_STEPS = 10_000_000

    @staticmethod
    def check_steps(horizon, control_period, where: str = "sim", substeps=1) -> None:
        """horizon / control_period at most ``MAX_CONTROL_STEPS`` and, times ``substeps``, at most
        ``MAX_PHYSICS_STEPS``, else a one-line error naming ``where``; values that are not positive finite
        numbers (or a positive integer ``substeps``) are left to the other checks."""
        ok = all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
                 for x in (horizon, control_period))
        if ok and horizon / control_period > SimConfig.MAX_CONTROL_STEPS * (1 + 1e-9):
            raise InputError(f"{where}: horizon {horizon:g} s / control_period {control_period:g} s = "
                             f"{horizon / control_period:.3g} control steps; at most {SimConfig.MAX_CONTROL_STEPS:,} "
                             "(MAX_CONTROL_STEPS) per run")
        if (ok and isinstance(substeps, int) and not isinstance(substeps, bool) and substeps >= 1
                and round(horizon / control_period) * substeps > SimConfig.MAX_PHYSICS_STEPS):
            raise InputError(f"{where}: horizon {horizon:g} s / control_period {control_period:g} s x {substeps:,} "
                             f"physics substeps = {round(horizon / control_period) * substeps:.3g} physics steps; "
                             f"at most {SimConfig.MAX_PHYSICS_STEPS:,} (MAX_PHYSICS_STEPS) per run")

    def __post_init__(self):
        for name in ("horizon", "control_period", "max_joint_angle", "max_joint_speed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise InputError(f"sim.{name}: must be a finite number > 0, got {value!r}")
        if isinstance(self.physics_substeps, bool) or not isinstance(self.physics_substeps, int) or self.physics_substeps < 1:
            raise InputError(f"sim.physics_substeps: must be an integer >= 1, got {self.physics_substeps!r}")
        self.check_steps(self.horizon, self.control_period, substeps=self.physics_substeps)
        if not isinstance(self.integrator, str) or self.integrator not in physics.INTEGRATORS:
            raise InputError(f"sim.integrator: must be one of {sorted(physics.INTEGRATORS)}, got {self.integrator!r}")
        if not isinstance(self.friction, str) or self.friction not in physics.FRICTION_MODES:
            raise InputError(f"sim.friction: must be one of {list(physics.FRICTION_MODES)}, got {self.friction!r}")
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


class Period(NamedTuple):
    """What one control period computes, stage by stage; the record stage reads it."""

    q: jax.Array  # (3,) true joint angles at t_k, rad
    qd: jax.Array  # (3,) true joint speeds at t_k, rad/s
    q_meas: jax.Array  # (3,) what the controller saw, rad
    qd_seen: jax.Array  # (3,) rad/s
    z_hat: jax.Array  # (3,) the controller's adaptive gain at t_k
    tau_c: jax.Array  # (3,) controller torque, N m
    tau_cmd: jax.Array  # (3,) command after delay and limit, N m
    saturated: jax.Array  # () bool, the command at the torque limit
    tau_a: jax.Array  # (3,) mean torque applied over the period, N m
    qd_next: jax.Array  # (3,) true joint speeds at t_k+1, rad/s


def measure(iface: itf.InterfaceParams | None, istate, q, qd, period):
    """What the controller sees of the true (q, qdot): themselves on an ideal plant, else the interface's readings."""
    if iface is None:
        return q, qd, istate
    return itf.controller_inputs(iface, istate, q, qd, period)


def control(gains, nominal: RobotParams, ctrl: ControllerState, q_meas, qd_seen, ref: Reference, period):
    """The controller's torque tau_c (N m) on what it sees, and its next state."""
    return controller.step(gains, nominal, ctrl, q_meas, qd_seen, ref, period)


def actuate(iface: itf.InterfaceParams | None, istate, tau_c):
    """The command the drives receive, (tau_cmd, interface state, at the torque limit): tau_c itself on an ideal
    plant, else delayed and limited."""
    if iface is None:
        return tau_c, istate, jnp.zeros((), bool)
    tau_cmd, istate = itf.command(iface, istate, tau_c)
    return tau_cmd, istate, itf.at_limit(iface, tau_cmd)


def controller_sample(gains, nominal: RobotParams, iface: itf.InterfaceParams | None, istate, ctrl: ControllerState,
                      q, qd, ref: Reference, period):
    """The controller's side of one sample, measure -> control -> actuate (the same in MJX and C MuJoCo).

    Returns (tau_c, tau_cmd, saturated, ctrl, istate, q_meas, qd_seen); ``iface`` None: an ideal plant.
    """
    q_meas, qd_seen, istate = measure(iface, istate, q, qd, period)
    tau_c, ctrl = control(gains, nominal, ctrl, q_meas, qd_seen, ref, period)
    tau_cmd, istate, saturated = actuate(iface, istate, tau_c)
    return tau_c, tau_cmd, saturated, ctrl, istate, q_meas, qd_seen


def drive(lam, fault_time, lag, t, tau_cmd, tau_m, xp=jnp):
    """(torque applied over one physics substep, lag state at its end): the current loop's lag of the held
    command (``lag`` = (beta, gamma) of ``interface.lag_coefficients``; None: no lag), then the fault."""
    if lag is None:
        mean = tau_cmd
    else:
        mean, tau_m = itf.lag_substep(tau_m, tau_cmd, *lag)
    return physics.actuator_torque(lam, fault_time, mean, t, xp=xp), tau_m


def substep(params: Params, sim: SimConfig, t, tau_cmd, data, tau_m):
    """The physics substeps of one control period under the held command: (data, tau_m, tau_a), tau_a the
    applied torque's mean over the period (the held torque itself where no lag acts)."""
    iface = params.plant.interface
    lag = None if iface is None else itf.lag_coefficients(iface.time_constant, sim.physics_timestep)

    def one(c, _):
        d, tm, total = c
        applied, tm = drive(params.plant.lam, params.plant.fault_time, lag, t, tau_cmd, tm)
        d = physics.mjx_substep(params.model, params.plant.friction, d, applied, sim.friction)
        return (d, tm, total + applied), applied

    (data, tau_m, total), applied = jax.lax.scan(one, (data, tau_m, physics.zero_like(tau_m)), None,
                                                 length=sim.physics_substeps)
    return data, tau_m, applied[-1] if lag is None else total / sim.physics_substeps


def record(params: Params, sim: SimConfig, acc: metrics.Accumulator, x: RefSample, period: Period, keep: bool):
    """The period reduced into the metrics and, when ``keep``, its row of every series (``series.NAMES``)."""
    qdd = (period.qd_next - period.qd) / sim.control_period
    p, v, a = ee_kinematics(params.nominal, period.q, period.qd, qdd)
    phi = jnp.sum(period.q)
    sample = metrics.Sample(t=x.t, q=period.q, qd=period.qd, tau_c=period.tau_c, p=p, v=v, a=a, phi=phi,
                            z_hat=period.z_hat, saturated=period.saturated)
    acc = metrics.update(acc, sample, x, sim)
    row = None
    if keep:
        row = series.of(t=x.t, q=period.q, qd=period.qd, qdd=qdd, q_des=x.q, qd_des=x.qd, qdd_des=x.qdd, p=p,
                        p_des=x.p, v=v, v_des=x.v, acc=a, acc_des=x.acc, phi=phi, phi_des=x.phi, tau_c=period.tau_c,
                        tau_a=period.tau_a, z_hat=period.z_hat, q_meas=period.q_meas, qd_meas=period.qd_seen,
                        tau_cmd=period.tau_cmd)
    return acc, row


def control_step(params: Params, sim: SimConfig, carry: Carry, x: RefSample, keep: bool = False):
    """One control period: measure -> control -> actuate -> substep -> record; returns (carry, series row or None).

    Ideal plants (``params.plant.interface`` None) skip the interface's stages (the controller sees the
    true q, qdot and its torque reaches the plant at once); the metrics are always those of the true motion.
    """
    iface, istate = params.plant.interface, carry.iface
    if iface is not None and istate is None:
        raise ValueError("control_step: a plant with an interface profile needs init_carry(model, dtype, plant)")
    q, qd = carry.data.qpos, carry.data.qvel
    ref = Reference(q=x.q, qd=x.qd, qdd=x.qdd)
    tau_c, tau_cmd, saturated, ctrl, istate, q_meas, qd_seen = controller_sample(
        params.gains, params.nominal, iface, istate, carry.ctrl, q, qd, ref, sim.control_period)
    # an ideal plant has no lag state: a zero batched like tau_c (physics.zero_like says why)
    tau_m = physics.zero_like(tau_c) if istate is None else istate.tau_m
    data, tau_m, tau_a = substep(params, sim, x.t, tau_cmd, carry.data, tau_m)
    if istate is not None:
        istate = dataclasses.replace(istate, tau_m=tau_m)
    period = Period(q=q, qd=qd, q_meas=q_meas, qd_seen=qd_seen, z_hat=carry.ctrl.z_hat, tau_c=tau_c, tau_cmd=tau_cmd,
                    saturated=saturated, tau_a=tau_a, qd_next=data.qvel)
    acc, row = record(params, sim, carry.acc, x, period, keep)
    return Carry(data=data, ctrl=ctrl, acc=acc, iface=istate), row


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
    return physics.put_model(physics.configure(mj_model, sim.physics_timestep, sim.integrator))
