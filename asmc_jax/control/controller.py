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

          Parameters, per joint: ``dead_zone`` delta (rad/s, >= 0): no adaptation while |s_i| <= delta_i,
          the measurement-noise level of s; ``tau_max`` (N m, > 0, inf allowed): the drive's rated torque,
          the growth of z_hat_i is frozen while |tau_c,i| >= tau_max_i (a controller setting, not the plant's
          interface limit). The freeze is one for all joints: M is not diagonal, so
          growing z_hat_j on an unsaturated joint j can pull a saturated joint's torque back under its limit
          and let it wind up again; frozen together, z_hat stops once any torque reaches its limit. ``leak`` l (1/s, >= 0): sigma-modification rate, z_hat relaxes to ``z_floor``
          z0 (rad/s^2, >= 0) with time constant 1/l. ``backcalc`` k (1/s, >= 0): back-calculation, z_hat_i
          shrinks at the rate k r_i while joint i's command exceeds its rated torque (by the fraction r_i): the
          freeze stops windup, this undoes it, and neither acts while every command stays below tau_max.
          ``z_max`` (rad/s^2, > 0, inf allowed): the projection's upper bound on z_hat_i. delta = 0,
          tau_max = inf, l = 0, k = 0 and z_max = inf give eq. (13) exactly (bit for bit). Defaults
          (``default_gains("basmc")``, docs/design.md says why): the paper's b, h, psi, sigma;
          delta = 0.001 rad/s; tau_max = (3.7, 0.92, 0.25) N m; l = 0.005 1/s; z0 = 0; k = 10 1/s;
          z_max = inf. Bound: under any s, z_hat_i stays below min(z_max,i, max(z_hat_i(0), z0_i + psi_i s_max
          sat(s_max / h_i) / l_i)) with s_max the largest |s_i|, and with the freeze it stops growing once any
          |tau_c,j| reaches tau_max_j.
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
#: The bounded law's own fields (``BoundedGains``), after GAIN_FIELDS.
BOUNDED_FIELDS = ("leak", "z_floor", "dead_zone", "tau_max", "backcalc", "z_max")
#: basmc fields a gains file may leave out, and what that means (the law without that mechanism).
OPTIONAL_BOUNDED = {"backcalc": 0.0, "z_max": None}
#: Controllers behind ``step``, and the gain fields each one's JSON holds.
CONTROLLERS = {"asmc": GAIN_FIELDS, "basmc": GAIN_FIELDS + BOUNDED_FIELDS, "smc": ("b", "h", "sigma"),
               "ctc": ("kp", "kd")}
#: Width of the smooth freeze (B2') as a fraction of tau_max: growth fades out from 0.9 tau_max to tau_max.
FREEZE_BAND = 0.1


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
class BoundedGains:
    """Bounded ASMC ("basmc") gains: the ASMC fields plus the bounded law's, each per joint (3,).

    Attributes:
      b, h, psi, sigma: as in ``Gains`` (1/s, rad/s, 1/s^2, rad/s^2).
      leak: sigma-modification rate l of (B3), 1/s (0: no leakage).
      z_floor: z0, the value z_hat relaxes to under the leak, rad/s^2.
      dead_zone: delta of (B1), rad/s: no adaptation while |s_i| <= delta_i (0: no dead-zone).
      tau_max: the drive's rated torque of (B2), N m: z_hat stops growing (every joint) while any
        |tau_c,j| >= tau_max_j (inf: never frozen).
      backcalc: back-calculation rate k of (B3), 1/s: z_hat_i shrinks at k r_i while |tau_c,i| exceeds
        tau_max_i by the fraction r_i (0: off).
      z_max: the projection's upper bound of (B4), rad/s^2 (inf: none).
      saturation: "sat" (hard forms B1, B2, B5) or "tanh" (smooth forms B1', B2', B5').
      controller: static, "basmc".
    """

    b: jax.Array
    h: jax.Array
    psi: jax.Array
    sigma: jax.Array
    leak: jax.Array
    z_floor: jax.Array
    dead_zone: jax.Array
    tau_max: jax.Array
    backcalc: jax.Array
    z_max: jax.Array
    saturation: str = dataclasses.field(default="sat", metadata=dict(static=True))
    controller: str = dataclasses.field(default="basmc", metadata=dict(static=True))

    def to_json(self) -> dict:
        """JSON object; an infinite tau_max or z_max entry is written as null (no limit)."""
        out = {"controller": "basmc"}
        out.update({k: [float(x) if np.isfinite(x) else None for x in np.asarray(getattr(self, k), np.float64)]
                    for k in CONTROLLERS["basmc"]})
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


def _bounded_vector(name, value, where, dtype, allow_zero: bool, allow_inf: bool = False):
    """A scalar or 3-vector, each entry >= 0 (``allow_zero``) or > 0, finite unless ``allow_inf``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise InputError(f"{where}.{name}: must be a number or a list of 3 numbers, got shape {arr.shape}")
    ok = ~np.isnan(arr) & (np.isfinite(arr) | (allow_inf & (arr > 0))) & ((arr >= 0) if allow_zero else (arr > 0))
    if not np.all(ok):
        rng = (">= 0" if allow_zero else "> 0") + (" (inf or null: no limit)" if allow_inf else " and finite")
        raise InputError(f"{where}.{name}: every entry must be {rng}, got {arr.tolist()}")
    return np.asarray(arr, dtype)


def make_bounded_gains(b, h, psi, sigma, leak, z_floor, dead_zone, tau_max, saturation: str = "sat",
                       dtype=np.float64, where: str = "gains", backcalc=0.0, z_max=None) -> BoundedGains:
    """Bounded ASMC gains: b, h, psi, sigma as ``make_gains``; leak (1/s), z_floor (rad/s^2), dead_zone
    (rad/s) and backcalc (1/s) each >= 0 and finite; tau_max (N m) and z_max (rad/s^2) > 0, inf allowed
    (None entries mean inf). backcalc 0 and z_max None (the defaults here) leave those mechanisms off."""
    if saturation not in SATURATIONS:
        raise InputError(f"{where}.saturation: must be one of {sorted(SATURATIONS)}, got {saturation!r}")
    values = {name: _vector(name, v, where, dtype) for name, v in zip(GAIN_FIELDS, (b, h, psi, sigma))}
    values["leak"] = _bounded_vector("leak", leak, where, dtype, allow_zero=True)
    values["z_floor"] = _bounded_vector("z_floor", z_floor, where, dtype, allow_zero=True)
    values["dead_zone"] = _bounded_vector("dead_zone", dead_zone, where, dtype, allow_zero=True)
    values["tau_max"] = _limit_vector("tau_max", tau_max, where, dtype)
    values["backcalc"] = _bounded_vector("backcalc", backcalc, where, dtype, allow_zero=True)
    values["z_max"] = _limit_vector("z_max", z_max, where, dtype)
    return BoundedGains(**values, saturation=saturation)


def _limit_vector(name, value, where, dtype):
    """A limit: a scalar or 3-vector, each entry > 0 or inf; None (or a None entry) means inf (no limit)."""
    if isinstance(value, (list, tuple)):
        value = [np.inf if x is None else x for x in value]
    return _bounded_vector(name, np.inf if value is None else value, where, dtype, allow_zero=False, allow_inf=True)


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
    if controller == "basmc":
        return bounded_gains("sat", dtype)
    raise InputError(f"controller: must be one of {sorted(CONTROLLERS)}, got {controller!r}")


def paper_gains(saturation: str = "sat", dtype=np.float64) -> Gains:
    """The paper's gains (Section 5): b = 15, h = 0.1, psi = 60, sigma = 1 on every joint."""
    return make_gains(15.0, 0.1, 60.0, 1.0, saturation, dtype)


#: Defaults of the bounded law (docs/design.md, "Bounded ASMC", says why): the rated torque of each drive
#: (N m), the dead-zone (rad/s), the leak (1/s), the floor (rad/s^2), the back-calculation rate (1/s) and no
#: projection bound (z_max None: inf).
BOUNDED_DEFAULTS = dict(leak=0.005, z_floor=0.0, dead_zone=0.001, tau_max=(3.7, 0.92, 0.25), backcalc=10.0, z_max=None)


def bounded_gains(saturation: str = "sat", dtype=np.float64) -> BoundedGains:
    """basmc's defaults: the paper's b, h, psi, sigma and ``BOUNDED_DEFAULTS``."""
    return make_bounded_gains(15.0, 0.1, 60.0, 1.0, saturation=saturation, dtype=dtype, **BOUNDED_DEFAULTS)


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
    """One sample of the controller the gains name (``asmc_step`` for "asmc" and "smc", ``basmc_step``,
    ``ctc_step``)."""
    if isinstance(gains, CTCGains):
        return ctc_step(gains, nominal, state, q, qd, ref, dt)
    if isinstance(gains, BoundedGains):
        return basmc_step(gains, nominal, state, q, qd, ref, dt)
    return asmc_step(gains, nominal, state, q, qd, ref, dt)


GAINS_KEYS = ("controller",) + GAIN_FIELDS + BOUNDED_FIELDS + ("saturation", "kp", "kd")


def gains_from_json(obj, where: str = "gains", dtype=np.float64):
    """Gains from ``{"controller": "asmc", "b": [3], "h": [3], "psi": [3], "sigma": [3], "saturation": "sat" | "tanh"}``
    (``controller`` defaults to "asmc"; "smc" takes b, h, sigma, saturation; "basmc" adds leak, z_floor,
    dead_zone and tau_max to asmc's, and optionally backcalc (absent: 0) and z_max (absent: no bound); tau_max
    and z_max entries may be null: no limit; "ctc" takes kp, kd)."""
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
    missing = [k for k in fields if k not in obj and not (name == "basmc" and k in OPTIONAL_BOUNDED)]
    if missing:
        raise InputError(f"{where}: missing field(s) {missing}")
    for k in fields:
        if k not in obj:  # an optional basmc field, off
            continue
        v = obj[k]
        ok = isinstance(v, list) and len(v) == 3 and all(
            (isinstance(x, (int, float)) and not isinstance(x, bool)) or (x is None and k in ("tau_max", "z_max"))
            for x in v)
        if not ok:
            what = "3 numbers (null: no limit)" if k in ("tau_max", "z_max") else "3 numbers"
            raise InputError(f"{where}.{k}: must be a list of {what}, got {v!r}")
    if name == "ctc":
        return make_ctc_gains(obj["kp"], obj["kd"], dtype, where)
    if name == "basmc":
        values = {k: obj[k] if k in obj else OPTIONAL_BOUNDED[k] for k in fields}
        return make_bounded_gains(**values, saturation=obj.get("saturation", "sat"), dtype=dtype, where=where)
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
