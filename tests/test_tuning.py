"""Gain tuning: config errors before compilation, CVaR, the non-finite stop, reproducibility, and the
gradient of the tuning loss against central finite differences in float64 (issue 6, item 3).

Cost: one float64 forward and one float64 train-step compilation, shared by the module (fixture
``tiny``), on 2 scenarios x 0.1 s. The tiny config steps the plant with MJX's semi-implicit Euler (split
friction as always): the gradient machinery under test (log-gains, checkpointed time chunks,
per-scenario masking and clipping, the reduction) is the same, and the RK4 step's four forward passes
would make the float64 train step compile about twice as long.
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax import tuning as tn
from asmc_jax.errors import InputError

SMOKE_SAMPLING = {"lam_lo": 0.3, "scale_range": [0.8, 1.2], "friction_range": [0.5, 2.0], "fault_time_range": [0.02, 0.08]}


def _tiny_config(**over):
    base = dict(seed=3, n_train=2, n_val=2, profile="ideal", horizon=0.1, iterations=3, lr=0.05, time_chunk_steps=50,
                val_every=1, dtype="float64", sampling=SMOKE_SAMPLING, integrator="euler")
    base.update(over)
    return tn.TuneConfig.from_json(base)


# ------------------------------------------------------------------------------- bad input, no compile


@pytest.mark.parametrize("field, value, message", [
    ("w_e", 0.0, "tune.w_e: must be a finite number > 0"),
    ("w_c", -1.0, "tune.w_c: must be a finite number > 0"),
    ("n_train", 0, "tune.n_train: must be an integer >= 1"),
    ("lr", 0.0, "tune.lr: must be a finite number > 0"),
    ("lr", -0.1, "tune.lr: must be a finite number > 0"),
    ("reduce", "max", "tune.reduce: must be one of"),
    ("cvar_alpha", 1.5, "tune.cvar_alpha"),
    ("profile", "noisy", "tune.profile: must be one of"),
    ("initial_gains", {"b": 500, "h": 0.1, "psi": 60, "sigma": 1}, "tune.initial_gains.b: must lie in the search range [1, 200]"),
    ("initial_gains", {"b": 15, "h": -1, "psi": 60, "sigma": 1}, "tune.initial_gains.h: every entry must be finite and > 0"),
    ("ranges", {"psi": [10, 1]}, "tune.ranges.psi: must be [lo, hi] with 0 < lo < hi"),
    ("horizon", 0.1005, "tune: sim.horizon"),
    ("integrator", "rk45", "tune: sim.integrator"),
    ("bogus", 1, "tune: unknown field(s) ['bogus']"),
])
def test_bad_config_is_a_one_line_error(field, value, message):
    with pytest.raises(InputError) as exc:
        _tiny_config(**{field: value})
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_bad_config_file_through_the_cli(tmp_path, capsys):
    from asmc_jax import cli

    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"n_train": 4, "lr": -1}))
    assert cli.main(["tune", "--config", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "asmc: error: tune.lr: must be a finite number > 0" in capsys.readouterr().err


def test_empty_batch_and_realistic_profile_before_compile(mj_model):
    spec = tn.LossSpec.from_config(_tiny_config())
    with pytest.raises(InputError, match="empty"):
        tn.make_loss_data(mj_model, [], spec, jnp.float32)
    realistic = tn.apply_profile(tn.sample_batch(jax.random.key(0), 2, _tiny_config(), "s"), "realistic", [1, 2])
    assert [(s.profile, s.seed) for s in realistic] == [("realistic", 1), ("realistic", 2)]


def test_cvar_against_numpy():
    rng = np.random.default_rng(0)
    for n, alpha in ((10, 0.1), (10, 0.25), (7, 0.5), (5, 1.0), (256, 0.1)):
        x = rng.exponential(size=n)
        k = math.ceil(alpha * n)
        ref = np.sort(x)[::-1][:k].mean()
        got = float(tn.reduce_losses(jnp.asarray(x), "cvar", alpha))
        assert abs(got - ref) <= 1e-6 * ref, (n, alpha)
        assert abs(float(tn.reduce_losses(jnp.asarray(x), "mean", alpha)) - x.mean()) <= 1e-6
        w = np.asarray(tn.reduce_weights(jnp.asarray(x), "cvar", alpha))
        assert np.isclose(w.sum(), 1) and (w > 0).sum() == k


def test_gain_space_round_trip_and_pinned():
    space = tn.GainSpace.from_ranges(tn.DEFAULT_RANGES)
    theta = tn.theta_from_gains({"b": [15, 200, 1.005], "h": [0.1] * 3, "psi": [60] * 3, "sigma": [1] * 3})
    g = tn.gains_json(theta)
    assert np.allclose(g["b"], [15, 200, 1.005]) and g["saturation"] == "tanh"
    assert space.pinned(theta)["b"] == [None, "hi", "lo"] and space.pinned(theta)["psi"] == [None] * 3
    clipped = np.asarray(space.project(jnp.asarray(theta + 10.0)))
    assert np.allclose(np.exp(clipped[0]), 200) and np.allclose(np.exp(clipped[1]), 10)


def test_nonfinite_loss_stops_with_the_last_good_gains(tmp_path, monkeypatch):
    """A fake train step whose loss turns NaN at iteration 3: stop there, keep iteration 2's gains."""
    from tuning import tune

    cfg = _tiny_config(iterations=10, dtype="float32")
    space = cfg.space()
    theta0 = tn.theta_from_gains(cfg.initial_gains)

    def fake_step(theta, opt_state, data, lo, hi, spec, lr, clip):
        it = fake_step.calls
        fake_step.calls += 1
        loss = float("nan") if it == 3 else 3.0 - it
        return theta + 0.01, opt_state, jnp.asarray(loss), jnp.asarray(1.0), {"bad": np.zeros(2, bool)}

    fake_step.calls = 0
    monkeypatch.setattr(tune, "train_step", fake_step)
    monkeypatch.setattr(tune, "eval_fn", lambda theta, data, spec: {"loss": jnp.asarray(1.0), "bad": np.zeros(2, bool)})
    prob = tune.Problem(cfg, tn.LossSpec.from_config(cfg), jnp.float32, None, None, theta0, space, np.ones(3), [], [])
    rec = tune.run(cfg, None, tmp_path, log=lambda m: None, problem=prob, figures=False)
    assert rec["outcome"] == "non-finite" and rec["stopped_at_iteration"] == 3
    saved = json.loads((tmp_path / "gains.json").read_text())
    np.testing.assert_allclose(np.log(saved["b"]), theta0[0] + 0.02, rtol=1e-6)  # iteration 2's gains
    assert json.loads((tmp_path / "history.json").read_text())["history"][-1]["loss"] is None


# ------------------------------------------------------------------------ compiled: float64, tiny batch


@pytest.fixture(scope="module")
def tiny(mj_model, tmp_path_factory):
    from tuning import tune

    with jax.enable_x64(True):
        cfg = _tiny_config()
        prob = tune.prepare(cfg, mj_model, log=lambda m: None)
        out = tmp_path_factory.mktemp("tune")
        a = tune.run(cfg, mj_model, out / "a", log=lambda m: None, problem=prob, figures=False)
        b = tune.run(cfg, mj_model, out / "b", log=lambda m: None, problem=tune.prepare(cfg, mj_model, log=lambda m: None),
                     figures=True)
        yield cfg, prob, a, b, out


def test_reproducible_from_the_seed(tiny):
    _, _, a, b, out = tiny
    assert a["outcome"] == "finished" and len(a["history"]) == 4
    strip = lambda r: [{k: v for k, v in h.items()} for h in r["history"]]
    assert strip(a) == strip(b)
    assert a["final_gains"] == b["final_gains"] == json.loads((out / "a" / "gains.json").read_text())
    assert (out / "b" / "loss.png").stat().st_size > 0
    assert a["history"][0]["loss"] == pytest.approx(3.0, rel=1e-9)  # normalised at the paper's gains


def test_gradient_matches_central_differences_float64(tiny):
    """d J / d theta (all 12 log-gains) of the train step against central differences of the forward loss."""
    from tuning import tune

    cfg, prob, _, _, _ = tiny
    with jax.enable_x64(True):
        # committed inputs, as in tune.run: the compiled train step and forward loss are reused
        put = lambda x: jax.device_put(x, jax.devices()[0])
        theta = put(jnp.asarray(prob.theta0, jnp.float64))
        opt_state = put(tune.make_optimizer(cfg.lr, cfg.clip).init(theta))
        lo, hi = put(jnp.asarray(prob.space.lo)), put(jnp.asarray(prob.space.hi))
        *_, aux = tune.train_step(theta, opt_state, prob.train, lo, hi, prob.spec, cfg.lr, cfg.clip)
        grad = np.asarray(aux["grad"])
        f = lambda th: float(tune.eval_fn(put(jnp.asarray(th)), prob.train, prob.spec)["loss"])
        assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
        eps = 1e-5
        fd = np.zeros_like(grad)
        th0 = np.asarray(theta)
        for idx in np.ndindex(grad.shape):
            e = np.zeros_like(th0)
            e[idx] = eps
            fd[idx] = (f(th0 + e) - f(th0 - e)) / (2 * eps)
        rel = np.abs(grad - fd).max() / np.abs(fd).max()
        assert rel < 1e-3, (rel, grad, fd)


def test_heldout_report_tables_and_figure(tmp_path, monkeypatch):
    """tune-report's bookkeeping on a stand-in engine (closed-form metrics, no simulation): rows labelled by
    gains set and saturation, medians over non-diverged runs, ratios to the paper's, the targets."""
    import sweeps.validate
    from asmc_jax.controller import make_gains
    from tuning import report

    def fake_engine(engine, mj_model, scen, gains, sim, log=print):
        n = len(scen)
        scale = float(gains.b[0]) / 15.0  # paper: b = 15 -> 1
        res = {"iae_p": np.full(n, 1e-3 / scale), "tau_rms": np.full(n, 0.2 * scale), "tau_tv": np.full(n, 100.0 * scale),
               "diverged": np.arange(n) == 0 if gains.saturation == "sat" else np.zeros(n, bool)}
        return res, None, 0.0

    monkeypatch.setattr(sweeps.validate, "run_engine", fake_engine)
    tuned = {"stiff": make_gains(30.0, 0.1, 60.0, 1.0, "tanh"), "soft": make_gains(7.5, 0.1, 60.0, 1.0, "tanh")}
    content = report.run(tmp_path, None, tuned, n=4, horizon=0.1, log=lambda m: None)
    rows = {(r["gains"], r["saturation"]): r for r in content["table"]}
    assert set(rows) == {(g, s) for g in ("paper", "stiff", "soft") for s in ("tanh", "sat")}
    assert rows[("stiff", "tanh")]["ratio_to_paper"]["iae_p"] == pytest.approx(0.5)
    assert rows[("stiff", "tanh")]["meets_targets"] is False  # twice the torque
    assert rows[("soft", "sat")]["ratio_to_paper"]["tau_tv"] == pytest.approx(0.5) and rows[("soft", "sat")]["n_diverged"] == 1
    md = (tmp_path / "report.md").read_text()
    assert "| stiff | tanh |" in md and "| paper | sat |" in md
    assert (tmp_path / "heldout.png").stat().st_size > 0
