"""Closed-loop rollouts in MJX: bounds, batching, metrics against an independent NumPy reduction."""


import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.control import controller
from asmc_jax.drivers import mjx
from asmc_jax.errors import InputError
from asmc_jax.scenario import plants, scenarios
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import metrics
from asmc_jax.sim import step as rollout

SHORT = rollout.SimConfig(horizon=0.5)


@pytest.fixture(scope="module")
def short_batch(mj_model):
    c1, c2, c3 = scenarios.paper_cases()
    late = Scenario("late", lam=(0.6, 0.6, 0.6), fault_time=0.2)
    batch = [c1, c2, c3, late]
    pb = plants.plant_batch(mj_model, batch)
    res, series = mjx.simulate(mj_model, pb, controller.paper_gains(), SHORT, record=True, chunk_seconds=0.2)
    return batch, res, series


def test_case1_closed_loop_bound(mj_model):
    """Case 1 over the full 10 s stays below the paper's own errors (1.1e-5 m, 4.1e-5 rad)."""
    pb = plants.plant_batch(mj_model, scenarios.paper_cases()[:1])
    res, _ = mjx.simulate(mj_model, pb, controller.paper_gains(), rollout.SimConfig())
    assert not res["diverged"][0]
    assert res["ep_max"][0] < 1.1e-5
    assert res["en_max"][0] < 4.1e-5


def test_metrics_match_numpy_reduction(short_batch):
    batch, res, series = short_batch
    for i in range(len(batch)):
        one = {k: v[i] for k, v in series.items()}
        ref = metrics.from_series(one, SHORT)
        for k in metrics.METRICS:
            assert res[k][i] == pytest.approx(ref[k], rel=2e-4, abs=1e-12), (batch[i].name, k)


def test_records(short_batch):
    batch, res, series = short_batch
    assert series["t"].shape == (4, SHORT.n_steps)
    np.testing.assert_allclose(series["t"][0, :3], [0.0, 1e-3, 2e-3], atol=1e-9)
    # tau_a = Lambda tau_c, with Lambda = I before fault_time (the "late" scenario).
    np.testing.assert_allclose(series["tau_a"][1], 0.9 * series["tau_c"][1], rtol=1e-6, atol=1e-9)
    t = series["t"][3]
    np.testing.assert_allclose(series["tau_a"][3][t < 0.2], series["tau_c"][3][t < 0.2])
    np.testing.assert_allclose(series["tau_a"][3][t >= 0.2], 0.6 * series["tau_c"][3][t >= 0.2], rtol=1e-6, atol=1e-9)
    # z_hat starts at zero and never decreases (psi s sat(s/h) >= 0).
    np.testing.assert_array_equal(series["z_hat"][:, 0], 0.0)
    assert np.all(np.diff(series["z_hat"], axis=1) >= 0)
    assert not res["diverged"].any()


def test_batched_run_matches_single(mj_model, short_batch):
    batch, res, _ = short_batch
    pb = plants.plant_batch(mj_model, [batch[2]])
    single, _ = mjx.simulate(mj_model, pb, controller.paper_gains(), SHORT, chunk_seconds=0.2)
    for k in metrics.METRICS:
        assert single[k][0] == pytest.approx(res[k][2], rel=1e-5, abs=1e-12), k


def test_divergence_is_a_flag_not_a_crash(mj_model):
    """An unstable sampled loop (50 ms period, stiff gains) is flagged; the batch's other run is unaffected."""
    sim = rollout.SimConfig(horizon=2.0, control_period=0.05, physics_substeps=10)
    pb = plants.plant_batch(mj_model, scenarios.paper_cases()[:1] * 2)
    stiff = controller.make_gains(400.0, 0.1, 60.0, 1.0)
    res, _ = mjx.simulate(mj_model, pb, stiff, sim)
    assert res["diverged"].all()
    calm, _ = mjx.simulate(mj_model, pb, controller.make_gains(2.0, 0.1, 1.0, 1.0), sim)
    assert not calm["diverged"].any()


@pytest.mark.parametrize("kwargs,match", [
    (dict(horizon=0.0), "sim.horizon"), (dict(control_period=-1e-3), "sim.control_period"),
    (dict(physics_substeps=0), "sim.physics_substeps"), (dict(integrator="verlet"), "sim.integrator"),
    (dict(horizon=0.0105), "whole number of control periods"), (dict(friction="implicit"), "needs integrator"),
    (dict(horizon=1e-9), "sim.horizon: must be at least one control period"),
    (dict(horizon=4e-4), "sim.horizon: must be at least one control period"),
    (dict(integrator=["rk4"]), "sim.integrator: must be one of"), (dict(friction=["split"]), "sim.friction: must be one of"),
])
def test_bad_sim_config(kwargs, match):
    with pytest.raises(InputError, match=match) as exc:
        rollout.SimConfig(**kwargs)
    assert "\n" not in str(exc.value)


def test_shortest_horizon_is_one_control_step():
    assert rollout.SimConfig(horizon=1e-3).n_steps == 1
    assert rollout.SimConfig(horizon=0.05, control_period=0.05).n_steps == 1


def test_wrap_angle():
    x = np.array([0.0, 1e-7, -3.0, np.pi, -np.pi, 3 * np.pi + 0.1, -7.0, 4e-6])
    w = np.asarray(metrics.wrap_angle(jnp.asarray(x, jnp.float32)))
    expected = np.angle(np.exp(1j * x))
    expected[expected <= -np.pi + 1e-7] += 2 * np.pi  # (-pi, pi]
    np.testing.assert_allclose(w, expected, atol=1e-6)
    assert w[1] == np.float32(1e-7) and w[7] == np.float32(4e-6)  # small errors pass through exactly
    assert np.all(w > -np.pi) and np.all(w <= np.pi + 1e-6)
