"""Standard C MuJoCo driven by the same controller code, against the MJX rollout (issue 3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.control import gains as gm
from asmc_jax.drivers import mjx, mujoco_c
from asmc_jax.scenario import plants, scenarios
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import metrics
from asmc_jax.sim import step as rollout

BATCH = scenarios.paper_cases() + [Scenario("late", lam=(0.7, 0.5, 0.9), mass_scale=(0.9, 1.1, 1.0),
                                            friction_scale=2.0, fault_time=0.15)]
#: The float64 MJX runs of BATCH go in time chunks of 20 steps: the 0.4 s comparison and the 0.02 s runaway
#: run (RK4, split friction, recorded) then compile one program.
CHUNK_SECONDS = 0.02


@pytest.mark.parametrize("sim", [rollout.SimConfig(horizon=0.4),
                                 rollout.SimConfig(horizon=0.4, friction="explicit"),
                                 rollout.SimConfig(horizon=0.4, integrator="euler", physics_substeps=1, friction="implicit")],
                         ids=["rk4-split", "rk4-explicit", "euler-implicit-friction"])
def test_mjx_float64_matches_c_mujoco(mj_model, sim):
    pb = plants.plant_batch(mj_model, BATCH, np.float64)
    gains = gm.paper_gains()
    c_res, c_ser = mujoco_c.simulate(mj_model, pb, gains, sim, record=True)
    with jax.enable_x64(True):
        x_res, x_ser = mjx.simulate(mj_model, pb, gains, sim, record=True, chunk_seconds=CHUNK_SECONDS,
                                    dtype=jnp.float64)
    # The paper's cases agree to round-off. In the extra scenario (friction x2, mixed faults), round-off
    # differences of ~1e-12 rad are amplified at stick-slip transitions of the stiff Coulomb friction, to
    # a few 1e-6 rad and ~1% on the chattering-sensitive ea_rms; the issue's tolerance is 1e-4 rad, 5%.
    np.testing.assert_allclose(x_ser["q"][:3], c_ser["q"][:3], rtol=0, atol=1e-10)
    np.testing.assert_allclose(x_ser["tau_c"][:3], c_ser["tau_c"][:3], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(x_ser["q"], c_ser["q"], rtol=0, atol=2e-5)
    for k in metrics.METRICS:
        np.testing.assert_allclose(x_res[k][:3], c_res[k][:3], rtol=1e-6, atol=1e-12, err_msg=k)
        np.testing.assert_allclose(x_res[k], c_res[k], rtol=0.05, atol=1e-12, err_msg=k)  # issue 3's 5%
    for k in metrics.TAIL_METRICS:  # on the fly (MJX) against from_series (C); ep_end_hold is NaN in both (0.4 s)
        np.testing.assert_allclose(x_res[k][:3], c_res[k][:3], rtol=1e-6, atol=1e-12, err_msg=k)
        np.testing.assert_allclose(x_res[k], c_res[k], rtol=0.05, atol=1e-9, err_msg=k)
    for k in ("recovered", "lost"):
        np.testing.assert_array_equal(x_res[k], c_res[k], err_msg=k)
    assert not c_res["diverged"].any()


def test_mjx_float32_within_issue_tolerance(mj_model):
    sim = rollout.SimConfig(horizon=0.4)
    pb32 = plants.plant_batch(mj_model, BATCH)
    pb64 = plants.plant_batch(mj_model, BATCH, np.float64)
    _, c_ser = mujoco_c.simulate(mj_model, pb64, gm.paper_gains(), sim, record=True)
    # in chunks of 0.1 s: the program of tests/test_rollout.py's short batch (4 ideal plants, 100 steps)
    _, x_ser = mjx.simulate(mj_model, pb32, gm.paper_gains(), sim, record=True, chunk_seconds=0.1)
    assert np.abs(x_ser["q"] - c_ser["q"]).max() <= 1e-4


def test_c_engine_flags_divergence(mj_model):
    sim = rollout.SimConfig(horizon=2.0, control_period=0.05, physics_substeps=10)
    pb = plants.plant_batch(mj_model, scenarios.paper_cases()[:1], np.float64)
    res, ser = mujoco_c.simulate(mj_model, pb, gm.make_gains(400.0, 0.1, 60.0, 1.0), sim, record=True)
    assert res["diverged"].all()


def test_c_engine_tail_metrics_with_a_clipping_limit(mj_model):
    """C MuJoCo's sat_frac from its tau_cmd series and the scenario's limit = MJX's on-the-fly count."""
    sim = rollout.SimConfig(horizon=0.3, integrator="euler")
    tight = Scenario("tight", lam=(0.6, 0.6, 0.6), profile="realistic", overrides={"torque_limit": [0.6, 0.3, 0.1]})
    pb = plants.plant_batch(mj_model, [tight], np.float64)
    c_res, c_ser = mujoco_c.simulate(mj_model, pb, gm.paper_gains(), sim, record=True)
    # MJX runs it second in a batch after paper case 3, recorded: the program of tests/test_rollout.py's
    # tail-metric run (the same batch, in chunks of 300 steps)
    beside = plants.plant_batch(mj_model, [scenarios.paper_cases()[2], tight], np.float64)
    with jax.enable_x64(True):
        x_res, _ = mjx.simulate(mj_model, beside, gm.paper_gains(), sim, record=True, dtype=jnp.float64)
    assert 0 < c_res["sat_frac"][0] < 1
    assert c_res["sat_frac"][0] == pytest.approx(np.mean(np.any(np.abs(c_ser["tau_cmd"][0]) >= [0.6, 0.3, 0.1], -1)))
    np.testing.assert_allclose(x_res["sat_frac"][1:], c_res["sat_frac"], rtol=0, atol=2 / sim.n_steps)
    np.testing.assert_allclose(x_res["z_max"][1:], c_res["z_max"], rtol=1e-6)


def test_runaway_command_is_diverged_in_both_engines(mj_model):
    """Absurd gains: C MuJoCo zeroes a control above 1e10 (BADCTRL) and would run on, finite; both engines
    must flag every run diverged, and sane gains on the same batch diverge none."""
    pb = plants.plant_batch(mj_model, BATCH, np.float64)
    sim = rollout.SimConfig(horizon=0.02)
    runaway = gm.make_gains(15.0, 0.1, 60.0, 1e13)
    c_res, _ = mujoco_c.simulate(mj_model, pb, runaway, sim)
    assert c_res["diverged"].tolist() == [True] * len(BATCH)
    with jax.enable_x64(True):  # recorded, in one chunk: the program of test_mjx_float64_matches_c_mujoco[rk4-split]
        x_res, _ = mjx.simulate(mj_model, pb, runaway, sim, record=True, chunk_seconds=CHUNK_SECONDS,
                                dtype=jnp.float64)
    assert x_res["diverged"].tolist() == [True] * len(BATCH)
    sane, _ = mujoco_c.simulate(mj_model, pb, gm.paper_gains(), sim)
    assert sane["diverged"].tolist() == [False] * len(BATCH)
