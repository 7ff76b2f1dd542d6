"""Min-max tuning (``TuneConfig.worst_case_every``): a worst-case search of the current gains replaces the first
training scenarios every few iterations. Bad settings are one-line errors; the scenarios put in are the ones
the search found (an independent run of the driver on them gives the search's ep_max after 1 s), under the
replaced scenarios' noise seeds; the searches' rollouts are counted; a run interrupted between searches and
resumed is bitwise the uninterrupted one; an ordinary config's file is what it always was."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax import tuning as tn
from asmc_jax.drivers import mjx
from asmc_jax.errors import InputError
from asmc_jax.scenario import plants
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.tuning import cmaes, gradient
from asmc_jax.tuning.batches import with_worst_cases

#: 4 training scenarios (2 with constant faults) x 1.2 s of semi-implicit Euler (the window of ep_max after
#: 1 s is 1 to 1.2 s), ideal profile, the paper's law; a search of 2 starts x 2 steps before iterations 0 and 2.
#: 4 validation scenarios too: one batch shape, so validation runs the training batch's compiled evaluation.
BASE = dict(seed=0, n_train=4, n_val=4, horizon=1.2, integrator="euler", iterations=3, profile="ideal",
            transform="log", val_every=1, time_chunk_steps=60, method="trust-region",
            sampling={"fault_time_range": [0.2, 0.8]})
MINMAX = dict(worst_case_every=2, worst_case_count=2, worst_case_starts=2, worst_case_steps=2)


@pytest.mark.parametrize("over, message", [
    (dict(worst_case_every=-1), "tune.worst_case_every: must be an integer >= 0, got -1"),
    (dict(worst_case_every=1.5), "tune.worst_case_every: must be an integer >= 0"),
    (dict(worst_case_count=3), "tune.worst_case_count: must be at most the 2 training scenarios"),
    (dict(worst_case_starts=1),
     "tune.worst_case_count: must be at most worst_case_starts = 1"),
    (dict(worst_case_every=1, worst_case_steps=0), "tune.worst_case_steps: must be an integer >= 1, got 0"),
    (dict(worst_case_every=1, horizon=1.0), "tune.horizon: must exceed 1 s for the worst-case search"),
    (dict(worst_case_every=1, sampling={"scale_range": [1.0, 1.0]}),
     "tune.sampling: the box of the worst-case search: worst-case.box.mass_scale"),
])
def test_bad_minmax_settings_are_one_line_errors(over, message):
    with pytest.raises(InputError) as exc:
        tn.TuneConfig.from_json({**BASE, **MINMAX, **over})
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_an_ordinary_config_is_written_as_before():
    assert not any(k.startswith("worst_case") for k in tn.TuneConfig.from_json(BASE).to_json())
    cfg = tn.TuneConfig.from_json({**BASE, **MINMAX})
    assert tn.TuneConfig.from_json(cfg.to_json()) == cfg


def test_cmaes_refuses_a_minmax_config_before_anything(mj_model, tmp_path):
    with pytest.raises(InputError, match="tune-cmaes: worst_case_every: min-max tuning is asmc tune's"):
        cmaes.run(tn.TuneConfig.from_json({**BASE, **MINMAX}), mj_model, tmp_path / "c")
    assert not (tmp_path / "c").exists()


def test_worst_cases_replace_the_first_scenarios_under_their_seeds():
    batch = [Scenario(name=f"train{i}", profile="realistic", seed=10 + i) for i in range(4)]
    worst = [Scenario(name=f"worst{k}", lam=(0.5, 0.6, 0.7), profile="ideal", seed=0) for k in range(2)]
    got = with_worst_cases(batch, worst)
    assert [s.name for s in got] == ["worst0", "worst1", "train2", "train3"]
    assert [s.seed for s in got] == [10, 11, 12, 13] and all(s.profile == "realistic" for s in got)
    assert got[0].lam == (0.5, 0.6, 0.7)


def _strip(record):
    out = {k: v for k, v in record.items() if k not in ("timing_s", "resumed_at_iterations", "command", "commit")}
    out["history"] = [{k: v for k, v in e.items() if k != "elapsed_s"} for e in out["history"]]
    return out


def test_minmax_trains_on_the_worst_cases_found_and_resumes_bitwise(mj_model, tmp_path):
    cfg = tn.TuneConfig.from_json({**BASE, **MINMAX})
    # one prepared problem (its programs and the search's compiled once) for the three runs
    quiet = dict(log=lambda m: None, problem=gradient.prepare(cfg, mj_model, programs=gradient.loop_programs))
    rec = gradient.run(cfg, mj_model, tmp_path / "a", **quiet)
    hist = rec["history"]
    assert ["worst_case" in h for h in hist[:3]] == [True, False, True]
    theta_size = 12  # the paper's law: b, h, psi, sigma per joint
    searched = hist[2]["worst_case"]["rollouts"]
    assert searched >= 3 * 2 * 7  # (steps + 1) x starts x varied values (lambda, masses, friction) at least
    assert hist[0]["rollouts"] == cfg.n_train * theta_size + hist[0]["worst_case"]["rollouts"]
    assert hist[2]["rollouts"] - hist[1]["rollouts"] > searched  # the tuner's own spending beside the search's
    # the scenarios put in are those the search found: the driver, run on them under the gains of that
    # iteration, gives the search's ep_max after 1 s (float32, as the search)
    for h in (hist[0], hist[2]):
        found = [Scenario.from_json(s, i) for i, s in enumerate(h["worst_case"]["scenarios"])]
        assert [s.name for s in found] == ["worst0", "worst1"] and all(s.fault_time == 0 for s in found)
        gains = tn.GainSpace.from_ranges(cfg.ranges).gains(tn.theta_from_gains(h["gains"]))
        again, _ = mjx.simulate(mj_model, plants.plant_batch(mj_model, found, np.float32), gains, cfg.sim(),
                                dtype=jnp.float32)
        np.testing.assert_allclose(again["ep_max_after_1s"], h["worst_case"]["ep_max_after_1s"], rtol=2e-3)
        assert min(h["worst_case"]["ep_max_after_1s"]) > 0
    # the training batch holds them: the worst training scenario is named from it
    names = {"worst0", "worst1", "train2", "train3"}
    assert all(h["worst_scenario"]["name"] in names for h in hist[:3])

    def stop_after(i):
        if i == 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        gradient.run(cfg, mj_model, tmp_path / "b", on_iteration=stop_after, **quiet)
    saved = json.loads((tmp_path / "b" / "history.json").read_text())
    assert saved["outcome"] == "interrupted" and len(saved["history"]) == 1
    resumed = gradient.run(cfg, mj_model, tmp_path / "b", resume=True, **quiet)
    assert _strip(resumed) == _strip(rec)
