"""The gradients that compile their own tuning problem (float64, 2 scenarios x 0.1 s): the bounded law's
leak and dead-zone, and the forward-mode gradient with the tail terms on, each against central differences
of the forward loss. Apart from tests/test_tuning.py so that the two files' compilations run on separate
test workers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_tuning import BASMC_PAPER, _tiny_config, assert_matches_central_differences

from asmc_jax import tuning as tn


def test_basmc_gradient_matches_central_differences_float64(mj_model):
    """d J / d (log leak, log dead_zone) of the train step against central differences of the forward loss,
    from a start where both matter over 0.1 s (a leak of 0.5 1/s, a dead-zone of 0.01 rad/s)."""
    from asmc_jax.tuning import gradient as tune

    with jax.enable_x64(True):
        # forward mode (it compiles in a third of reverse mode's time; the two agree, test below)
        cfg = _tiny_config(controller="basmc", initial_gains={**BASMC_PAPER, "leak": 0.5, "dead_zone": 0.01, "backcalc": 10.0},
                           gradient="forward")
        prob = tune.prepare(cfg, mj_model, log=lambda m: None)
        put = lambda x: tune.replicate(x, prob.train)  # as tune.run places it: compiled steps are reused
        theta = put(jnp.asarray(prob.theta0, jnp.float64))
        assert theta.shape == (7, 3)
        opt_state = put(tune.make_optimizer(cfg.lr, cfg.clip).init(theta))
        lo, hi = put(jnp.asarray(prob.space.lo)), put(jnp.asarray(prob.space.hi))
        *_, aux = tune.train_step(theta, opt_state, prob.train, lo, hi, prob.spec, cfg.lr, cfg.clip)
        grad = np.asarray(aux["grad"])
        f = lambda th: float(tune.eval_fn(put(jnp.asarray(th)), prob.train, prob.spec)["loss"])
        assert np.all(np.isfinite(grad))
        eps = 1e-5
        th0 = np.asarray(theta)
        for row in (4, 5):  # leak, dead_zone
            fd = np.zeros(3)
            for j in range(3):
                e = np.zeros_like(th0)
                e[row, j] = eps
                fd[j] = (f(th0 + e) - f(th0 - e)) / (2 * eps)
            assert np.abs(fd).max() > 0
            rel = np.abs(grad[row] - fd).max() / np.abs(fd).max()
            assert rel < 1e-3, (row, rel, grad[row], fd)


def test_forward_mode_gradient_with_tail_terms_matches_central_differences(mj_model):
    """The forward-mode gradient (one jvp per log-gain) of the budget loss with both tail terms on, against
    central differences of the forward loss (the reverse-mode one is checked the same way above; forward
    mode compiles in a third of its time, so this test uses it alone)."""
    from asmc_jax.tuning import gradient as tune

    with jax.enable_x64(True):
        # no per-scenario clip: the tail terms make the scenario gradients larger than the default's 10 (the
        # loss of test_trust_region's TAIL, whose trust region runs forward mode too: one compiled program)
        cfg = _tiny_config(transform="log", reduce="budget", log_cap=2.0, lost_weight=1.0, lost_tol=1e-5,
                           tail_weight=1.0, cvar_alpha=0.5, gradient="forward", scenario_clip=1e9)
        prob = tune.prepare(cfg, mj_model, log=lambda m: None)
        put = lambda x: tune.replicate(x, prob.train)  # as tune.run places it: compiled steps are reused
        theta = put(jnp.asarray(prob.theta0, jnp.float64) + 0.05)  # off the paper's gains: the terms are not 0
        f = lambda th: float(tune.eval_fn(put(jnp.asarray(th)), prob.train, prob.spec)["loss"])
        loss, grad, aux = jax.jit(tn.loss_and_grad, static_argnames="spec")(theta, prob.train, prob.spec)
        grad = np.asarray(grad)
        assert float(loss) == pytest.approx(f(np.asarray(theta)), rel=1e-12)
        # the lost-path term is live: the end errors sit above lost_tol = 10 um in this short run
        assert np.asarray(aux["ends"]).max() > 1e-5
        assert_matches_central_differences(grad, f, np.asarray(theta))
