"""Run metrics (paper eqs. 26, 27 and Section 5), reduced on the fly inside the compiled rollout.

Per control sample t_k:
  e_p = |p_d - p| (eq. 26; the plane, p_z is constant), m
  e_n = wrap(q123_d - q123) to (-pi, pi] (eq. 27), rad
  e_v = |v_d - v|, m/s, and e_a = |a_d - a|, m/s^2 (a: the plant's mean acceleration over the period)

Reported (``METRIC_UNITS``):
  ep_max, ep_max_after_1s   max e_p over the whole run and over t >= ``SimConfig.settle_time`` (1 s)
                            (a window the run does not reach reports 0)
  en_max, en_max_phase2     max |e_n| over the run and over ``SimConfig.phase2_window`` (4-10 s: line AB)
  ev_rms, ea_rms            RMS over time of e_v and e_a (peaks are not used: the largest acceleration
                            error sits in the first sample, the breakaway from rest against the stiff
                            friction, and does not converge under timestep halving; the RMS does)
  iae_p                     integral of e_p dt, m s
  tau_rms                   sqrt(mean over time of |tau_c|^2), N m (|.| the norm over the three joints)
  tau_tv                    chattering: total variation of tau_c, sum_k sum_j |tau_c,j(t_k) - tau_c,j(t_k-1)|, N m
  diverged                  a state became non-finite or left the sane bounds of ``SimConfig``

The accumulator also keeps ise_p (integral of e_p^2 dt, m^2 s) and the integral of |tau_c|^2 dt for
differentiable losses; every norm is a ``safe_norm`` so gradients stay finite where an error is 0.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

METRIC_UNITS = {
    "ep_max": "m", "ep_max_after_1s": "m", "en_max": "rad", "en_max_phase2": "rad", "ev_rms": "m/s",
    "ea_rms": "m/s^2", "iae_p": "m s", "tau_rms": "N m", "tau_tv": "N m",
}
METRICS = tuple(METRIC_UNITS)

#: Round-off level of each metric: a relative change is taken against at least this magnitude, so
#: comparisons of metrics that are essentially zero are not judged on noise.
ROUNDOFF_FLOOR = {"ep_max": 1e-9, "ep_max_after_1s": 1e-9, "en_max": 1e-8, "en_max_phase2": 1e-8, "ev_rms": 1e-9,
                  "ea_rms": 1e-8, "iae_p": 1e-10, "tau_rms": 1e-9, "tau_tv": 1e-9}


def relative_change(reference: float, value: float, metric: str) -> float:
    """|value - reference| / max(|reference|, ROUNDOFF_FLOOR[metric])."""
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


def init(dtype=jnp.float32) -> Accumulator:
    z = jnp.zeros((), dtype)
    return Accumulator(z, z, z, z, z, z, z, z, z, z, jnp.zeros(3, dtype), jnp.zeros((), jnp.int32), jnp.zeros((), bool))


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
    bounded = (jnp.max(jnp.abs(s.q)) <= sim.max_joint_angle) & (jnp.max(jnp.abs(s.qd)) <= sim.max_joint_speed)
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
    )


def finalize(acc: Accumulator, sim) -> dict:
    """Metrics dict (arrays; leading batch axes kept) from the accumulator."""
    out = {k: getattr(acc, k) for k in ("ep_max", "ep_max_after_1s", "en_max", "en_max_phase2", "iae_p", "tau_tv")}
    out["ev_rms"] = jnp.sqrt(acc.ev_sq / acc.n)
    out["ea_rms"] = jnp.sqrt(acc.ea_sq / acc.n)
    out["tau_rms"] = jnp.sqrt(acc.tau_sq / (acc.n * sim.control_period))
    out["diverged"] = acc.diverged
    return {k: out[k] for k in METRICS + ("diverged",)}


def from_series(series: dict, sim) -> dict:
    """The same metrics computed in NumPy from a recorded time series (an independent check)."""
    t = np.asarray(series["t"], np.float64)
    ep = np.linalg.norm(series["p_des"] - series["p"], axis=-1)
    en = np.abs(np.angle(np.exp(1j * (np.asarray(series["phi_des"], np.float64) - series["phi"]))))
    ev = np.linalg.norm(series["v_des"] - series["v"], axis=-1)
    ea = np.linalg.norm(series["acc_des"] - series["acc"], axis=-1)
    tau = np.asarray(series["tau_c"], np.float64)
    phase2 = (t >= sim.phase2_window[0] - 1e-9) & (t <= sim.phase2_window[1] + 1e-9)
    return {
        "ep_max": ep.max(), "ep_max_after_1s": np.max(ep[t >= sim.settle_time - 1e-9], initial=0.0), "en_max": en.max(),
        "en_max_phase2": np.max(en[phase2], initial=0.0), "ev_rms": np.sqrt(np.mean(ev**2)),
        "ea_rms": np.sqrt(np.mean(ea**2)),
        "iae_p": ep.sum() * sim.control_period, "tau_rms": np.sqrt(np.mean(np.sum(tau**2, axis=-1))),
        "tau_tv": np.abs(np.diff(tau, axis=0)).sum(),
    }
