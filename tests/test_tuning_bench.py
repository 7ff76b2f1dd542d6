"""``asmc bench --tuning``: bad sizes are one-line errors before anything is compiled, and the record's
rates follow from its own timings (a 1-scenario x 0.05 s forward-mode iteration, float32)."""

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


def test_tuning_bench_record(mj_model):
    import dataclasses

    from asmc_jax import data, tuning
    from asmc_jax.tuning.benchmark import measure

    cfg = dataclasses.replace(tuning.load_config(data.config_path("smoke")), integrator="euler")
    r = measure(mj_model, cfg, "forward", 1, 0.05, repeats=1, log=lambda m: None)
    assert r["grad_finite"] and r["n_diverged"] == 0
    assert r["scenario_s_per_s"] == pytest.approx(0.05 / r["s_per_iteration"])
    assert r["physics_steps_per_s"] == pytest.approx(50 * 2 / r["s_per_iteration"])
    assert r["compile_and_first_s"] > r["s_per_iteration"] > 0
