"""Nominal analytic dynamics (eqs. 6-8) against MuJoCo's own computations of the MJCF model."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from asmc_jax.model import dynamics, robot


@pytest.fixture(scope="module")
def params64():
    return robot.NOMINAL


def _mujoco_state(model, q, qd=None):
    data = mujoco.MjData(model)
    data.qpos[:] = q
    data.qvel[:] = 0 if qd is None else qd
    mujoco.mj_forward(model, data)
    return data


def test_mass_matrix_matches_mujoco_fullM(mj_model, params64):
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(20):
            q = rng.uniform(-np.pi, np.pi, 3)
            data = _mujoco_state(mj_model, q)
            full = np.zeros((3, 3))
            mujoco.mj_fullM(mj_model, data, full)
            ours = np.asarray(dynamics.mass_matrix(params64, jnp.asarray(q)))
            assert ours.dtype == np.float64
            np.testing.assert_allclose(ours, full, rtol=1e-9, atol=1e-9 * np.abs(full).max())


def test_coriolis_vector_matches_mujoco_bias(mj_model, params64):
    """C(q, qd) qd from eq. (7) equals MuJoCo's qfrc_bias (gravity gives no joint torque here)."""
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        for _ in range(20):
            q, qd = rng.uniform(-np.pi, np.pi, 3), rng.normal(scale=2.0, size=3)
            data = _mujoco_state(mj_model, q, qd)
            ours = np.asarray(dynamics.bias_forces(params64, jnp.asarray(q), jnp.asarray(qd)))
            np.testing.assert_allclose(ours, data.qfrc_bias, rtol=1e-9, atol=1e-12)


def test_mdot_minus_2c_is_skew_symmetric(params64):
    rng = np.random.default_rng(2)
    eps = 1e-6
    with jax.enable_x64(True):
        for _ in range(10):
            q, qd = jnp.asarray(rng.uniform(-3, 3, 3)), jnp.asarray(rng.normal(size=3))
            # dM/dt by central finite differences along qd: independent of the autodiff inside eq. (7).
            mdot = (dynamics.mass_matrix(params64, q + eps * qd) - dynamics.mass_matrix(params64, q - eps * qd)) / (2 * eps)
            n = np.asarray(mdot - 2 * dynamics.coriolis_matrix(params64, q, qd))
            np.testing.assert_allclose(n, -n.T, atol=1e-8)
            assert np.abs(n).max() > 1e-4  # not trivially zero


def test_gravity_vector_is_computed_not_assumed(mj_model, params64):
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        q = jnp.asarray(rng.uniform(-3, 3, 3))
        np.testing.assert_allclose(np.asarray(dynamics.gravity_vector(params64, q)), 0.0, atol=1e-12)
        # Tilt gravity into the plane: G(q) must become non-zero and equal MuJoCo's bias at rest.
        tilted = robot.RobotParams(params64.a, params64.mass, params64.com, params64.inertia,
                                   np.array([3.0, -2.0, -9.0]))
        m2 = robot.load_model()
        m2.opt.gravity[:] = [3.0, -2.0, -9.0]
        data = _mujoco_state(m2, np.asarray(q))
        g = np.asarray(dynamics.gravity_vector(tilted, q))
        assert np.abs(g).max() > 0.1
        np.testing.assert_allclose(g, data.qfrc_bias, rtol=1e-9, atol=1e-12)


def test_end_effector_is_the_wrist_site(mj_model, params64):
    """Eq. (25): p is joint 3's axis; MuJoCo's wrist site, less the base offset (a0, 0, d0)."""
    rng = np.random.default_rng(4)
    wrist = robot.site_id(mj_model, "wrist")
    tool = robot.site_id(mj_model, "tool")
    with jax.enable_x64(True):
        for _ in range(10):
            q = rng.uniform(-np.pi, np.pi, 3)
            data = _mujoco_state(mj_model, q)
            p = np.asarray(dynamics.end_effector(params64, jnp.asarray(q)))
            np.testing.assert_allclose(p, data.site_xpos[wrist][:2] - [0.15, 0.0], atol=1e-12)
            assert data.site_xpos[wrist][2] == pytest.approx(0.3725)
            frame3 = np.asarray(dynamics.joint_origins(params64, jnp.asarray(q))[3])
            np.testing.assert_allclose(frame3[:2], data.site_xpos[tool][:2] - [0.15, 0.0], atol=1e-12)


def test_start_pose_is_point_o(params64):
    p = np.asarray(dynamics.end_effector(params64, jnp.zeros(3)))
    np.testing.assert_allclose(p, [0.4, 0.0], atol=1e-7)
