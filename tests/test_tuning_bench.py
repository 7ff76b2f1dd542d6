"""``asmc bench --tuning``: bad sizes are one-line errors before anything is compiled, and the record's
rates follow from its own timings."""

import pytest

from asmc_jax import cli


@pytest.mark.parametrize("argv, message", [
    (["--tune-batch", "0"], "bench.tune_batch: must be an integer >= 1, got 0"),
    (["--tune-horizon", "-1"], "bench.tune_horizon: must be > 0, got -1.0"),
    (["--config", "nosuch"], "--config 'nosuch' is neither a file nor one of"),
])
def test_bad_tuning_bench_input_is_one_line(argv, message, tmp_path, capsys):
    assert cli.main(["bench", "--tuning", "--out", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_tuning_bench_record(mj_model, monkeypatch):
    """The record's rates follow from its own timings; the step is a stand-in (the tuning loss itself is
    tested in tests/test_tuning.py), so nothing of the rollout is compiled here."""
    import dataclasses

    import jax.numpy as jnp

    from asmc_jax import data, tuning
    from asmc_jax.tuning import benchmark

    def stand_in(theta, data, spec):
        return jnp.sum(theta), 2 * theta, {"bad": jnp.zeros(data.norm.shape[0], bool)}

    monkeypatch.setattr(benchmark, "loss_and_grad", stand_in)
    cfg = dataclasses.replace(tuning.load_config(data.config_path("smoke")), integrator="euler")
    r = benchmark.measure(mj_model, cfg, "forward", 3, 0.05, repeats=1, log=lambda m: None)
    assert r["grad_finite"] and r["n_diverged"] == 0 and r["batch"] == 3 and r["gradient"] == "forward"
    assert r["scenario_s_per_s"] == pytest.approx(3 * 0.05 / r["s_per_iteration"])
    assert r["physics_steps_per_s"] == pytest.approx(3 * 50 * 2 / r["s_per_iteration"])
    assert r["compile_and_first_s"] > 0 and r["s_per_iteration"] > 0
