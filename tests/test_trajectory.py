"""The Section 5 trajectory: boundary values, continuity, IK round trip, the singular start."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.control import trajectory as tr
from asmc_jax.errors import InputError
from asmc_jax.model import dynamics, robot

CFG = tr.TrajectoryConfig()


@pytest.fixture(scope="module")
def table():
    t = np.round(np.arange(0.0, 10.5, 1e-3), 9)
    return t, tr.reference_table(CFG, t)


def at(t_grid, value):
    return int(np.argmin(np.abs(t_grid - value)))


def test_boundary_values(table):
    t, ref = table
    np.testing.assert_allclose(ref["p_des"][0], [0.4, 0.0], atol=1e-15)
    np.testing.assert_allclose(ref["q_des"][0], 0.0, atol=1e-12)
    for time in (3.0, 3.5, 4.0):
        np.testing.assert_allclose(ref["p_des"][at(t, time)], [0.36, 0.0], atol=1e-12)
        assert ref["phi_des"][at(t, time)] == pytest.approx(math.pi / 4, abs=1e-12)
    for time in (10.0, 10.4):
        np.testing.assert_allclose(ref["p_des"][at(t, time)], [0.0, 0.36], atol=1e-12)
    # q123 = phi on the whole run, pi/4 through phase 2.
    np.testing.assert_allclose(ref["q_des"].sum(axis=1), ref["phi_des"], atol=1e-12)
    ph2 = (t >= 4.0) & (t <= 10.0)
    np.testing.assert_allclose(ref["phi_des"][ph2], math.pi / 4, atol=1e-12)
    # Phase 1 runs along x0; phase 2 along the line AB (x + y = 0.36).
    ph1 = t <= 3.0
    np.testing.assert_allclose(ref["p_des"][ph1, 1], 0.0, atol=1e-15)
    np.testing.assert_allclose(ref["p_des"][ph2].sum(axis=1), 0.36, atol=1e-12)
    # Rest at the ends of each phase.
    for time in (3.0, 4.0, 10.0):
        np.testing.assert_allclose(ref["v_des"][at(t, time)], 0.0, atol=1e-12)
        np.testing.assert_allclose(ref["qd_des"][at(t, time)], 0.0, atol=1e-10)


def test_profile_closed_form():
    """Trapezoidal acceleration: peak speed and acceleration of a unit profile in closed form."""
    with jax.enable_x64(True):
        accel, cruise, frac = 1.0, 1.0, 1.0 / 3.0
        tj = frac * accel
        jerk = 1.0 / (tj * (accel - tj) * (accel + cruise))
        s = lambda tt: tr.rest_to_rest(tt, 0.0, accel, cruise, frac)
        v = jax.grad(s)
        a = jax.grad(v)
        assert float(s(3.0)) == pytest.approx(1.0, abs=1e-14)
        assert float(v(1.5)) == pytest.approx(jerk * tj * (accel - tj), rel=1e-12)  # cruise speed
        assert float(a(0.5)) == pytest.approx(jerk * tj, rel=1e-12)  # acceleration plateau
        assert float(a(2.5)) == pytest.approx(-jerk * tj, rel=1e-12)
        assert float(s(-1.0)) == 0.0 and float(s(5.0)) == pytest.approx(1.0, abs=1e-14)


def test_continuity(table):
    t, ref = table
    dt = 1e-3
    for key, deriv in (("q_des", "qd_des"), ("qd_des", "qdd_des"), ("p_des", "v_des"), ("v_des", "acc_des")):
        jumps = np.abs(np.diff(ref[key], axis=0)).max(axis=0)
        bound = np.abs(ref[deriv]).max(axis=0) * dt * 1.01 + 1e-12
        assert np.all(jumps <= bound), key


def test_autodiff_derivatives_match_finite_differences(table):
    t, ref = table
    inner = slice(20, -20)
    fd = (ref["q_des"][2:] - ref["q_des"][:-2]) / 2e-3
    np.testing.assert_allclose(fd[inner], ref["qd_des"][1:-1][inner], atol=2e-4)
    fd2 = (ref["qd_des"][2:] - ref["qd_des"][:-2]) / 2e-3
    # The jerk is piecewise constant, so the accelerations agree to O(jerk * dt) at the knots.
    np.testing.assert_allclose(fd2[inner], ref["qdd_des"][1:-1][inner], atol=5e-2)


def test_ik_round_trip(table):
    t, ref = table
    with jax.enable_x64(True):
        p = jax.vmap(lambda q: dynamics.end_effector(robot.NOMINAL, q))(jnp.asarray(ref["q_des"]))
    np.testing.assert_allclose(np.asarray(p), ref["p_des"], atol=1e-12)
    assert np.all(ref["q_des"][:, 1] >= 0)  # elbow branch q2 >= 0


def test_singular_start_is_finite_and_consistent(table):
    t, ref = table
    for key in ("q_des", "qd_des", "qdd_des"):
        assert np.all(np.isfinite(ref[key])), key
    window = CFG.singular_window
    k = at(t, window)
    # Inside the window: qdd is the mean acceleration that reaches the exact qd at its end.
    np.testing.assert_allclose(ref["qdd_des"][0], ref["qd_des"][k] / window, rtol=1e-12)
    np.testing.assert_allclose(ref["qd_des"][0], 0.0, atol=1e-15)
    # Beyond it the exact derivative: qdd ~ t^-1/2 near O, so qdd(4 ms) = qdd(1 ms) / 2.
    np.testing.assert_allclose(ref["qdd_des"][at(t, 4e-3)], ref["qdd_des"][k] / 2, rtol=2e-2)
    # Gradients through the reference at t = 0 stay finite.
    with jax.enable_x64(True):
        g = jax.grad(lambda tt: jnp.sum(tr.joint_reference(CFG, jnp.asarray(robot.NOMINAL.a), tt)[2]))(0.0)
        assert np.isfinite(float(g))


def test_float32_would_lose_the_start():
    """Why the table is built in float64: in float32, 0.4 - d(t) rounds away the first milliseconds."""
    q32 = tr.inverse_kinematics(jnp.asarray(robot.NOMINAL.a, jnp.float32),
                                *[jnp.asarray(x, jnp.float32) for x in tr.task_reference(CFG, jnp.float32(5e-3))])
    ref = tr.reference_table(CFG, np.array([5e-3]))
    assert abs(float(q32[1]) - ref["q_des"][0, 1]) > 0.5 * ref["q_des"][0, 1]


@pytest.mark.parametrize("field,value", [("phase1_accel", 0.0), ("phase2_accel", -1.0), ("jerk_fraction", 0.7),
                                         ("singular_window", 0.0), ("elbow", 0), ("point_b", (0.0, 0.5)),
                                         ("phase2_start", 2.0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(InputError, match=f"trajectory.{field}"):
        tr.TrajectoryConfig(**{field: value})
