"""Adaptive sliding mode controller of Section 3 (eqs. 9, 11, 13), on the nominal analytic model.

    e = q_d - q,  s = B e + edot                                        (9)
    tau_c = Delta_hat^-1 [B edot + qdd_d - k_hat + (Z_hat + Sigma) sat(s / h)]   (11)
    zdot_i = psi_i s_i sat(s_i / h_i),  z_hat(0) = 0                      (13)

with k_hat = -M^-1 (C qdot + G) and Delta_hat = M^-1 Lambda_hat from the nominal parameters, Lambda_hat = I
and no friction, so tau_c = M [B edot + qdd_d + (Z_hat + Sigma) sat(s / h)] + C qdot + G.

The controller is a pure step ``(gains, nominal, state, obs, ref, dt) -> (tau_c, state)``; every plant
(MJX, C MuJoCo) calls this same function. Between samples the adaptive gain z_hat is integrated by
forward Euler over the control period ``dt`` (zero-order hold).

Baselines behind the same interface (their gains: ``gains.LAWS``; ``step`` dispatches on the gains' static
``controller`` name):
  "asmc"  the law above (the paper's).
  "smc"   fixed-gain sliding mode control: the same law with the adaptation off (Psi = 0, z_hat = 0),
          tau_c = M [B edot + qdd_d + Sigma sat(s / h)] + C qdot + G.
  "ctc"   computed-torque PD on the nominal model: tau_c = M (qdd_d + Kd edot + Kp e) + C qdot + G.
  "basmc" bounded ASMC: eqs. (9) and (11) unchanged, eq. (13) replaced by a bounded adaptation law
          (``BoundedGains``, ``basmc_step``):

    s_dz,i = s_i - clip(s_i, -delta_i, delta_i)                  rad/s   dead-zone ("sat")      (B1)
    s_dz,i = sgn(s_i) dz(|s_i| - delta_i), dz(r) = 0 (r <= 0), r^2 / (2 delta_i) (0 < r < delta_i),
             r - delta_i / 2 (r >= delta_i)                      rad/s   C1 dead-zone ("tanh")  (B1')
    g = prod_j 1[|tau_c,j| < tau_max,j]                          -       conditional integration ("sat")  (B2)
    g = prod_j (1 - x_j^2 (3 - 2 x_j)), x_j = clip((|tau_c,j| / tau_max,j - 1 + w) / w, 0, 1), w = 0.1
                                                                 -       smooth freeze ("tanh") (B2')
    r_i = max(|tau_c,i| / tau_max,i - 1, 0)                       -       excess over the rated torque ("sat")  (B5)
    r_i = x^2 / (2 w) (x < w), x - w / 2 (x >= w), x = max(|tau_c,i| / tau_max,i - 1, 0)
                                                                 -       C1 ramp ("tanh")  (B5')
    zdot_i = g psi_i s_dz,i sat(s_dz,i / h_i) - l_i (z_hat_i - z0_i) - k_i r_i z_hat_i   rad/s^3          (B3)
    z_hat_i(k+1) = min(max(z_hat_i(k) + dt zdot_i, 0), z_max,i),  z_hat(0) = 0   rad/s^2  forward Euler,
             projected onto [0, z_max,i]                                                                (B4)

          with delta = ``dead_zone``, tau_max, l = ``leak``, z0 = ``z_floor``, k = ``backcalc`` and z_max of
          ``BoundedGains`` (their units, ranges and defaults: ``asmc_jax.control.gains``). The freeze is one
          for all joints: M is not diagonal, so growing z_hat_j on an unsaturated joint j can pull a saturated
          joint's torque back under its limit and let it wind up again; frozen together, z_hat stops once any
          torque reaches its limit. The freeze stops windup, the back-calculation undoes it, and neither acts
          while every command stays below tau_max. delta = 0, tau_max = inf, l = 0, k = 0 and z_max = inf give
          eq. (13) exactly (bit for bit). Bound: under any s, z_hat_i stays below min(z_max,i, max(z_hat_i(0),
          z0_i + psi_i s_max sat(s_max / h_i) / l_i)) with s_max the largest |s_i|, and with the freeze it
          stops growing once any |tau_c,j| reaches tau_max_j.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from asmc_jax.control.gains import SATURATIONS, BoundedGains, CTCGains, Gains
from asmc_jax.model import dynamics
from asmc_jax.model.robot import RobotParams

#: Width of the smooth freeze (B2') as a fraction of tau_max: growth fades out from 0.9 tau_max to tau_max.
FREEZE_BAND = 0.1


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ControllerState:
    """z_hat: (3,) adaptive switching gains of eq. (13), rad/s^2; starts at 0."""

    z_hat: jax.Array


def init_state(dtype=jnp.float32) -> ControllerState:
    return ControllerState(z_hat=jnp.zeros(3, dtype))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Reference:
    """Desired joint trajectory sample: q_d (rad), qd_d (rad/s), qdd_d (rad/s^2), each (3,)."""

    q: jax.Array
    qd: jax.Array
    qdd: jax.Array


def sliding_variable(gains: Gains, q, qd, ref: Reference):
    """s = B e + edot of eq. (9), rad/s, and edot."""
    edot = ref.qd - qd
    return gains.b * (ref.q - q) + edot, edot


def asmc_step(
    gains: Gains,
    nominal: RobotParams,
    state: ControllerState,
    q: jax.Array,
    qd: jax.Array,
    ref: Reference,
    dt,
):
    """One controller sample: control torque tau_c (N m, shape (3,)) and the next state.

    Args:
      gains: ASMC gains.
      nominal: the controller's nominal model (the paper's eq. 24 values).
      state: adaptive gains z_hat at this sample.
      q, qd: measured joint positions (rad) and velocities (rad/s).
      ref: desired trajectory at this sample.
      dt: control period, s (z_hat is integrated over it).
    """
    sat = SATURATIONS[gains.saturation]
    s, edot = sliding_variable(gains, q, qd, ref)
    switch = sat(s / gains.h)
    m_hat = dynamics.mass_matrix(nominal, q)
    accel = gains.b * edot + ref.qdd + (state.z_hat + gains.sigma) * switch
    tau_c = m_hat @ accel + dynamics.bias_forces(nominal, q, qd)
    z_next = state.z_hat + dt * gains.psi * s * switch
    return tau_c, ControllerState(z_hat=z_next)


def dead_zone(s, delta, smooth: bool):
    """s_dz of (B1) (hard) or (B1') (C1, exactly 0 for |s| <= delta); delta = 0 returns s itself."""
    if not smooth:
        return s - jnp.clip(s, -delta, delta)
    r = jnp.abs(s) - delta
    safe = jnp.where(delta > 0, delta, 1.0)  # double where: no 0/0 in the unused branch's gradient
    quad = jnp.where(r > 0, r, 0.0) ** 2 / (2 * safe)
    d = jnp.where(r <= 0, 0.0, jnp.where(r < delta, quad, r - delta / 2))
    return jnp.sign(s) * d


def growth_gate(tau_c, tau_max, smooth: bool):
    """g of (B2) or (B2'), one for all joints: the product over joints of 1[|tau_c,j| < tau_max,j] (hard) or
    of a smoothstep that fades from 1 at 0.9 tau_max,j to 0 at tau_max,j (FREEZE_BAND)."""
    u = jnp.abs(tau_c) / tau_max
    if not smooth:
        return jnp.all(u < 1).astype(tau_c.dtype)
    x = jnp.clip((u - (1 - FREEZE_BAND)) / FREEZE_BAND, 0.0, 1.0)
    return jnp.prod(1 - x * x * (3 - 2 * x))


def basmc_step(gains: BoundedGains, nominal: RobotParams, state: ControllerState, q, qd, ref: Reference, dt):
    """Bounded ASMC: tau_c of eq. (11) as ``asmc_step``, z_hat by (B1)-(B4) (module docstring)."""
    sat = SATURATIONS[gains.saturation]
    smooth = gains.saturation == "tanh"
    s, edot = sliding_variable(gains, q, qd, ref)
    switch = sat(s / gains.h)
    m_hat = dynamics.mass_matrix(nominal, q)
    accel = gains.b * edot + ref.qdd + (state.z_hat + gains.sigma) * switch
    tau_c = m_hat @ accel + dynamics.bias_forces(nominal, q, qd)
    s_dz = dead_zone(s, gains.dead_zone, smooth)
    gate = growth_gate(tau_c, gains.tau_max, smooth)
    # asmc_step's update with psi gated, minus the leak and the back-calculation: delta = 0, tau_max = inf
    # (gate 1, excess 0), leak = 0, backcalc = 0 and z_max = inf give eq. (13) bit for bit, also where XLA
    # fuses the multiply-adds.
    z_next = state.z_hat + dt * (gains.psi * gate) * s_dz * sat(s_dz / gains.h)
    z_next = z_next - dt * gains.leak * (state.z_hat - gains.z_floor)
    z_next = z_next - dt * gains.backcalc * torque_excess(tau_c, gains.tau_max, smooth) * state.z_hat
    return tau_c, ControllerState(z_hat=jnp.minimum(jnp.maximum(z_next, 0.0), gains.z_max))


def torque_excess(tau_c, tau_max, smooth: bool):
    """r of (B5) (hard: the fraction by which |tau_c,i| exceeds tau_max,i, 0 below) or of (B5') (the C1 ramp
    ``dead_zone`` shape: quadratic over the first ``FREEZE_BAND`` of excess, then the excess less half the
    band); 0 wherever tau_max is inf."""
    x = jnp.maximum(jnp.abs(tau_c) / tau_max - 1.0, 0.0)
    if not smooth:
        return x
    return jnp.where(x < FREEZE_BAND, x * x / (2 * FREEZE_BAND), x - FREEZE_BAND / 2)


def ctc_step(gains: CTCGains, nominal: RobotParams, state: ControllerState, q, qd, ref: Reference, dt):
    """Computed torque PD on the nominal model: tau_c = M (qdd_d + Kd edot + Kp e) + C qdot + G (N m)."""
    accel = ref.qdd + gains.kd * (ref.qd - qd) + gains.kp * (ref.q - q)
    return dynamics.mass_matrix(nominal, q) @ accel + dynamics.bias_forces(nominal, q, qd), state


def step(gains, nominal: RobotParams, state: ControllerState, q, qd, ref: Reference, dt):
    """One sample of the law the gains name (``gains.controller``, static): ``LAW_STEPS``."""
    return LAW_STEPS[gains.controller](gains, nominal, state, q, qd, ref, dt)


#: The step of each law (``gains.LAWS``): smc is asmc's law with its psi fixed at 0.
LAW_STEPS = {"asmc": asmc_step, "smc": asmc_step, "basmc": basmc_step, "ctc": ctc_step}
