"""Joint friction of Table 2, as Simscape's Rotational Friction block defines it.

tau_f(w) = sqrt(2e) (tau_brk - tau_C) exp(-(w / w_St)^2) w / w_St + tau_C tanh(w / w_Coul) + k_v w,
with w_St = sqrt(2) w_brk (Stribeck velocity) and w_Coul = w_brk / 10 (Coulomb velocity threshold).

tau_f opposes motion: it enters eq. (1) on the left, M qdd + C qd + G + tau_f = tau_a, so every plant
applies -tau_f as a generalized force. The controller never sees it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FrictionParams:
    """Per-joint friction parameters, each shape (3,).

    Attributes:
      tau_brk: breakaway friction torque, N m.
      w_brk: breakaway friction velocity, rad/s.
      tau_c: Coulomb friction torque, N m.
      k_v: viscous friction coefficient, N m / (rad/s).
    """

    tau_brk: jax.Array
    w_brk: jax.Array
    tau_c: jax.Array
    k_v: jax.Array

    def scaled(self, scale) -> "FrictionParams":
        """All torques (tau_brk, tau_C, k_v) times ``scale``; the velocities stay. 0 turns friction off."""
        return FrictionParams(self.tau_brk * scale, self.w_brk, self.tau_c * scale, self.k_v * scale)


def table2(dtype=np.float64) -> FrictionParams:
    """Table 2 of the paper (joints 1, 2, 3)."""
    return FrictionParams(
        tau_brk=np.asarray([30e-3, 23e-3, 10e-3], dtype),
        w_brk=np.asarray([0.01, 0.01, 0.01], dtype),
        tau_c=np.asarray([29e-3, 20e-3, 9e-3], dtype),
        k_v=np.asarray([0.001, 0.001, 0.001], dtype),
    )


TABLE2 = table2()


def friction_torque(params: FrictionParams, w: jax.Array, xp=jnp) -> jax.Array:
    """Friction torque tau_f(w) of each joint, N m, for joint velocities ``w`` (rad/s), shape (3,).

    ``xp`` is the array module: ``jax.numpy`` (MJX plant, default) or ``numpy`` (the C MuJoCo plant's
    host loop), so both plants run this one formula.
    """
    w_st = xp.sqrt(2.0) * params.w_brk
    w_coul = params.w_brk / 10.0
    x = w / w_st
    stribeck = xp.sqrt(2.0 * xp.e) * (params.tau_brk - params.tau_c) * xp.exp(-(x**2)) * x
    return stribeck + params.tau_c * xp.tanh(w / w_coul) + params.k_v * w


def friction_slope(params: FrictionParams, w: jax.Array, xp=jnp) -> jax.Array:
    """d tau_f / d w of each joint, N m s/rad (closed form), shape (3,).

    Used by the plants for a linearly implicit treatment of the stiff Coulomb term.
    """
    w_st = xp.sqrt(2.0) * params.w_brk
    w_coul = params.w_brk / 10.0
    x = w / w_st
    stribeck = xp.sqrt(2.0 * xp.e) * (params.tau_brk - params.tau_c) * xp.exp(-(x**2)) * (1.0 - 2.0 * x**2) / w_st
    coulomb = params.tau_c / w_coul * (1.0 - xp.tanh(w / w_coul) ** 2)
    return stribeck + coulomb + params.k_v
