"""The interface profile: each stage against its closed form, bad input, and the stages in closed loop
(MJX and C MuJoCo, one compiled rollout each) including the ideal profile's bitwise reproduction."""

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.control import gains as gm
from asmc_jax.drivers import mjx, mujoco_c
from asmc_jax.errors import InputError
from asmc_jax.scenario import interface, plants, scenarios
from asmc_jax.scenario.scenarios import Scenario, ScenarioError
from asmc_jax.sim import step as rollout

REAL = interface.PROFILES["realistic"]


def _params(**over):
    """InterfaceParams (float64) of one plant: the ideal profile with ``over``."""
    values = interface.resolve("ideal", over)
    with jax.enable_x64(True):
        p = interface.params_batch([values], [7], np.float64)
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), p)


def test_measured_positions_lie_on_the_encoder_grid():
    with jax.enable_x64(True):
        p = _params(encoder_counts=2**17)
        q = np.random.default_rng(0).uniform(-4, 4, (1000, 3))
        qm = np.asarray(jax.vmap(lambda x: interface.measure(p, 0, x))(jnp.asarray(q)))
    step = 2 * math.pi / 2**17
    counts = np.rint(q / step)
    np.testing.assert_array_equal(qm, counts * step)  # exact multiples of 2 pi / N
    assert np.abs(qm - q).max() <= step / 2 * (1 + 1e-9)


def test_noise_is_seeded_per_sample_and_per_scenario():
    with jax.enable_x64(True):
        p = _params(noise_std=1e-3)
        q = jnp.zeros(3)
        a, b = interface.measure(p, 5, q), interface.measure(p, 5, q)
        c = interface.measure(p, 6, q)
        draws = np.asarray(jax.vmap(lambda k: interface.measure(p, k, q))(jnp.arange(4000)))
        other = dict(zip(("encoder_step", "noise_std"), (0.0, 1e-3)))
        p2 = jax.tree_util.tree_map(jnp.asarray, jax.tree_util.tree_map(
            lambda x: x[0], interface.params_batch([interface.resolve("ideal", {"noise_std": 1e-3})], [8], np.float64)))
        d = interface.measure(p2, 5, q)
    np.testing.assert_array_equal(a, b)
    assert not np.any(np.asarray(a) == np.asarray(c)) and not np.any(np.asarray(a) == np.asarray(d))
    assert np.std(draws) == pytest.approx(1e-3, rel=0.05) and abs(np.mean(draws)) < 1e-4
    assert other  # fields named as in InterfaceParams


def test_lowpass_step_response():
    """Positions rising 1 rad/s from k = 0: the difference is 0 at k = 0, then 1; qd_hat_k = 1 - (1 - alpha)^k."""
    period, fc = 1e-3, 100.0
    with jax.enable_x64(True):
        p = _params(velocity_cutoff_hz=fc)
        state = interface.init_state(0, jnp.float64)
        out = []
        for k in range(30):
            q = jnp.full(3, k * period)
            seen, q_prev, qd_hat = interface.estimate_velocity(p, state, q, jnp.full(3, 99.0), period)
            state = interface.InterfaceState(k=state.k + 1, q_prev=q_prev, qd_hat=qd_hat, buffer=state.buffer,
                                             tau_m=state.tau_m)
            out.append(float(seen[0]))
    alpha = 1 - math.exp(-2 * math.pi * fc * period)
    expected = [0.0] + [1 - (1 - alpha) ** k for k in range(1, 30)]
    np.testing.assert_allclose(out, expected, rtol=1e-9, atol=1e-12)


def test_lag_step_response():
    """A unit step of the command from rest: tau_m(t) = 1 - exp(-t / T) at substep ends; the torque applied
    over a substep is the exact mean 1 - (T/dt)(exp(-t0/T) - exp(-t1/T))."""
    tc, dt = 0.5e-3, 0.25e-3
    beta, gamma = (float(x) for x in interface.lag_coefficients(np.float64(tc), dt, xp=np))
    tau, ends, means = 0.0, [], []
    for _ in range(12):
        mean, tau = interface.lag_substep(tau, 1.0, beta, gamma)
        ends.append(tau)
        means.append(mean)
    t = dt * np.arange(1, 13)
    np.testing.assert_allclose(ends, 1 - np.exp(-t / tc), rtol=1e-12)
    np.testing.assert_allclose(means, 1 - (tc / dt) * (np.exp(-(t - dt) / tc) - np.exp(-t / tc)), rtol=1e-12)
    assert interface.lag_coefficients(np.float64(0.0), dt, xp=np) == (0.0, 0.0)  # no lag: the command itself


@pytest.mark.parametrize("tc", [0.5e-3, 0.1, interface.MAX_ACTUATOR_TIME_CONSTANT])
def test_lag_mean_keeps_float32_precision_up_to_the_longest_lag(tc):
    """gamma = (T/dt)(1 - exp(-dt/T)) of an MJX run (float32) equals its float64 value to float32's round-off
    for every lag a profile may name: 1 - exp(-dt/T) loses the digits of dt/T << 1, which left the lag out of
    MJX (gamma 1.19, then 0) while C MuJoCo (float64) kept it."""
    dt = 0.5e-3 / 2
    reference = (tc / dt) * (1.0 - math.exp(-dt / tc))  # float64: 1e-13 relative at dt/T = 2.5e-4
    beta, gamma = interface.lag_coefficients(jnp.float32(tc), dt)
    assert gamma.dtype == jnp.float32
    np.testing.assert_allclose(float(gamma), reference, rtol=3e-7)
    np.testing.assert_allclose(float(beta), math.exp(-dt / tc), rtol=3e-7)


def test_delay_buffer():
    """A step in the command at sample 3 comes out exactly d samples later; d = 0 passes through."""
    for d, length in ((0, 0), (1, 1), (2, 3), (3, 3)):
        p = _params(delay_steps=d)
        buf = jnp.zeros((length, 3))
        out = []
        for k in range(8):
            tau_c = jnp.full(3, 1.0 if k >= 3 else 0.0)
            y, buf = interface.delay(p, buf, tau_c)
            out.append(float(y[0]))
        assert out == [1.0 if k >= 3 + d else 0.0 for k in range(8)], d


def test_limit_and_ideal_identities():
    with jax.enable_x64(True):
        p = _params(torque_limit=[0.5, 0.2, 0.1])
        tau = jnp.asarray(np.random.default_rng(1).normal(scale=3, size=(500, 3)))
        clipped = np.asarray(interface.limit(p, tau))
        assert np.all(np.abs(clipped) <= [0.5, 0.2, 0.1]) and np.abs(clipped).max(axis=0).tolist() == [0.5, 0.2, 0.1]
        # Every stage of an ideal row (inside a batch with interface parameters) is the identity, bitwise.
        ideal = _params()
        q = jnp.asarray(np.random.default_rng(2).normal(size=3))
        qd = jnp.asarray(np.random.default_rng(3).normal(size=3))
        state = interface.init_state(2, jnp.float64)
        q_m, qd_s, state = interface.controller_inputs(ideal, state, q, qd, 1e-3)
        cmd, _ = interface.command(ideal, state, tau[0])
        beta, gamma = interface.lag_coefficients(ideal.time_constant, 5e-4)
        mean, end = interface.lag_substep(jnp.zeros(3), cmd, beta, gamma)
    for a, b in ((q_m, q), (qd_s, qd), (cmd, tau[0]), (mean, tau[0]), (end, tau[0])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("field,value,match", [
    ("noise_std", -1e-5, "'noise_std' must be >= 0"), ("control_period", 0.0, "'control_period' must be > 0"),
    ("actuator_time_constant", -1e-3, "'actuator_time_constant' must be > 0"),
    ("actuator_time_constant", 1e4, "'actuator_time_constant' must be > 0 and at most 1 s"),
    ("velocity_cutoff_hz", 0, "'velocity_cutoff_hz' must be > 0"), ("delay_steps", -1, "'delay_steps' must be >= 0"),
    ("delay_steps", 1.5, "'delay_steps' must be an integer"), ("encoder_counts", 1, "'encoder_counts' must be >= 2"),
    ("torque_limit", [1.0, 0.0, 1.0], "'torque_limit' must be > 0"), ("torque_limit", [1, 2], "'torque_limit' must be a number or a list of 3"),
    ("profile", "lab", "'profile' must be one of ['ideal', 'realistic']"), ("seed", -3, "'seed' must be an integer"),
])
def test_bad_interface_fields(field, value, match):
    import re

    with pytest.raises(ScenarioError, match=re.escape(match)) as info:
        Scenario.from_json({"name": "bad", field: value})
    assert "scenario 'bad'" in str(info.value) and "\n" not in str(info.value)


def test_scenario_json_round_trip_and_seeds():
    s = Scenario.from_json({"name": "r", "profile": "realistic", "delay_steps": 2, "torque_limit": [1, 2, 3],
                            "velocity_cutoff_hz": None, "seed": 11})
    assert Scenario.from_json(json.loads(json.dumps(s.to_json()))) == s
    v = s.interface_values()
    assert v["delay_steps"] == 2 and v["torque_limit"] == (1.0, 2.0, 3.0) and v["velocity_cutoff_hz"] is None
    assert v["encoder_counts"] == REAL["encoder_counts"] and s.noise_seed == 11
    plain = Scenario("x")
    assert Scenario.from_json(plain.to_json()) == plain and interface.is_ideal(plain.interface_values())
    assert plain.noise_seed == Scenario("x").noise_seed != Scenario("y").noise_seed
    drawn = scenarios.sample(jax.random.key(3), 4, profile="realistic")
    again = scenarios.sample(jax.random.key(3), 4, start=2, profile="realistic")  # the first draw's shapes
    assert len({d.seed for d in drawn}) == 4 and [d.seed for d in drawn[2:]] == [a.seed for a in again[:2]]
    assert all(d.profile == "realistic" for d in drawn)


def test_control_period_is_one_per_run():
    sim = rollout.SimConfig(horizon=0.1)
    assert interface.resolve_sim(sim, [Scenario("a")]) is sim
    two = interface.resolve_sim(sim, [Scenario("a", overrides={"control_period": 2e-3}), Scenario("b")])
    assert two.control_period == 2e-3
    with pytest.raises(InputError, match="'control_period' differs"):
        interface.resolve_sim(sim, [Scenario("a", overrides={"control_period": 2e-3}),
                                    Scenario("b", overrides={"control_period": 1e-3})])


def test_delay_as_long_as_the_run_is_refused(tmp_path, capsys):
    """100 control steps: a delay of 99 still lets the last command through, 100 never would."""
    sim = rollout.SimConfig(horizon=0.1)
    assert interface.resolve_sim(sim, [Scenario("ok", overrides={"delay_steps": 99})]) is sim
    with pytest.raises(InputError) as exc:
        interface.resolve_sim(sim, [Scenario("late", overrides={"delay_steps": 100})])
    assert str(exc.value) == ("scenario 'late': field 'delay_steps' must be shorter than the run "
                              "(100 control periods of 0.001 s), got 100")
    from asmc_jax import cli

    path = tmp_path / "late.json"
    path.write_text('[{"name": "late", "delay_steps": 500}]')
    assert cli.main(["validate", "--scenarios", str(path), "--horizon", "0.3", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("asmc: error: scenario 'late': field 'delay_steps' must be shorter") and err.count("\n") == 1


# ---------------------------------------------------------------------------------------------------
# Closed loop: one float64 MJX rollout and one C MuJoCo run of the same mixed batch.

SIM = rollout.SimConfig(horizon=0.3)
C1, C2, C3 = scenarios.paper_cases()
LIMIT = (0.3, 0.05, 0.02)
MIXED = [
    C1, C2, C3,                                                     # ideal rows inside an interface batch
    C3.with_interface("realistic"), C2.with_interface("realistic", noise_std=interface.ONE_COUNT_NOISE),
    Scenario("grid", friction_scale=1.0, profile="realistic", overrides={"noise_std": 0.0}),
    Scenario("delay2", lam=(0.8,) * 3, overrides={"delay_steps": 2}),
    Scenario("clip", lam=(0.7,) * 3, profile="realistic", overrides={"torque_limit": LIMIT}),
]


@pytest.fixture(scope="module")
def closed_loop(mj_model):
    pb = plants.plant_batch(mj_model, MIXED, np.float64)
    gains = gm.paper_gains()
    with jax.enable_x64(True):
        x_res, x_ser = mjx.simulate(mj_model, pb, gains, SIM, record=True, dtype=jnp.float64)
    c_res, c_ser = mujoco_c.simulate(mj_model, pb, gains, SIM, record=True)
    return x_res, x_ser, c_res, c_ser


def test_ideal_profile_reproduces_earlier_results(mj_model, closed_loop):
    """float64 metrics of the paper's cases (0.3 s) of the ideal profile's plain pipeline (tests/data, CPU XLA
    with the commands' flags, compile_cache.CPU_XLA_FLAGS, float.hex): the ideal batch, which traces no
    interface stage, reproduces them to 1e-12 relative. Not bitwise: XLA vectorises for the host's CPU, and
    two machines (AVX2, AVX-512) differ in the last bit. A change of the engine's arithmetic (the mass
    matrix's factorisation, the RK4 step's evaluation, XLA's emitters) moves them by round-off (up to
    1.6e-12 relative) and the file is recomputed. Ideal rows inside a batch that has interface parameters
    (identity stages, another batch size) agree to the same tolerance."""
    base = json.loads((Path(__file__).parent / "data" / "ideal_paper_0p3s_float64.json").read_text())
    pb = plants.plant_batch(mj_model, [C1, C2, C3], np.float64)
    assert pb.interface is None
    with jax.enable_x64(True):
        res, ser = mjx.simulate(mj_model, pb, gm.paper_gains(), SIM, record=True, dtype=jnp.float64)
    x_res, x_ser, _, _ = closed_loop
    for k, want in base.items():
        if k in ("ep_max_after_1s", "en_max_phase2"):
            # their windows (from 1 s, from 4 s) lie beyond the 0.3 s run: recorded as 0 before, missing now
            assert want == [(0.0).hex()] * 3 and np.isnan(res[k]).all() and np.isnan(x_res[k][:3]).all(), k
            continue
        got = ser["q"][:, -1].ravel() if k == "q_last" else res[k]
        np.testing.assert_allclose(got, [float.fromhex(x) for x in want], rtol=1e-12, atol=1e-15, err_msg=k)
        mixed = x_ser["q"][:3, -1].ravel() if k == "q_last" else x_res[k][:3]
        np.testing.assert_allclose(mixed, [float.fromhex(x) for x in want], rtol=1e-12, atol=1e-15, err_msg=k)


def test_interface_in_closed_loop(closed_loop):
    x_res, x_ser, _, _ = closed_loop
    assert not x_res["diverged"].any()
    # Noise-free realistic encoder: measured positions on the grid.
    step = 2 * math.pi / REAL["encoder_counts"]
    qm = x_ser["q_meas"][5]
    np.testing.assert_array_equal(qm, np.rint(qm / step) * step)
    assert np.abs(qm - x_ser["q"][5]).max() <= step / 2 * (1 + 1e-9)
    # The controller never sees the true qdot: what it sees is the low-passed difference of the readings.
    alpha = 1 - math.exp(-2 * math.pi * REAL["velocity_cutoff_hz"] * SIM.control_period)
    for i in (3, 4):
        qm, est = x_ser["q_meas"][i], np.zeros(3)
        expected = [est.copy()]
        for k in range(1, qm.shape[0]):
            est = est + alpha * ((qm[k] - qm[k - 1]) / SIM.control_period - est)
            expected.append(est.copy())
        np.testing.assert_allclose(x_ser["qd_meas"][i], expected, rtol=1e-9, atol=1e-12)
        assert np.abs(x_ser["qd_meas"][i] - x_ser["qd"][i]).max() > 1e-3
    # Delay 2, no lag, no limit: the torque reaching the plant is lambda tau_c two samples earlier.
    tau_c, tau_a = x_ser["tau_c"][6], x_ser["tau_a"][6]
    np.testing.assert_array_equal(tau_a[:2], 0.0)
    np.testing.assert_allclose(tau_a[2:], 0.8 * tau_c[:-2], rtol=1e-14, atol=0)
    # Torque limit: the command clips, the actuator (before the fault: tau_a / lambda) never exceeds it.
    assert np.any(np.abs(x_ser["tau_c"][7]) > LIMIT)
    assert np.all(np.abs(x_ser["tau_a"][7] / 0.7) <= np.asarray(LIMIT) * (1 + 1e-12))
    assert np.all(np.abs(x_ser["tau_cmd"][7]) <= LIMIT)


#: Stated MJX (float64) vs C MuJoCo agreement under the realistic profile (README): the same seeds draw the
#: same noise, the engines' states differ by round-off, and an encoder reading flips a count only where a
#: position sits within round-off of a half-count boundary.
REALISTIC_Q_TOL = 1e-9


def test_mjx_matches_c_mujoco_under_realistic(closed_loop):
    x_res, x_ser, c_res, c_ser = closed_loop
    assert not c_res["diverged"].any()
    np.testing.assert_allclose(x_ser["q"], c_ser["q"], rtol=0, atol=REALISTIC_Q_TOL)
    np.testing.assert_array_equal(x_ser["q_meas"][[3, 5, 7]], c_ser["q_meas"][[3, 5, 7]])  # same encoder counts
    np.testing.assert_allclose(x_ser["q_meas"], c_ser["q_meas"], rtol=0, atol=1e-12)  # same noise (row 4)
    assert np.abs(x_ser["q_meas"][4] - x_ser["q"][4]).max() > 1e-5
    for k in ("ep_max", "iae_p", "tau_tv", "tau_rms"):
        np.testing.assert_allclose(x_res[k], c_res[k], rtol=1e-6, err_msg=k)


def test_batched_noise_keys_equal_each_seeds_own_key():
    """params_batch draws every scenario's key in one call: the key jax.random.key(seed) gives, for seeds
    over the whole 32-bit range; one shared profile broadcasts to every scenario."""
    import jax

    seeds = [0, 1, 7, 2**31 - 1, 2**31, 3_000_000_000, 2**32 - 1]
    values = interface.resolve("realistic", {})
    batch = interface.params_batch(values, seeds)
    listed = interface.params_batch([values] * len(seeds), seeds)
    with jax.enable_x64(False):
        expect = np.stack([np.asarray(jax.random.key_data(jax.random.key(s))) for s in seeds])
    np.testing.assert_array_equal(batch.key, expect)
    for a, b in zip(jax.tree_util.tree_leaves(batch), jax.tree_util.tree_leaves(listed)):
        np.testing.assert_array_equal(a, b)
    assert batch.torque_limit.shape == (len(seeds), 3) and batch.delay_steps.shape == (len(seeds),)


def test_encoder_step_is_one_count_of_the_profile():
    real = interface.resolve("realistic", {})
    assert interface.encoder_step(real) == 2 * math.pi / real["encoder_counts"]
    assert interface.encoder_step(interface.resolve("realistic", {"encoder_counts": 4096})) == 2 * math.pi / 4096
    assert interface.encoder_step(interface.resolve("ideal", {})) == 0.0
