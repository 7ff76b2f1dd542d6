"""Run metrics (paper eqs. 26, 27 and Section 5), reduced on the fly inside the compiled rollout.

Per control sample t_k:
  e_p = |p_d - p| (eq. 26; the plane, p_z is constant), m
  e_n = wrap(q123_d - q123) to (-pi, pi] (eq. 27), rad
  e_v = |v_d - v|, m/s, and e_a = |a_d - a|, m/s^2 (a: the plant's mean acceleration over the period)

Reported (``METRIC_UNITS``):
  ep_max, ep_max_after_1s   max e_p over the whole run and over t >= ``SimConfig.settle_time`` (1 s)
  en_max, en_max_phase2     max |e_n| over the run and over ``SimConfig.phase2_window`` (4-10 s: line AB)
                            A windowed metric whose window the run does not reach (ep_max_after_1s of a run
                            shorter than 1 s, en_max_phase2 of one shorter than 4 s) is missing: NaN in the
                            arrays, null in JSON, no percentiles in summaries; never 0, which would read as
                            perfect tracking (``window_reached``)
  ev_rms, ea_rms            RMS over time of e_v and e_a (peaks are not used: the largest acceleration
                            error sits in the first sample, the breakaway from rest against the stiff
                            friction, and does not converge under timestep halving; the RMS does)
  iae_p                     integral of e_p dt, m s
  tau_rms                   sqrt(mean over time of |tau_c|^2), N m (|.| the norm over the three joints)
  tau_tv                    chattering: total variation of tau_c, sum_k sum_j |tau_c,j(t_k) - tau_c,j(t_k-1)|, N m
  diverged                  a state became non-finite or left the sane bounds of ``SimConfig``, or a command
                            exceeded ``MAX_CONTROL``

The tail metrics (``TAIL_METRICS``, ``FLAGS``): what a median hides, one number or flag per run.
  sat_frac                  share of control samples in which the command sits at the interface's torque
                            limit on any joint (|tau_cmd,j| >= tau_max,j: clipped); 0 for ideal plants
  z_max                     max over time and joints of the adaptive gain z_hat at the samples, rad/s^2
                            (0 for SMC and CTC)
  ep_end_hold               e_p at the end of the hold at A: the last sample before ``phase2_window[0]``
                            (4 s), m; NaN (missing, not 0) when the horizon ends before the hold does
  ep_end                    e_p at the last sample, m
  recovered                 ep_end_hold <= ``RECOVERY_TOL`` and ep_end <= ``RECOVERY_TOL`` (the end alone
                            where ep_end_hold is missing)
  lost                      ep_max_after_1s > ``LOST_TOL`` and not diverged: the run stayed finite but
                            left the path by more than 10 mm (False where ep_max_after_1s is missing)

The accumulator also keeps ise_p (integral of e_p^2 dt, m^2 s) and the integral of |tau_c|^2 dt for
differentiable losses; every norm is a ``safe_norm`` so gradients stay finite where an error is 0.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

METRIC_UNITS = {
    "ep_max": "m", "ep_max_after_1s": "m", "en_max": "rad", "en_max_phase2": "rad", "ev_rms": "m/s",
    "ea_rms": "m/s^2", "iae_p": "m s", "tau_rms": "N m", "tau_tv": "N m",
}
#: The tail metrics (module docstring): reduced on the fly with the others, kept out of ``METRICS`` so the
#: paper-style tables and the timestep-convergence check stay as they were.
TAIL_METRIC_UNITS = {"sat_frac": "1", "z_max": "rad/s^2", "ep_end_hold": "m", "ep_end": "m"}
METRIC_UNITS.update(TAIL_METRIC_UNITS)
METRICS = ("ep_max", "ep_max_after_1s", "en_max", "en_max_phase2", "ev_rms", "ea_rms", "iae_p", "tau_rms", "tau_tv")
TAIL_METRICS = tuple(TAIL_METRIC_UNITS)
#: Every float metric a run reports, in results files (``METRICS`` then ``TAIL_METRICS``).
ALL_METRICS = METRICS + TAIL_METRICS
#: Boolean per-run flags.
FLAGS = ("diverged", "recovered", "lost")
#: Version of what a run's results mean (the metrics, the flags, their columns): part of a sweep's fingerprint,
#: so a resumed sweep never mixes chunks computed under other definitions. Raise it whenever a metric changes.
#: 2: windowed metrics whose window the run does not reach are NaN (missing), no longer 0.
RESULTS_VERSION = 2
#: |tau_c| (N m) above which a run counts as diverged in both engines: C MuJoCo zeroes a control above
#: 1e10 (its BADCTRL warning) and would otherwise report a finite run with a meaningless torque.
MAX_CONTROL = 1e10

#: A run has recovered when e_p is at most this at the end of the hold at A and at the end of the run, m
#: (1 mm: a hundred times the tracking error of the paper's worst case at those instants, well below what a
#: pick-and-place cell tolerates).
RECOVERY_TOL = 1e-3
#: A run is lost when e_p exceeds this after the first second (ep_max_after_1s) without diverging, m (10 mm).
LOST_TOL = 1e-2

#: Round-off level of each metric: a relative change is taken against at least this magnitude, so
#: comparisons of metrics that are essentially zero are not judged on noise.
ROUNDOFF_FLOOR = {"ep_max": 1e-9, "ep_max_after_1s": 1e-9, "en_max": 1e-8, "en_max_phase2": 1e-8, "ev_rms": 1e-9,
                  "ea_rms": 1e-8, "iae_p": 1e-10, "tau_rms": 1e-9, "tau_tv": 1e-9,
                  "sat_frac": 1e-3, "z_max": 1e-6, "ep_end_hold": 1e-7, "ep_end": 1e-7}


def relative_change(reference: float, value: float, metric: str) -> float:
    """|value - reference| / max(|reference|, ROUNDOFF_FLOOR[metric]); 0 where both are NaN (both missing,
    e.g. ep_end_hold of a short run), inf where only one is."""
    if math.isnan(reference) or math.isnan(value):
        return 0.0 if math.isnan(reference) and math.isnan(value) else math.inf
    return abs(value - reference) / max(abs(reference), ROUNDOFF_FLOOR[metric])

def wrap_angle(x):
    """Wrap to (-pi, pi]; exact (no round-off) for |x| < pi, which matters in float32 for tiny errors."""
    w = x - 2 * jnp.pi * jnp.round(x / (2 * jnp.pi))
    return jnp.where(w <= -jnp.pi, w + 2 * jnp.pi, w)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Sample:
    t: jax.Array
    q: jax.Array
    qd: jax.Array
    tau_c: jax.Array
    p: jax.Array
    v: jax.Array
    a: jax.Array
    phi: jax.Array
    z_hat: jax.Array | None = None  # (3,) adaptive gains at the sample; None: 0
    saturated: jax.Array | None = None  # () bool, the command at the torque limit; None: False


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Accumulator:
    ep_max: jax.Array
    ep_max_after_1s: jax.Array
    en_max: jax.Array
    en_max_phase2: jax.Array
    ev_sq: jax.Array
    ea_sq: jax.Array
    iae_p: jax.Array
    ise_p: jax.Array
    tau_sq: jax.Array
    tau_tv: jax.Array
    tau_prev: jax.Array
    n: jax.Array
    diverged: jax.Array
    n_sat: jax.Array
    z_max: jax.Array
    ep_end_hold: jax.Array  # (2,) p_d - p at the last sample before phase2_window[0], m
    ep_end: jax.Array  # (2,) p_d - p at the latest sample, m


def init(dtype=jnp.float32) -> Accumulator:
    z = jnp.zeros((), dtype)
    n0 = jnp.zeros((), jnp.int32)
    z2 = jnp.zeros(2, dtype)
    return Accumulator(z, z, z, z, z, z, z, z, z, z, jnp.zeros(3, dtype), n0, jnp.zeros((), bool), n0, z, z2, z2)


def safe_norm(x):
    """Euclidean norm with a finite gradient at 0 (the "double where"): errors start exactly at zero."""
    sq = jnp.sum(x**2)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _max(a, b):
    # NaN-propagating max so a diverged run cannot report a small error.
    return jnp.where(jnp.isnan(b), b, jnp.maximum(a, b))


def update(acc: Accumulator, s: Sample, ref, sim) -> Accumulator:
    """Fold one control sample into the running metrics."""
    dt = sim.control_period
    ep = safe_norm(ref.p - s.p)
    en = jnp.abs(wrap_angle(ref.phi - s.phi))
    ev = safe_norm(ref.v - s.v)
    ea = safe_norm(ref.acc - s.a)
    zero = jnp.zeros_like(ep)
    in_phase2 = (s.t >= sim.phase2_window[0] - 1e-9) & (s.t <= sim.phase2_window[1] + 1e-9)
    finite = jnp.all(jnp.isfinite(s.q)) & jnp.all(jnp.isfinite(s.qd)) & jnp.all(jnp.isfinite(s.tau_c))
    bounded = ((jnp.max(jnp.abs(s.q)) <= sim.max_joint_angle) & (jnp.max(jnp.abs(s.qd)) <= sim.max_joint_speed)
               & (jnp.max(jnp.abs(s.tau_c)) <= MAX_CONTROL))
    tv = jnp.where(acc.n > 0, jnp.sum(jnp.abs(s.tau_c - acc.tau_prev)), zero)
    return Accumulator(
        ep_max=_max(acc.ep_max, ep),
        ep_max_after_1s=_max(acc.ep_max_after_1s, jnp.where(s.t >= sim.settle_time - 1e-9, ep, zero)),
        en_max=_max(acc.en_max, en),
        en_max_phase2=_max(acc.en_max_phase2, jnp.where(in_phase2, en, zero)),
        ev_sq=acc.ev_sq + ev**2,
        ea_sq=acc.ea_sq + ea**2,
        iae_p=acc.iae_p + ep * dt,
        ise_p=acc.ise_p + jnp.sum((ref.p - s.p) ** 2) * dt,
        tau_sq=acc.tau_sq + jnp.sum(s.tau_c**2) * dt,
        tau_tv=acc.tau_tv + tv,
        tau_prev=s.tau_c,
        n=acc.n + 1,
        diverged=acc.diverged | ~(finite & bounded),
        n_sat=acc.n_sat + (0 if s.saturated is None else s.saturated.astype(jnp.int32)),
        z_max=acc.z_max if s.z_hat is None else _max(acc.z_max, jnp.max(s.z_hat)),
        ep_end_hold=jnp.where(s.t < sim.phase2_window[0] - 1e-9, ref.p - s.p, acc.ep_end_hold),
        ep_end=ref.p - s.p,
    )


def window_reached(sim, start: float) -> bool:
    """Static: the run has a control sample at or after ``start`` s (the last one is at horizon - period)."""
    return (sim.n_steps - 1) * sim.control_period >= start - 1e-9


#: The windowed metrics and the start of their window (a ``SimConfig`` attribute).
WINDOWED = {"ep_max_after_1s": lambda sim: sim.settle_time, "en_max_phase2": lambda sim: sim.phase2_window[0]}


def reaches_hold_end(sim) -> bool:
    """Static: the horizon covers the hold at A (its last sample is before ``phase2_window[0]``). A run that
    does not has no recovery verdict where results are reported (its ``recovered`` flag, computed at its end
    only, steers the tuning loss on short horizons, not a user's reading)."""
    return sim.horizon >= sim.phase2_window[0] - 1e-9


def flags(m: dict, sim, xp=jnp) -> dict:
    """``recovered`` and ``lost`` from ep_end_hold, ep_end, ep_max_after_1s and diverged (NaN compares
    False: a NaN error is neither recovered nor lost)."""
    end_ok = m["ep_end"] <= RECOVERY_TOL
    recovered = (m["ep_end_hold"] <= RECOVERY_TOL) & end_ok if reaches_hold_end(sim) else end_ok
    lost = (m["ep_max_after_1s"] > LOST_TOL) & ~xp.asarray(m["diverged"], bool)
    return {"recovered": recovered, "lost": lost}


def finalize(acc: Accumulator, sim) -> dict:
    """Metrics dict (arrays; leading batch axes kept) from the accumulator."""
    out = {k: getattr(acc, k) for k in ("ep_max", "ep_max_after_1s", "en_max", "en_max_phase2", "iae_p", "tau_tv")}
    for k, start in WINDOWED.items():  # a window the run does not reach: missing, not 0
        if not window_reached(sim, start(sim)):
            out[k] = jnp.full_like(out[k], jnp.nan)
    out["ev_rms"] = jnp.sqrt(acc.ev_sq / acc.n)
    out["ea_rms"] = jnp.sqrt(acc.ea_sq / acc.n)
    out["tau_rms"] = jnp.sqrt(acc.tau_sq / (acc.n * sim.control_period))
    out["diverged"] = acc.diverged
    out["sat_frac"] = acc.n_sat / acc.n
    out["z_max"] = acc.z_max
    # The error vectors are kept and their norms taken here: keeping e_p itself in the carry changes how
    # XLA fuses the other reductions of e_p (iae_p moved by one ulp).
    hold = jnp.linalg.norm(acc.ep_end_hold, axis=-1)
    out["ep_end_hold"] = hold if reaches_hold_end(sim) else jnp.full_like(hold, jnp.nan)
    out["ep_end"] = jnp.linalg.norm(acc.ep_end, axis=-1)
    out.update(flags(out, sim))
    return {k: out[k] for k in ALL_METRICS + FLAGS}


def from_series(series: dict, sim, torque_limit=None) -> dict:
    """The same metrics computed in NumPy from a recorded time series (an independent check).

    ``torque_limit``: (3,) the interface's limit, N m (None or inf: none), against which ``tau_cmd`` of the
    series gives sat_frac; the series' ``z_hat`` (absent: 0) gives z_max. ``diverged`` and the flags that
    need it (``flags``) are the caller's.
    """
    t = np.asarray(series["t"], np.float64)
    ep = np.linalg.norm(series["p_des"] - series["p"], axis=-1)
    en = np.abs(np.angle(np.exp(1j * (np.asarray(series["phi_des"], np.float64) - series["phi"]))))
    ev = np.linalg.norm(series["v_des"] - series["v"], axis=-1)
    ea = np.linalg.norm(series["acc_des"] - series["acc"], axis=-1)
    tau = np.asarray(series["tau_c"], np.float64)
    phase2 = (t >= sim.phase2_window[0] - 1e-9) & (t <= sim.phase2_window[1] + 1e-9)
    after = t >= sim.settle_time - 1e-9
    return {
        "ep_max": ep.max(), "ep_max_after_1s": ep[after].max() if after.any() else np.nan, "en_max": en.max(),
        "en_max_phase2": en[phase2].max() if phase2.any() else np.nan, "ev_rms": np.sqrt(np.mean(ev**2)),
        "ea_rms": np.sqrt(np.mean(ea**2)),
        "iae_p": ep.sum() * sim.control_period, "tau_rms": np.sqrt(np.mean(np.sum(tau**2, axis=-1))),
        "tau_tv": np.abs(np.diff(tau, axis=0)).sum(),
        "sat_frac": _sat_frac(series, torque_limit),
        "z_max": _nanmax(np.asarray(series["z_hat"], np.float64)) if "z_hat" in series else 0.0,
        "ep_end_hold": ep[t < sim.phase2_window[0] - 1e-9][-1] if t[-1] + sim.control_period
                       >= sim.phase2_window[0] - 1e-9 else np.nan,
        "ep_end": ep[-1],
    }


def _nanmax(x):
    """Max, NaN where any element is NaN (as the on-the-fly ``_max``)."""
    return np.nan if np.isnan(x).any() else float(np.max(x, initial=0.0))


def _sat_frac(series: dict, torque_limit) -> float:
    if torque_limit is None:
        return 0.0
    limit = np.asarray(torque_limit, np.float64)
    return float(np.mean(np.any(np.abs(np.asarray(series["tau_cmd"], np.float64)) >= limit, axis=-1)))
