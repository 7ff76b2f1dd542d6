"""Closed-loop rollouts in MJX: bounds, batching, metrics against an independent NumPy reduction."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.control import gains as gm
from asmc_jax.drivers import mjx
from asmc_jax.errors import InputError
from asmc_jax.scenario import plants, scenarios
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import metrics
from asmc_jax.sim import step as rollout
from asmc_jax.sim.scan import tangent_from_start

SHORT = rollout.SimConfig(horizon=0.4)
#: The time chunk of the float32 rollouts below (100 steps): the short batch, the single run and the 10 s run
#: compile one chunk program per batch size and record flag, which the on-disk cache shares with runs of the
#: same shapes and settings in other files: the short batch's (four ideal plants, recorded) with
#: tests/test_mujoco_c.py's float32 run and tests/test_series.py's ideal run, the single run's (one plant)
#: with tests/test_sweep.py's single run.
CHUNK_SECONDS = 0.1


@pytest.fixture(scope="module")
def short_batch(mj_model):
    c1, c2, c3 = scenarios.paper_cases()
    late = Scenario("late", lam=(0.6, 0.6, 0.6), fault_time=0.2)
    batch = [c1, c2, c3, late]
    pb = plants.plant_batch(mj_model, batch)
    res, series = mjx.simulate(mj_model, pb, gm.paper_gains(), SHORT, record=True, chunk_seconds=CHUNK_SECONDS)
    return batch, res, series


def test_case1_closed_loop_bound(mj_model):
    """Case 1 over the full 10 s stays below the paper's own errors (1.1e-5 m, 4.1e-5 rad)."""
    pb = plants.plant_batch(mj_model, scenarios.paper_cases()[:1])
    res, _ = mjx.simulate(mj_model, pb, gm.paper_gains(), rollout.SimConfig(), chunk_seconds=CHUNK_SECONDS)
    assert not res["diverged"][0]
    assert res["ep_max"][0] < 1.1e-5
    assert res["en_max"][0] < 4.1e-5


def test_metrics_match_numpy_reduction(short_batch):
    batch, res, series = short_batch
    for i in range(len(batch)):
        one = {k: v[i] for k, v in series.items()}
        ref = metrics.from_series(one, SHORT)
        for k in metrics.METRICS:
            assert res[k][i] == pytest.approx(ref[k], rel=2e-4, abs=1e-12, nan_ok=True), (batch[i].name, k)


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
    single, _ = mjx.simulate(mj_model, pb, gm.paper_gains(), SHORT, chunk_seconds=CHUNK_SECONDS)
    for k in metrics.METRICS:
        assert single[k][0] == pytest.approx(res[k][2], rel=1e-5, abs=1e-12, nan_ok=True), k


def test_chunked_run_compiles_its_chunk_program_once(mj_model):
    """The chunks after the first reuse the first one's traced and compiled program."""
    import jax

    names = []

    def listener(event, duration, **kw):
        if event in ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/backend_compile_duration"):
            names.append((event.rsplit("/", 1)[-1], kw.get("fun_name")))

    pb = plants.plant_batch(mj_model, scenarios.paper_cases()[:2])
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        drv = mjx.MJXDriver(mj_model, rollout.SimConfig(horizon=0.02, integrator="euler"), programs=None)
        drv.run(pb, gm.paper_gains(), record=True, chunk_seconds=0.005)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert names.count(("jaxpr_trace_duration", "batched")) == 1, names
    assert names.count(("backend_compile_duration", "jit(batched)")) == 1, names


def test_divergence_is_a_flag_not_a_crash(mj_model):
    """An unstable sampled loop (50 ms period, stiff gains) is flagged; the batch's other run is unaffected."""
    sim = rollout.SimConfig(horizon=2.0, control_period=0.05, physics_substeps=10)
    pb = plants.plant_batch(mj_model, scenarios.paper_cases()[:1] * 2)
    stiff = gm.make_gains(400.0, 0.1, 60.0, 1.0)
    res, _ = mjx.simulate(mj_model, pb, stiff, sim)
    assert res["diverged"].all()
    calm, _ = mjx.simulate(mj_model, pb, gm.make_gains(2.0, 0.1, 1.0, 1.0), sim)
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


def test_tail_metrics_match_numpy_reduction(mj_model):
    """sat_frac, z_max, ep_end_hold, ep_end, recovered, lost: on the fly = NumPy from the series, past the
    hold's end (4.2 s), with a torque limit that clips; a 0.4 s run reports ep_end_hold as missing."""
    sim = rollout.SimConfig(horizon=4.2, integrator="euler")
    tight = Scenario("tight", lam=(0.6, 0.6, 0.6), profile="realistic", overrides={"torque_limit": [0.6, 0.3, 0.1]})
    batch = [scenarios.paper_cases()[2], tight]
    pb = plants.plant_batch(mj_model, batch, np.float64)
    import jax

    # chunks of 300 steps: the program of tests/test_mujoco_c.py's 0.3 s run of the same batch
    with jax.enable_x64(True):
        res, series = mjx.simulate(mj_model, pb, gm.paper_gains(), sim, record=True, chunk_seconds=0.3,
                                   dtype=jnp.float64)
    limits = [None, np.array([0.6, 0.3, 0.1])]
    for i in range(len(batch)):
        one = {k: v[i] for k, v in series.items()}
        ref = metrics.from_series(one, sim, torque_limit=limits[i])
        ref["diverged"] = bool(res["diverged"][i])
        ref.update(metrics.flags(ref, sim, xp=np))
        for k in metrics.TAIL_METRICS:
            assert res[k][i] == pytest.approx(ref[k], rel=1e-12, abs=1e-15), (batch[i].name, k)
        for k in ("recovered", "lost"):
            assert bool(res[k][i]) == bool(ref[k]), (batch[i].name, k)
        # Independent of from_series: the hold's end is the sample at 3.999 s, the end the last one.
        t = one["t"]
        ep = np.linalg.norm(one["p_des"] - one["p"], axis=-1)
        assert res["ep_end_hold"][i] == pytest.approx(ep[np.flatnonzero(np.isclose(t, 3.999))[0]], rel=1e-12)
        assert res["ep_end"][i] == pytest.approx(ep[-1], rel=1e-12)
        assert res["z_max"][i] == pytest.approx(np.max(one["z_hat"]), rel=1e-12)
    assert res["sat_frac"][0] == 0.0 and 0.0 < res["sat_frac"][1] < 1.0
    # Closed form of sat_frac: the share of samples where the delayed command exceeds the limit.
    delayed = np.concatenate([np.zeros((1, 3)), series["tau_c"][1][:-1]])  # one sample of delay
    assert res["sat_frac"][1] == pytest.approx(np.mean(np.any(np.abs(delayed) >= limits[1], axis=-1)), abs=1e-3)
    assert res["z_max"][0] > 0 and bool(res["recovered"][0]) and not bool(res["lost"][0])


def test_short_run_reports_missing_hold(short_batch):
    batch, res, series = short_batch
    assert np.isnan(res["ep_end_hold"]).all() and np.isfinite(res["ep_end"]).all()
    np.testing.assert_array_equal(res["recovered"], res["ep_end"] <= metrics.RECOVERY_TOL)
    np.testing.assert_array_equal(res["lost"], (res["ep_max_after_1s"] > metrics.LOST_TOL) & ~res["diverged"])
    assert (res["sat_frac"] == 0).all()


def test_tangent_from_start_changes_neither_the_carry_nor_the_jacobian():
    # the carry's values (an infinite x too: no 0 * inf) and its integer parts are what they were
    carry = (jnp.array([1.0, 2.5, -3.0]), jnp.array([3, 4], jnp.int32))
    out = tangent_from_start(carry, jnp.array([jnp.inf, 1.0]))
    np.testing.assert_array_equal(out[0], carry[0])
    assert out[1].dtype == jnp.int32 and np.array_equal(out[1], carry[1])

    # a scan's forward-mode Jacobian is the same with the dependence and without, and both are the closed form
    def final(x, tie):
        c0 = jnp.array([1.0, 0.0])
        c0 = tangent_from_start(c0, x) if tie else c0
        c, _ = jax.lax.scan(lambda c, _: (c * x[0] + x[1], None), c0, None, length=3)
        return c
    x = jnp.array([0.5, 2.0])
    a, b = jax.jacfwd(final)(x, True), jax.jacfwd(final)(x, False)
    np.testing.assert_array_equal(a, b)
    # c3 = c0 x0^3 + x1 (x0^2 + x0 + 1): d/dx0 = 3 c0 x0^2 + x1 (2 x0 + 1), d/dx1 = x0^2 + x0 + 1
    c0 = np.array([1.0, 0.0])
    expect = np.stack([3 * c0 * 0.25 + 2.0 * 2.0, np.full(2, 0.25 + 0.5 + 1)], axis=1)
    np.testing.assert_allclose(a, expect, rtol=1e-6)
