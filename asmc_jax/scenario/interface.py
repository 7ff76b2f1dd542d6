"""The robot as a real cell sees it: sampled control, encoders, delay, servo limits and current-loop lag.

The interface profile sits between the plant and the controller (paper's conclusion: chattering,
measurement noise, signal processing, sampling time and the drives' inner current loops are what a real
robot adds to Section 5's idealised set-up). Per control sample t_k = k T_c:

  q_meas  = round(q / Delta) Delta + n_k,  Delta = 2 pi / N  (N encoder counts per revolution),
            n_k ~ N(0, noise_std^2) from ``fold_in(key(seed), k)``             (rad)
  v_k     = (q_meas,k - q_meas,k-1) / T_c  (backward difference; 0 at k = 0)   (rad/s)
  qd_hat  = qd_hat + alpha (v_k - qd_hat),  alpha = 1 - exp(-2 pi f_c T_c)     (exact discretisation of a
            first-order low-pass of cutoff f_c Hz under a zero-order hold; step response 1 - (1 - alpha)^k)
  tau_c   = controller(q_meas, qd_hat, ...)                                     (N m)
  tau_cmd = clip(tau_c(t_k-d), -tau_max, tau_max)   (computation delay of d samples; servo torque limit)
and per physics substep of length dt, the current loop as a first-order lag of time constant T_a, integrated
exactly under the held command:
  tau_m(t + dt) = tau_cmd + (tau_m(t) - tau_cmd) exp(-dt / T_a)
the plant receiving that lag's mean over the substep, times the fault: tau_a = Lambda(t) mean(tau_m). Both
the limit and the lag act on the command before the fault Lambda (the drive limits what it is asked for;
the degraded actuator then delivers a fraction of it). |tau_m| never exceeds tau_max (a lag from rest
is a convex combination of its bounded inputs).

Profiles (``PROFILES``): ``"ideal"`` is the paper's assumptions (exact continuous measurement of q and
qdot, no delay, no limit, no lag: every stage is the identity, and a batch of ideal plants traces no
interface stage at all, so earlier results are reproduced bitwise); ``"realistic"`` holds the defaults
below. A scenario takes ``"profile"`` and any field overriding it; ``None`` (JSON ``null``) switches a
stage off (exact positions, the true qdot, no limit, no lag).

Static vs traced. The control period sets the time grid, so it is static: it belongs to
``asmc_jax.sim.step.SimConfig``; a scenario may name it (``control_period``) but one run uses one period
(``resolve_sim``). The delay's buffer length is static (the carry's shape, the largest ``delay_steps``
of the batch); each scenario's own d is traced, so one compiled rollout serves plants with different
delays (the ablation of ``asmc reproduce``). Everything else is a traced per-scenario array of
``InterfaceParams``.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.errors import InputError

#: Fields of the interface profile a scenario may override (JSON names), with their meaning.
FIELDS = ("control_period", "delay_steps", "encoder_counts", "noise_std", "velocity_cutoff_hz", "torque_limit",
          "actuator_time_constant")

#: Peak |tau_c| per joint of case 3 (Section 5: +10% parameters, Table 2 friction, lambda = 0.5) with the
#: paper's gains, ideal profile, float64 MJX over the 10 s run, N m. See ``REALISTIC_TORQUE_LIMIT``.
CASE3_PEAK_TAU = (1.817, 0.4568, 0.1213)
#: Servo torque limit of the realistic profile, N m: twice case 3's peak command per joint (rounded up to
#: two significant digits), so the paper's worst case uses at most half the drive's range, the usual
#: sizing margin; a tuning that asks for more torque than that hits the limit.
REALISTIC_TORQUE_LIMIT = (3.7, 0.92, 0.25)

#: 2^17 counts per revolution (17-bit absolute encoders, common on SCARA servo motors; on the joint side,
#: no gear ratio is modelled): Delta = 4.79e-5 rad.
REALISTIC_COUNTS = 2**17

#: White measurement noise of the ablation's "noise" run and a common opt-in: one count (std), rad.
ONE_COUNT_NOISE = 2 * math.pi / REALISTIC_COUNTS

#: The longest current-loop lag a profile may name, s: a drive's current loop settles in milliseconds (the
#: realistic profile's 0.5 ms); a lag of a second is already a thousand control periods, a slow actuator
#: model rather than a current loop.
MAX_ACTUATOR_TIME_CONSTANT = 1.0

PROFILES = {
    # The paper's assumptions: every stage is the identity.
    "ideal": dict(control_period=None, delay_steps=0, encoder_counts=None, noise_std=0.0, velocity_cutoff_hz=None,
                  torque_limit=None, actuator_time_constant=None),
    # A typical industrial cell: the simulation's control period (1 ms by default), one sample of computation
    # delay, 17-bit encoders (noise optional: 0 here; ``ONE_COUNT_NOISE`` is the
    # ablation's), velocity by differencing and a 100 Hz low-pass (a decade and a half above the closed
    # loop's b = 15 rad/s = 2.4 Hz, a fifth of the 500 Hz Nyquist rate), servo torque limits
    # (``REALISTIC_TORQUE_LIMIT``) and a 0.5 ms current loop.
    "realistic": dict(control_period=None, delay_steps=1, encoder_counts=REALISTIC_COUNTS, noise_std=0.0,
                      velocity_cutoff_hz=100.0, torque_limit=REALISTIC_TORQUE_LIMIT, actuator_time_constant=0.5e-3),
}


def _positive(value, where, field, integer=False, minimum=None):
    bad = isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating))
    if not bad and not integer:
        bad = not math.isfinite(value)
    if integer and not bad:
        bad = isinstance(value, (float, np.floating)) and not float(value).is_integer()
    if bad:
        kind = "an integer" if integer else "a finite number"
        raise InputError(f"{where}: field {field!r} must be {kind}, got {value!r}")
    if minimum is None and value <= 0:
        raise InputError(f"{where}: field {field!r} must be > 0 (or null: off), got {value!r}")
    if minimum is not None and value < minimum:
        raise InputError(f"{where}: field {field!r} must be >= {minimum}, got {value!r}")
    return int(value) if integer else float(value)


def check_field(name: str, value, where: str):
    """A validated override value (``None`` where the field may be switched off); raises naming the field."""
    if name == "delay_steps":
        if value is None:
            raise InputError(f"{where}: field 'delay_steps' must be an integer >= 0 (0: no delay), got null")
        return _positive(value, where, name, integer=True, minimum=0)
    if name == "noise_std":
        if value is None:
            raise InputError(f"{where}: field 'noise_std' must be a number >= 0 rad (0: no noise), got null")
        return _positive(value, where, name, minimum=0.0)
    if value is None:
        return None
    if name == "encoder_counts":
        return _positive(value, where, name, integer=True, minimum=2)
    if name == "torque_limit":
        vec = [value] * 3 if isinstance(value, (int, float)) and not isinstance(value, bool) else value
        if not isinstance(vec, (list, tuple, np.ndarray)) or len(vec) != 3:
            raise InputError(f"{where}: field 'torque_limit' must be a number or a list of 3 numbers (N m), got {value!r}")
        return tuple(_positive(x, where, name) for x in vec)
    if name == "actuator_time_constant":
        value = _positive(value, where, name)
        if value > MAX_ACTUATOR_TIME_CONSTANT:
            raise InputError(f"{where}: field 'actuator_time_constant' must be > 0 and at most "
                             f"{MAX_ACTUATOR_TIME_CONSTANT:g} s (a current loop's lag; null: none), got {value!r}")
        return value
    if name in ("control_period", "velocity_cutoff_hz"):
        return _positive(value, where, name)
    raise InputError(f"{where}: unknown interface field {name!r}; allowed: {list(FIELDS)}")


def check_profile(profile, where: str) -> str:
    if profile not in PROFILES:
        raise InputError(f"{where}: field 'profile' must be one of {sorted(PROFILES)}, got {profile!r}")
    return profile


def name_seed(name: str) -> int:
    """Default seed of a scenario: CRC-32 of its name (deterministic, and distinct names draw independent noise)."""
    return zlib.crc32(name.encode())


def resolve(profile: str, overrides: dict) -> dict:
    """The profile's values with the overrides applied (``None`` overrides are explicit: the stage off)."""
    out = dict(PROFILES[profile])
    out.update(overrides)
    return out


def encoder_step(values: dict) -> float:
    """The encoder's count of resolved profile ``values``, rad (2 pi / encoder_counts; 0: exact positions)."""
    return 0.0 if values["encoder_counts"] is None else 2 * math.pi / values["encoder_counts"]


def is_ideal(values: dict) -> bool:
    """Every stage the identity (the control period does not count: it is the simulation's grid)."""
    return (values["delay_steps"] == 0 and values["encoder_counts"] is None and values["noise_std"] == 0.0
            and values["velocity_cutoff_hz"] is None and values["torque_limit"] is None
            and values["actuator_time_constant"] is None)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InterfaceParams:
    """Traced per-scenario interface parameters (add a leading batch axis for a batch). 0 / inf: stage off.

    Attributes:
      encoder_step: () Delta = 2 pi / N, rad; 0: exact positions.
      noise_std: () white measurement noise, rad.
      cutoff_hz: () velocity low-pass cutoff f_c, Hz; 0: the controller sees the true qdot.
      torque_limit: (3,) servo limit |tau_cmd| <= tau_max per joint, N m; inf: none.
      time_constant: () current-loop lag T_a, s; 0: none.
      delay_steps: () int32, computation delay d in control samples.
      key: (2,) uint32, raw PRNG key data of ``jax.random.key(seed)`` (threefry).
    """

    encoder_step: jax.Array
    noise_std: jax.Array
    cutoff_hz: jax.Array
    torque_limit: jax.Array
    time_constant: jax.Array
    delay_steps: jax.Array
    key: jax.Array


def params_batch(values: list[dict] | dict, seeds, dtype=np.float32) -> InterfaceParams:
    """NumPy ``InterfaceParams`` of resolved profiles (leading axis: scenario): one dict per seed, or one
    dict (alone or in a list of one) that every scenario shares (a sampled batch: broadcast, nothing per
    scenario but its key)."""
    seeds = np.asarray(seeds, np.int64)
    n = len(seeds)
    rows = [values] if isinstance(values, dict) else values
    f = lambda xs: np.broadcast_to(np.asarray(xs, np.float64).astype(dtype), (n,) + np.shape(xs)[1:]).copy()
    off0 = lambda x: 0.0 if x is None else x
    with jax.enable_x64(False):  # the key of jax.random.key(seed) for each seed, drawn in one call
        keys = np.asarray(jax.random.key_data(jax.vmap(jax.random.key)(seeds.astype(np.uint32))), np.uint32)
    return InterfaceParams(
        encoder_step=f([encoder_step(v) for v in rows]),
        noise_std=f([v["noise_std"] for v in rows]),
        cutoff_hz=f([off0(v["velocity_cutoff_hz"]) for v in rows]),
        torque_limit=f([(math.inf,) * 3 if v["torque_limit"] is None else v["torque_limit"] for v in rows]),
        time_constant=f([off0(v["actuator_time_constant"]) for v in rows]),
        delay_steps=np.broadcast_to(np.asarray([v["delay_steps"] for v in rows], np.int32), (n,)).copy(),
        key=keys,
    )


def resolve_sim(sim, scenarios):
    """``sim`` with the control period the scenarios name (all alike), or ``sim`` when none names one; a
    scenario whose delay is as long as the run is an error."""
    for sc in scenarios:  # a scenario's own period, checked (``sim.check_steps``) before a time grid is built from it
        period = sc.interface_values()["control_period"]
        if period is not None:
            sim.check_steps(sim.horizon, period, f"scenario {sc.name!r}", sim.physics_substeps)
    periods = {s.interface_values()["control_period"] for s in scenarios} - {None}
    if len(periods) > 1:
        raise InputError(f"scenarios: field 'control_period' differs between scenarios ({sorted(periods)} s); "
                         "one run has one control period (it sets the time grid)")
    if periods:
        period = periods.pop()
        if not math.isclose(period, sim.control_period, rel_tol=1e-12):
            sim = dataclasses.replace(sim, control_period=period)
    for sc in scenarios:  # a delay as long as the run: no command would ever reach the plant
        delay = sc.interface_values()["delay_steps"]
        if delay >= sim.n_steps:
            raise InputError(f"scenario {sc.name!r}: field 'delay_steps' must be shorter than the run "
                             f"({sim.n_steps} control periods of {sim.control_period:g} s), got {delay}")
    return sim


def buffer_length(iface: InterfaceParams | None) -> int:
    """Static delay-buffer length for a batch: its largest ``delay_steps`` (host side)."""
    if iface is None:
        return 0
    return int(np.max(np.asarray(iface.delay_steps), initial=0))


# ----------------------------------------------------------------------------------------------------
# Pure stages. ``xp`` picks the array module where the C MuJoCo driver runs a stage in NumPy.


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InterfaceState:
    """Carried between control samples.

    Attributes:
      k: () int32 sample counter (the noise of sample k is drawn from fold_in(key, k)).
      q_prev: (3,) previous measured position, rad.
      qd_hat: (3,) low-passed velocity estimate, rad/s.
      buffer: (L, 3) the last L controller torques, newest first, N m (L: the batch's largest delay).
      tau_m: (3,) current-loop (lag) output torque at the start of the next substep, N m.
    """

    k: jax.Array
    q_prev: jax.Array
    qd_hat: jax.Array
    buffer: jax.Array
    tau_m: jax.Array


def init_state(length: int, dtype=jnp.float32) -> InterfaceState:
    z = jnp.zeros(3, dtype)
    return InterfaceState(k=jnp.zeros((), jnp.int32), q_prev=z, qd_hat=z, buffer=jnp.zeros((length, 3), dtype), tau_m=z)


@jax.custom_jvp
def quantize(q, step):
    """round(q / step) * step (rad), with a straight-through derivative: d/dq = 1 (and 0 in ``step``).

    The exact derivative of a quantiser is 0 almost everywhere, which would cut every gradient through the
    feedback path (the loss would see the measurements as exogenous, the loop as open). The forward value
    is exact (readings lie on the grid); only the tangent is the identity, the standard surrogate.
    """
    return jnp.round(q / step) * step


@quantize.defjvp
def _quantize_jvp(primals, tangents):
    q, step = primals
    dq, _ = tangents
    return quantize(q, step), dq


def measure(p: InterfaceParams, k, q_true):
    """Encoder reading of ``q_true`` (rad): quantised to the grid Delta, plus white noise of sample ``k``.

    Gradients pass the quantiser straight through (``quantize``)."""
    on = p.encoder_step > 0
    step = jnp.where(on, p.encoder_step, 1.0)  # double where: no 0/0 in the untaken branch
    q = jnp.where(on, quantize(q_true, step), q_true)
    noise = jax.random.normal(jax.random.fold_in(jax.random.wrap_key_data(p.key), k), q.shape, q.dtype)
    return jnp.where(p.noise_std > 0, q + p.noise_std * noise, q)


def lowpass_alpha(cutoff_hz, period):
    """alpha = 1 - exp(-2 pi f_c T_c): the first-order low-pass of cutoff f_c (Hz) sampled at T_c (s)."""
    return 1.0 - jnp.exp(-2.0 * jnp.pi * cutoff_hz * period)


def estimate_velocity(p: InterfaceParams, state: InterfaceState, q_meas, qd_true, period):
    """(velocity the controller sees, new q_prev, new qd_hat): the filtered backward difference, or the true
    qdot where the estimator is off (cutoff 0)."""
    diff = jnp.where(state.k > 0, (q_meas - state.q_prev) / period, jnp.zeros_like(q_meas))
    qd_hat = state.qd_hat + lowpass_alpha(p.cutoff_hz, period) * (diff - state.qd_hat)
    seen = jnp.where(p.cutoff_hz > 0, qd_hat, qd_true)
    return seen, q_meas, qd_hat


def delay(p: InterfaceParams, buffer, tau_c):
    """(torque d samples old, new buffer): ``buffer`` holds the last L torques, newest first."""
    history = jnp.concatenate([tau_c[None], buffer], axis=0)  # history[j] = tau_c(t_k-j)
    out = jnp.take(history, jnp.clip(p.delay_steps, 0, buffer.shape[0]), axis=0)
    return out, history[:-1]


def limit(p: InterfaceParams, tau, xp=jnp):
    """The servo torque limit: clip to [-tau_max, tau_max] per joint, N m."""
    return xp.clip(tau, -p.torque_limit, p.torque_limit)


def at_limit(p: InterfaceParams, tau_cmd, xp=jnp):
    """() bool: the limited command ``tau_cmd`` sits at the torque limit on any joint (the limit clipped it,
    or the delayed torque landed exactly on it); False with no limit (inf). The metric ``sat_frac``."""
    return xp.any(xp.abs(tau_cmd) >= p.torque_limit, axis=-1)


def lag_coefficients(time_constant, dt, xp=jnp):
    """(beta, gamma) of the exact first-order lag over a substep dt under a held input:
    end = cmd + (start - cmd) beta, mean over the substep = cmd + (start - cmd) gamma, with beta = exp(-dt/T),
    gamma = (T/dt)(1 - beta); both 0 where T = 0 (no lag; double where keeps gradients finite). Both engines
    take them from here. 1 - beta is -expm1(-dt/T): for T >> dt, 1 - exp(-dt/T) in float32 cancels to the
    last bits (gamma 1.19 at T = 1e4 s, 0 from 1e5 s) where expm1 keeps full precision."""
    on = time_constant > 0
    t = xp.where(on, time_constant, 1.0)
    x = -dt / t
    return xp.where(on, xp.exp(x), 0.0), xp.where(on, -xp.expm1(x) / -x, 0.0)


def lag_substep(tau_m, tau_cmd, beta, gamma):
    """(mean torque over the substep, torque at its end), N m."""
    gap = tau_m - tau_cmd
    return tau_cmd + gamma * gap, tau_cmd + beta * gap


def controller_inputs(p: InterfaceParams, state: InterfaceState, q_true, qd_true, period):
    """Stage 1 of a sample: (q_meas, qd seen by the controller, state with the estimator advanced)."""
    q_meas = measure(p, state.k, q_true)
    qd_seen, q_prev, qd_hat = estimate_velocity(p, state, q_meas, qd_true, period)
    return q_meas, qd_seen, dataclasses.replace(state, q_prev=q_prev, qd_hat=qd_hat)


def command(p: InterfaceParams, state: InterfaceState, tau_c):
    """Stage 2 of a sample: (tau_cmd for this period: delayed and limited, state with buffer and k advanced)."""
    delayed, buffer = delay(p, state.buffer, tau_c)
    return limit(p, delayed), dataclasses.replace(state, buffer=buffer, k=state.k + 1)
