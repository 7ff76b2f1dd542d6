"""The series format: both engines record the declared names; a run's file reads back as written."""

import numpy as np
import pytest

from asmc_jax.control import gains as gm
from asmc_jax.drivers import mjx, mujoco_c
from asmc_jax.scenario import plants, scenarios
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import series
from asmc_jax.sim.step import SimConfig

#: Four plants over 100 control steps (one time chunk): the ideal batch's MJX program is the one of
#: tests/test_rollout.py's short batch (four ideal plants, chunks of 100 steps), shared through the on-disk
#: compilation cache.
SIM = SimConfig(horizon=0.1)
CASES = scenarios.paper_cases() + [Scenario("late", lam=(0.6, 0.6, 0.6), fault_time=0.05)]


@pytest.mark.parametrize("profile", ["ideal", "realistic"])
@pytest.mark.parametrize("engine", ["mjx", "mujoco"])
def test_engines_record_the_declared_names(mj_model, engine, profile):
    cases = [c.with_interface(profile) for c in CASES]
    pb = plants.plant_batch(mj_model, cases, np.float64)
    simulate = mjx.simulate if engine == "mjx" else mujoco_c.simulate
    _, rec = simulate(mj_model, pb, gm.paper_gains(), SIM, record=True)
    assert set(rec) == set(series.NAMES)
    for k in series.NAMES:
        assert np.shape(rec[k]) == (len(cases),) + series.shape(k, SIM.n_steps), k


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    batch = {k: rng.normal(size=(2,) + series.shape(k, 5)) for k in series.NAMES}
    meta = [{"gain_b": np.full(3, 15.0), "gain_h": np.full(3, 0.1), "lam": np.ones(3), "fault_time": np.float64(1.0),
             "torque_limit": np.full(3, np.inf), "profile": np.str_("ideal"), "controller": np.str_("asmc")}] * 2
    paths = series.save_batch(tmp_path, ["a", "b"], "mjx", batch, meta)
    assert paths == [tmp_path / "a_mjx.npz", tmp_path / "b_mjx.npz"]
    back = series.load(paths[1])
    assert list(back) == list(series.NAMES) + list(meta[1])
    for k in series.NAMES:
        np.testing.assert_array_equal(back[k], batch[k][1])
    assert str(back["profile"]) == "ideal"
    assert series.checked(back)["controller"] == "asmc"


def test_measured_series_are_optional(tmp_path):
    run = {k: np.zeros(series.shape(k, 4)) for k in series.NAMES if k not in series.MEASURED}
    series.save(tmp_path / "old.npz", run)
    assert set(series.load(tmp_path / "old.npz")) == set(run)
    del run["tau_a"]
    with pytest.raises(ValueError, match="tau_a"):
        series.save(tmp_path / "bad.npz", run)


def test_load_refuses_a_foreign_file(tmp_path):
    np.savez(tmp_path / "x.npz", t=np.arange(4.0))
    with pytest.raises(ValueError, match="not a saved run: missing key"):
        series.load(tmp_path / "x.npz")
    run = {k: np.zeros(series.shape(k, 4)) for k in series.NAMES}
    run["q"] = np.zeros((4, 2))
    series.save(tmp_path / "y.npz", run)
    with pytest.raises(ValueError, match="'q' has shape"):
        series.load(tmp_path / "y.npz")
    with pytest.raises(ValueError, match="no such file"):
        series.load(tmp_path / "none.npz")
