"""Table 2 friction against values computed by hand from the Simscape Rotational Friction formula."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.model import friction as fr


def hand(joint, w):
    brk, wbrk, c, kv = [(30e-3, 0.01, 29e-3, 0.001), (23e-3, 0.01, 20e-3, 0.001), (10e-3, 0.01, 9e-3, 0.001)][joint]
    wst, wcoul = math.sqrt(2) * wbrk, wbrk / 10
    return (math.sqrt(2 * math.e) * (brk - c) * math.exp(-((w / wst) ** 2)) * w / wst
            + c * math.tanh(w / wcoul) + kv * w)


@pytest.mark.parametrize("w", [-1.0, -0.02, -0.01, -1e-4, 0.0, 5e-4, 0.001, 0.01, 0.0141421356, 0.1, 2.0])
def test_matches_hand_computed(w):
    with jax.enable_x64(True):
        ours = np.asarray(fr.friction_torque(fr.TABLE2, jnp.full(3, w)))
    np.testing.assert_allclose(ours, [hand(j, w) for j in range(3)], rtol=1e-12, atol=1e-15)


def test_known_points():
    # At w = w_brk the Stribeck term peaks (w_St / sqrt(2) = w_brk) at exactly tau_brk - tau_C
    # (sqrt(2e) exp(-1/2) / sqrt(2) = 1), and tanh(w_brk / w_Coul) = tanh(10):
    # tau_f(w_brk) = tau_brk - tau_C (1 - tanh 10) + k_v w_brk.
    with jax.enable_x64(True):
        t = np.asarray(fr.friction_torque(fr.TABLE2, jnp.full(3, 0.01)))
        np.testing.assert_allclose(t, np.array([30e-3, 23e-3, 10e-3]) - np.array([29e-3, 20e-3, 9e-3]) * (1 - np.tanh(10.0))
                                   + 0.001 * 0.01, rtol=1e-9)
        # Odd in w, zero at rest.
        w = jnp.array([0.3, -0.002, 0.05])
        np.testing.assert_allclose(np.asarray(fr.friction_torque(fr.TABLE2, -w)),
                                   -np.asarray(fr.friction_torque(fr.TABLE2, w)), rtol=1e-14)
        np.testing.assert_array_equal(np.asarray(fr.friction_torque(fr.TABLE2, jnp.zeros(3))), 0.0)


def test_slope_matches_finite_differences():
    with jax.enable_x64(True):
        for w in [-0.5, -0.01, -3e-4, 0.0, 2e-4, 0.007, 0.02, 1.0]:
            h = 1e-8
            fd = (fr.friction_torque(fr.TABLE2, jnp.full(3, w + h)) - fr.friction_torque(fr.TABLE2, jnp.full(3, w - h))) / (2 * h)
            np.testing.assert_allclose(np.asarray(fr.friction_slope(fr.TABLE2, jnp.full(3, w))), np.asarray(fd),
                                       rtol=1e-5, atol=1e-7)


def test_numpy_and_jax_paths_agree_and_scale():
    w = np.array([0.03, -0.004, 0.2])
    with jax.enable_x64(True):
        np.testing.assert_allclose(fr.friction_torque(fr.TABLE2, w, xp=np), np.asarray(fr.friction_torque(fr.TABLE2, jnp.asarray(w))),
                                   rtol=1e-14)
    np.testing.assert_allclose(fr.friction_torque(fr.TABLE2.scaled(2.0), w, xp=np), 2 * fr.friction_torque(fr.TABLE2, w, xp=np))
    np.testing.assert_array_equal(fr.friction_torque(fr.TABLE2.scaled(0.0), w, xp=np), 0.0)
