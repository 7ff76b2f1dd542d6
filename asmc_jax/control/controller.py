"""Adaptive sliding mode controller of Section 3 (eqs. 9, 11, 13), on the nominal analytic model.

    e = q_d - q,  s = B e + edot                                        (9)
    tau_c = Delta_hat^-1 [B edot + qdd_d - k_hat + (Z_hat + Sigma) sat(s / h)]   (11)
    zdot_i = psi_i s_i sat(s_i / h_i),  z_hat(0) = 0                      (13)

with k_hat = -M^-1 (C qdot + G) and Delta_hat = M^-1 Lambda_hat from the nominal parameters, Lambda_hat = I
and no friction, so tau_c = M [B edot + qdd_d + (Z_hat + Sigma) sat(s / h)] + C qdot + G.

The controller is a pure step ``(gains, nominal, state, obs, ref, dt) -> (tau_c, state)``; every plant
(MJX, C MuJoCo) calls this same function. Between samples the adaptive gain z_hat is integrated by
forward Euler over the control period ``dt`` (zero-order hold).

Baselines behind the same interface (``CONTROLLERS``, dispatched by ``step`` on the gains' static
``controller`` name):
  "asmc"  the law above (the paper's).
  "smc"   fixed-gain sliding mode control: the same law with the adaptation off (Psi = 0, z_hat = 0),
          tau_c = M [B edot + qdd_d + Sigma sat(s / h)] + C qdot + G. Its default Sigma must cover the fault
          from the start: ``default_gains("smc")`` takes the switching gain ASMC's adaptation reaches in case 3
          (z_hat at 10 s, 3.5 / 18.3 / 51.3 rad/s^2) plus the paper's sigma = 1, rounded up: (5, 20, 55).
  "ctc"   computed-torque PD on the nominal model: tau_c = M (qdd_d + Kd edot + Kp e) + C qdot + G.
          Default Kp = b^2, Kd = 2 b with b = 15 (225, 30): a critically damped double pole at -b, the
          closed-loop bandwidth of ASMC's sliding surface s = B e + edot.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.errors import InputError
from asmc_jax.model import dynamics
from asmc_jax.model.robot import RobotParams

#: Saturation functions replacing sgn(.) in eqs. (11) and (13). ``sat`` is the paper's hard
#: saturation clip(x, -1, 1); ``tanh`` is the smooth one used for gradients.
SATURATIONS = {
    "sat": lambda x: jnp.clip(x, -1.0, 1.0),
    "tanh": jnp.tanh,
}

GAIN_FIELDS = ("b", "h", "psi", "sigma")
#: Controllers behind ``step``, and the gain fields each one's JSON holds.
CONTROLLERS = {"asmc": GAIN_FIELDS, "smc": ("b", "h", "sigma"), "ctc": ("kp", "kd")}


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
      controller: static, "asmc" or "smc" (the same law with psi = 0: no adaptation).
    """

    b: jax.Array
    h: jax.Array
    psi: jax.Array
    sigma: jax.Array
    saturation: str = dataclasses.field(default="sat", metadata=dict(static=True))
    controller: str = dataclasses.field(default="asmc", metadata=dict(static=True))

    def to_json(self) -> dict:
        out = {"controller": self.controller}
        out.update({k: [float(x) for x in np.asarray(getattr(self, k))] for k in CONTROLLERS[self.controller]})
        out["saturation"] = self.saturation
        return out


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CTCGains:
    """Computed-torque PD gains, per joint (3,): kp (1/s^2) and kd (1/s); ``controller`` is "ctc" (static)."""

    kp: jax.Array
    kd: jax.Array
    controller: str = dataclasses.field(default="ctc", metadata=dict(static=True))

    def to_json(self) -> dict:
        return {"controller": "ctc", **{k: [float(x) for x in np.asarray(getattr(self, k))] for k in ("kp", "kd")}}


def _vector(name, value, where, dtype):
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise InputError(f"{where}.{name}: must be a number or a list of 3 numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise InputError(f"{where}.{name}: every entry must be finite and > 0, got {arr.tolist()}")
    return np.asarray(arr, dtype)


def make_gains(b, h, psi, sigma, saturation: str = "sat", dtype=np.float64, where: str = "gains",
               controller: str = "asmc") -> Gains:
    """Build and check gains: each a positive finite scalar or 3-vector; ``saturation`` a known name.

    ``controller`` "smc" ignores ``psi`` (set to 0: no adaptation). The arrays are NumPy (host side,
    float64 by default); the rollout casts them to its dtype.
    """
    if saturation not in SATURATIONS:
        raise InputError(f"{where}.saturation: must be one of {sorted(SATURATIONS)}, got {saturation!r}")
    if controller not in ("asmc", "smc"):
        raise InputError(f"{where}.controller: make_gains builds 'asmc' or 'smc' gains, got {controller!r}")
    values = {}
    for name, value in zip(GAIN_FIELDS, (b, h, psi, sigma)):
        if name == "psi" and controller == "smc":
            values[name] = np.zeros(3, dtype)
            continue
        values[name] = _vector(name, value, where, dtype)
    return Gains(**values, saturation=saturation, controller=controller)


def make_ctc_gains(kp, kd, dtype=np.float64, where: str = "gains") -> CTCGains:
    """Computed-torque gains, each a positive finite scalar or 3-vector."""
    return CTCGains(kp=_vector("kp", kp, where, dtype), kd=_vector("kd", kd, where, dtype))


def default_gains(controller: str = "asmc", dtype=np.float64):
    """The paper's ASMC gains, or the baselines' defaults (module docstring: how they were chosen)."""
    if controller == "asmc":
        return paper_gains("sat", dtype)
    if controller == "smc":
        return make_gains(15.0, 0.1, 0.0, (5.0, 20.0, 55.0), "sat", dtype, controller="smc")
    if controller == "ctc":
        return make_ctc_gains(15.0**2, 2 * 15.0, dtype)
    raise InputError(f"controller: must be one of {sorted(CONTROLLERS)}, got {controller!r}")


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


def ctc_step(gains: CTCGains, nominal: RobotParams, state: ControllerState, q, qd, ref: Reference, dt):
    """Computed torque PD on the nominal model: tau_c = M (qdd_d + Kd edot + Kp e) + C qdot + G (N m)."""
    accel = ref.qdd + gains.kd * (ref.qd - qd) + gains.kp * (ref.q - q)
    return dynamics.mass_matrix(nominal, q) @ accel + dynamics.bias_forces(nominal, q, qd), state


def step(gains, nominal: RobotParams, state: ControllerState, q, qd, ref: Reference, dt):
    """One sample of the controller the gains name (``asmc_step`` for "asmc" and "smc", ``ctc_step``)."""
    if isinstance(gains, CTCGains):
        return ctc_step(gains, nominal, state, q, qd, ref, dt)
    return asmc_step(gains, nominal, state, q, qd, ref, dt)


GAINS_KEYS = ("controller",) + GAIN_FIELDS + ("saturation", "kp", "kd")


def gains_from_json(obj, where: str = "gains", dtype=np.float64):
    """Gains from ``{"controller": "asmc", "b": [3], "h": [3], "psi": [3], "sigma": [3], "saturation": "sat" | "tanh"}``
    (``controller`` defaults to "asmc"; "smc" takes b, h, sigma, saturation; "ctc" takes kp, kd)."""
    if not isinstance(obj, dict):
        raise InputError(f"{where}: must be a JSON object with keys {list(GAINS_KEYS)}")
    name = obj.get("controller", "asmc")
    if name not in CONTROLLERS:
        raise InputError(f"{where}.controller: must be one of {sorted(CONTROLLERS)}, got {name!r}")
    fields = CONTROLLERS[name]
    allowed = ("controller",) + fields + (() if name == "ctc" else ("saturation",))
    unknown = sorted(set(obj) - set(allowed))
    if unknown:
        raise InputError(f"{where}: unknown field(s) {unknown} for controller {name!r}; allowed: {list(allowed)}")
    missing = [k for k in fields if k not in obj]
    if missing:
        raise InputError(f"{where}: missing field(s) {missing}")
    for k in fields:
        v = obj[k]
        ok = isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        if not ok:
            raise InputError(f"{where}.{k}: must be a list of 3 numbers, got {v!r}")
    if name == "ctc":
        return make_ctc_gains(obj["kp"], obj["kd"], dtype, where)
    return make_gains(obj["b"], obj["h"], obj.get("psi", 0.0), obj["sigma"], obj.get("saturation", "sat"), dtype, where,
                      controller=name)


def load_gains(source, dtype=np.float64, controller: str | None = None):
    """Gains from ``source``: the name ``paper`` (the paper's hard sat ASMC gains, or with ``controller``
    given that controller's ``default_gains``), a JSON file, or the name of a committed gains file
    (``tuning/gains/NAME.json``, ``asmc_jax.data.gains_names()``; an existing file of that name wins).
    A file naming another controller than ``controller`` is an error."""
    from pathlib import Path

    from asmc_jax import data
    from asmc_jax.io import read_json_input

    if controller is not None and controller not in CONTROLLERS:
        raise InputError(f"controller: must be one of {sorted(CONTROLLERS)}, got {controller!r}")
    if str(source) == "paper":
        return default_gains(controller or "asmc", dtype)
    if not Path(source).is_file():
        names = data.gains_names()
        if str(source) not in names:
            raise InputError(f"gains: {str(source)!r} is neither a file nor a gains name (one of "
                             f"{', '.join(['paper'] + names)})")
        source = data.gains_path(str(source))
    obj = read_json_input(source, "gains")
    gains = gains_from_json(obj, f"gains {Path(source).name}", dtype)
    if controller is not None and gains.controller != controller:
        raise InputError(f"gains {Path(source).name}: field 'controller' is {gains.controller!r} (default 'asmc'), "
                         f"but --controller {controller} was asked for")
    return gains
