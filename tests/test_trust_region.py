"""The trust-region tuner's pieces against closed forms: the model's minimiser on a linear least-squares
problem is the Gauss-Newton solution in one step; a candidate that raises the loss (or loses a kept
scenario) is refused and the radius shrinks; the model's slope at 0 is the loss's gradient (float64, real
rollouts, against ``loss_and_grad``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax import tuning as tn
from asmc_jax.errors import InputError
from asmc_jax.sim.step import SimConfig
from asmc_jax.tuning import trust_region as tr

from test_tuning import _tiny_config


def test_one_model_step_lands_on_the_least_squares_minimiser():
    """f(r) = |r|^2 / 2 with r(theta) = A theta - b linear: the model is exact, and one step from theta0 with a
    region that holds the solution lands on lstsq's minimiser."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(9, 4)), rng.normal(size=9)
    theta0 = rng.normal(size=4)
    star = np.linalg.lstsq(a, b, rcond=None)[0]
    r0 = a @ theta0 - b
    model = lambda d: (0.5 * np.sum((r0 + a @ d) ** 2), a.T @ (r0 + a @ d))  # noqa: E731
    lower, upper = tr.trust_box(theta0, np.full(4, -50.0), np.full(4, 50.0), 10.0)
    d, m0, md = tr.solve_model(model, 4, lower, upper)
    np.testing.assert_allclose(theta0 + d, star, atol=1e-6)
    assert m0 == pytest.approx(0.5 * r0 @ r0) and md == pytest.approx(0.5 * np.sum((a @ star - b) ** 2), abs=1e-10)
    # a region that does not hold it: the step stops at its boundary, never beyond
    lower, upper = tr.trust_box(theta0, np.full(4, -50.0), np.full(4, 50.0), 0.01)
    d, _, _ = tr.solve_model(model, 4, lower, upper)
    assert np.abs(d).max() == pytest.approx(0.01)


def test_search_box_bounds_the_step():
    lower, upper = tr.trust_box(np.array([0.0, 0.95]), np.array([-1.0, -1.0]), np.array([1.0, 1.0]), 0.5)
    np.testing.assert_allclose(lower, [-0.5, -0.5])
    np.testing.assert_allclose(upper, [0.5, 0.05])


def _hand_built(curvature: float, end_error=lambda th: 1e-4):
    """One scenario whose terms are exp(theta_00 + curvature theta_00^2) (ise_p) and constants: a model from
    the slope at 0 sees the loss fall linearly as theta_00 falls; the true loss rises once |theta_00| > 1 /
    curvature. The end errors (m) are ``end_error(theta)``."""
    sim = SimConfig(horizon=0.5)
    spec = tn.LossSpec(sim=sim, chunk_steps=50, remat_steps=False, reduce="mean", alpha=1.0, penalty=30.0,
                       transform="log")
    data = tn.LossData(model=None, plant=None, nominal=None, ref=None, carry0=None, weights=np.ones(3),
                       norm=np.ones((1, 3)), feasible=np.ones(1))

    def terms(th):
        x = th[0, 0]
        e = end_error(th)
        return np.array([[np.exp(x + curvature * x * x), 1.0, 1.0, e, e, e]])

    def evaluate(th):
        t = terms(np.asarray(th))
        loss, _ = tn.reduce_terms(jnp.asarray(t), jnp.zeros(1, bool), data.weights, data.norm, spec)
        return {"loss": loss, "all_terms": t, "bad": np.zeros(1, bool)}

    theta = np.zeros((4, 3))
    jac = np.zeros((1, 6, 4, 3))
    jac[0, 0, 0, 0] = 1.0  # d ise_p / d theta_00 at 0
    return theta, terms(theta), jac, data, spec, evaluate


def test_a_step_that_raises_the_loss_is_refused_and_the_radius_shrinks():
    theta, terms, jac, data, spec, evaluate = _hand_built(curvature=100.0)
    settings = tn.config.TrustRegion(radius=0.1, steps=1)
    res = tr.step(theta, 0.1, terms, np.zeros(1, bool), jac, 0.0, data, spec, np.full((4, 3), -5.0),
                  np.full((4, 3), 5.0), settings, evaluate)
    # the first stage scores the regions 0.25, 1 and 4 times the radius: every candidate raises the loss
    first = res.tries[:3]
    assert [t["radius"] for t in first] == pytest.approx([0.025, 0.1, 0.4])
    assert all(not t["accepted"] and t["actual"] < 0 for t in first)
    # then smaller regions, all below the smallest refused one; of those the rule accepts, the lowest loss is taken
    second = res.tries[3:]
    assert second and all(t["radius"] < 0.025 for t in second)  # 0.025's candidate is not scored again
    taken = [t for t in second if t["accepted"]]
    assert len(taken) == 1 and taken[0]["loss"] == min(t["loss"] for t in second if t["acceptable"])
    assert res.accepted and float(evaluate(res.theta)["loss"]) < 0.0
    assert abs(res.theta[0, 0]) <= taken[0]["radius"] + 1e-12
    np.testing.assert_array_equal(np.delete(res.theta.ravel(), 0), 0.0)


def test_a_step_that_loses_a_kept_scenario_is_refused_though_the_loss_falls():
    """The loss falls linearly (no curvature), but every step beyond 0.02 in theta_00 leaves the scenario 5 mm
    off the path at the end (not recovered): refused until the radius keeps it."""
    end = lambda th: 5e-3 if abs(th[0, 0]) > 0.02 else 1e-4
    theta, terms, jac, data, spec, evaluate = _hand_built(curvature=0.0, end_error=end)
    res = tr.step(theta, 0.1, terms, np.zeros(1, bool), jac, 0.0, data, spec, np.full((4, 3), -5.0),
                  np.full((4, 3), 5.0), tn.config.TrustRegion(radius=0.1, steps=1), evaluate, names=["one"])
    assert not res.tries[0]["accepted"] and res.tries[0]["lost"] == ["one"] and res.tries[0]["actual"] > 0
    assert res.accepted and abs(res.theta[0, 0]) <= 0.02


def test_later_steps_use_the_secant_corrected_model():
    """After a scored candidate, Broyden's update makes the model reproduce the measured log-terms along its
    step exactly; the next steps (no new Jacobian) keep lowering the true loss, each checked."""
    theta, terms, jac, data, spec, evaluate = _hand_built(curvature=100.0)
    model = tr.loss_model(terms, np.zeros(1, bool), jac, data, spec)
    d = np.zeros(12)
    d[0] = -0.05
    measured = evaluate((theta.ravel() + d).reshape(4, 3))["all_terms"]
    model.secant(d, measured, np.zeros(1, bool))
    np.testing.assert_allclose(model.log_terms + model.d_log @ d, np.log(measured), atol=1e-12)
    # a milder curvature: log t0 = x + 2 x^2, least at x = -0.25, where one linear step from 0 cannot land
    theta, terms, jac, data, spec, evaluate = _hand_built(curvature=2.0)
    res = tr.step(theta, 0.1, terms, np.zeros(1, bool), jac, 0.0, data, spec, np.full((4, 3), -5.0),
                  np.full((4, 3), 5.0), tn.config.TrustRegion(radius=0.1, steps=3, max_tries=8), evaluate)
    taken = [t for t in res.tries if t["accepted"]]
    assert len(taken) >= 2 and taken[-1]["secant"]
    losses = [t["loss"] for t in taken]
    assert all(b < a for a, b in zip(losses, losses[1:]))
    assert -0.35 < res.theta[0, 0] < -0.15


def test_decide_grows_on_good_agreement_at_the_boundary():
    s = tn.config.TrustRegion(radius=0.1, radius_max=0.3)
    assert tr.decide(1.0, 1.0, 0, 0.1, 0.1, s)[:2] == (True, pytest.approx(0.2))
    assert tr.decide(1.0, 1.0, 0, 0.2, 0.2, s)[:2] == (True, pytest.approx(0.3))  # capped at radius_max
    assert tr.decide(1.0, 1.0, 0, 0.01, 0.1, s)[:2] == (True, pytest.approx(0.1))  # inside: unchanged
    assert tr.decide(0.05, 1.0, 0, 0.1, 0.1, s)[0] is False  # rho below ETA


@pytest.mark.parametrize("over, message", [
    ({"tr_radius": 0.0}, "tune.tr_radius: must be a finite number > 0"),
    ({"tr_radius": 2.0}, "tune.tr_radius: must lie in [tr_radius_min, tr_radius_max]"),
    ({"tr_max_tries": 0}, "tune.tr_max_tries: must be an integer >= 1"),
    ({"tr_steps": 1.5}, "tune.tr_steps: must be an integer >= 1"),
    ({"method": "lbfgs"}, "tune.method: must be one of ['trust-region', 'adam']"),
])
def test_bad_trust_region_config_is_a_one_line_error(over, message):
    with pytest.raises(InputError, match=message.replace("[", r"\[").replace("]", r"\]")):
        _tiny_config(**over)


#: The tail-safe loss's terms on the tiny batch (2 scenarios x 0.1 s, float64), tuned by the trust region. The
#: loss is test_tuning_gradients' forward-mode one (lost_tol 10 um: the lost-path term live in 0.1 s), so the
#: two files run one compiled loss and gradient.
TAIL = dict(transform="log", reduce="budget", log_cap=2.0, lost_weight=1.0, lost_tol=1e-5, tail_weight=1.0,
            cvar_alpha=0.5, scenario_clip=1e9, method="trust-region", iterations=3)


def test_model_slope_at_zero_is_the_loss_gradient(mj_model):
    """On real rollouts: the model's gradient at d = 0 is dJ/dtheta of ``loss_and_grad`` (no scenario clipped),
    and m(0) = J(theta)."""
    from asmc_jax.tuning import gradient as tune

    with jax.enable_x64(True):
        prob = tune.prepare(_tiny_config(**TAIL), mj_model)
        theta = tune.replicate(jnp.asarray(prob.theta0 + 0.05, jnp.float64), prob.train)
        loss, grad, aux = tune.compiled("grad")(theta, prob.train, prob.spec)
        model = tr.loss_model(aux["all_terms"], aux["bad"], aux["jac"], prob.train, prob.spec)
        m0, g0 = model(np.zeros(theta.size))
    assert float(m0) == pytest.approx(float(loss), rel=1e-10, abs=1e-12)
    np.testing.assert_allclose(np.asarray(g0), np.asarray(grad).ravel(), rtol=1e-7, atol=1e-10)


def test_trust_region_run_never_raises_the_training_loss_and_resumes_bitwise(mj_model, tmp_path):
    """``tune.run`` with the trust region: the training loss of successive iterations never rises, every
    iteration records its radius and candidates (each accepted one with actual >= ETA x predicted > 0), and a
    run interrupted after iteration 0 and resumed is the uninterrupted run (timings aside)."""
    from asmc_jax.tuning import gradient as tune
    from test_tune_resume import _interrupt_after, _strip

    with jax.enable_x64(True):
        cfg = _tiny_config(**TAIL)
        full = tune.run(cfg, mj_model, tmp_path / "full")
        with pytest.raises(KeyboardInterrupt):
            tune.run(cfg, mj_model, tmp_path / "part", on_iteration=_interrupt_after(0))
        resumed = tune.run(cfg, mj_model, tmp_path / "part", resume=True)
    assert full["method"] == "trust-region" and full["outcome"] in ("finished", "converged")
    assert _strip(full) == _strip(resumed)
    losses = [h["loss"] for h in full["history"]]
    assert all(b <= a for a, b in zip(losses, losses[1:])) and losses[-1] < losses[0]
    for h in full["history"][:-1]:
        assert h["tries"] and h["radius"] > 0
        for t in h["tries"]:
            if t["accepted"]:
                assert t["actual"] >= tr.ETA * t["predicted"] > 0


def test_resampled_batches_are_trained_on_in_turn_and_resume_bitwise(mj_model, tmp_path, monkeypatch):
    """Scenario resampling (``resample_every`` 1): iteration i trains on draw i (``batches.training_batch``,
    draw 0 the ordinary batch): the loss it records is that of its gains on that batch built afresh and
    normalised at the paper's gains as the first batch was; the draws are fresh scenarios; a run interrupted
    after iteration 0 and resumed (at draw 1) is the uninterrupted run (timings aside)."""
    from asmc_jax.tuning import gradient as tune
    from asmc_jax.tuning import summary
    from asmc_jax.tuning.batches import training_batch
    from test_tune_resume import _interrupt_after, _strip

    steps = []  # (theta, the batch's names) of every trust-region iteration of the first run
    step = tune.trust_step
    monkeypatch.setattr(tune, "trust_step", lambda theta, state, prob, lo, hi: (
        steps.append((np.asarray(theta), list(prob.train_names))), step(theta, state, prob, lo, hi))[1])
    with jax.enable_x64(True):
        cfg = _tiny_config(**TAIL, resample_every=1)
        full = tune.run(cfg, mj_model, tmp_path / "full")
        monkeypatch.setattr(tune, "trust_step", step)
        with pytest.raises(KeyboardInterrupt):
            tune.run(cfg, mj_model, tmp_path / "part", on_iteration=_interrupt_after(0))
        resumed = tune.run(cfg, mj_model, tmp_path / "part", resume=True)
        assert _strip(full) == _strip(resumed) and resumed["resumed_at_iterations"] == [1]
        assert any("scenario resampling: a fresh training batch every 1 iteration(s), 3 drawn" in f
                   for f in summary.tune_summary(full)[0])
        entries = [h for h in full["history"] if h["iteration"] < cfg.iterations]
        assert [h["batch_draw"] for h in entries] == [h["iteration"] for h in entries] == list(range(len(steps)))
        assert len(steps) >= 2
        prob = tune.prepare(cfg, mj_model)
        for h, (theta, names) in zip(entries, steps):
            batch = training_batch(cfg, h["batch_draw"])
            assert names == [s.name for s in batch] and h["worst_scenario"]["name"] in names
            # the exact theta: the loss of stick-slip friction moves at the last bit of the gains
            data = tune.with_batch(prob, mj_model, batch).train
            loss = tune.eval_fn(tune.replicate(jnp.asarray(theta), data), data, prob.spec)["loss"]
            assert h["loss"] == pytest.approx(float(loss), rel=1e-12, abs=1e-14)
    draws = [training_batch(cfg, d) for d in range(3)]
    assert draws[0] == tn.profiled_batch(cfg, "train", cfg.n_train)
    assert [s.name for s in draws[2]] == [f"train{2 * cfg.n_train + i}" for i in range(cfg.n_train)]
    assert len({tuple(np.ravel([s.lam for s in b])) for b in draws}) == 3  # every draw its own plants
    assert training_batch(cfg, 2) == draws[2]  # deterministic


def test_resampling_is_refused_with_min_max_tuning_and_by_cmaes():
    with pytest.raises(InputError, match="resample_every: must be 0 with min-max tuning"):
        _tiny_config(resample_every=2, worst_case_every=1, horizon=1.5, worst_case_count=1, worst_case_starts=1)
    with pytest.raises(InputError, match="resample_every: must be an integer >= 0"):
        _tiny_config(resample_every=-1)
    assert "resample_every" not in _tiny_config().to_json()  # off: the fingerprint of an ordinary run
