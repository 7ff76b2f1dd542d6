"""``asmc bench --tuning``: bad sizes are one-line errors before anything is compiled, and the record's
timings and rates against a closed form."""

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
    """The record against a closed form: the timed step is a stand-in on a clock the test controls (each call
    "takes" a known time), so the compile-and-first time, the best of the repeats, the rates, the diverged
    count and the finiteness of the gradient are exact. Nothing of the rollout is compiled (the loss
    itself is tested in tests/test_tuning.py); the stand-in checks what the harness hands it."""
    import dataclasses
    import types

    import jax
    import jax.numpy as jnp
    import numpy as np

    from asmc_jax import data, tuning
    from asmc_jax.tuning import benchmark

    now = [0.0]
    takes = iter([5.0, 0.4, 0.25, 0.3])  # seconds: the first call, then each repeat
    seen = {}

    def tick(theta):
        now[0] += next(takes)
        return np.asarray(now[0], theta.dtype)

    def stand_in(theta, data, spec):
        seen.update(gradient=spec.gradient, horizon=spec.sim.horizon, n=data.norm.shape[0], shape=theta.shape)
        # the loss comes from the clock, so every call runs it (a jitted stand-in traces once)
        loss = jax.pure_callback(tick, jax.ShapeDtypeStruct((), theta.dtype), theta)
        grad = theta.at[0, 0].set(jnp.nan)
        return loss, grad, {"bad": jnp.arange(data.norm.shape[0]) == 1}

    monkeypatch.setattr(benchmark, "loss_and_grad", stand_in)
    monkeypatch.setattr(benchmark, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))
    cfg = dataclasses.replace(tuning.load_config(data.config_path("smoke")), integrator="euler")
    r = benchmark.measure(mj_model, cfg, "forward", 3, 0.05, repeats=3, log=lambda m: None)
    assert seen == {"gradient": "forward", "horizon": 0.05, "n": 3, "shape": (4, 3)}
    assert (r["batch"], r["horizon_s"], r["gradient"], r["controller"]) == (3, 0.05, "forward", "asmc")
    assert r["compile_and_first_s"] == 5.0 and r["s_per_iteration"] == 0.25  # the best repeat, not the first
    assert r["scenario_s_per_s"] == pytest.approx(3 * 0.05 / 0.25)  # 0.6
    assert r["physics_steps_per_s"] == pytest.approx(3 * 50 * 2 / 0.25)  # 50 control steps x 2 substeps
    assert r["n_diverged"] == 1 and r["grad_finite"] is False
