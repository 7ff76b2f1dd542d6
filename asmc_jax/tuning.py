"""Gain tuning, the library part: config, log-parametrisation, the loss, and the chunked rollout.

The 12 gains (b, h, psi, sigma per joint) are tuned as theta = log(gains), an array of shape (4, 3)
(rows in ``controller.GAIN_FIELDS`` order). Each gain has a search range [lo, hi] (``DEFAULT_RANGES``);
theta is clipped into [log lo, log hi] after every update, so a gain that ends at a bound is visible
(``pinned``: within ``PIN_TOL`` of a bound in log space, i.e. within 1% of the bound's value).

Loss over a batch of scenarios i = 1..N (per-scenario terms t_i,k from the rollout's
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
form of issue 6's target (tracking better, torque and chattering no higher). A weighted sum of the
three log-ratios has no interior optimum under the realistic profile (measured: weights (1, 1, 1) drive
every gain up, towards tracking; (1, 3, 3) drive them down, towards torque), because the trade-off
between tracking and noise-driven torque is close to a straight line in log space.

``log_cap`` c soft-caps every log-ratio (x -> c tanh(x / c), ``log_ratios``) before the sums and means
above. Without it the budget's batch means are still set by the few scenarios that wind up: one of 16
training scenarios with a tau_sq log-ratio of 10 moves m_tau by 0.6, so the other 15 are held to about
0.55x of the paper's torque, and the jumps of that one scenario in and out of windup dominate the
training loss.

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

Gradients: one reverse pass through the batch. ``jax.vjp`` of the batch's terms (N, 3) with respect to
a per-scenario copy of theta (N, 4, 3) runs the rollouts forward; J is a function of the terms matrix
alone (``reduce_terms``), so dJ/dterms is cheap; the pullback of dJ/dterms gives each scenario's
contribution c_i to dJ/dtheta (for "mean", c_i = grad l_i / N; for "cvar" the subgradient, 1/k on the
worst k). A diverged scenario's contribution is masked with ``jnp.where`` so its NaNs cannot reach the
sum, and each N c_i (the scenario's gradient at the scale of the whole batch's) is clipped to norm
``scenario_clip`` (counted in the history) before the global-norm clip of the optimiser. Memory is bounded by
``chunked_rollout``: an outer ``lax.scan`` over time chunks of K control steps, each chunk a
``jax.checkpoint`` of ``rollout.rollout``, so reverse mode stores one carry per chunk boundary plus one
chunk's internals.

Nothing here is jit-compiled or vmapped over the batch at import time: ``make_functions`` returns the
pure functions, and the experiment layer (``tuning/``) jit-compiles them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import plants, rollout
from asmc_jax.controller import GAIN_FIELDS, Gains, make_gains, paper_gains
from asmc_jax.errors import InputError
from asmc_jax.scenarios import SamplingConfig, Scenario, ScenarioError, sample

#: Default search range [lo, hi] of each gain (same range on every joint).
#: b: sliding-surface slope, 1/s; h: boundary layer, rad/s; psi: adaptation rate, 1/s^2;
#: sigma: additive switching gain, rad/s^2. The paper's (15, 0.1, 60, 1) lies well inside each.
DEFAULT_RANGES = {"b": (1.0, 200.0), "h": (1e-3, 10.0), "psi": (1.0, 1e4), "sigma": (1e-2, 1e3)}
#: A gain counts as pinned at a bound when |log(gain) - log(bound)| <= PIN_TOL (within 1%).
PIN_TOL = 0.01
PROFILES = ("ideal", "realistic")
REDUCTIONS = ("mean", "cvar", "budget")
TRANSFORMS = ("linear", "log")
DTYPES = {"float32": jnp.float32, "float64": jnp.float64}


# ---------------------------------------------------------------------------------------------- config


def _number(where, value, lo=None, hi=None, lo_open=False, integer=False):
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    if ok and integer:
        ok = float(value).is_integer()
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        kind = "an integer" if integer else "a finite number"
        rng = ""
        if lo is not None:
            rng = f" {'>' if lo_open else '>='} {lo:g}"
        if hi is not None:
            rng += f"{' and' if rng else ''} <= {hi:g}"
        raise InputError(f"{where}: must be {kind}{rng}, got {value!r}")
    return int(value) if integer else float(value)


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A tuning run (validated at construction; ``from_json`` reads the config file format).

    Attributes:
      seed: PRNG seed; the training, validation and noise seeds are folded from it.
      n_train, n_val: scenarios in the training and validation batches (validation: same distribution,
        other draws; forward only, every ``val_every`` iterations).
      sampling: the scenario distribution (``scenarios.SamplingConfig``); ``fault_fraction`` of the
        scenarios have an abrupt fault at fault_time ~ U[fault_time_range], the rest from t = 0.
      profile: interface profile of every scenario, "realistic" (default) or "ideal" (``apply_profile``).
      horizon: simulated seconds per rollout.
      integrator, physics_substeps: the plant's physics (``rollout.SimConfig``; default the project's RK4
        with 2 substeps of 0.5 ms under the 1 ms control period).
      iterations, lr, clip: Adam steps on theta = log(gains), learning rate (log units per step), and
        the global-norm gradient clip.
      w_e, w_tau, w_c: weights of the tracking, torque and chattering terms (> 0; see the module doc).
      transform: per-scenario loss, "linear" (default: terms over the batch means at the paper's gains)
        or "log" (log-ratios to the scenario's own terms at the paper's gains; module doc).
      reduce, cvar_alpha: "mean", or "cvar": the mean of the worst ceil(alpha N) scenario losses, or
        "budget" (needs transform "log"): the tracking log-ratio with the torque and chattering
        log-ratios held to a budget (module doc).
      budget_weight, budget_tau, budget_c: mu, B_tau and B_c of "budget" (B: ratios to the paper's gains).
      log_cap: null (default) or c > 0: each log-ratio x becomes c tanh(x / c) (``log_ratios``; log only).
      time_chunk_steps: control steps per ``jax.checkpoint`` chunk (the largest divisor of the horizon's
        steps not above it is used).
      remat_steps: also checkpoint every control step inside a chunk (less memory, ~1.3x compute).
      divergence_penalty: loss of a diverged scenario (linear: normalised units, 3 is the paper gains'
        loss; log: every term counts as this many times its value at the paper's gains).
      scenario_clip: each scenario's gradient (N times its contribution to dJ/dtheta: d l_i / d theta
        under "mean") is scaled down to this norm before the sum. Typical per-scenario gradients are O(1) (measured: |d log term /
        d theta| <= 4 at the paper's gains); a rare scenario whose gradient explodes (seen: a batch
        gradient norm of 5e15 in float32 over 0.5 s, from one scenario; the sensitivity of a stick-slip
        transition of the stiff Coulomb friction) would otherwise set the whole step's direction.
      val_every: iterations between validation evaluations.
      initial_gains: {"b", "h", "psi", "sigma"}: numbers or lists of 3 (default: the paper's).
      ranges: {"b": [lo, hi], ...} search ranges (default ``DEFAULT_RANGES``).
      dtype: "float32" (default) or "float64".
    """

    seed: int = 0
    n_train: int = 256
    n_val: int = 64
    sampling: SamplingConfig = SamplingConfig(lam_lo=0.3, scale_range=(0.8, 1.2), friction_range=(0.0, 2.0),
                                              fault_time_range=(0.5, 8.0))
    fault_fraction: float = 0.5
    profile: str = "realistic"
    horizon: float = 10.0
    integrator: str = "rk4"
    physics_substeps: int = 2
    iterations: int = 120
    lr: float = 0.05
    clip: float = 1.0
    w_e: float = 1.0
    w_tau: float = 1.0
    w_c: float = 1.0
    transform: str = "linear"
    reduce: str = "mean"
    cvar_alpha: float = 0.1
    budget_weight: float = 10.0
    budget_tau: float = 1.0
    budget_c: float = 1.0
    log_cap: float | None = None
    time_chunk_steps: int = 100
    remat_steps: bool = False
    divergence_penalty: float = 30.0
    scenario_clip: float = 10.0
    val_every: int = 5
    initial_gains: dict | None = None
    ranges: dict | None = None
    dtype: str = "float32"

    def __post_init__(self):
        w = "tune"
        _number(f"{w}.seed", self.seed, 0, integer=True)
        for name in ("n_train", "n_val", "iterations", "time_chunk_steps", "val_every"):
            _number(f"{w}.{name}", getattr(self, name), 1, integer=True)
        _number(f"{w}.fault_fraction", self.fault_fraction, 0.0, 1.0)
        if self.profile not in PROFILES:
            raise InputError(f"{w}.profile: must be one of {list(PROFILES)}, got {self.profile!r}")
        _number(f"{w}.horizon", self.horizon, 0.0, lo_open=True)
        _number(f"{w}.lr", self.lr, 0.0, lo_open=True)
        _number(f"{w}.clip", self.clip, 0.0, lo_open=True)
        for name in ("w_e", "w_tau", "w_c"):
            _number(f"{w}.{name}", getattr(self, name), 0.0, lo_open=True)
        if self.transform not in TRANSFORMS:
            raise InputError(f"{w}.transform: must be one of {list(TRANSFORMS)}, got {self.transform!r}")
        if self.reduce not in REDUCTIONS:
            raise InputError(f"{w}.reduce: must be one of {list(REDUCTIONS)}, got {self.reduce!r}")
        _number(f"{w}.cvar_alpha", self.cvar_alpha, 0.0, 1.0, lo_open=True)
        for name in ("budget_weight", "budget_tau", "budget_c"):
            _number(f"{w}.{name}", getattr(self, name), 0.0, lo_open=True)
        if self.log_cap is not None:
            _number(f"{w}.log_cap", self.log_cap, 0.0, lo_open=True)
            if self.transform != "log":
                raise InputError(f"{w}.log_cap: needs transform 'log', got transform {self.transform!r}")
        if self.reduce == "budget" and self.transform != "log":
            raise InputError(f"{w}.reduce: 'budget' needs transform 'log', got transform {self.transform!r}")
        _number(f"{w}.divergence_penalty", self.divergence_penalty, 1.0 if self.transform == "log" else 0.0,
                lo_open=True)
        _number(f"{w}.scenario_clip", self.scenario_clip, 0.0, lo_open=True)
        if not isinstance(self.remat_steps, bool):
            raise InputError(f"{w}.remat_steps: must be true or false, got {self.remat_steps!r}")
        if self.dtype not in DTYPES:
            raise InputError(f"{w}.dtype: must be one of {list(DTYPES)}, got {self.dtype!r}")
        if not isinstance(self.sampling, SamplingConfig):
            raise InputError(f"{w}.sampling: must be a SamplingConfig")
        object.__setattr__(self, "ranges", _ranges(self.ranges))
        object.__setattr__(self, "initial_gains", _initial(self.initial_gains, self.ranges))
        self.sim()  # the horizon must be a whole number of control periods

    def sim(self) -> rollout.SimConfig:
        try:
            return rollout.SimConfig(horizon=self.horizon, integrator=self.integrator,
                                     physics_substeps=self.physics_substeps)
        except InputError as exc:
            raise InputError(f"tune: {exc}") from None

    def space(self) -> "GainSpace":
        return GainSpace.from_ranges(self.ranges)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["sampling"] = dataclasses.asdict(self.sampling)
        return d

    @classmethod
    def from_json(cls, obj) -> "TuneConfig":
        if not isinstance(obj, dict):
            raise InputError("tune: the config must be a JSON object")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(obj) - fields - {"comment"})
        if unknown:
            raise InputError(f"tune: unknown field(s) {unknown}; allowed: {sorted(fields)}")
        kw = {k: v for k, v in obj.items() if k in fields}
        if "sampling" in kw:
            s = kw["sampling"]
            sfields = {f.name for f in dataclasses.fields(SamplingConfig)}
            if not isinstance(s, dict) or set(s) - sfields:
                raise InputError(f"tune.sampling: must be an object with keys from {sorted(sfields)}, got {s!r}")
            s = {k: tuple(v) if isinstance(v, list) else v for k, v in s.items()}
            try:
                kw["sampling"] = SamplingConfig(**{**dataclasses.asdict(cls.sampling), **s})
            except ScenarioError as exc:
                raise InputError(f"tune.{exc}") from None
        return cls(**kw)


def _ranges(ranges) -> dict:
    out = dict(DEFAULT_RANGES)
    if ranges is None:
        return out
    if not isinstance(ranges, dict) or set(ranges) - set(GAIN_FIELDS):
        raise InputError(f"tune.ranges: must be an object with keys from {list(GAIN_FIELDS)}, got {ranges!r}")
    for k, v in ranges.items():
        if (not isinstance(v, (list, tuple)) or len(v) != 2
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in v)
                or not 0 < v[0] < v[1]):
            raise InputError(f"tune.ranges.{k}: must be [lo, hi] with 0 < lo < hi, got {v!r}")
        out[k] = (float(v[0]), float(v[1]))
    return out


def _initial(initial, ranges) -> dict:
    if initial is None:
        g = paper_gains("tanh").to_json()
    else:
        if not isinstance(initial, dict) or set(initial) != set(GAIN_FIELDS):
            raise InputError(f"tune.initial_gains: must be an object with exactly the keys {list(GAIN_FIELDS)}")
        g = make_gains(*(initial[k] for k in GAIN_FIELDS), "tanh", where="tune.initial_gains").to_json()
    for k in GAIN_FIELDS:
        lo, hi = ranges[k]
        if any(not lo <= x <= hi for x in g[k]):
            raise InputError(f"tune.initial_gains.{k}: must lie in the search range [{lo:g}, {hi:g}], got {g[k]}")
    return {k: g[k] for k in GAIN_FIELDS}


def load_config(path) -> TuneConfig:
    from asmc_jax.io import read_json_input

    return TuneConfig.from_json(read_json_input(path, "tune config"))


# ----------------------------------------------------------------------------------- parametrisation


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """theta = log(gains), shape (4, 3) (rows: b, h, psi, sigma), boxed in [lo, hi] (log, (4, 3) each)."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def from_ranges(cls, ranges: dict) -> "GainSpace":
        lo = np.log(np.array([[ranges[k][0]] * 3 for k in GAIN_FIELDS]))
        hi = np.log(np.array([[ranges[k][1]] * 3 for k in GAIN_FIELDS]))
        return cls(lo, hi)

    def project(self, theta):
        return jnp.clip(theta, jnp.asarray(self.lo, theta.dtype), jnp.asarray(self.hi, theta.dtype))

    def pinned(self, theta) -> dict:
        """Per gain name, a list of 3: "lo" / "hi" when within ``PIN_TOL`` of that bound, else None."""
        th = np.asarray(theta, np.float64)
        out = {}
        for r, k in enumerate(GAIN_FIELDS):
            out[k] = ["lo" if th[r, j] - self.lo[r, j] <= PIN_TOL else "hi" if self.hi[r, j] - th[r, j] <= PIN_TOL
                      else None for j in range(3)]
        return out


def theta_from_gains(gains) -> np.ndarray:
    """log of a Gains (or its JSON dict), shape (4, 3), float64."""
    d = gains.to_json() if isinstance(gains, Gains) else gains
    return np.log(np.array([d[k] for k in GAIN_FIELDS], np.float64))


def gains_from_theta(theta, saturation: str = "tanh") -> Gains:
    """exp(theta) as a (traceable) Gains pytree."""
    g = jnp.exp(theta)
    return Gains(b=g[0], h=g[1], psi=g[2], sigma=g[3], saturation=saturation)


def gains_json(theta, saturation: str = "tanh") -> dict:
    """The ``asmc validate`` gains format of theta (host side)."""
    g = np.exp(np.asarray(theta, np.float64))
    out = {k: [float(x) for x in g[r]] for r, k in enumerate(GAIN_FIELDS)}
    out["saturation"] = saturation
    return out


# --------------------------------------------------------------------------------------- scenarios


def sample_batch(key, n: int, cfg: TuneConfig, prefix: str) -> list[Scenario]:
    """n scenarios from ``cfg.sampling``: the first n - round(fault_fraction n) with faults from t = 0,
    the rest with abrupt faults at fault_time ~ U[fault_time_range] (each group its own stream of ``key``)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(f"tune: a scenario batch must hold at least 1 scenario, got {n!r}")
    n_abrupt = int(round(cfg.fault_fraction * n))
    out = []
    if n - n_abrupt:
        base = dataclasses.replace(cfg.sampling, fault_time_range=(0.0, 0.0))
        out += sample(jax.random.fold_in(key, 0), n - n_abrupt, base, prefix, 0)
    if n_abrupt:
        out += sample(jax.random.fold_in(key, 1), n_abrupt, cfg.sampling, prefix, n - n_abrupt)
    return out


def noise_seeds(seed: int, stream: int, n: int) -> list[int]:
    """Per-scenario noise seeds (distinct per stream: 0 training, 1 validation, 2 held-out), as ints."""
    ss = np.random.SeedSequence([int(seed), int(stream)])
    return [int(x) for x in ss.generate_state(n, np.uint32)]


#: Scenario streams of a seed: each batch draws its scenarios and noise seeds from its own stream.
STREAMS = {"train": 0, "val": 1, "heldout": 2}


def profiled_batch(cfg: TuneConfig, stream: str, n: int) -> list[Scenario]:
    """The n scenarios of ``stream`` ("train", "val", "heldout") of ``cfg.seed``: drawn by ``sample_batch``
    from ``fold_in(key(seed), stream)``, named ``<stream><i>``, under ``cfg.profile`` with per-scenario
    noise seeds of the same stream (``noise_seeds``)."""
    k = STREAMS[stream]
    drawn = sample_batch(jax.random.fold_in(jax.random.key(cfg.seed), k), n, cfg, stream)
    return apply_profile(drawn, cfg.profile, noise_seeds(cfg.seed, k, n))


def apply_profile(scenarios: list[Scenario], profile: str, seeds: list[int]) -> list[Scenario]:
    """The one place where the tuning config's interface profile meets the scenarios.

    Every scenario gets ``profile`` ("ideal": no sensor or actuator effects; "realistic": the defaults of
    ``asmc_jax.interface.PROFILES``) and its own noise seed from ``seeds``.
    """
    if profile not in PROFILES:
        raise InputError(f"tune.profile: must be one of {list(PROFILES)}, got {profile!r}")
    if len(seeds) != len(scenarios):
        raise ValueError("one noise seed per scenario")
    return [dataclasses.replace(s, profile=profile, seed=int(k)) for s, k in zip(scenarios, seeds)]


# ----------------------------------------------------------------------------------------- the loss


def chunked_rollout(params: rollout.Params, sim: rollout.SimConfig, carry, ref: rollout.RefSample,
                    chunk_steps: int, remat_steps: bool = False):
    """``rollout.rollout`` over ``ref`` as a scan of ``jax.checkpoint``-ed chunks of ``chunk_steps`` rows.

    ``chunk_steps`` must divide the number of rows. Each chunk calls ``rollout.rollout``, which applies
    the plant's mass properties to the model at its start: ``plants.perturb`` sets (does not scale)
    them, so doing it once per chunk gives the same model. Returns the final carry.
    """
    n = ref.t.shape[0]
    if n % chunk_steps:
        raise ValueError(f"chunk_steps {chunk_steps} must divide the {n} reference rows")
    rows = jax.tree_util.tree_map(lambda x: x.reshape((n // chunk_steps, chunk_steps) + x.shape[1:]), ref)

    @jax.checkpoint
    def chunk(p, c, r):
        c, _ = rollout.rollout(p, sim, c, r, record=False, remat=remat_steps)
        return c

    carry, _ = jax.lax.scan(lambda c, r: (chunk(params, c, r), None), carry, rows)
    return carry


def scenario_terms(acc) -> tuple[jax.Array, jax.Array]:
    """(terms (3,): ise_p, tau_sq, tau_tv; bad: diverged or non-finite) of one scenario's accumulator."""
    terms = jnp.stack([acc.ise_p, acc.tau_sq, acc.tau_tv])
    bad = acc.diverged | ~jnp.all(jnp.isfinite(terms))
    return terms, bad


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


def reduce_terms(terms, bad, weights, norm, spec: "LossSpec"):
    """(J, per-scenario losses (N,)) of a batch's terms (N, 3), bad (N,), norms (N, 3) (module doc)."""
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

    sim: rollout.SimConfig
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

    @classmethod
    def from_config(cls, cfg: TuneConfig) -> "LossSpec":
        sim = cfg.sim()
        return cls(sim=sim, chunk_steps=rollout.chunk_length(sim.n_steps, cfg.time_chunk_steps), remat_steps=cfg.remat_steps,
                   reduce=cfg.reduce, alpha=float(cfg.cvar_alpha), penalty=float(cfg.divergence_penalty),
                   scenario_clip=float(cfg.scenario_clip), transform=cfg.transform,
                   budget_weight=float(cfg.budget_weight), budget_tau=float(cfg.budget_tau), budget_c=float(cfg.budget_c),
                   log_cap=None if cfg.log_cap is None else float(cfg.log_cap))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LossData:
    """What the loss reads (traced): MJX model, plants (leading axis: scenario), nominal model, reference,
    initial carry, weights (3,) and per-scenario normalisation (N, 3) (``normalisation``)."""

    model: Any
    plant: plants.PlantParams
    nominal: Any
    ref: rollout.RefSample
    carry0: Any
    weights: jax.Array
    norm: jax.Array


def scenario_rollout_terms(theta, data: LossData, plant, spec: LossSpec):
    """(terms (3,), bad) of one scenario under gains exp(theta)."""
    gains = gains_from_theta(theta, spec.saturation)
    params = rollout.Params(model=data.model, plant=plant, gains=gains, nominal=data.nominal)
    carry = chunked_rollout(params, spec.sim, data.carry0, data.ref, spec.chunk_steps, spec.remat_steps)
    return scenario_terms(carry.acc)


def evaluate(theta, data: LossData, spec: LossSpec):
    """Forward only: dict of J, per-scenario losses (N,), terms (N, 3) and bad (N,)."""
    terms, bad = jax.vmap(lambda p: scenario_rollout_terms(theta, data, p, spec))(data.plant)
    loss, losses = reduce_terms(terms, bad, data.weights, data.norm, spec)
    return dict(loss=loss, losses=losses, terms=terms, bad=bad)


def loss_and_grad(theta, data: LossData, spec: LossSpec):
    """(J, dJ/dtheta (4, 3), aux): one forward and one reverse pass through the batch (module doc), with
    each scenario's contribution masked where it is bad or non-finite and clipped."""
    n = data.norm.shape[0]
    thetas = jnp.broadcast_to(theta, (n,) + theta.shape)
    batch = lambda ths: jax.vmap(lambda th, p: scenario_rollout_terms(th, data, p, spec))(ths, data.plant)
    terms, pullback, bad = jax.vjp(batch, thetas, has_aux=True)
    (loss, losses), d_terms = jax.value_and_grad(reduce_terms, has_aux=True)(terms, bad, data.weights, data.norm, spec)
    d_terms = jnp.where(bad[:, None] | ~jnp.isfinite(d_terms), jnp.zeros_like(d_terms), d_terms)
    (grads,) = pullback(d_terms)
    grads = jnp.where(bad[:, None, None] | ~jnp.isfinite(grads), jnp.zeros_like(grads), grads)
    norms = n * jnp.sqrt(jnp.sum(grads**2, axis=(1, 2)))
    clipped = norms > spec.scenario_clip
    scale = jnp.where(clipped, spec.scenario_clip / jnp.where(clipped, norms, 1.0), 1.0)
    grad = jnp.sum(grads * scale[:, None, None], axis=0)
    return loss, grad, dict(losses=losses, terms=terms, bad=bad, clipped=clipped, scenario_grad_norm=norms)


def make_loss_data(mj_model, scenarios: list[Scenario], spec: LossSpec, dtype, weights=(1.0, 1.0, 1.0),
                   norm=(1.0, 1.0, 1.0)) -> LossData:
    """Host side: the LossData of a scenario batch (after ``apply_profile``)."""
    from asmc_jax.robot import NOMINAL
    from asmc_jax.trajectory import TrajectoryConfig

    if not scenarios:
        raise InputError("tune: the scenario batch is empty")
    model = rollout.put_configured(mj_model, spec.sim)
    np_dtype = np.dtype(jnp.dtype(dtype).name)
    host = plants.plant_batch(mj_model, scenarios, np_dtype)
    plant = jax.tree_util.tree_map(jnp.asarray, host)
    return LossData(model=model, plant=plant, nominal=NOMINAL.astype(dtype),
                    ref=rollout.make_reference(TrajectoryConfig(), spec.sim, dtype),
                    carry0=rollout.init_carry(model, dtype, host), weights=jnp.asarray(weights, dtype),
                    norm=jnp.asarray(np.broadcast_to(np.asarray(norm, np.float64), (len(scenarios), 3)), dtype))
