"""Torque demand before any controller runs: against the analytic model, mj_inverse and hand-built ratios."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.control.trajectory import TrajectoryConfig, reference_table
from asmc_jax.model import dynamics
from asmc_jax.model.robot import NOMINAL
from asmc_jax.scenario import interface, plants, scenarios
from asmc_jax.sim import demand, physics
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim.step import SimConfig

SIM = SimConfig()
TIMES = np.concatenate([[0.0, 0.0005], np.linspace(0.01, 9.99, 120)])  # a coarse grid: t = 0, then 1 s on
PLANT = Scenario("odd", lam=(0.7, 0.5, 0.9), mass_scale=(0.9, 1.2, 1.05), com_scale=(1.1, 0.8, 1.3),
                 inertia_scale=(1.3, 0.7, 1.1), friction_scale=1.7, fault_time=3.0, profile="realistic")


@pytest.fixture(scope="module")
def basis(mj_model):
    return demand.InverseBasis.build(mj_model, TIMES)


def test_analytic_nominal_dynamics_equal_mj_inverse(mj_model):
    """M(q) qdd + C qd + G of the controller's nominal model = mj_inverse on the unperturbed model."""
    tab = reference_table(TrajectoryConfig(), TIMES)
    mj = demand.inverse_dynamics(mj_model, tab["q_des"], tab["qd_des"], tab["qdd_des"])
    with jax.enable_x64(True):
        nom = NOMINAL.astype(jnp.float64)
        f = jax.vmap(lambda q, qd, qdd: dynamics.mass_matrix(nom, q) @ qdd + dynamics.bias_forces(nom, q, qd))
        ana = np.asarray(f(*(jnp.asarray(tab[k]) for k in ("q_des", "qd_des", "qdd_des"))))
    assert np.abs(mj).max() > 0.1
    np.testing.assert_allclose(ana, mj, rtol=0, atol=1e-9)


def test_needed_torque_equals_mj_inverse_on_the_perturbed_plant(mj_model, basis):
    """The linear-in-parameters reconstruction = mj_inverse on perturb_mujoco's model + friction at qd_d."""
    tab = reference_table(TrajectoryConfig(), TIMES)
    cases = [PLANT] + scenarios.paper_cases()
    got = basis.needed_torque(cases)
    for s, tau in zip(cases, got):
        p = plants.plant_params(mj_model, s, np.float64)
        direct = demand.inverse_dynamics(plants.perturb_mujoco(mj_model, p), tab["q_des"], tab["qd_des"], tab["qdd_des"])
        direct = direct - physics.friction_forces(p.friction, tab["qd_des"], "explicit", xp=np)[0]
        np.testing.assert_allclose(tau, direct, rtol=0, atol=1e-10, err_msg=s.name)


def test_ratio_hand_built_and_scales_as_one_over_lambda(mj_model, basis):
    full = Scenario("full", mass_scale=(1.1, 1.1, 1.1), profile="realistic", overrides={"torque_limit": [2.0, 0.5, 0.1]})
    half = Scenario("half", lam=(0.5, 0.5, 0.5), mass_scale=(1.1, 1.1, 1.1), profile="realistic",
                    overrides={"torque_limit": [2.0, 0.5, 0.1]})
    late = Scenario("late", lam=(0.5, 0.5, 0.5), mass_scale=(1.1, 1.1, 1.1), fault_time=20.0, profile="realistic",
                    overrides={"torque_limit": [2.0, 0.5, 0.1]})
    ideal = Scenario("ideal", mass_scale=(1.1, 1.1, 1.1))
    out = demand.demand(mj_model, [full, half, late, ideal, PLANT], SIM, basis=basis)
    tau = basis.needed_torque([full])[0]
    judged = TIMES >= 1.0
    expect = np.max(np.abs(tau[judged]) / np.array([2.0, 0.5, 0.1]))
    assert out["demand_ratio"][0] == pytest.approx(expect, rel=1e-15)
    assert out["demand_ratio_full"][0] == pytest.approx(np.max(np.abs(tau) / np.array([2.0, 0.5, 0.1])), rel=1e-15)
    assert out["demand_ratio"][1] == 2 * out["demand_ratio"][0]  # 1 / lambda, exactly for lambda = 1/2
    assert out["demand_ratio"][2] == out["demand_ratio"][0]  # the fault never comes
    # Ideal plants are measured against the realistic profile's limit.
    ideal_expect = np.max(np.abs(tau[judged]) / np.array(interface.REALISTIC_TORQUE_LIMIT))
    assert out["demand_ratio"][3] == pytest.approx(ideal_expect, rel=1e-15)
    # A fault from 3 s on: lambda before, 1/lambda after, by hand.
    t4 = basis.needed_torque([PLANT])[0]
    lam_t = np.where(TIMES[:, None] >= 3.0, np.array(PLANT.lam), 1.0)
    r = np.abs(t4) / (lam_t * np.array(interface.REALISTIC_TORQUE_LIMIT))
    assert out["demand_ratio"][4] == pytest.approx(r[judged].max(), rel=1e-15)
    np.testing.assert_array_equal(out["feasible"], out["demand_ratio"] <= 1.0)
    # A drive just too small is infeasible.
    tight = Scenario("tight", mass_scale=(1.1, 1.1, 1.1), profile="realistic",
                     overrides={"torque_limit": list(np.abs(tau[judged]).max(axis=0) * 0.99)})
    assert not demand.demand(mj_model, [tight], SIM, basis=basis)["feasible"][0]
