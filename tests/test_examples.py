"""The example scripts in sweeps/ and tuning/, run as a user runs them (imported from their files)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from asmc_jax import data
from asmc_jax.control import gains as gm
from asmc_jax.drivers import mjx
from asmc_jax.scenario import plants
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim.step import SimConfig

ROOT = Path(__file__).resolve().parents[1]


def _load(relpath: str):
    spec = importlib.util.spec_from_file_location(Path(relpath).stem, ROOT / relpath)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_elbow_margin_against_a_direct_run(mj_model):
    """The example's table (chunked driver, one batch) equals a separate run of the same two plants (the
    driver's time-chunked path), and its margin is the one those direct runs give: at 1 mm over 1.2 s the
    elbow at lambda_2 = 0.2 loses the path and at lambda_2 = 1 tracks, so the margin is lambda_2 = 1."""
    ex = _load("sweeps/elbow_margin.py")
    lam2, table, margins = ex.elbow_margin(2, 1.2, controllers=("asmc",), profiles=("ideal",), tol=1e-3)
    np.testing.assert_allclose(lam2, [0.2, 1.0])
    runs = [Scenario(name=f"lam2_{x}", lam=(1.0, x, 1.0), profile="ideal", seed=0) for x in (0.2, 1.0)]
    direct, _ = mjx.simulate(mj_model, plants.plant_batch(mj_model, runs), gm.default_gains("asmc"),
                             SimConfig(horizon=1.2), chunk_seconds=0.4)
    ep = direct["ep_max_after_1s"]
    assert not direct["diverged"].any() and ep[0] > 2e-3 and ep[1] < 0.5e-3, ep  # clear of the 1 mm line
    # float32, another batch layout and time chunking: round-off of ~1e-7 grows at the stick-slip transitions
    # of this weak elbow (docs/engines.md), measured 1.2e-4 relative here
    np.testing.assert_allclose(table["asmc", "ideal"], ep, rtol=1e-3)
    assert margins == {("asmc", "ideal"): 1.0}


def test_elbow_margin_rejects_a_horizon_before_the_metric_window(capsys):
    ex = _load("sweeps/elbow_margin.py")
    with pytest.raises(SystemExit) as stop:
        ex.main(["--n", "3", "--horizon", "0.5"])
    assert stop.value.code == 2
    assert "--horizon > 1 s" in capsys.readouterr().err


def test_tune_from_script_changes_the_packaged_config(tmp_path, monkeypatch, capsys):
    """The script hands gradient.run the packaged config with exactly its own changes (no compile here: the
    loop itself is tested in test_tuning)."""
    ex = _load("tuning/tune_from_script.py")
    seen = {}

    def fake_run(cfg, mj_model, out_dir, **kw):
        seen.update(cfg=cfg, out=out_dir, nq=mj_model.nq)
        gains = gm.paper_gains("tanh").to_json()
        return {"outcome": "finished", "history": [{}], "final_gains": gains}

    monkeypatch.setattr(ex.gradient, "run", fake_run)
    assert ex.main(["--config", "smoke", "--seed", "7", "--iterations", "2", "--out", str(tmp_path)]) == 0
    packaged = json.loads(data.config_path("smoke").read_text())
    cfg = seen["cfg"]
    assert (cfg.seed, cfg.iterations, cfg.horizon) == (7, 2, packaged["horizon"])
    assert (cfg.n_train, cfg.profile) == (packaged["n_train"], packaged["profile"])
    assert seen["out"] == tmp_path and seen["nq"] == 3
    assert "b     15, 15, 15" in capsys.readouterr().out
