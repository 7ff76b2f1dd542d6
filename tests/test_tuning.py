"""Gain tuning: config errors before compilation, CVaR, the non-finite stop, reproducibility, and the
gradient of the tuning loss against central finite differences in float64 (issue 6, item 3).

Cost: one float64 forward and one float64 train-step compilation, shared by the module (fixture
``tiny``), on 2 scenarios x 0.1 s. The tiny config steps the plant with MJX's semi-implicit Euler (split
friction as always): the gradient machinery under test (log-gains, checkpointed time chunks,
per-scenario masking and clipping, the reduction) is the same, and the RK4 step's four forward passes
would make the float64 train step compile about twice as long.
"""

import dataclasses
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
                val_every=1, dtype="float64", sampling=SMOKE_SAMPLING, integrator="euler", method="adam")
    base.update(over)
    return tn.TuneConfig.from_json(base)


def assert_matches_central_differences(grad, f, th0, eps=1e-5, rtol=1e-3):
    """Every component of ``grad`` against central differences of the scalar ``f`` at ``th0``, to a relative
    error (against the largest component) below ``rtol``."""
    fd = np.zeros_like(th0)
    for idx in np.ndindex(th0.shape):
        e = np.zeros_like(th0)
        e[idx] = eps
        fd[idx] = (f(th0 + e) - f(th0 - e)) / (2 * eps)
    rel = np.abs(grad - fd).max() / np.abs(fd).max()
    assert rel < rtol, (rel, grad, fd)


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
    ("transform", "sqrt", "tune.transform: must be one of ['linear', 'log']"),
    ("reduce", "budget", "tune.reduce: 'budget' needs transform 'log'"),
    ("budget_tau", 0.0, "tune.budget_tau: must be a finite number > 0"),
    # integer fields take integers only: a JSON float (even a whole one) or a bool is an error
    ("seed", 2.0, "tune.seed: must be an integer >= 0, got 2.0"),
    ("seed", True, "tune.seed: must be an integer >= 0, got True"),
    ("n_train", 4.0, "tune.n_train: must be an integer >= 1, got 4.0"),
    ("n_val", 2.0, "tune.n_val: must be an integer >= 1, got 2.0"),
    ("iterations", 2.0, "tune.iterations: must be an integer >= 1, got 2.0"),
    ("iterations", True, "tune.iterations: must be an integer >= 1, got True"),
    ("time_chunk_steps", 50.0, "tune.time_chunk_steps: must be an integer >= 1, got 50.0"),
    ("val_every", 1.0, "tune.val_every: must be an integer >= 1, got 1.0"),
    ("physics_substeps", 2.0, "tune.physics_substeps: must be an integer >= 1, got 2.0"),
    ("physics_substeps", False, "tune.physics_substeps: must be an integer >= 1, got False"),
    ("initial_gains", {"b": "15", "h": 0.1, "psi": 60, "sigma": 1}, "tune.initial_gains.b: must be a number or a list of 3 numbers"),
    ("initial_gains", {"b": 15, "h": 0.1, "psi": ["60", 60, 60], "sigma": 1}, "tune.initial_gains.psi: must be a number"),
    ("initial_gains", {"b": 15, "h": 0.1, "psi": 60, "sigma": True}, "tune.initial_gains.sigma: must be a number"),
    ("horizon", 1e-9, "tune: sim.horizon: must be at least one control period"),
    ("profile", ["ideal"], "tune.profile: must be one of ['ideal', 'realistic'], got ['ideal']"),
    ("transform", ["log"], "tune.transform: must be one of ['linear', 'log'], got ['log']"),
    ("reduce", ["mean"], "tune.reduce: must be one of ['mean', 'cvar', 'budget'], got ['mean']"),
    ("dtype", ["float32"], "tune.dtype: must be one of ['float32', 'float64'], got ['float32']"),
    ("integrator", ["euler"], "tune: sim.integrator: must be one of"),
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


def test_log_penalty_must_exceed_one():
    """log(penalty) must be > 0, or a diverged scenario would score better than the paper's gains."""
    with pytest.raises(InputError, match=r"tune.divergence_penalty: must be a finite number > 1"):
        _tiny_config(transform="log", divergence_penalty=0.5)
    _tiny_config(transform="linear", divergence_penalty=0.5)


def test_transforms_and_normalisation_against_numpy():
    rng = np.random.default_rng(1)
    terms = rng.lognormal(size=(6, 3))
    bad = np.array([False, True, False, False, False, False])
    terms[1] = np.nan
    w = np.array([1.0, 2.0, 0.5])
    mean = terms[~bad].mean(axis=0)
    lin = tn.normalisation(terms, bad, "linear")
    assert np.allclose(lin, mean[None, :])
    own = tn.normalisation(terms, bad, "log")
    assert np.allclose(own[~bad], terms[~bad]) and np.allclose(own[1], mean)  # the diverged one: batch mean
    theta_terms = terms * rng.uniform(0.5, 2.0, size=terms.shape)  # the terms at other gains
    for transform, norm in (("linear", lin), ("log", own)):
        got = np.array([float(tn.scenario_loss(jnp.asarray(t), jnp.asarray(b), jnp.asarray(w), jnp.asarray(n), 30.0,
                                               transform)) for t, b, n in zip(theta_terms, bad, norm)])
        ref = (np.sum(w * theta_terms / norm, axis=1) if transform == "linear"
               else np.sum(w * np.log(theta_terms / norm), axis=1))
        ref[1] = 30.0 if transform == "linear" else w.sum() * np.log(30.0)
        np.testing.assert_allclose(got, ref, rtol=1e-6)
    with pytest.raises(RuntimeError, match="every scenario diverges"):
        tn.normalisation(terms, np.ones(6, bool), "log")


def test_budget_reduction_against_numpy():
    """J = w_e m_e + mu sum_k w_k relu(m_k - log B_k), m_k the mean log-ratio of term k; a diverged
    scenario counts log(penalty) in every term."""
    rng = np.random.default_rng(2)
    norm = rng.lognormal(size=(8, 3))
    bad = np.zeros(8, bool)
    bad[3] = True
    w = np.array([1.0, 0.5, 2.0])
    cfg = _tiny_config(transform="log", reduce="budget", budget_weight=7.0, budget_tau=1.1, budget_c=0.9)
    spec = tn.LossSpec.from_config(cfg)
    for scale in ((0.5, 1.3, 0.7), (2.0, 0.8, 1.0), (0.9, 1.0, 1.2)):
        terms = norm * np.asarray(scale) * rng.uniform(0.9, 1.1, size=norm.shape)
        logs = np.log(terms / norm)
        logs[3] = np.log(cfg.divergence_penalty)
        m = logs.mean(axis=0)
        ref = w[0] * m[0] + 7.0 * (w[1] * max(0.0, m[1] - np.log(1.1)) + w[2] * max(0.0, m[2] - np.log(0.9)))
        terms[3] = np.nan
        got, losses = tn.reduce_terms(jnp.asarray(terms), jnp.asarray(bad), jnp.asarray(w), jnp.asarray(norm), spec)
        assert abs(float(got) - ref) <= 1e-6 * max(1.0, abs(ref)), (scale, float(got), ref)  # float32
        assert np.allclose(np.asarray(losses)[~bad], (w * np.log(terms / norm)).sum(axis=1)[~bad])


def test_log_cap_against_numpy():
    """log_cap c: every log-ratio x becomes c tanh(x / c), the diverged scenario's log(penalty) too."""
    rng = np.random.default_rng(3)
    norm = rng.lognormal(size=(5, 3))
    terms = norm * np.exp(rng.normal(scale=3.0, size=norm.shape))  # log-ratios of a few units
    bad = np.array([False, False, True, False, False])
    w = np.array([1.0, 2.0, 0.5])
    x = np.log(terms / norm)
    x[2] = np.log(30.0)
    capped = 2.0 * np.tanh(x / 2.0)
    cfg = _tiny_config(transform="log", reduce="budget", log_cap=2.0, budget_weight=4.0)
    spec = tn.LossSpec.from_config(cfg)
    got, losses = tn.reduce_terms(jnp.asarray(terms), jnp.asarray(bad), jnp.asarray(w), jnp.asarray(norm), spec)
    m = capped.mean(axis=0)
    ref = w[0] * m[0] + 4.0 * (w[1] * max(0.0, m[1]) + w[2] * max(0.0, m[2]))
    assert abs(float(got) - ref) <= 1e-5 * max(1.0, abs(ref))
    np.testing.assert_allclose(np.asarray(losses), (w * capped).sum(axis=1), rtol=1e-5)
    assert np.abs(capped).max() < 2.0 and np.abs(x).max() > 2.0  # the cap was exercised
    with pytest.raises(InputError, match="tune.log_cap: needs transform 'log'"):
        _tiny_config(log_cap=2.0)


def test_gain_space_round_trip_and_pinned():
    space = tn.GainSpace.from_ranges(tn.DEFAULT_RANGES)
    theta = tn.theta_from_gains({"b": [15, 200, 1.005], "h": [0.1] * 3, "psi": [60] * 3, "sigma": [1] * 3})
    g = tn.gains_json(theta)
    assert np.allclose(g["b"], [15, 200, 1.005]) and g["saturation"] == "tanh"
    assert space.pinned(theta)["b"] == [None, "hi", "lo"] and space.pinned(theta)["psi"] == [None] * 3
    clipped = np.asarray(space.project(jnp.asarray(theta + 10.0)))
    assert np.allclose(np.exp(clipped[0]), 200) and np.allclose(np.exp(clipped[1]), 10)


def test_nonfinite_loss_stops_with_the_last_good_gains(mj_model, tmp_path, monkeypatch):
    """A fake train step whose loss turns NaN at iteration 3: stop there, keep iteration 2's gains."""
    from asmc_jax.tuning import gradient as tune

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
    rec = tune.run(cfg, mj_model, tmp_path, log=lambda m: None, problem=prob)
    assert rec["outcome"] == "non-finite" and rec["stopped_at_iteration"] == 3
    saved = json.loads((tmp_path / "gains.json").read_text())
    np.testing.assert_allclose(np.log(saved["b"]), theta0[0] + 0.02, rtol=1e-6)  # iteration 2's gains
    assert json.loads((tmp_path / "history.json").read_text())["history"][-1]["loss"] is None


def test_nonfinite_loss_at_iteration_0_keeps_the_initial_gains(mj_model, tmp_path, monkeypatch):
    """A fake train step whose first loss is NaN: outcome "non-finite" at iteration 0, the initial gains
    written, and a final log line without losses (there is no finite one)."""
    from asmc_jax.tuning import gradient as tune

    cfg = _tiny_config(iterations=5, dtype="float32")
    space = cfg.space()
    theta0 = tn.theta_from_gains(cfg.initial_gains)
    calls = []

    def fake_step(theta, opt_state, data, lo, hi, spec, lr, clip):
        calls.append(len(calls))
        return theta + 0.01, opt_state, jnp.asarray(float("nan")), jnp.asarray(1.0), {"bad": np.zeros(2, bool)}

    monkeypatch.setattr(tune, "train_step", fake_step)
    monkeypatch.setattr(tune, "eval_fn", lambda theta, data, spec: {"loss": jnp.asarray(1.0), "bad": np.zeros(2, bool)})
    prob = tune.Problem(cfg, tn.LossSpec.from_config(cfg), jnp.float32, None, None, theta0, space, np.ones(3), [], [])
    lines = []
    rec = tune.run(cfg, mj_model, tmp_path, log=lines.append, problem=prob)
    assert calls == [0]
    assert rec["outcome"] == "non-finite" and rec["stopped_at_iteration"] == 0
    saved = json.loads((tmp_path / "gains.json").read_text())
    for i, k in enumerate(("b", "h", "psi", "sigma")):  # the config's initial (the paper's) gains
        np.testing.assert_allclose(saved[k], cfg.initial_gains[k], rtol=1e-6)
        np.testing.assert_allclose(np.log(saved[k]), theta0[i], rtol=1e-6)
    assert [h["loss"] for h in json.loads((tmp_path / "history.json").read_text())["history"]] == [None]
    assert any("non-finite at iteration 0" in m and "initial gains" in m for m in lines)
    # what asmc tune then prints: the initial gains kept, with no loss to show
    from asmc_jax.tuning import summary

    said, _ = summary.tune_summary(rec)
    assert said[0] == "tune: outcome: non-finite after 1 evaluations (adam)"
    assert "tune: gains.json holds the initial gains (no finite loss)" in said


# ------------------------------------------------------------------------ compiled: float64, tiny batch


@pytest.fixture(scope="module")
def tiny(mj_model, tmp_path_factory):
    from asmc_jax.plots import tuning as tuning_plots
    from asmc_jax.tuning import gradient as tune

    with jax.enable_x64(True):
        cfg = _tiny_config()
        prob = tune.prepare(cfg, mj_model, log=lambda m: None)
        out = tmp_path_factory.mktemp("tune")
        a = tune.run(cfg, mj_model, out / "a", log=lambda m: None, problem=prob)
        b = tune.run(cfg, mj_model, out / "b", log=lambda m: None, problem=tune.prepare(cfg, mj_model, log=lambda m: None))
        tuning_plots.loss_figure(b, out / "b" / "loss.png")  # what asmc tune draws from the record
        yield cfg, prob, a, b, out


def test_reproducible_from_the_seed(tiny):
    _, _, a, b, out = tiny
    assert a["outcome"] == "finished" and len(a["history"]) == 4
    strip = lambda r: [{k: v for k, v in h.items() if k != "elapsed_s"} for h in r["history"]]  # wall time aside
    assert strip(a) == strip(b)
    assert a["final_gains"] == b["final_gains"] == json.loads((out / "a" / "gains.json").read_text())
    assert (out / "b" / "loss.png").stat().st_size > 0
    assert a["history"][0]["loss"] == pytest.approx(3.0, rel=1e-9)  # normalised at the paper's gains


def test_log_transform_is_zero_at_the_paper_gains(tiny, mj_model):
    """Per-scenario normalisation: J and every l_i are log(1) = 0 at the paper's gains, training and validation."""
    from asmc_jax.tuning import gradient as tune

    cfg, *_ = tiny
    with jax.enable_x64(True):
        cfg = dataclasses.replace(cfg, transform="log")
        prob = tune.prepare(cfg, mj_model, log=lambda m: None)
        # placed as tune.run places it (replicated over the driver's mesh): the compiled forward loss is reused
        theta = tune.replicate(jnp.asarray(prob.theta0, jnp.float64), prob.train)
        for data in (prob.train, prob.val):
            out = tune.eval_fn(theta, data, prob.spec)
            assert not np.asarray(out["bad"]).any()
            np.testing.assert_allclose(np.asarray(out["losses"]), 0.0, atol=1e-12)
        # and not 0 elsewhere: 10% larger gains change every scenario's loss
        out = tune.eval_fn(theta + 0.1, prob.train, prob.spec)
        assert np.all(np.abs(np.asarray(out["losses"])) > 1e-6)


def test_gradient_matches_central_differences_float64(tiny):
    """d J / d theta (all 12 log-gains) of the train step against central differences of the forward loss."""
    from asmc_jax.tuning import gradient as tune

    cfg, prob, _, _, _ = tiny
    with jax.enable_x64(True):
        # committed inputs, as in tune.run: the compiled train step and forward loss are reused
        put = lambda x: tune.replicate(x, prob.train)
        theta = put(jnp.asarray(prob.theta0, jnp.float64))
        opt_state = put(tune.make_optimizer(cfg.lr, cfg.clip).init(theta))
        lo, hi = put(jnp.asarray(prob.space.lo)), put(jnp.asarray(prob.space.hi))
        *_, aux = tune.train_step(theta, opt_state, prob.train, lo, hi, prob.spec, cfg.lr, cfg.clip)
        grad = np.asarray(aux["grad"])
        f = lambda th: float(tune.eval_fn(put(jnp.asarray(th)), prob.train, prob.spec)["loss"])
        assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
        assert_matches_central_differences(grad, f, np.asarray(theta))


def test_heldout_report_tables_and_figure(tmp_path, monkeypatch):
    """tune-report's bookkeeping on a stand-in engine (closed-form metrics, no simulation): rows labelled by
    gains set and saturation, medians over non-diverged runs, ratios to the paper's, the targets."""
    import asmc_jax.drivers.engines
    from asmc_jax.control.gains import make_gains
    from asmc_jax.plots import tuning as tuning_plots
    from asmc_jax.tuning import report

    def fake_engine(engine, mj_model, scen, gains, sim, log=print):
        n = len(scen)
        scale = float(gains.b[0]) / 15.0  # paper: b = 15 -> 1
        diverged = np.arange(n) == 0 if gains.saturation == "sat" else np.zeros(n, bool)
        ep = np.array([1e-4, 2e-3, 3e-2, 4e-4][:n]) / scale
        res = {"iae_p": np.full(n, 1e-3 / scale) * np.arange(1, n + 1), "tau_rms": np.full(n, 0.2 * scale),
               "tau_tv": np.full(n, 100.0 * scale), "diverged": diverged, "ep_max_after_1s": ep,
               "lost": (ep > 1e-2) & ~diverged, "recovered": (ep <= 1e-3) & ~diverged,
               # the stiff set rings in its last run: a limit cycle that no median shows
               "oscillating": (np.arange(n) == n - 1) & (scale == 2), "tau_osc": np.full(n, 0.01), "tau_osc_hz": np.full(n, 7.0)}
        return res, None, 0.0

    import asmc_jax.sim.demand
    monkeypatch.setattr(report, "run_engine", fake_engine)
    monkeypatch.setattr(asmc_jax.sim.demand, "demand", lambda m, scen, sim: {
        "demand_ratio": np.array([0.5, 1.2, 0.9, 2.0]), "feasible": np.array([True, False, True, False])})
    from asmc_jax.control.gains import default_gains

    tuned = {"stiff": make_gains(30.0, 0.1, 60.0, 1.0, "tanh"), "soft": make_gains(7.5, 0.1, 60.0, 1.0, "tanh"),
             "bounded": default_gains("basmc")}
    content = report.run(tmp_path, None, tuned, n=4, horizon=4.5, log=lambda m: None)  # reaches the hold: a recovery verdict
    tuning_plots.heldout_figure(content, tmp_path / "heldout.png")  # what asmc tune-report draws from it
    rows = {(r["gains"], r["saturation"]): r for r in content["table"]}
    assert set(rows) == {(g, s) for g in ("paper", "smc", "stiff", "soft", "bounded") for s in ("tanh", "sat")}
    assert rows[("smc", "sat")]["gain_values"]["sigma"] == [5.0, 20.0, 55.0] and rows[("smc", "sat")]["meets_targets"] is None
    assert rows[("stiff", "tanh")]["ratio_to_paper"]["iae_p"] == pytest.approx(0.5)
    # The tail, by hand: iae_p = 1e-3/scale x (1, 2, 3, 4), ep = (1e-4, 2e-3, 3e-2, 4e-4)/scale; run 0 diverges
    # under "sat".
    paper_sat, stiff = rows[("paper", "sat")], rows[("stiff", "tanh")]
    # one of the paper's four sat runs diverged: the p90 falls on it (ranked worst), not on the best three
    assert paper_sat["p90"]["iae_p"] is None and paper_sat["p90"]["ep_max_after_1s"] is None
    assert rows[("paper", "tanh")]["p90"]["iae_p"] == pytest.approx(np.percentile([1e-3, 2e-3, 3e-3, 4e-3], 90))
    assert stiff["p90"]["ep_max_after_1s"] == pytest.approx(np.percentile([5e-5, 1e-3, 1.5e-2, 2e-4], 90))
    assert (paper_sat["n_lost"], paper_sat["n_not_recovered"], paper_sat["n_infeasible"]) == (1, 3, 2)
    assert (stiff["n_lost"], stiff["n_not_recovered"], stiff["n_diverged"]) == (1, 1, 0)
    assert (rows[("soft", "tanh")]["n_lost"], rows[("soft", "tanh")]["n_not_recovered"]) == (1, 2)  # ep x 2
    assert rows[("stiff", "tanh")]["meets_targets"] is False  # twice the torque, by hand:
    assert rows[("stiff", "tanh")]["missed_targets"] == ["tau_rms 2.00x > 1x", "tau_tv 2.00x > 1x",
                                                         "1 oscillating > paper's 0"]
    assert rows[("stiff", "tanh")]["n_oscillating"] == 1 and rows[("soft", "tanh")]["n_oscillating"] == 0
    # half the gains: half the torque, twice the error, and every tail target missed
    assert rows[("soft", "tanh")]["missed_targets"] == ["iae_p 2.00x > 0.6x"] + [
        m for m in rows[("soft", "tanh")]["missed_targets"] if m.startswith("p90 iae_p")]
    # the bounded law has its own targets: the paper's median (1x > 0.45x), run 2 (feasible) lost, runs 1 and
    # 2 not recovered; its p90 ep_max_after_1s equals SMC's here (same b), so that one is met
    assert rows[("bounded", "tanh")]["missed_targets"] == ["iae_p 1.00x > 0.45x", "1 feasible lost or diverged > 0",
                                                           "2 not recovered > 0"]
    assert rows[("soft", "sat")]["ratio_to_paper"]["tau_tv"] == pytest.approx(0.5) and rows[("soft", "sat")]["n_diverged"] == 1
    md = (tmp_path / "report.md").read_text()
    assert "| stiff | tanh |" in md and "| paper | sat |" in md and "| lost | not recovered | infeasible |" in md
    assert "| diverged | oscillating | targets met |" in md
    assert (tmp_path / "heldout.png").stat().st_size > 0


def test_cmaes_keeps_the_best_validated_candidate_not_the_best_trained():
    """gains.json is the best-so-far candidate with the lowest validation loss (a later, better-trained one
    that validates worse is not deployed); with no validation yet, the best by training."""
    from asmc_jax.tuning.cmaes import selected

    g = lambda gen, train, val, name: {"generation": gen, "best_so_far": train, "best_val_loss": val,
                                        "best_gains": {"b": [name] * 3}}
    hist = [g(0, 0.5, 0.4, 1.0), g(1, -0.3, -0.9, 2.0), g(2, -0.3, -0.9, 2.0), g(3, -1.5, 0.2, 3.0)]
    sel = selected(hist, {"b": [3.0] * 3})
    assert sel["gains"] == {"b": [2.0] * 3} and sel["generation"] == 1 and sel["val_loss"] == -0.9
    assert sel["train_loss"] == -0.3
    none = selected([{**h, "best_val_loss": None} for h in hist], {"b": [3.0] * 3})
    assert none["gains"] == {"b": [3.0] * 3} and none["generation"] is None


def test_cmaes_comparison_counts_rollouts_with_negative_losses():
    """The log transform's losses are negative once better than the paper's: the 0.1% tolerance is on |J|,
    and a record's tuples compare equal to a loaded history's lists."""
    from asmc_jax.tuning.cmaes import compare_runs

    cfg = {"sampling": {"scale_range": (0.8, 1.2)}, "n_train": 4}
    cma = {"final_best_loss": -1.0, "config": cfg,
           "generations": [{"rollouts": 32 * (g + 1), "best_so_far": b} for g, b in enumerate((-0.2, -0.5, -0.9995, -1.0))]}
    grad = {"n_train": 4, "config": json.loads(json.dumps(cfg)),
            "history": [{"iteration": i, "loss": l} for i, l in enumerate((0.0, -0.4, None, -1.2, -0.1))]}
    c = compare_runs(cma, grad)
    assert c["grad_rollouts_to_reach"] == 16 and c["cmaes_rollouts"] == 128 and c["ratio"] == 16 / 128
    assert c["cmaes_rollouts_to_within_0.1pct"] == 96 and c["meets_one_fifth"] and c["same_config"]


# ------------------------------------------------------------------ the bounded law ("basmc") in the tuner

BASMC_PAPER = {"b": 15, "h": 0.1, "psi": 60, "sigma": 1}


def test_asmc_theta_shape_and_values_unchanged():
    """The default controller's gain space is the paper's (4, 3) log-gains; its gains JSON names the law."""
    cfg = _tiny_config()
    assert cfg.controller == "asmc" and set(cfg.ranges) == set(cfg.initial_gains) == {"b", "h", "psi", "sigma"}
    theta = tn.theta_from_gains(cfg.initial_gains)
    np.testing.assert_array_equal(theta, np.log(np.array([[15.0] * 3, [0.1] * 3, [60.0] * 3, [1.0] * 3])))
    space = cfg.space()
    assert space.lo.shape == space.hi.shape == (4, 3) and space.fields == ("b", "h", "psi", "sigma")
    np.testing.assert_array_equal(space.lo[:, 0], np.log([1.0, 1e-3, 1.0, 1e-2]))
    assert list(tn.gains_json(theta)) == ["controller", "b", "h", "psi", "sigma", "saturation"]
    assert type(tn.gains_from_theta(jnp.asarray(theta))).__name__ == "Gains"


def test_basmc_theta_round_trips_through_load_gains(tmp_path):
    from asmc_jax.control import gains as gm

    cfg = _tiny_config(controller="basmc", initial_gains={**BASMC_PAPER, "leak": [0.01, 0.02, 0.5], "dead_zone": 2e-3, "backcalc": 10.0})
    theta = tn.theta_from_gains(cfg.initial_gains, "basmc")
    assert theta.shape == (7, 3) and cfg.space().lo.shape == (7, 3) and cfg.space().controller == "basmc"
    g = cfg.space().gains_json(theta)
    assert g["controller"] == "basmc" and g["z_floor"] == [0.0] * 3 and g["tau_max"] == [3.7, 0.92, 0.25] and g["z_max"] == [None] * 3
    (tmp_path / "gains.json").write_text(json.dumps(g))
    loaded = gm.load_gains(tmp_path / "gains.json", controller="basmc")
    assert isinstance(loaded, gm.BoundedGains) and loaded.saturation == "tanh"
    np.testing.assert_allclose(loaded.leak, [0.01, 0.02, 0.5], rtol=1e-12)
    np.testing.assert_allclose(tn.theta_from_gains(loaded), theta, rtol=0, atol=1e-12)
    assert loaded.to_json() == g
    traced = cfg.space().gains(jnp.asarray(theta))
    assert isinstance(traced, gm.BoundedGains)
    np.testing.assert_allclose(np.asarray(traced.tau_max), [3.7, 0.92, 0.25], rtol=1e-6)
    # the default start is basmc's defaults
    assert _tiny_config(controller="basmc").initial_gains["leak"] == [0.005] * 3


@pytest.mark.parametrize("over, message", [
    ({"controller": "ctc"}, "tune.controller: must be one of ['asmc', 'basmc', 'smc'], got 'ctc'"),
    ({"controller": "basmc", "initial_gains": {**BASMC_PAPER, "leak": 0, "dead_zone": 1e-3, "backcalc": 10}},
     "tune.initial_gains.leak: must lie in the search range [0.0001, 1], got [0.0, 0.0, 0.0] (a tuned gain is log"),
    ({"controller": "basmc", "initial_gains": {**BASMC_PAPER, "leak": -1, "dead_zone": 1e-3, "backcalc": 10}},
     "tune.initial_gains.leak: every entry must be >= 0 and finite"),
    ({"controller": "basmc", "initial_gains": {**BASMC_PAPER, "leak": "0.1", "dead_zone": 1e-3, "backcalc": 10}},
     "tune.initial_gains.leak: must be a number or a list of 3 numbers"),
    ({"controller": "basmc", "initial_gains": BASMC_PAPER}, "tune.initial_gains: must be an object with exactly the keys"),
    ({"initial_gains": {**BASMC_PAPER, "leak": 0.1}}, "tune.initial_gains: must be an object with exactly the keys"),
    ({"ranges": {"leak": [1e-3, 1]}}, "tune.ranges: must be an object with keys from ['b', 'h', 'psi', 'sigma'], got"),
    ({"controller": "basmc", "ranges": {"tau_max": [1, 2]}}, "tune.ranges: must be an object with keys from"),
    ({"controller": "basmc", "ranges": {"dead_zone": [0, 1]}}, "tune.ranges.dead_zone: must be [lo, hi] with 0 < lo < hi"),
])
def test_bad_basmc_config_is_a_one_line_error(over, message):
    with pytest.raises(InputError) as exc:
        _tiny_config(**over)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_packaged_basmc_smoke_config():
    from asmc_jax import data

    cfg = tn.load_config(data.config_path("smoke_basmc"))
    assert cfg.controller == "basmc" and cfg.space().lo.shape == (7, 3)


def test_heldout_report_takes_bounded_gains(tmp_path, monkeypatch):
    """tune-report runs a basmc gains set under both saturations (``dataclasses.replace``) and records its JSON."""
    import asmc_jax.drivers.engines
    import asmc_jax.sim.demand
    from asmc_jax.control.gains import BoundedGains, bounded_gains
    from asmc_jax.tuning import report

    seen = []

    def fake_engine(engine, mj_model, scen, gains, sim, log=print):
        n = len(scen)
        seen.append((type(gains).__name__, gains.saturation))
        res = {"iae_p": np.full(n, 1e-3), "tau_rms": np.full(n, 0.2), "tau_tv": np.full(n, 100.0),
               "diverged": np.zeros(n, bool), "ep_max_after_1s": np.full(n, 1e-4), "lost": np.zeros(n, bool),
               "recovered": np.ones(n, bool), "oscillating": np.zeros(n, bool), "tau_osc": np.zeros(n),
               "tau_osc_hz": np.full(n, np.nan)}
        return res, None, 0.0

    monkeypatch.setattr(report, "run_engine", fake_engine)
    monkeypatch.setattr(asmc_jax.sim.demand, "demand", lambda m, scen, sim: {
        "demand_ratio": np.full(len(scen), 0.5), "feasible": np.ones(len(scen), bool)})
    g = bounded_gains("tanh")
    assert isinstance(report.dataclasses.replace(g, saturation="sat"), BoundedGains)
    content = report.run(tmp_path, None, {"bounded": g}, n=2, horizon=0.1, log=lambda m: None)
    assert ("BoundedGains", "tanh") in seen and ("BoundedGains", "sat") in seen
    rows = {(r["gains"], r["saturation"]): r for r in content["table"]}
    vals = rows[("bounded", "sat")]["gain_values"]
    assert vals["controller"] == "basmc" and vals["saturation"] == "sat" and vals["tau_max"] == [3.7, 0.92, 0.25]


# ------------------------------------------------------------- tail terms, forward mode, SMC (float64)


def test_lost_penalty_against_numpy():
    """The lost-path hinge of a batch of terms against its closed form, and its slope: ~0 well below the
    threshold, ~1 per log unit of error well above it (never saturated), 3 log(penalty) where bad."""
    from asmc_jax.tuning.loss import LOST_SHARPNESS, lost_penalty

    horizon, tol = 10.0, 1e-3
    terms = np.array([[1e-9 * horizon, 1.0, 1.0, 1e-5, 2e-5],      # tracked: every error 1e-5 .. 2e-5 m
                      [1e-2 * horizon, 1.0, 1.0, 0.2, 0.1],        # lost: RMS 0.1 m, ends 0.2 and 0.1 m
                      [np.nan, 1.0, 1.0, 0.0, 0.0]])
    bad = np.array([False, False, True])
    with jax.enable_x64(True):
        got = np.asarray(lost_penalty(jnp.asarray(terms), jnp.asarray(bad), horizon, tol, 30.0))
        e = np.stack([np.sqrt(terms[:2, 0] / horizon), terms[:2, 3], terms[:2, 4]], axis=1)
        want = np.log1p(np.exp(LOST_SHARPNESS * np.log(e / tol))).sum(axis=1) / LOST_SHARPNESS
        np.testing.assert_allclose(got[:2], want, rtol=1e-12)
        assert got[2] == pytest.approx(3 * math.log(30.0))
        assert got[0] < 1e-3 < 10 < got[1]
        # d penalty / d log(end error): sigmoid(beta u), ~1 for the lost scenario
        g = jax.grad(lambda x: lost_penalty(jnp.asarray(terms[1:2]).at[0, 4].set(jnp.exp(x)), jnp.asarray(bad[1:2]),
                                            horizon, tol, 30.0)[0])(math.log(0.1))
        assert 0.99 < float(g) <= 1.0
        # in the loss: lost_weight times the mean over the feasible scenarios only (an infeasible one is lost
        # under any gains)
        spec = tn.LossSpec(sim=tn.TuneConfig(horizon=horizon).sim(), chunk_steps=100, remat_steps=False,
                           reduce="mean", alpha=0.1, penalty=30.0, transform="log", lost_weight=2.0, lost_tol=tol)
        args = (jnp.asarray(terms[:2]), jnp.asarray(bad[:2]), jnp.ones(3), jnp.ones((2, 3)), spec)
        base, _ = tn.reduce_terms(*args[:4], dataclasses.replace(spec, lost_weight=0.0))
        for feasible, mean in (([1.0, 1.0], want.mean()), ([1.0, 0.0], want[0]), ([0.0, 0.0], 0.0)):
            j, _ = tn.reduce_terms(*args, jnp.asarray(feasible))
            assert float(j - base) == pytest.approx(2.0 * mean, rel=1e-12, abs=1e-15)


def test_smc_theta_round_trips_through_load_gains(tmp_path):
    """The tuner's SMC space: theta (3, 3) of b, h, sigma from the baseline's defaults, psi held at 0, and
    its gains file read back by load_gains as the same SMC gains."""
    from asmc_jax.control import gains as gm

    cfg = _tiny_config(controller="smc")
    theta = tn.theta_from_gains(cfg.initial_gains, "smc")
    d = gm.default_gains("smc")
    np.testing.assert_allclose(np.exp(theta), np.stack([d.b, d.h, d.sigma]), rtol=1e-12)
    g = cfg.space().gains(jnp.asarray(theta))
    assert g.controller == "smc" and np.all(np.asarray(g.psi) == 0)
    path = tmp_path / "smc.json"
    path.write_text(json.dumps(cfg.space().gains_json(theta)))
    back = gm.load_gains(str(path))
    assert back.controller == "smc" and back.saturation == "tanh"
    np.testing.assert_allclose(np.asarray(back.sigma), d.sigma, rtol=1e-12)


def test_tail_percentile_ranks_diverged_worst_and_keeps_missing_apart():
    from asmc_jax.tuning.report import tail_percentile

    v = np.arange(10.0)
    assert tail_percentile(v, np.zeros(10, bool), 90) == pytest.approx(np.percentile(v, 90))
    assert tail_percentile(v, np.arange(10) == 0, 50) == pytest.approx(np.percentile(np.r_[v[1:], np.inf], 50))
    assert tail_percentile(v, np.arange(10) >= 8, 90) is None  # the 90th percentile falls on a diverged run
    assert math.isnan(tail_percentile(np.full(10, np.nan), np.zeros(10, bool), 90))  # missing, not diverged


@pytest.mark.parametrize("argv, message", [
    (["--horizon", "1e12"], "tune-report: horizon 1e+12 s / control_period 0.001 s"),
    (["--horizon", "nan"], "tune-report.horizon: must be a finite number > 0, got nan"),
    (["--seed", str(2**64)], "tune-report.seed: must be an integer in [0, 2^32)"),
])
def test_bad_tune_report_input_is_one_line(argv, message, tmp_path, capsys):
    from asmc_jax import cli

    assert cli.main(["tune-report", "--gains", "tuned", "--out", str(tmp_path / "r"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
