"""Adaptive sliding mode controller of Section 3 (eqs. 9, 11, 13), on the nominal analytic model.

    e = q_d - q,  s = B e + edot                                        (9)
    tau_c = Delta_hat^-1 [B edot + qdd_d - k_hat + (Z_hat + Sigma) sat(s / h)]   (11)
    zdot_i = psi_i s_i sat(s_i / h_i),  z_hat(0) = 0                      (13)

with k_hat = -M^-1 (C qdot + G) and Delta_hat = M^-1 Lambda_hat from the nominal parameters, Lambda_hat = I
and no friction, so tau_c = M [B edot + qdd_d + (Z_hat + Sigma) sat(s / h)] + C qdot + G.

The controller is a pure step ``(gains, nominal, state, obs, ref, dt) -> (tau_c, state)``; every plant
(MJX, C MuJoCo) calls this same function. Between samples the adaptive gain z_hat is integrated by
forward Euler over the control period ``dt`` (zero-order hold).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.errors import InputError

from asmc_jax import dynamics
from asmc_jax.robot import RobotParams

#: Saturation functions replacing sgn(.) in eqs. (11) and (13). ``sat`` is the paper's hard
#: saturation clip(x, -1, 1); ``tanh`` is the smooth one used for gradients.
SATURATIONS = {
    "sat": lambda x: jnp.clip(x, -1.0, 1.0),
    "tanh": jnp.tanh,
}

GAIN_FIELDS = ("b", "h", "psi", "sigma")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gains:
    """ASMC gains, each a per-joint vector of shape (3,) (a pytree; ``saturation`` is static).

    Attributes:
      b: sliding-surface slopes B = diag(b), 1/s.
      h: boundary-layer widths of sat(s / h), rad/s.
      psi: adaptation rates Psi = diag(psi) of eq. (13), 1/s^2 (z_hat is in rad/s^2).
      sigma: additive switching gains Sigma = diag(sigma), rad/s^2.
      saturation: "sat" (hard, the paper's) or "tanh" (smooth).
    """

    b: jax.Array
    h: jax.Array
    psi: jax.Array
    sigma: jax.Array
    saturation: str = dataclasses.field(default="sat", metadata=dict(static=True))

    def to_json(self) -> dict:
        out = {k: [float(x) for x in np.asarray(getattr(self, k))] for k in GAIN_FIELDS}
        out["saturation"] = self.saturation
        return out


def make_gains(b, h, psi, sigma, saturation: str = "sat", dtype=np.float64, where: str = "gains") -> Gains:
    """Build and check gains: each a positive finite scalar or 3-vector; ``saturation`` a known name.

    The arrays are NumPy (host side, float64 by default); the rollout casts them to its dtype.
    """
    if saturation not in SATURATIONS:
        raise InputError(f"{where}.saturation: must be one of {sorted(SATURATIONS)}, got {saturation!r}")
    values = {}
    for name, value in zip(GAIN_FIELDS, (b, h, psi, sigma)):
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(3, float(arr))
        if arr.shape != (3,):
            raise InputError(f"{where}.{name}: must be a number or a list of 3 numbers, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise InputError(f"{where}.{name}: every entry must be finite and > 0, got {arr.tolist()}")
        values[name] = np.asarray(arr, dtype)
    return Gains(**values, saturation=saturation)


def paper_gains(saturation: str = "sat", dtype=np.float64) -> Gains:
    """The paper's gains (Section 5): b = 15, h = 0.1, psi = 60, sigma = 1 on every joint."""
    return make_gains(15.0, 0.1, 60.0, 1.0, saturation, dtype)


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


GAINS_KEYS = GAIN_FIELDS + ("saturation",)


def gains_from_json(obj, where: str = "gains", dtype=np.float64) -> Gains:
    """Gains from ``{"b": [3], "h": [3], "psi": [3], "sigma": [3], "saturation": "sat" | "tanh"}``."""
    if not isinstance(obj, dict):
        raise InputError(f"{where}: must be a JSON object with keys {list(GAINS_KEYS)}")
    unknown = sorted(set(obj) - set(GAINS_KEYS))
    if unknown:
        raise InputError(f"{where}: unknown field(s) {unknown}; allowed: {list(GAINS_KEYS)}")
    missing = [k for k in GAIN_FIELDS if k not in obj]
    if missing:
        raise InputError(f"{where}: missing field(s) {missing}")
    for k in GAIN_FIELDS:
        v = obj[k]
        ok = isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        if not ok:
            raise InputError(f"{where}.{k}: must be a list of 3 numbers, got {v!r}")
    return make_gains(obj["b"], obj["h"], obj["psi"], obj["sigma"], obj.get("saturation", "sat"), dtype, where)


def load_gains(source, dtype=np.float64) -> Gains:
    """Gains from a JSON file, or the paper's (hard sat) for the name ``paper``."""
    from pathlib import Path

    from asmc_jax.io import read_json_input

    if str(source) == "paper":
        return paper_gains("sat", dtype)
    obj = read_json_input(source, "gains")
    return gains_from_json(obj, f"gains {Path(source).name}", dtype)
