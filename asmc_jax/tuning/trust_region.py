"""Checked steps on the log-gains: a trust region around a model built from forward-mode Jacobians.

The tuning loss is a composite J(theta) = f(r(theta)): the inner map r is each training scenario's terms
through the rollout (``loss.batch_jacobian`` gives r and dr/dtheta in one forward-mode pass), the outer f is
``loss.reduce_terms`` (log-ratios, soft cap, budget, CVaR, lost-path hinge: cheap, known in closed form). The
model of J near theta keeps f exact and linearises only the inner map, in the log of the terms (the loss
reads log-ratios, and exp keeps every term positive):

    m(d) = f(exp(log r + (dr/dtheta / r) d)),   m(0) = J(theta)

For f = |r|^2 / 2 this is the Gauss-Newton model (its minimiser, with no trust region, is the Gauss-Newton
step); for the budget and the CVaR it keeps the kinks that a quadratic model would smear. Its curvature
comes from f and from the exp, so it needs no Hessian of the rollout.

Each iteration (``step``) starts from one Jacobian pass and goes in stages. A stage minimises m by L-BFGS-B
(``scipy.optimize``) over boxes |d_k| <= r (an infinity-norm trust region in log units: no gain moves by
more than a factor exp(r)), for r = ``RADII`` times the radius, each intersected with the search box, and
scores each candidate on the training batch (one forward pass). The rule accepts a candidate only when

  - the loss falls, by at least ``ETA`` of the model's predicted decrease (rho = actual / predicted), and
  - no training scenario that the current gains keep is lost by it (``loss.kept``: the held-out report's
    lost and recovered, plus divergence, read from the rollout).

Of the accepted candidates the one with the lowest loss is taken: good agreement (rho > ``GOOD``) at the
boundary of its region grows the radius by ``GROW``, poor agreement halves it. Where none is accepted the
radius shrinks by ``SHRINK`` below the smallest region tried and the model is minimised again (the Jacobian
still holds: theta has not moved). A taken step corrects the model by Broyden's secant update along it and
moves the model there, so the next stage needs no new Jacobian. So no accepted step raises the training
loss, and a cliff (windup of one scenario) costs refused candidates, not the run.

optimistix's Levenberg-Marquardt and dogleg solvers globalise a least-squares problem the same way, but do not
fit here: J is not a sum of squares, the search box needs bounds, and the acceptance rule reads each
scenario (a step that loses a robot is refused even where it lowers J); the model's minimisation is a
bound-constrained problem of at most 21 variables, which L-BFGS-B solves exactly enough in milliseconds.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy import optimize

from asmc_jax.tuning.config import TrustRegion
from asmc_jax.tuning.loss import kept, reduce_terms

#: Accept a candidate when its actual decrease is at least this share of the predicted one.
ETA = 0.1
#: Grow the radius when rho exceeds this and the step reached the region's boundary.
GOOD = 0.75
#: Radius factors: on a rejected candidate, and on a good step at the boundary.
SHRINK = 0.25
GROW = 2.0
#: The regions each stage scores, as factors of the radius: a candidate costs one forward pass of the
#: training batch, a Jacobian one per entry of theta, so three sizes of step per model are cheap.
RADII = (0.25, 1.0, 4.0)


def solve_model(value_and_grad: Callable, n: int, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(d, m(0), m(d)): a minimiser d (n,) of the model over the box [lower, upper] (which holds 0), by
    L-BFGS-B from d = 0, given ``value_and_grad(d) -> (m(d), dm/dd)`` (float64); d = 0 where nothing better is
    found."""
    def fun(d):
        v, g = value_and_grad(np.asarray(d, np.float64))
        v = float(v)
        if not np.isfinite(v):
            return 1e300, np.zeros(n)
        return v, np.nan_to_num(np.asarray(g, np.float64))

    m0 = fun(np.zeros(n))[0]
    res = optimize.minimize(fun, np.zeros(n), jac=True, method="L-BFGS-B",
                            bounds=list(zip(np.asarray(lower, float), np.asarray(upper, float))),
                            options={"maxiter": 500, "ftol": 1e-12, "gtol": 1e-10})
    d = np.clip(np.asarray(res.x, np.float64), lower, upper)
    md = fun(d)[0]
    if not md < m0:
        return np.zeros(n), m0, m0
    return d, m0, md


def trust_box(theta: np.ndarray, lo: np.ndarray, hi: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The bounds on a step d (flat) from theta: |d_k| <= radius, and theta + d inside [lo, hi]."""
    th, lo, hi = (np.asarray(x, np.float64).ravel() for x in (theta, lo, hi))
    return np.minimum(0.0, np.maximum(lo - th, -radius)), np.maximum(0.0, np.minimum(hi - th, radius))


def decide(actual: float, predicted: float, n_lost: int, step_inf: float, radius: float,
           settings: TrustRegion) -> tuple[bool, float | None, str]:
    """(accepted, the next radius, why) for a candidate scored in a region of ``radius``: ``actual`` and
    ``predicted`` decreases of the loss (J(theta) - J(candidate), m(0) - m(d)), ``n_lost`` training scenarios
    the current gains keep and the candidate loses, ``step_inf`` = max |d_k|. A refused candidate has no
    radius of its own (None): ``step`` shrinks below the smallest region of the stage."""
    rho = actual / predicted if predicted > 0 else -np.inf
    if n_lost > 0:
        return False, None, f"loses {n_lost} kept training scenario(s)"
    if not np.isfinite(actual) or actual <= 0:
        return False, None, "the loss does not fall"
    if rho < ETA:
        return False, None, f"rho {rho:.3g} < {ETA:g}"
    if rho > GOOD and step_inf >= 0.9 * radius:
        return True, min(radius * GROW, settings.radius_max), "good agreement at the boundary: radius grows"
    if rho < 1 - GOOD:
        return True, radius * 0.5, "accepted, poor agreement: radius halves"
    return True, radius, "accepted"


def _model(d, log_terms, d_log_terms, bad, weights, norm, feasible, spec):
    return reduce_terms(jnp.exp(log_terms + d_log_terms @ d), bad, weights, norm, spec, feasible)[0]


#: The model's value and gradient in d, compiled once a process (its data are arguments, not constants).
_model_value_and_grad = jax.jit(jax.value_and_grad(_model), static_argnames=("spec",))


def _log_rows(terms, bad):
    """(log terms (N, T), frozen (N, T)): the log of each term, floored at 1e-30; frozen where the scenario is
    bad or the term non-finite (held at log 1, it does not move)."""
    terms = np.asarray(terms, np.float64)
    frozen = np.asarray(bad, bool)[:, None] | ~np.isfinite(terms)
    return np.log(np.where(frozen, 1.0, np.maximum(terms, 1e-30))), frozen


@dataclasses.dataclass
class Model:
    """The model of the tuning loss at a point (module doc): the log-terms (N, T) there, their derivatives
    (N, T, n) with respect to the flat theta, the bad flags and the loss data's weights, norms and
    feasibility (host, float64). ``value_and_grad(d)`` is (m(d), dm/dd); ``secant`` corrects the derivatives
    along a step whose terms were measured, and ``move`` re-centres the model on an accepted step."""

    log_terms: np.ndarray
    d_log: np.ndarray
    bad: np.ndarray
    args: tuple
    spec: object

    def value_and_grad(self, d):
        with jax.enable_x64(True):
            v, g = _model_value_and_grad(jnp.asarray(d, jnp.float64), jnp.asarray(self.log_terms),
                                         jnp.asarray(self.d_log), jnp.asarray(self.bad),
                                         *map(jnp.asarray, self.args), spec=self.spec)
            return float(v), np.asarray(g, np.float64)

    __call__ = value_and_grad

    def secant(self, d, terms, bad) -> None:
        """Broyden's update of each scenario's rows from a step d (n,) whose terms (N, T) were measured: the
        derivatives change by the least (in Frobenius norm) that makes log terms(theta + d) = log terms(theta)
        + d_log d exact along d. Rows of a scenario that is bad at either end are left as they are."""
        logs, frozen = _log_rows(terms, bad)
        ok = ~(frozen | self.bad[:, None])[..., None]
        miss = logs - self.log_terms - self.d_log @ d
        dd = float(d @ d)
        if dd > 0:
            self.d_log = np.where(ok, self.d_log + miss[..., None] * d[None, None, :] / dd, self.d_log)

    def move(self, terms, bad) -> None:
        """Re-centre on an accepted step: its measured terms become the model's value at d = 0."""
        self.log_terms, frozen = _log_rows(terms, bad)
        self.bad = np.asarray(bad, bool)
        self.d_log = np.where(frozen[..., None], 0.0, self.d_log)


def loss_model(terms, bad, jac, data, spec) -> Model:
    """The model of the tuning loss at theta (module doc) from ``loss.batch_jacobian``'s terms (N, T), bad
    (N,) and d terms / d theta (N, T) + theta.shape: ``loss.reduce_terms`` of the linearised log-terms, the
    bad scenarios held at their penalty (their rows do not move), each scenario's d log terms / d theta
    clipped to norm ``spec.scenario_clip``."""
    logs, frozen = _log_rows(terms, bad)
    n, t = logs.shape
    jac = np.asarray(jac, np.float64).reshape(n, t, -1)
    safe = np.exp(logs)
    d_log = np.where(frozen[..., None] | ~np.isfinite(jac), 0.0, jac / safe[..., None])
    # a scenario whose sensitivity explodes (a stick-slip transition of the stiff Coulomb friction: seen at
    # 1e15 in float32) would make the model a cliff of its own: its rows are scaled down to the norm the
    # gradient's scenarios are clipped to (``scenario_clip``)
    norms = np.sqrt(np.sum(d_log**2, axis=(1, 2)))
    d_log *= np.minimum(1.0, spec.scenario_clip / np.maximum(norms, 1e-300))[:, None, None]
    host = lambda x: np.asarray(x, np.float64)  # noqa: E731
    return Model(logs, d_log, np.asarray(bad, bool), (host(data.weights), host(data.norm), host(data.feasible)), spec)


@dataclasses.dataclass(frozen=True)
class Step:
    """One trust-region iteration: theta after its accepted steps (the starting one where every candidate
    was refused), the next radius, and the record of every candidate tried."""

    theta: np.ndarray
    radius: float
    accepted: bool
    tries: list


def step(theta, radius: float, terms, bad, jac, loss: float, data, spec, lo, hi, settings: TrustRegion,
         evaluate: Callable, names=None) -> Step:
    """One iteration from theta (module doc), given ``loss.batch_jacobian``'s terms, bad and Jacobian at theta
    and J(theta) = ``loss``. Each stage minimises the model in regions of ``RADII`` times the radius and scores
    each distinct candidate with ``evaluate(theta')`` (``loss.evaluate``'s dict on the training batch): a
    candidate costs one forward pass, a Jacobian one per entry of theta, so a few radii per Jacobian are
    cheap. Of the candidates the rule accepts, the one with the lowest loss is taken and sets the radius;
    where none is, the radius shrinks below the smallest tried. A taken step corrects the model's
    derivatives by Broyden's secant update along it, and the model moves there, so later stages need no
    Jacobian. Up to ``settings.steps`` taken steps and ``settings.max_tries``
    candidates per Jacobian; two stages in a row without a step on the corrected model end the iteration
    (the next starts from a fresh Jacobian, at the radius the last step earned). ``names``: the training
    scenarios' names, for the record of a candidate that loses one."""
    theta = np.asarray(theta, np.float64)
    model = loss_model(terms, bad, jac, data, spec)
    keep0 = kept(terms, bad, spec.sim)
    tries, n_steps, refused, kept_radius, seen = [], 0, 0, radius, []
    while len(tries) < settings.max_tries and n_steps < settings.steps:
        radii = sorted({min(max(radius * f, settings.radius_min), settings.radius_max) for f in RADII})
        stage = []
        for r in radii:
            if len(tries) >= settings.max_tries:
                break
            lower, upper = trust_box(theta, lo, hi, r)
            d, m0, md = solve_model(model, theta.size, lower, upper)
            predicted = m0 - md
            if predicted <= 0:
                tries.append({"radius": r, "predicted": predicted, "actual": None, "rho": None, "accepted": False,
                              "secant": n_steps > 0, "why": "the model predicts no decrease in the region"})
                continue
            if any(np.allclose(d, e, rtol=0, atol=1e-9) for e in seen):
                continue  # a candidate already scored from this point (its minimiser lies inside a smaller region)
            seen.append(d)
            cand = theta + d.reshape(theta.shape)
            out = evaluate(cand)
            new_loss = float(out["loss"])
            new_terms, new_bad = np.asarray(out["all_terms"], np.float64), np.asarray(out["bad"], bool)
            keep1 = kept(new_terms, new_bad, spec.sim)
            lost = np.flatnonzero(keep0 & ~keep1)
            actual = loss - new_loss if np.isfinite(new_loss) else -np.inf
            ok, next_radius, why = decide(actual, predicted, len(lost), float(np.abs(d).max()), r, settings)
            rec = {"radius": r, "step_inf": float(np.abs(d).max()), "predicted": predicted,
                   "actual": actual if np.isfinite(actual) else None,
                   "rho": actual / predicted if np.isfinite(actual) else None,
                   "loss": new_loss if np.isfinite(new_loss) else None, "accepted": False, "acceptable": ok,
                   "secant": n_steps > 0, "why": why}
            if len(lost):
                rec["lost"] = [names[i] if names is not None else int(i) for i in lost]
            tries.append(rec)
            stage.append((rec, d, cand, new_loss, new_terms, new_bad, keep1, next_radius))
        good = [x for x in stage if x[0]["acceptable"]]
        if good:
            rec, d, cand, new_loss, new_terms, new_bad, keep1, next_radius = min(good, key=lambda x: x[3])
            rec["accepted"] = True
            theta, loss, keep0, n_steps, refused, seen = cand, new_loss, keep1, n_steps + 1, 0, []
            radius = kept_radius = max(next_radius, settings.radius_min)
            # Broyden along the step taken, then the model moves there (refused candidates leave it as it is:
            # a far one would bend the derivatives at this point to fit where the loss is not)
            model.secant(d, new_terms, new_bad)
            model.move(new_terms, new_bad)
            continue
        refused += 1
        radius = radii[0] * SHRINK
        if n_steps > 0 and refused >= 2:
            # the secant model has gone stale: a fresh Jacobian, at the radius the last step earned
            radius = kept_radius
            break
        if radius < settings.radius_min:
            break
    return Step(theta, max(radius, settings.radius_min), n_steps > 0, tries)

