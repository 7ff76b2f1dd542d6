"""Plant perturbations and the fault, checked against the analytic model with scaled parameters."""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax.model import dynamics, robot
from asmc_jax.model.robot import quiet_import
from asmc_jax.scenario import plants
from asmc_jax.sim import physics
from asmc_jax.scenario.scenarios import Scenario

with quiet_import():
    from mujoco import mjx

SCEN = Scenario("p", lam=(0.9, 0.6, 0.3), mass_scale=(1.2, 0.8, 1.1), com_scale=(0.9, 1.15, 1.05),
                inertia_scale=(1.1, 0.85, 1.2), friction_scale=0.5, fault_time=0.25)


def scaled_nominal(s: Scenario) -> robot.RobotParams:
    n = robot.NOMINAL
    return dataclasses.replace(n, mass=n.mass * np.asarray(s.mass_scale), com=n.com * np.asarray(s.com_scale)[:, None],
                               inertia=n.inertia * np.asarray(s.inertia_scale)[:, None, None])


def test_perturbed_mujoco_mass_matrix_matches_scaled_analytic(mj_model):
    pp = plants.plant_params(mj_model, SCEN, np.float64)
    m = plants.perturb_mujoco(mj_model, pp)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(5):
            q = rng.uniform(-3, 3, 3)
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            full = np.zeros((3, 3))
            mujoco.mj_fullM(m, d, full)
            np.testing.assert_allclose(np.asarray(dynamics.mass_matrix(scaled_nominal(SCEN), jnp.asarray(q))), full, rtol=1e-9)
    # The loaded model itself is untouched.
    np.testing.assert_array_equal(mj_model.body_mass, robot.load_model().body_mass)


def test_perturbed_mjx_mass_matrix_matches_scaled_analytic(mj_model):
    with jax.enable_x64(True):
        pp = plants.plant_params(mj_model, SCEN, np.float64)
        mx = plants.perturb(physics.put_model(mj_model), jax.tree_util.tree_map(jnp.asarray, pp))
        with quiet_import():
            d = mjx.make_data(mx, impl="jax")
        q = jnp.array([0.3, -1.1, 2.0])
        # one compiled program for the forward pass and the mass matrix (eagerly, each operation compiles alone)
        full = np.asarray(jax.jit(lambda mx, d: mjx.full_m(mx, mjx.forward(mx, d)))(mx, d.replace(qpos=q)))
        np.testing.assert_allclose(np.asarray(dynamics.mass_matrix(scaled_nominal(SCEN), q)), full, rtol=1e-9)


def test_only_link_bodies_change(mj_model):
    pp = plants.plant_params(mj_model, SCEN, np.float64)
    ids = robot.body_ids(mj_model)
    others = np.setdiff1d(np.arange(mj_model.nbody), ids)
    np.testing.assert_array_equal(pp.body_mass[others], mj_model.body_mass[others])
    np.testing.assert_allclose(pp.body_mass[ids], mj_model.body_mass[ids] * np.array(SCEN.mass_scale))
    np.testing.assert_allclose(pp.friction.tau_c, np.array([29e-3, 20e-3, 9e-3]) * 0.5)
    np.testing.assert_allclose(pp.friction.w_brk, 0.01)


def test_fault_applies_from_fault_time(mj_model):
    pp = jax.tree_util.tree_map(jnp.asarray, plants.plant_params(mj_model, SCEN))
    tau = jnp.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(np.asarray(physics.actuator_torque(pp.lam, pp.fault_time, tau, 0.1)), tau)
    np.testing.assert_allclose(np.asarray(physics.actuator_torque(pp.lam, pp.fault_time, tau, 0.25)),
                               np.array([0.9, -1.2, 0.15]), rtol=1e-6)


def test_implicit_friction_force_is_exact(mj_model):
    """The implicit mode only moves the linear part into dof_damping: the net force is still -tau_f."""
    from asmc_jax.model import friction as fr

    w = np.array([0.004, -0.3, 1e-5])
    qfrc, damping = physics.friction_forces(fr.TABLE2, w, "implicit", xp=np)
    np.testing.assert_allclose(qfrc - damping * w, -fr.friction_torque(fr.TABLE2, w, xp=np), rtol=1e-12, atol=1e-15)
    assert np.all(damping >= 0)


def test_spd_solve_matches_lapack_in_both_engines():
    """The closed-form Cholesky solve against LAPACK's LU (numpy), float64, for well- and ill-conditioned
    symmetric positive definite 3x3 systems like (M + dt D) of the friction step."""
    rng = np.random.default_rng(7)
    a = rng.normal(size=(64, 3, 3))
    a = a @ np.swapaxes(a, -1, -2) + np.diag([1e-4, 1e-2, 1.0])  # conditioning up to ~1e5
    b = rng.normal(size=(64, 3))
    want = np.linalg.solve(a, b[..., None])[..., 0]
    np.testing.assert_allclose(physics.spd_solve(a, b, np), want, rtol=1e-9, atol=1e-12)
    with jax.enable_x64(True):
        got = np.asarray(physics.spd_solve(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_engine_step_is_mujocos_rk4_step(mj_model):
    """``physics.engine_step`` (MuJoCo's RK4 evaluated in a loop of four) against C MuJoCo's ``mj_step``
    with the RK4 integrator, float64, from states away from rest and under torques: two steps agree to
    round-off in qpos, qvel and time."""
    model = physics.configure(mj_model, 5e-4, "rk4")
    rng = np.random.default_rng(3)
    step = jax.jit(physics.engine_step)
    for _ in range(3):
        d = mujoco.MjData(model)
        d.qpos[:] = rng.uniform(-2.0, 2.0, 3)
        d.qvel[:] = rng.uniform(-3.0, 3.0, 3)
        d.ctrl[:] = rng.uniform(-5.0, 5.0, 3)
        with jax.enable_x64(True):
            mx = physics.put_model(model)  # float64 arrays under x64
            dx = mjx.make_data(mx, impl="jax").replace(qpos=d.qpos.copy(), qvel=d.qvel.copy(), ctrl=d.ctrl.copy())
            # on the device, as the step's outputs are: both steps call one compiled program
            dx = jax.device_put(dx, jax.devices()[0])
            for _ in range(2):
                dx = step(mx, dx)
            got = jax.device_get((dx.qpos, dx.qvel, dx.time))
        for _ in range(2):
            mujoco.mj_step(model, d)
        for name, x, want in zip(("qpos", "qvel", "time"), got, (d.qpos, d.qvel, d.time)):
            np.testing.assert_allclose(x, want, rtol=1e-12, atol=1e-13, err_msg=name)


def test_engine_step_holds_one_forward_pass(mj_model):
    """The point of ``engine_step``: its jaxpr holds the forward pass once (the body of a loop of four),
    ``mjx.step``'s twice (the first evaluation, then its loop's body, which lowering unrolls three times);
    traced, not compiled: the jaxprs' sizes (281k and 511k characters when written)."""
    model = physics.configure(mj_model, 5e-4, "rk4")
    mx = physics.put_model(model)
    d = mjx.make_data(mx, impl="jax")
    size = lambda f: len(str(jax.make_jaxpr(f)(mx, d)))
    assert size(physics.engine_step) < 0.6 * size(mjx.step)


def test_closed_loop_calls_no_library_kernel(mj_model):
    """The MJX closed loop lowers to no custom call (no batched LAPACK / cuSOLVER factorisation or solve):
    on the CPU, jaxlib's batched LAPACK kernels split a large batch over the thread pool that the calling
    program occupies and never return (a chunk of 25,000 hung), and on a GPU each would be a library kernel
    between the fused ones. The MJCF asking for a dense mass matrix brings MJX's Cholesky back."""
    from asmc_jax.control import gains as gm
    from asmc_jax.drivers.mjx import MJXDriver
    from asmc_jax.scenario.scenarios import sample_batch
    from asmc_jax.sim.step import SimConfig

    sim = SimConfig(horizon=0.002, integrator="euler")  # Euler factorises M as RK4 does, in a smaller program

    def lowered(model):
        """The program a sweep's chunk runs (``MJXDriver.submit``'s), lowered."""
        driver = MJXDriver(model, sim, programs=None)
        pb = plants.plant_batch(model, sample_batch(jax.random.key(0), 4, profile="realistic"))
        return driver.lower(pb, gm.paper_gains()).as_text()

    assert "custom_call" not in lowered(mj_model)
    dense = copy.deepcopy(mj_model)
    dense.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    assert "lapack_spotrf_ffi" in lowered(dense)
