"""Interruptible, resumable tuning: ``asmc tune`` and ``asmc tune-cmaes`` save as they go and on Ctrl-C
or SIGTERM, and ``--resume`` continues bitwise; folders holding another run, or a checkpoint of another
config, are refused with one line before anything is compiled.

Cost: the ``asmc tune`` tests run a small compiled stand-in for the MJX train step (whose compilation
alone takes about a minute on 2 CPU cores; the MJX step's own determinism is tested in test_tuning). The
CMA-ES tests run MJX on a tiny float32 problem (2 scenarios x 0.1 s, semi-implicit Euler, population 2):
one forward and one population compilation between them.
"""

import dataclasses
import functools
import json
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from asmc_jax import tuning as tn
from asmc_jax.errors import InputError
from asmc_jax.model import robot
from asmc_jax.plots import tuning as tuning_plots
from asmc_jax.run_folder import comparable
from asmc_jax.tuning import cmaes
from asmc_jax.tuning import gradient as tune

SAMPLING = {"lam_lo": 0.3, "scale_range": [0.8, 1.2], "friction_range": [0.5, 2.0], "fault_time_range": [0.02, 0.08]}
QUIET = dict(log=lambda m: None)


def _config(**over):
    base = dict(seed=5, n_train=2, n_val=2, profile="ideal", horizon=0.1, iterations=4, lr=0.05, time_chunk_steps=50,
                val_every=1, dtype="float32", sampling=SAMPLING, integrator="euler", method="adam")
    base.update(over)
    return tn.TuneConfig.from_json(base)


def _strip(record: dict) -> dict:
    """A record without what differs between an uninterrupted and a resumed run (timings, the resumes)."""
    drop = {"timing_s", "wall_s", "resumed_at_iterations", "resumed_at_generations", "command", "commit"}
    out = {k: v for k, v in record.items() if k not in drop}
    for key in ("history", "generations"):  # each entry's wall time so far
        if key in out:
            out[key] = [{k: v for k, v in e.items() if k != "elapsed_s"} for e in out[key]]
    return out


def _interrupt_after(k):
    def hook(i):
        if i == k:
            raise KeyboardInterrupt
    return hook


def _read(path):
    return json.loads(path.read_text())


# ------------------------------------------------------------------------------- fake steps, no compile


@pytest.fixture
def fake(monkeypatch):
    """A deterministic, compiled stand-in for the train step (optax Adam, as the real one, on a smooth fake
    gradient: the resumed run feeds the restored state to a compiled step as the real run does) and a
    validation loss least at iteration 2, so that the best and the last gains differ."""

    @functools.partial(jax.jit, static_argnames=("spec", "lr", "clip"))
    def fake_step(theta, opt_state, data, lo, hi, spec, lr, clip):
        grad = jnp.sin(3.0 * theta) + 0.5
        updates, opt_state = tune.make_optimizer(lr, clip).update(grad, opt_state, theta)
        theta_next = jnp.clip(optax.apply_updates(theta, updates), lo, hi)
        return theta_next, opt_state, jnp.sum(jnp.cos(theta)), optax.global_norm(grad), {"bad": jnp.zeros(2, bool)}

    at = {}

    def fake_eval(theta, data, spec):
        return {"loss": jnp.sum((theta - at[2]) ** 2), "bad": np.zeros(2, bool)}

    monkeypatch.setattr(tune, "train_step", fake_step)
    monkeypatch.setattr(tune, "eval_fn", fake_eval)
    cfg = _config(iterations=7, lr=0.2)

    def problem():
        return tune.Problem(cfg, tn.LossSpec.from_config(cfg), jnp.float32, None, None,
                            tn.theta_from_gains(cfg.initial_gains), cfg.space(), np.ones(3), [], [])

    # where the fake optimiser is after 2 updates: the validation loss is least at iteration 2
    theta = jnp.asarray(problem().space.project(jnp.asarray(problem().theta0, jnp.float32)))
    state = tune.make_optimizer(cfg.lr, cfg.clip).init(theta)
    lo, hi = jnp.asarray(cfg.space().lo, jnp.float32), jnp.asarray(cfg.space().hi, jnp.float32)
    for _ in range(2):
        theta, state, *_ = fake_step(theta, state, None, lo, hi, None, cfg.lr, cfg.clip)
    at[2] = theta
    return cfg, problem


def test_interrupted_fake_run_leaves_a_usable_folder_and_resumes_bitwise(mj_model, tmp_path, fake):
    from asmc_jax.control import gains as gm

    cfg, problem = fake
    ref = tune.run(cfg, mj_model, tmp_path / "ref", problem=problem(), **QUIET)
    assert ref["outcome"] == "finished" and ref["best"]["iteration"] == 2 and ref["best"]["by"] == "val_loss"
    assert ref["final_gains"] == ref["history"][2]["gains"] != ref["last_gains"] == ref["history"][-1]["gains"]
    assert _read(tmp_path / "ref" / "gains.json") == ref["final_gains"]
    assert _read(tmp_path / "ref" / "last_gains.json") == ref["last_gains"]

    out = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        tune.run(cfg, mj_model, out, problem=problem(), on_iteration=_interrupt_after(1), **QUIET)
    rec = _read(out / "history.json")  # Ctrl-C after 2 iterations: history, gains, checkpoint
    assert rec["outcome"] == "interrupted" and rec["stopped_at_iteration"] == 2
    assert [h["iteration"] for h in rec["history"]] == [0, 1]
    assert _strip(rec)["history"] == _strip(ref)["history"][:2]
    gm.load_gains(str(out / "gains.json"))
    gm.load_gains(str(out / "last_gains.json"))
    assert (out / tune.CHECKPOINT).is_file()
    with pytest.raises(InputError, match="already holds a run"):
        tune.run(cfg, mj_model, out, problem=problem(), **QUIET)

    (out / ".history.json.killed.tmp").write_text("{")  # a write killed midway
    # stopped again (by SIGTERM this time), then resumed to the end
    def term(i):
        if i == 4:
            os.kill(os.getpid(), signal.SIGTERM)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        tune.run(cfg, mj_model, out, problem=problem(), resume=True, on_iteration=term, **QUIET)
    assert _read(out / "history.json")["stopped_at_iteration"] == 5
    assert not list(out.glob(".*.tmp"))
    assert signal.getsignal(signal.SIGTERM) is before  # the run's handler is gone again
    done = tune.run(cfg, mj_model, out, problem=problem(), resume=True, **QUIET)
    assert _strip(done) == _strip(ref) and done["resumed_at_iterations"] == [2, 5]
    elapsed = [h["elapsed_s"] for h in done["history"]]  # the wall-time clock continues across both resumes
    assert len(elapsed) == len(ref["history"]) and all(0 < a <= b for a, b in zip(elapsed, elapsed[1:]))
    assert _read(out / "history.json") == comparable(done)
    # a complete run resumes to itself
    assert tune.run(cfg, mj_model, out, problem=problem(), resume=True, **QUIET) == _read(out / "history.json")


def test_periodic_checkpoints_and_time_budget_resume(mj_model, tmp_path, fake):
    cfg, problem = fake
    ref = tune.run(cfg, mj_model, tmp_path / "ref", problem=problem(), **QUIET)
    seen = []

    def look(i):  # after iteration i: the state saved at i + 1 = 3 (every 3 iterations)
        if (tmp_path / "a" / tune.CHECKPOINT).exists():
            seen.append((i, _read(tmp_path / "a" / "history.json")["outcome"],
                         len(_read(tmp_path / "a" / "history.json")["history"])))
    tune.run(cfg, mj_model, tmp_path / "a", problem=problem(), checkpoint_every=3, on_iteration=look, **QUIET)
    assert seen[0] == (2, "in progress", 3)

    budget = tune.run(cfg, mj_model, tmp_path / "b", problem=problem(), max_seconds=0.0, **QUIET)
    assert budget["outcome"] == "time budget" and budget["history"][-1]["grad_norm"] is None
    done = tune.run(cfg, mj_model, tmp_path / "b", problem=problem(), resume=True, **QUIET)
    assert _strip(done) == _strip(ref)


def test_nonfinite_first_loss_with_figures(mj_model, tmp_path, monkeypatch):
    """A NaN loss at iteration 0: outcome non-finite, the initial gains, the files and the figure, no crash."""
    monkeypatch.setattr(tune, "train_step", lambda theta, opt_state, *a: (
        theta, opt_state, jnp.asarray(jnp.nan), jnp.asarray(1.0), {"bad": np.zeros(2, bool)}))
    monkeypatch.setattr(tune, "eval_fn", lambda theta, data, spec: {"loss": jnp.asarray(1.0), "bad": np.zeros(2, bool)})
    cfg = _config()
    prob = tune.Problem(cfg, tn.LossSpec.from_config(cfg), jnp.float32, None, None,
                        tn.theta_from_gains(cfg.initial_gains), cfg.space(), np.ones(3), [], [])
    rec = tune.run(cfg, mj_model, tmp_path, log=lambda m: None, problem=prob)
    tuning_plots.loss_figure(rec, tmp_path / "loss.png")  # what asmc tune draws from the record
    assert rec["outcome"] == "non-finite" and rec["best"] is None
    assert _read(tmp_path / "gains.json") == _read(tmp_path / "last_gains.json")
    for k in ("b", "h", "psi", "sigma"):  # the initial gains (through float32)
        np.testing.assert_allclose(_read(tmp_path / "gains.json")[k], cfg.initial_gains[k], rtol=1e-6)
    assert (tmp_path / "loss.png").stat().st_size > 0 and (tmp_path / tune.CHECKPOINT).is_file()


def test_best_entry_by_validation_then_training_loss():
    h = [{"iteration": 0, "loss": 3.0, "val_loss": 2.0}, {"iteration": 1, "loss": 1.0},
         {"iteration": 2, "loss": 2.0, "val_loss": 1.0}, {"iteration": 3, "loss": 0.5, "val_loss": 1.0},
         {"iteration": 4, "loss": None, "val_loss": 0.1}]
    best, by = tune.best_entry(h)
    assert best["iteration"] == 3 and by == "val_loss"  # the later on a tie; a non-finite training loss never
    best, by = tune.best_entry([{"iteration": 0, "loss": 2.0, "val_loss": float("nan")}, {"iteration": 1, "loss": 1.0}])
    assert best["iteration"] == 1 and by == "loss"
    assert tune.best_entry([{"iteration": 0, "loss": None}]) == (None, None)


# ------------------------------------------------------------------ folder checks, before any compiling


def test_cli_refuses_folders_before_compiling(tmp_path, capsys):
    from asmc_jax import cli, data

    smoke = tn.load_config(data.config_path("smoke"))
    other = tmp_path / "other"
    other.mkdir()
    (other / "history.json").write_text("{}")
    cases = [
        (["tune", "--config", "smoke", "--out", str(other)], "already holds a run (history.json); pass --resume"),
        (["tune", "--config", "smoke", "--out", str(other), "--resume"], "history.json but no checkpoint.npz"),
        (["tune", "--config", "smoke", "--out", "/etc/passwd/x"], "is a file, not a folder"),
        (["tune-cmaes", "--config", "smoke", "--out", str(other / "history.json")], "is a file; give a folder"),
        (["tune", "--config", "smoke", "--out", str(tmp_path / "t"), "--checkpoint-every", "0"], "checkpoint_every"),
    ]
    saved = tmp_path / "saved"
    model = robot.load_model()
    tune.folder(saved, dataclasses.replace(smoke, seed=9), model).write_checkpoint(
        {"outcome": "interrupted", "next_iteration": 1, "history": []})
    cases.append((["tune", "--config", "smoke", "--out", str(saved), "--resume"], "differs in seed"))
    cases.append((["tune", "--config", "smoke", "--out", str(saved), "--resume", "--seed", "9", "--iterations", "3"],
                  "differs in iterations"))
    cases.append((["tune-cmaes", "--config", "smoke", "--out", str(saved), "--resume", "--seed", "9"],
                  "checkpoint.npz belongs to a run of asmc tune, not tune-cmaes"))
    cmaes_dir = tmp_path / "cma"
    cmaes.folder(cmaes_dir, smoke, model, 60, None, 0.3).write_checkpoint(
        {"outcome": "interrupted", "next_generation": 1, "generations": [], "best": None})
    cases.append((["tune-cmaes", "--config", "smoke", "--out", str(cmaes_dir)], "already holds a run (checkpoint.npz)"))
    cases.append((["tune-cmaes", "--config", "smoke", "--out", str(cmaes_dir), "--resume", "--popsize", "6"],
                  "differs in popsize"))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / tune.CHECKPOINT).write_bytes(b"PK\x03\x04 truncated")
    cases.append((["tune", "--config", "smoke", "--out", str(tmp_path / "broken"), "--resume"], "cannot be read"))
    for argv, message in cases:
        capsys.readouterr()
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and err.startswith("asmc: error: "), (argv, err)
    assert not (tmp_path / "t").exists()


# --------------------------------------------------------------------------- compiled: a tiny MJX problem


def test_prepare_compiles_every_program_the_loop_runs(mj_model, tmp_path, method="trust-region"):
    # prepare compiles the loop's programs with the normalisation's (at once, on several cores): the loop then
    # traces none of them again (a rollout program takes seconds to trace; the small helpers far less)
    cfg = _config(method=method, n_train=3, n_val=3, iterations=2)
    prob = tune.prepare(cfg, mj_model, programs=tune.loop_programs)
    slow = []

    def listener(event, duration, **_):
        if event == "/jax/core/compile/jaxpr_trace_duration" and duration > 1.0:
            slow.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        rec = tune.run(cfg, mj_model, tmp_path / "t", problem=prob, log=lambda m: None)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert rec["outcome"] in ("finished", "converged") and slow == []


def test_cmaes_whose_samples_are_all_worse_keeps_the_start(mj_model, tmp_path):
    # one generation of two samples drawn at the largest step size, far from the start: both are worse, and
    # gains.json is the start, not the better of two bad samples
    cfg = _config()
    rec = cmaes.run(cfg, mj_model, tmp_path / "c", generations=1, popsize=2, sigma0=cmaes.SIGMA0_MAX,
                    log=lambda m: None)
    g = rec["generations"][0]
    assert g["best_loss"] > rec["initial_loss"], "precondition: the samples are worse than the start"
    assert g["best_so_far"] == rec["initial_loss"] and g["best_val_loss"] == rec["initial_val_loss"]
    start = tune.prepare(cfg, mj_model, lambda m: None)
    assert _read(tmp_path / "c" / "gains.json") == start.space.gains_json(
        np.clip(start.theta0, start.space.lo, start.space.hi))


def test_mjx_cmaes_interrupted_and_resumed_is_bitwise_the_uninterrupted_run(mj_model, tmp_path):
    cfg = _config()
    kw = dict(generations=4, popsize=2, log=lambda m: None)  # the population program of the test above
    ref = cmaes.run(cfg, mj_model, tmp_path / "ref", **kw)
    assert ref["outcome"] == "finished" and len(ref["generations"]) == 4
    # the start is scored (as the gradient tuner's own evaluation scores it) and the best so far never exceeds it
    prob = tune.prepare(cfg, mj_model, lambda m: None)
    theta0 = tune.replicate(jnp.asarray(prob.theta0, prob.dtype), prob.train)
    assert ref["initial_loss"] == pytest.approx(float(tune.eval_fn(theta0, prob.train, prob.spec)["loss"]), rel=1e-5)
    assert all(g["best_so_far"] <= ref["initial_loss"] for g in ref["generations"])
    assert ref["generations"][-1]["rollouts"] == (4 * 2 + 1) * cfg.n_train
    out = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        cmaes.run(cfg, mj_model, out, on_generation=_interrupt_after(1), **kw)
    rec = _read(out / "cmaes.json")
    assert rec["outcome"] == "interrupted" and _strip(rec)["generations"] == _strip(ref)["generations"][:2]
    vals = [g["best_val_loss"] for g in rec["generations"]]
    first_best = rec["generations"][int(np.argmin(vals))]
    assert _read(out / "gains.json") == first_best["best_gains"] == rec["selected"]["gains"]
    np.random.seed(123)  # whatever else draws from numpy's global stream, the strategy keeps its own
    done = cmaes.run(cfg, mj_model, out, resume=True, **kw)
    assert _strip(done) == _strip(ref) and done["resumed_at_generations"] == [2]
    assert _read(out / "gains.json") == _read(tmp_path / "ref" / "gains.json")
    with pytest.raises(InputError, match="differs in generations"):
        cmaes.run(cfg, mj_model, out, resume=True, **dict(kw, generations=5))
