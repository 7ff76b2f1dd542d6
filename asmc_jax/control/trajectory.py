"""Desired trajectory of Section 5: O -> A along x0 while q123 turns to pi/4, hold, then A -> B.

Every timing and shape choice the paper leaves open lives in ``TrajectoryConfig``:

* Each phase is rest-to-rest with a trapezoidal (jerk-limited) acceleration profile: acceleration ramps
  up at constant jerk, holds, ramps down (each ramp ``jerk_fraction`` of the acceleration time), the path
  cruises at constant speed, then decelerates symmetrically. Position, velocity and acceleration are
  continuous; the jerk is piecewise constant.
* Phase 1 on 0-3 s (accelerate 0-1 s, cruise 1-2 s, decelerate 2-3 s), hold at A on 3-4 s, phase 2 on
  4-10 s (thirds: 2 s each), hold at B afterwards. The orientation q123 follows phase 1's profile.
* Inverse kinematics uses the elbow branch ``elbow`` (+1: q2 >= 0).

Joint references q_d, qdot_d, qddot_d come from the inverse kinematics differentiated exactly by JAX
autodiff (forward mode in time), in float64.

The singular start. O = (0.4, 0) is full extension (q2 = 0). Near t = 0 the path moves by
d(t) ~ t^3, so q2 ~ sqrt(d) ~ t^1.5, qdot_d ~ t^0.5 (finite, -> 0) and qddot_d ~ t^-0.5, unbounded as
t -> 0+. On the first ``singular_window`` seconds (default: one control period) the reference keeps the
exact q_d, and replaces qdot_d and qddot_d by the mean-value ramp: qddot_d = qdot_d(T_w) / T_w and
qdot_d = (t / T_w) qdot_d(T_w), which reaches the exact velocity at T_w and is consistent with it. The
derivatives are always evaluated at t >= T_w (the "double where" pattern), so neither values nor
gradients ever see the infinite slope at t = 0. In float32 the inverse kinematics near O loses the
displacement entirely (0.4 - d(t) rounds to 0.4 for the first ~12 ms), which is why the table is built in
float64 and cast afterwards.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.errors import InputError
from asmc_jax.model.robot import NOMINAL


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig:
    """Section 5 trajectory. Positions in the base frame (m), angles rad, times s."""

    point_o: tuple[float, float] = (0.4, 0.0)
    point_a: tuple[float, float] = (0.36, 0.0)
    point_b: tuple[float, float] = (0.0, 0.36)
    phi_o: float = 0.0
    phi_a: float = math.pi / 4
    phase1_start: float = 0.0
    phase1_accel: float = 1.0
    phase1_cruise: float = 1.0
    phase2_start: float = 4.0
    phase2_accel: float = 2.0
    phase2_cruise: float = 2.0
    jerk_fraction: float = 1.0 / 3.0
    elbow: int = 1
    singular_window: float = 1e-3

    def __post_init__(self):
        for name in ("phase1_accel", "phase2_accel", "singular_window"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"trajectory.{name}: must be a finite time > 0 s, got {value}")
        for name in ("phase1_start", "phase1_cruise", "phase2_cruise"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"trajectory.{name}: must be a finite time >= 0 s, got {value}")
        if not 0 < self.jerk_fraction <= 0.5:
            raise InputError(f"trajectory.jerk_fraction: must be in (0, 0.5], got {self.jerk_fraction}")
        if self.phase2_start < self.phase1_end:
            raise InputError(
                f"trajectory.phase2_start: must be >= the end of phase 1 ({self.phase1_end} s), got {self.phase2_start}"
            )
        if self.elbow not in (1, -1):
            raise InputError(f"trajectory.elbow: must be +1 or -1, got {self.elbow}")
        a1, a2 = float(NOMINAL.a[0]), float(NOMINAL.a[1])
        for name in ("point_o", "point_a", "point_b"):
            r = math.hypot(*getattr(self, name))
            if not abs(a1 - a2) < r <= a1 + a2 + 1e-12:
                raise InputError(f"trajectory.{name}: distance {r:.4f} m from the base is outside the workspace "
                                 f"({abs(a1 - a2):.2f}, {a1 + a2:.2f}] m")

    @property
    def phase1_end(self) -> float:
        return self.phase1_start + 2 * self.phase1_accel + self.phase1_cruise

    @property
    def phase2_end(self) -> float:
        return self.phase2_start + 2 * self.phase2_accel + self.phase2_cruise


def rest_to_rest(t, start, accel, cruise, jerk_fraction):
    """Normalised rest-to-rest profile s(t) in [0, 1], C^2 with piecewise-linear acceleration.

    The jerk is +J, 0, -J over the acceleration time ``accel`` (ramps of ``jerk_fraction * accel``),
    zero while cruising, and mirrored while decelerating. Written as a sum of cubic ramps
    J c_k max(t - t_k, 0)^3 / 6, so autodiff gives velocity and acceleration exactly.
    """
    tj = jerk_fraction * accel
    td = accel + cruise
    knots = (0.0, tj, accel - tj, accel, td, td + tj, td + accel - tj, td + accel)
    signs = (1.0, -1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0)
    # Displacement per unit jerk: v_max * (accel + cruise) with v_max = tj * (accel - tj).
    scale = 1.0 / (tj * (accel - tj) * (accel + cruise))
    tau = jnp.clip(t - start, 0.0, td + accel)
    total = sum(c * jnp.maximum(tau - k, 0.0) ** 3 for c, k in zip(signs, knots))
    return scale * total / 6.0


def task_reference(cfg: TrajectoryConfig, t):
    """Desired end-effector point (x, y) (m) and angle q123 (rad) at time ``t`` (s), scalar t."""
    s1 = rest_to_rest(t, cfg.phase1_start, cfg.phase1_accel, cfg.phase1_cruise, cfg.jerk_fraction)
    s2 = rest_to_rest(t, cfg.phase2_start, cfg.phase2_accel, cfg.phase2_cruise, cfg.jerk_fraction)
    o, a, b = (jnp.asarray(p, dtype=jnp.result_type(t)) for p in (cfg.point_o, cfg.point_a, cfg.point_b))
    p = o + (a - o) * s1 + (b - a) * s2
    phi = cfg.phi_o + (cfg.phi_a - cfg.phi_o) * s1
    return p, phi


def inverse_kinematics(a, p, phi, elbow: int = 1):
    """Joint angles (rad) putting the eq. (25) point at ``p`` (m) with q123 = ``phi``.

    q2 by the half-angle form 2 atan2(sqrt((a1+a2)^2 - r^2), sqrt(r^2 - (a1-a2)^2)), accurate near full
    extension; its derivative is infinite exactly at r = a1 + a2.
    """
    a1, a2 = a[0], a[1]
    r2 = p[0] ** 2 + p[1] ** 2
    r = jnp.sqrt(r2)
    outer = jnp.maximum((a1 + a2 - r) * (a1 + a2 + r), 0.0)
    inner = r2 - (a1 - a2) ** 2
    q2 = elbow * 2.0 * jnp.arctan2(jnp.sqrt(outer), jnp.sqrt(inner))
    q1 = jnp.arctan2(p[1], p[0]) - jnp.arctan2(a2 * jnp.sin(q2), a1 + a2 * jnp.cos(q2))
    return jnp.stack([q1, q2, phi - q1 - q2])


def _joint_position(cfg: TrajectoryConfig, a, t):
    p, phi = task_reference(cfg, t)
    return inverse_kinematics(a, p, phi, cfg.elbow)


def _derivatives(f, t):
    """f(t), f'(t), f''(t) by nested forward-mode autodiff."""
    one = jnp.ones_like(t)
    first = lambda tt: jax.jvp(f, (tt,), (one,))
    (value, d1), (_, d2) = jax.jvp(first, (t,), (one,))
    return value, d1, d2


def joint_reference(cfg: TrajectoryConfig, a, t):
    """(q_d, qdot_d, qddot_d) at scalar time ``t`` (s): rad, rad/s, rad/s^2, each shape (3,).

    Finite everywhere, including the singular start (see the module docstring).
    """
    f = lambda tt: _joint_position(cfg, a, tt)
    q = f(t)
    t_w = cfg.phase1_start + cfg.singular_window
    inside = t < t_w
    _, qd_w, qdd_w = _derivatives(f, jnp.where(inside, t_w, t))  # never evaluated inside the window
    ramp = jnp.clip((t - cfg.phase1_start) / cfg.singular_window, 0.0, 1.0)
    qd = jnp.where(inside, ramp * qd_w, qd_w)
    qdd = jnp.where(inside, qd_w / cfg.singular_window, qdd_w)
    return q, qd, qdd


@functools.lru_cache(maxsize=8)
def _table_fn(cfg: TrajectoryConfig):
    """Compiled (joint, task) reference on a time vector, cached per configuration (hashable, frozen)."""

    def task(t):
        p, phi = task_reference(cfg, t)
        return jnp.concatenate([p, phi[None]])

    def table(a, t):
        return jax.vmap(lambda tt: joint_reference(cfg, a, tt))(t), jax.vmap(lambda tt: _derivatives(task, tt))(t)

    return jax.jit(table)


def reference_table(cfg: TrajectoryConfig, times: np.ndarray) -> dict[str, np.ndarray]:
    """Reference on a time grid, computed in float64 (see the module docstring).

    Returns NumPy float64 arrays: ``q_des``, ``qd_des``, ``qdd_des`` (N, 3) rad, rad/s, rad/s^2;
    ``p_des``, ``v_des``, ``acc_des`` (N, 2) m, m/s, m/s^2; ``phi_des`` (N,) rad.
    """
    times = np.asarray(times, np.float64)
    with jax.enable_x64(True):
        (q, qd, qdd), (x, xd, xdd) = _table_fn(cfg)(jnp.asarray(NOMINAL.a, jnp.float64), jnp.asarray(times))
        out = dict(q_des=q, qd_des=qd, qdd_des=qdd, p_des=x[:, :2], v_des=xd[:, :2], acc_des=xdd[:, :2],
                   phi_des=x[:, 2])
        return {k: np.asarray(v, np.float64) for k, v in out.items()}

