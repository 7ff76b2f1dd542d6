"""The tuning loss and its gradient, over a batch of scenarios rolled out in MJX.

The gains are tuned as theta = log(gains), shape (4, 3) for "asmc", (7, 3) for "basmc", (3, 3) for "smc" (``asmc_jax.tuning.space``;
the law is ``spec.controller``). Loss over a batch of scenarios i = 1..N (per-scenario terms t_i,k from the rollout's
``metrics.Accumulator``: k = ise_p, tau_sq, tau_tv), with one of two per-scenario transforms:

    "linear":  l_i = w_e ise_p,i / ref_e + w_tau tau_sq,i / ref_tau + w_c tau_tv,i / ref_c
    "log":     l_i = w_e log(ise_p,i / ref_i,e) + w_tau log(tau_sq,i / ref_i,tau) + w_c log(tau_tv,i / ref_i,c)
    J   = mean_i l_i                    (reduce "mean")
        | mean of the worst ceil(alpha N) l_i   (reduce "cvar", alpha = ``cvar_alpha``)
        | w_e m_e + mu [w_tau relu(m_tau - log B_tau) + w_c relu(m_c - log B_c)]   (reduce "budget", log only)

where, for "budget", m_k = mean_i log(t_i,k / ref_i,k) is the batch's mean log-ratio of term k, mu =
``budget_weight`` and B_tau, B_c = ``budget_tau``, ``budget_c`` (ratios to the paper's gains, default 1).
"budget" minimises the tracking term with the torque and the chattering held to a budget: an exact
penalty, so for mu above the constraints' Lagrange multipliers the optimum sits on the budget. It is the
form of the tuning target (tracking better, torque and chattering no higher). A weighted sum of the
three log-ratios has no interior optimum under the realistic profile (measured: weights (1, 1, 1) drive
every gain up, towards tracking; (1, 3, 3) drive them down, towards torque), because the trade-off
between tracking and noise-driven torque is close to a straight line in log space.

``log_cap`` c soft-caps every log-ratio (x -> c tanh(x / c), ``log_ratios``) before the sums and means
above. Without it the budget's batch means are still set by the few scenarios that wind up: one of 16
training scenarios with a tau_sq log-ratio of 10 moves m_tau by 0.6, so the other 15 are held to about
0.55x of the paper's torque, and the jumps of that one scenario in and out of windup dominate the
training loss.

Tail terms (added to J of any reduction; both off by default): ``lost_weight`` times the mean over the
feasible scenarios (``LossData.feasible``) of ``lost_penalty`` (a smooth hinge on the log of each scenario's RMS tracking error and of its e_p at the
end of the hold at A and at the end, against ``lost_tol``), and ``tail_weight`` times the CVaR over the
worst ceil(alpha N) of the uncapped tracking log-ratio log(ise_p,i / ref_i,e). The soft cap makes the
budget blind to a lost scenario (tanh' ~ 0 at a log-ratio of 5); both tail terms grow with slope 1 per
log unit there, and the lost-path one is absolute (an error of 10 mm costs whatever the paper's gains
did on that scenario), so a gain change that loses a robot costs the loss what it costs the user.

with ise_p = integral of |e_p|^2 dt (m^2 s), tau_sq = integral of |tau_c|^2 dt (N^2 m^2 s), tau_tv = the
total variation of tau_c (chattering, N m). Both normalise at the paper's gains (tanh saturation):
"linear" by the batch means ref_k of each term on the training batch, so every term is 1 at the paper's
gains and the weights (1, 1, 1) weigh a relative change of each term's batch mean equally; "log" by each
scenario's own terms ref_i,k, so J = 0 at the paper's gains and J is the weighted mean log-ratio to them
(the log of a geometric mean). The linear mean is dominated by the worst scenarios: under the
realistic profile, the paper gains' batch mean of tau_sq is 50-100x its median (a few scenarios wind
the adaptive gain up against the servo limit), so it tunes those few scenarios. The log transform weighs
a relative change in every scenario equally; its gradient d l_i = sum_k w_k d t_i,k / t_i,k cannot be
dominated by a scenario whose terms are large. A scenario that diverges (``acc.diverged`` or a
non-finite term) scores ``divergence_penalty`` (linear; log: sum_k w_k log(divergence_penalty)) with a
zero gradient.

The batch's rollouts are the MJX driver's ``asmc_jax.drivers.mjx.batched_rollout``, differentiated here.

Gradients, ``gradient`` "forward": one jvp of the batch's terms per entry of theta (12 for asmc), vmapped
so a single forward pass carries every tangent (``batch_jacobian``); no reverse sweep, no checkpoints, and
the chain rule through ``reduce_terms`` as below. Measured on CPU (2 scenarios x 0.1 s, float64): it
compiles in a third of the reverse pass's time and runs 4x faster. "reverse" (default): one reverse pass through the batch. ``jax.vjp`` of the batch's terms (N, 3) with respect to
a per-scenario copy of theta (N, n, 3) runs the rollouts forward; J is a function of the terms matrix
alone (``reduce_terms``), so dJ/dterms is cheap; the pullback of dJ/dterms gives each scenario's
contribution c_i to dJ/dtheta (for "mean", c_i = grad l_i / N; for "cvar" the subgradient, 1/k on the
worst k). A diverged scenario's contribution is masked with ``jnp.where`` so its NaNs cannot reach the
sum, and each N c_i (the scenario's gradient at the scale of the whole batch's) is clipped to norm
``scenario_clip`` (counted in the history) before the global-norm clip of the optimiser. Memory is bounded by
``asmc_jax.sim.scan.checkpointed_rollout``: an outer ``lax.scan`` over time chunks of K control steps,
each chunk a ``jax.checkpoint`` of the scan, so reverse mode stores one carry per chunk boundary plus one
chunk's internals.

Nothing here is jit-compiled: ``evaluate`` and ``loss_and_grad`` are pure functions, and the optimisers
(``asmc_jax.tuning.gradient``, ``asmc_jax.tuning.cmaes``) jit-compile them at their call sites.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.drivers.mjx import MJXDriver, batched_rollout
from asmc_jax.errors import InputError
from asmc_jax.scenario import plants
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import demand
from asmc_jax.sim import metrics
from asmc_jax.sim.metrics import safe_norm
from asmc_jax.sim.scan import chunk_length, tangent_from_start
from asmc_jax.sim.step import Params, RefSample, SimConfig
from asmc_jax.tuning.config import TuneConfig
from asmc_jax.tuning.space import gains_from_theta

#: Terms per scenario: the three the budget weighs (ise_p, tau_sq, tau_tv), then the tracking errors at
#: the end of the hold at A and at the end (|e_p|, m) that the lost-path penalty reads, then ep_max after
#: 1 s (m), which only ``kept`` reads.
N_TERMS = 6
#: Sharpness beta of the lost-path hinge softplus(beta u) / beta (u in log units): 0.05 of slope where
#: the error is a fifth of lost_tol, 0.95 where it is 5 times it.
LOST_SHARPNESS = 2.0


def scenario_terms(acc) -> tuple[jax.Array, jax.Array]:
    """(terms (``N_TERMS``,): ise_p, tau_sq, tau_tv, |e_p| at the end of the hold, |e_p| at the end, ep_max
    after 1 s; bad: diverged or non-finite) of one scenario's accumulator."""
    terms = jnp.stack([acc.ise_p, acc.tau_sq, acc.tau_tv, safe_norm(acc.ep_end_hold), safe_norm(acc.ep_end),
                       acc.ep_max_after_1s])
    bad = acc.diverged | ~jnp.all(jnp.isfinite(terms))
    return terms, bad


def kept(terms, bad, sim: SimConfig) -> np.ndarray:
    """Host side: per scenario (N,), whether the run is kept, as the held-out report counts it
    (``metrics.flags`` of its terms): not bad (diverged or non-finite), not lost and recovered."""
    terms, bad = np.asarray(terms, np.float64), np.asarray(bad, bool)
    f = metrics.flags({"ep_end_hold": terms[:, 3], "ep_end": terms[:, 4], "ep_max_after_1s": terms[:, 5],
                       "diverged": bad}, sim, xp=np)
    return ~bad & f["recovered"] & ~f["lost"]


def lost_penalty(terms, bad, horizon_s: float, tol_m: float, penalty):
    """Per-scenario lost-path penalty (N,) of a batch's terms (N, ``N_TERMS``): the sum over
    u = log(e / tol) of softplus(beta u) / beta, for e the run's RMS tracking error sqrt(ise_p / horizon),
    |e_p| at the end of the hold at A and |e_p| at the end, m (beta = ``LOST_SHARPNESS``). About 0 for a
    scenario tracked well below ``tol_m``; for a lost one it grows as the log of its errors, with slope 1
    in each: never saturated, so a gain change that loses a scenario costs, and its gradient says how to win
    it back. A bad scenario scores 3 log(penalty) (zero gradient)."""
    dt = terms.dtype
    tiny = jnp.asarray(1e-30, dt)
    safe = jnp.where(bad[:, None], jnp.ones_like(terms), terms)
    errors = jnp.stack([jnp.sqrt(jnp.maximum(safe[:, 0], tiny) / horizon_s), safe[:, 3], safe[:, 4]], axis=1)
    u = jnp.log(jnp.maximum(errors, tiny) / tol_m)
    hinge = jnp.sum(jax.nn.softplus(LOST_SHARPNESS * u), axis=1) / LOST_SHARPNESS
    return jnp.where(bad, 3 * jnp.log(jnp.asarray(penalty, dt)), hinge)


def log_ratios(terms, bad, norm, penalty, cap=None):
    """log(terms / norm) of one scenario (3,) (or a batch, (N, 3) with bad (N, 1)); where ``bad``,
    log(penalty) in every term. With ``cap`` (> 0), each is soft-capped to cap tanh(x / cap): linear near
    0, bounded by +-cap, so a scenario that winds up (a log-ratio of 10 or more in tau_sq) neither sets
    the batch mean nor, with tanh' ~ 0 there, the gradient. Double where: NaN-safe; a term of exactly 0
    is floored at 1e-30 of its norm."""
    safe = jnp.where(bad, norm, terms)
    logs = jnp.log(jnp.maximum(safe / norm, jnp.asarray(1e-30, terms.dtype)))
    logs = jnp.where(bad, jnp.log(jnp.asarray(penalty, terms.dtype)), logs)
    if cap is not None:
        logs = cap * jnp.tanh(logs / cap)
    return logs


def scenario_loss(terms, bad, weights, norm, penalty, transform: str = "linear", cap=None):
    """One scenario's loss (module doc): "linear" sum_k w_k terms_k / norm_k, or ``penalty`` where ``bad``;
    "log" sum_k w_k ``log_ratios`` (soft-capped at ``cap`` if given), where ``bad`` log(penalty) in every
    term. Double where: NaN-safe."""
    if transform == "log":
        return jnp.sum(weights * log_ratios(terms, bad, norm, penalty, cap))
    safe = jnp.where(bad, norm, terms)
    return jnp.where(bad, jnp.asarray(penalty, terms.dtype), jnp.sum(weights * safe / norm))


def normalisation(terms, bad, transform: str) -> np.ndarray:
    """Per-scenario norms (N, 3) from the terms (N, 3) at the paper's gains (host side, float64).

    "linear": every row is the batch mean over the scenarios that did not diverge. "log": row i is
    scenario i's own terms; a scenario that diverged (or has a term <= 0) under the paper's gains takes
    the batch mean instead. A mean of 0 (a term that is 0 in every scenario) becomes 1.
    """
    terms, bad = np.asarray(terms, np.float64), np.asarray(bad, bool)
    if bad.all():
        raise RuntimeError("tune: every scenario diverges under the paper's gains; cannot normalise")
    mean = terms[~bad].mean(axis=0)
    mean = np.where(mean > 0, mean, 1.0)
    norm = np.broadcast_to(mean, terms.shape).copy()
    if transform == "log":
        own = ~bad[:, None] & (terms > 0) & np.isfinite(terms)
        norm = np.where(own, terms, norm)
    return norm


def n_worst(n: int, alpha: float) -> int:
    """ceil(alpha n), at least 1: the number of scenarios the CVaR averages."""
    return max(1, min(n, math.ceil(alpha * n - 1e-9)))


def reduce_weights(losses, reduce: str, alpha: float):
    """Weights w_i (sum 1) such that J = sum_i w_i l_i: 1/N, or 1/k on the worst k = ceil(alpha N)."""
    n = losses.shape[0]
    if reduce == "mean":
        return jnp.full((n,), 1.0 / n, losses.dtype)
    k = n_worst(n, alpha)
    _, idx = jax.lax.top_k(losses, k)
    return jnp.zeros((n,), losses.dtype).at[idx].set(1.0 / k)


def reduce_losses(losses, reduce: str, alpha: float):
    """J: mean of the per-scenario losses, or their CVaR_alpha (mean of the worst ceil(alpha N))."""
    return jnp.sum(reduce_weights(losses, reduce, alpha) * losses)


def reduce_terms(terms, bad, weights, norm, spec: "LossSpec", feasible=None):
    """(J, per-scenario losses (N,)) of a batch's terms (N, ``N_TERMS``), bad (N,), norms (N, 3) (module
    doc): the budget (or mean, or CVaR) of the first three, plus the tail terms where their weights are
    set (``lost_weight`` times the mean of ``lost_penalty`` over the scenarios with ``feasible`` 1 (N,),
    every one where None; ``tail_weight`` times the CVaR of the uncapped tracking log-ratio); the
    per-scenario losses are the first part's."""
    if feasible is None:
        feasible = jnp.ones(terms.shape[:1], terms.dtype)
    j, losses = _reduce_main(terms[:, :3], bad, weights, norm, spec)
    if spec.lost_weight > 0:
        # over the feasible scenarios only: one whose drive cannot deliver what the path needs is lost under
        # any gains, and its gradient would only trade the others' tracking for its own
        pen = lost_penalty(terms, bad, spec.sim.horizon, spec.lost_tol, spec.penalty)
        j = j + spec.lost_weight * jnp.sum(feasible * pen) / jnp.maximum(jnp.sum(feasible), 1.0)
    if spec.tail_weight > 0:
        track = log_ratios(terms[:, :1], bad[:, None], norm[:, :1], spec.penalty)[:, 0]
        j = j + spec.tail_weight * reduce_losses(track, "cvar", spec.alpha)
    return j, losses


def _reduce_main(terms, bad, weights, norm, spec: "LossSpec"):
    if spec.transform == "log":
        # the (N, 3) log-ratios once: the per-scenario losses and the budget's means both read them
        logs = log_ratios(terms, bad[:, None], norm, spec.penalty, spec.log_cap)
        losses = logs @ weights
    else:
        losses = jax.vmap(lambda t, b, n: scenario_loss(t, b, weights, n, spec.penalty))(terms, bad, norm)
    if spec.reduce != "budget":
        return reduce_losses(losses, spec.reduce, spec.alpha), losses
    m = jnp.mean(logs, axis=0)  # "budget" needs transform "log" (TuneConfig checks it)
    over = jax.nn.relu(m[1:] - jnp.log(jnp.asarray([spec.budget_tau, spec.budget_c], terms.dtype)))
    return weights[0] * m[0] + spec.budget_weight * jnp.sum(weights[1:] * over), losses


@dataclasses.dataclass(frozen=True)
class LossSpec:
    """Static description of the loss (hashable: a jit static argument)."""

    sim: SimConfig
    chunk_steps: int
    remat_steps: bool
    reduce: str
    alpha: float
    penalty: float
    scenario_clip: float = 10.0
    saturation: str = "tanh"
    transform: str = "linear"
    budget_weight: float = 10.0
    budget_tau: float = 1.0
    budget_c: float = 1.0
    log_cap: float | None = None
    lost_weight: float = 0.0
    lost_tol: float = 1e-3
    tail_weight: float = 0.0
    gradient: str = "reverse"
    #: the law theta is read under (its rows: ``space.TUNED_FIELDS``)
    controller: str = "asmc"

    @classmethod
    def from_config(cls, cfg: TuneConfig) -> "LossSpec":
        sim = cfg.sim()
        return cls(sim=sim, chunk_steps=chunk_length(sim.n_steps, cfg.time_chunk_steps), remat_steps=cfg.remat_steps,
                   reduce=cfg.reduce, alpha=float(cfg.cvar_alpha), penalty=float(cfg.divergence_penalty),
                   scenario_clip=float(cfg.scenario_clip), transform=cfg.transform,
                   budget_weight=float(cfg.budget_weight), budget_tau=float(cfg.budget_tau), budget_c=float(cfg.budget_c),
                   log_cap=None if cfg.log_cap is None else float(cfg.log_cap),
                   lost_weight=float(cfg.lost_weight), lost_tol=float(cfg.lost_tol),
                   tail_weight=float(cfg.tail_weight),
                   # the trust region's model reads every scenario's Jacobian: forward mode, whatever Adam would use
                   gradient="forward" if cfg.method == "trust-region" else cfg.gradient, controller=cfg.controller)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LossData:
    """What the loss reads (traced): MJX model, plants (leading axis: scenario), nominal model, reference,
    initial carry, weights (3,), per-scenario normalisation (N, 3) (``normalisation``) and feasibility
    (N,): 1 where the plant's demand ratio is at most 1 (``sim.demand``), else 0."""

    model: Any
    plant: plants.PlantParams
    nominal: Any
    ref: RefSample
    carry0: Any
    weights: jax.Array
    norm: jax.Array
    feasible: jax.Array

    def with_norm(self, norm) -> "LossData":
        """This data normalised by ``norm`` ((N, 3), or (3,) for every scenario; ``normalisation``), placed
        and typed as the current norms are, so that a jit-compiled loss fed both does not compile twice."""
        norm = jnp.broadcast_to(jnp.asarray(norm, self.norm.dtype), self.norm.shape)
        return dataclasses.replace(self, norm=jax.device_put(norm, self.norm.sharding))


def batch_terms(theta, data: LossData, spec: LossSpec):
    """(terms (N, ``N_TERMS``), bad (N,)) of the batch's rollouts (``drivers.mjx.batched_rollout``,
    checkpointed in chunks of ``spec.chunk_steps``) under gains exp(theta): one theta for every scenario,
    or with a leading scenario axis (N,) + theta.shape, one per scenario (the reverse pass's copies)."""
    per_scenario = theta.ndim == 3
    to_gains = lambda th: gains_from_theta(th, spec.saturation, spec.controller)
    gains = jax.vmap(to_gains)(theta) if per_scenario else to_gains(theta)
    params = Params(model=data.model, plant=data.plant, gains=gains, nominal=data.nominal)
    carry, _ = batched_rollout(params, spec.sim, tangent_from_start(data.carry0, theta), data.ref,
                               batched_gains=per_scenario,
                               chunk_steps=spec.chunk_steps, remat=spec.remat_steps)
    return jax.vmap(scenario_terms)(carry.acc)


def evaluate(theta, data: LossData, spec: LossSpec):
    """Forward only: dict of J, per-scenario losses (N,), terms (N, 3) (ise_p, tau_sq, tau_tv), the end
    errors (N, 2) (|e_p| at the end of the hold and at the end, m) and bad (N,)."""
    terms, bad = batch_terms(theta, data, spec)
    loss, losses = reduce_terms(terms, bad, data.weights, data.norm, spec, data.feasible)
    return dict(loss=loss, losses=losses, terms=terms[:, :3], ends=terms[:, 3:5], bad=bad, all_terms=terms)


def batch_jacobian(theta, data: LossData, spec: LossSpec):
    """(terms (N, ``N_TERMS``), bad (N,), d terms / d theta (N, ``N_TERMS``) + theta.shape) in forward
    mode: one jvp per entry of theta, vmapped, so one pass carries every tangent beside the primal state
    (which the vmap leaves unbatched: it is computed once). No reverse sweep, no stored trajectory: memory
    is that of a forward rollout with theta.size extra copies of the carry."""
    f = lambda th: batch_terms(th, data, spec)
    basis = jnp.eye(theta.size, dtype=theta.dtype).reshape((theta.size,) + theta.shape)
    push = lambda t: jax.jvp(f, (theta,), (t,), has_aux=True)
    terms, tangents, bad = jax.vmap(push, out_axes=(None, 0, None))(basis)
    return terms, bad, jnp.moveaxis(tangents, 0, -1).reshape(terms.shape + theta.shape)


def loss_and_grad(theta, data: LossData, spec: LossSpec):
    """(J, dJ/dtheta (theta's shape), aux): the batch's terms and their sensitivities, then the chain rule
    through ``reduce_terms`` (module doc), with each scenario's contribution masked where it is bad or
    non-finite and clipped. ``spec.gradient`` "reverse": one forward and one reverse pass (``jax.vjp``);
    "forward": ``batch_jacobian`` (the same gradient, to round-off)."""
    n = data.norm.shape[0]
    if spec.gradient == "forward":
        terms, bad, jac = batch_jacobian(theta, data, spec)
        jac = jnp.where(jnp.isfinite(jac), jac, jnp.zeros_like(jac))
        pull = lambda d: jnp.einsum("ik,ik...->i...", d, jac)
    else:
        thetas = jnp.broadcast_to(theta, (n,) + theta.shape)
        terms, pullback, bad = jax.vjp(lambda ths: batch_terms(ths, data, spec), thetas, has_aux=True)
        pull = lambda d: pullback(d)[0]
    (loss, losses), d_terms = jax.value_and_grad(reduce_terms, has_aux=True)(terms, bad, data.weights, data.norm,
                                                                             spec, data.feasible)
    d_terms = jnp.where(bad[:, None] | ~jnp.isfinite(d_terms), jnp.zeros_like(d_terms), d_terms)
    grads = pull(d_terms)
    grads = jnp.where(bad[:, None, None] | ~jnp.isfinite(grads), jnp.zeros_like(grads), grads)
    norms = n * jnp.sqrt(jnp.sum(grads**2, axis=(1, 2)))
    clipped = norms > spec.scenario_clip
    scale = jnp.where(clipped, spec.scenario_clip / jnp.where(clipped, norms, 1.0), 1.0)
    grad = jnp.sum(grads * scale[:, None, None], axis=0)
    aux = dict(losses=losses, terms=terms[:, :3], ends=terms[:, 3:5], bad=bad, clipped=clipped,
               scenario_grad_norm=norms, all_terms=terms)
    if spec.gradient == "forward":
        aux["jac"] = jac  # the trust region's model reads it
    return loss, grad, aux


def make_loss_data(mj_model, scenarios: list[Scenario], spec: LossSpec, dtype, weights=(1.0, 1.0, 1.0),
                   norm=(1.0, 1.0, 1.0)) -> LossData:
    """Host side: the LossData of a scenario batch (after ``apply_profile``), placed by the MJX driver: the
    plants sharded over the devices where the batch divides evenly among them (on the first device
    otherwise; the loss averages over real scenarios only, so it is never padded), the rest replicated."""
    if not scenarios:
        raise InputError("tune: the scenario batch is empty")
    n = len(scenarios)
    devices = jax.devices()
    driver = MJXDriver(mj_model, spec.sim, dtype=dtype, devices=devices if n % len(devices) == 0 else devices[:1])
    host = driver.host_plants(plants.plant_batch(mj_model, scenarios, jnp.dtype(dtype)), n)
    feasible = np.ones(n)
    if spec.lost_weight > 0:
        feasible = demand.demand(mj_model, scenarios, spec.sim)["feasible"].astype(np.float64)
    rep = lambda x: driver.replicate(jnp.asarray(x, dtype))
    return LossData(model=driver.model, plant=driver.put_plants(host), nominal=driver.nominal, ref=driver.ref,
                    carry0=driver.initial_carry(host), weights=rep(weights),
                    norm=rep(np.broadcast_to(np.asarray(norm, np.float64), (n, 3))), feasible=rep(feasible))
