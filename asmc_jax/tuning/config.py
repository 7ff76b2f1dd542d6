"""The tuning config: one JSON file per run (``tuning/configs/``), validated at construction.

Every field is checked before anything is compiled; a bad value ends the command with a one-line error
naming the field (``tune.<field>``) and its allowed range.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from asmc_jax import data
from asmc_jax.control import gains as gm
from asmc_jax.drivers.mjx import DTYPES
from asmc_jax.errors import InputError
from asmc_jax.io import read_json_input
from asmc_jax.scenario.scenarios import SamplingConfig, ScenarioError, check_fault_times, check_seed
from asmc_jax.sim.step import SimConfig
from asmc_jax.tuning.space import DEFAULT_RANGES, TUNED_FIELDS, GainSpace
from asmc_jax.tuning.worst_case import WorstCaseSpec

PROFILES = ("ideal", "realistic")
REDUCTIONS = ("mean", "cvar", "budget")
GRADIENTS = ("reverse", "forward")
METHODS = ("trust-region", "adam")
TRANSFORMS = ("linear", "log")


def _finite(value) -> bool:
    """A finite number; an integer beyond +-2^63 is not (math.isfinite would overflow on it)."""
    if isinstance(value, int):
        return -2**63 < value < 2**63
    return math.isfinite(value)


def _number(where, value, lo=None, hi=None, lo_open=False, integer=False):
    ok = not isinstance(value, bool) and isinstance(value, int if integer else (int, float)) and _finite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        kind = "an integer" if integer else "a finite number"
        bound = lambda x: str(x) if isinstance(x, int) else f"{x:g}"  # noqa: E731
        rng = ""
        if lo is not None:
            rng = f" {'>' if lo_open else '>='} {bound(lo)}"
        if hi is not None:
            rng += f"{' and' if rng else ''} <= {bound(hi)}"
        shown = repr(value)
        if len(shown) > 40:  # a 400-digit integer: its head and its length
            shown = f"{shown[:16]}... ({len(shown)} characters)"
        raise InputError(f"{where}: must be {kind}{rng}, got {shown}")
    return int(value) if integer else float(value)


@dataclasses.dataclass(frozen=True)
class TrustRegion:
    """Settings of the trust region (``trust_region``; log units of the gains: 0.1 lets every gain move by up to 10.5%)."""

    radius: float = 0.1
    radius_max: float = 1.0
    radius_min: float = 1e-3
    max_tries: int = 16
    steps: int = 10

    def __post_init__(self):
        for name in ("radius", "radius_max", "radius_min"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise InputError(f"tune.tr_{name}: must be a finite number > 0, got {v!r}")
        if not self.radius_min <= self.radius <= self.radius_max:
            raise InputError(f"tune.tr_radius: must lie in [tr_radius_min, tr_radius_max] = [{self.radius_min:g}, "
                             f"{self.radius_max:g}], got {self.radius:g}")
        for name in ("max_tries", "steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"tune.tr_{name}: must be an integer >= 1, got {v!r}")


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
      integrator, physics_substeps: the plant's physics (``SimConfig``; default the project's RK4
        with 2 substeps of 0.5 ms under the 1 ms control period).
      method: the optimiser on theta = log(gains): "trust-region" (default: checked steps on a model from
        forward-mode Jacobians, ``trust_region``) or "adam" (optax; ``lr`` and ``clip``).
      iterations: optimiser iterations (a trust-region iteration: one Jacobian pass and up to
        ``tr_max_tries`` scored candidates).
      lr, clip: Adam's learning rate (log units per step) and global-norm gradient clip.
      tr_radius, tr_radius_max, tr_radius_min: the trust region's initial, largest and smallest radius (log
        units: 0.1 lets each gain move by up to 10.5% per step); a region that shrinks below tr_radius_min
        restarts at tr_radius once, and a run whose region collapses twice in a row stops ("converged").
      tr_max_tries, tr_steps: candidates scored, and steps accepted, per Jacobian pass (the steps after the
        first on the model corrected by Broyden's secant update: one forward pass each).
      w_e, w_tau, w_c: weights of the tracking, torque and chattering terms (> 0; see the module doc).
      transform: per-scenario loss, "linear" (default: terms over the batch means at the paper's gains)
        or "log" (log-ratios to the scenario's own terms at the paper's gains; module doc).
      reduce, cvar_alpha: "mean", or "cvar": the mean of the worst ceil(alpha N) scenario losses, or
        "budget" (needs transform "log"): the tracking log-ratio with the torque and chattering
        log-ratios held to a budget (module doc).
      budget_weight, budget_tau, budget_c: mu, B_tau and B_c of "budget" (B: ratios to the paper's gains).
      log_cap: null (default) or c > 0: each log-ratio x becomes c tanh(x / c) (``log_ratios``; log only).
      lost_weight, lost_tol: weight (>= 0; default 0, off) of the lost-path penalty, and its threshold, m
        (default 1 mm): a smooth hinge on the log of the run's RMS tracking error and of e_p at the end
        of the hold at A and at the end, each against lost_tol (``loss.lost_penalty``; never capped).
      tail_weight: weight (>= 0; default 0, off) of the CVaR (over the worst ceil(cvar_alpha N)
        scenarios) of the uncapped tracking log-ratio, added to the loss.
      gradient: Adam's gradient, "reverse" (default: one vjp through the checkpointed rollout) or "forward"
        (one jvp per tuned parameter, in one pass: no reverse sweep, no checkpoints; ``loss.loss_and_grad``).
        The trust-region method always runs forward mode: its model reads every scenario's Jacobian.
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
      controller: the law tuned, "asmc" (default: the paper's; theta (4, 3)), "basmc" (the bounded law:
        also leak, dead_zone and backcalc, theta (7, 3); z_floor, tau_max and z_max held at their defaults,
        ``space``) or
        "smc" (the fixed-gain baseline: b, h, sigma, theta (3, 3); from ``gains.default_gains("smc")``).
        The loss is normalised at the paper's ASMC gains under every one.
      initial_gains: {"b", "h", "psi", "sigma"} (basmc: and "leak", "dead_zone", "backcalc"): numbers or lists of 3,
        or a gains source of the law (``gains.load_gains``: "paper", a committed name or a path; its held
        fields must be the law's defaults); default the law's defaults (``gains.LAWS``). Stored as the dict.
      ranges: {"b": [lo, hi], ...} search ranges of the controller's tuned fields (default ``DEFAULT_RANGES``).
      dtype: "float32" (default) or "float64".
      worst_case_every: min-max tuning (0, the default: off): before every this many iterations (the first
        included), a worst-case search of the current gains (``worst_case``: ``worst_case_starts`` starts x
        ``worst_case_steps`` steps of projected ascent over the faults, masses and friction of the
        sampling box, constant faults, among plants the drives can track) replaces the first
        ``worst_case_count`` training scenarios (constant faults all) with the worst it found, each under
        the replaced one's profile and noise seed; the validation batch stays as drawn.
      resample_every: scenario resampling (0, the default: off): every this many iterations a fresh training
        batch of n_train scenarios is drawn from the sampling box (``batches.training_batch``: draw
        iteration // resample_every, its own stream of the seed; draw 0 is the usual batch), each normalised
        at the paper's gains as the first batch was, so that the run sees more scenarios for the same
        programs (same shapes: nothing recompiles). Every draw runs the whole horizon; the validation batch
        stays as drawn. Not with min-max tuning (worst_case_every), which trains on a batch of its own.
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
    method: str = "trust-region"
    tr_radius: float = 0.1
    tr_radius_max: float = 1.0
    tr_radius_min: float = 1e-3
    tr_max_tries: int = 16
    tr_steps: int = 10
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
    lost_weight: float = 0.0
    lost_tol: float = 1e-3
    tail_weight: float = 0.0
    gradient: str = "reverse"
    time_chunk_steps: int = 100
    remat_steps: bool = False
    divergence_penalty: float = 30.0
    scenario_clip: float = 10.0
    val_every: int = 5
    initial_gains: dict | str | None = None
    ranges: dict | None = None
    dtype: str = "float32"
    controller: str = "asmc"
    worst_case_every: int = 0
    worst_case_count: int = 4
    worst_case_starts: int = 4
    worst_case_steps: int = 4
    resample_every: int = 0

    def __post_init__(self):
        w = "tune"
        if isinstance(self.seed, int) and not isinstance(self.seed, bool):
            check_seed(self.seed, f"{w}.seed")
        _number(f"{w}.seed", self.seed, 0, integer=True)
        for name in ("n_train", "n_val", "iterations", "time_chunk_steps", "val_every", "physics_substeps"):
            _number(f"{w}.{name}", getattr(self, name), 1, integer=True)
        _number(f"{w}.fault_fraction", self.fault_fraction, 0.0, 1.0)
        if not isinstance(self.profile, str) or self.profile not in PROFILES:
            raise InputError(f"{w}.profile: must be one of {list(PROFILES)}, got {self.profile!r}")
        _number(f"{w}.horizon", self.horizon, 0.0, lo_open=True)
        SimConfig.check_steps(self.horizon, SimConfig.control_period, w, self.physics_substeps)
        if not isinstance(self.method, str) or self.method not in METHODS:
            raise InputError(f"{w}.method: must be one of {list(METHODS)}, got {self.method!r}")
        self.trust_region()
        _number(f"{w}.lr", self.lr, 0.0, lo_open=True)
        _number(f"{w}.clip", self.clip, 0.0, lo_open=True)
        for name in ("w_e", "w_tau", "w_c"):
            _number(f"{w}.{name}", getattr(self, name), 0.0, lo_open=True)
        if not isinstance(self.transform, str) or self.transform not in TRANSFORMS:
            raise InputError(f"{w}.transform: must be one of {list(TRANSFORMS)}, got {self.transform!r}")
        if not isinstance(self.reduce, str) or self.reduce not in REDUCTIONS:
            raise InputError(f"{w}.reduce: must be one of {list(REDUCTIONS)}, got {self.reduce!r}")
        _number(f"{w}.cvar_alpha", self.cvar_alpha, 0.0, 1.0, lo_open=True)
        for name in ("budget_weight", "budget_tau", "budget_c"):
            _number(f"{w}.{name}", getattr(self, name), 0.0, lo_open=True)
        if self.log_cap is not None:
            _number(f"{w}.log_cap", self.log_cap, 0.0, lo_open=True)
            if self.transform != "log":
                raise InputError(f"{w}.log_cap: needs transform 'log', got transform {self.transform!r}")
        _number(f"{w}.lost_weight", self.lost_weight, 0.0)
        _number(f"{w}.lost_tol", self.lost_tol, 0.0, lo_open=True)
        _number(f"{w}.tail_weight", self.tail_weight, 0.0)
        if self.tail_weight > 0 and self.transform != "log":
            raise InputError(f"{w}.tail_weight: needs transform 'log', got transform {self.transform!r}")
        if not isinstance(self.gradient, str) or self.gradient not in GRADIENTS:
            raise InputError(f"{w}.gradient: must be one of {list(GRADIENTS)}, got {self.gradient!r}")
        if self.reduce == "budget" and self.transform != "log":
            raise InputError(f"{w}.reduce: 'budget' needs transform 'log', got transform {self.transform!r}")
        _number(f"{w}.divergence_penalty", self.divergence_penalty, 1.0 if self.transform == "log" else 0.0,
                lo_open=True)
        _number(f"{w}.scenario_clip", self.scenario_clip, 0.0, lo_open=True)
        if not isinstance(self.remat_steps, bool):
            raise InputError(f"{w}.remat_steps: must be true or false, got {self.remat_steps!r}")
        if not isinstance(self.dtype, str) or self.dtype not in DTYPES:
            raise InputError(f"{w}.dtype: must be one of {list(DTYPES)}, got {self.dtype!r}")
        if not isinstance(self.sampling, SamplingConfig):
            raise InputError(f"{w}.sampling: must be a SamplingConfig")
        if not isinstance(self.controller, str) or self.controller not in TUNED_FIELDS:
            raise InputError(f"{w}.controller: must be one of {list(TUNED_FIELDS)}, got {self.controller!r}")
        object.__setattr__(self, "ranges", _ranges(self.ranges, self.controller))
        object.__setattr__(self, "initial_gains", _initial(self.initial_gains, self.ranges, self.controller))
        self.sim()  # the horizon must be a whole number of control periods
        self.check_worst_case()
        _number(f"{w}.resample_every", self.resample_every, 0, integer=True)
        if self.resample_every and self.worst_case_every:
            raise InputError(f"{w}.resample_every: must be 0 with min-max tuning (worst_case_every "
                             f"{self.worst_case_every}), which trains on a batch of its own; got {self.resample_every}")

    def sim(self) -> SimConfig:
        try:
            return SimConfig(horizon=self.horizon, integrator=self.integrator,
                                     physics_substeps=self.physics_substeps)
        except InputError as exc:
            raise InputError(f"tune: {exc}") from None

    def check_fault_times(self) -> None:
        """Refuse a sampling.fault_time_range that reaches the horizon where faults start in the run
        (``fault_fraction`` > 0): those scenarios would tune for a fault that never acts. (A benchmark of the
        step's speed on a shorter horizon does not call this.)"""
        if self.fault_fraction > 0:
            check_fault_times(self.horizon, fault_time_range=self.sampling.fault_time_range, where="tune.sampling.fault_time_range")

    def check_worst_case(self) -> None:
        """The min-max settings (``worst_case_every``): a one-line error naming the field."""
        w = "tune"
        _number(f"{w}.worst_case_every", self.worst_case_every, 0, integer=True)
        for name in ("worst_case_count", "worst_case_starts", "worst_case_steps"):
            _number(f"{w}.{name}", getattr(self, name), 1, integer=True)
        if not self.worst_case_every:
            return
        constant = self.n_train - int(round(self.fault_fraction * self.n_train))
        if self.worst_case_count > constant:
            raise InputError(f"{w}.worst_case_count: must be at most the {constant} training scenarios with "
                             f"constant faults (n_train x (1 - fault_fraction)), got {self.worst_case_count}")
        if self.worst_case_count > self.worst_case_starts:
            raise InputError(f"{w}.worst_case_count: must be at most worst_case_starts = {self.worst_case_starts} "
                             f"(one worst scenario per start), got {self.worst_case_count}")
        if self.horizon <= SimConfig.settle_time:
            raise InputError(f"{w}.horizon: must exceed {SimConfig.settle_time:g} s for the worst-case search "
                             f"(it maximises ep_max after 1 s), got {self.horizon:g}")
        try:
            self.worst_case_spec()
        except InputError as exc:
            raise InputError(f"{w}.sampling: the box of the worst-case search: {exc}") from None

    def worst_case_spec(self):
        """The search of min-max tuning (``worst_case.WorstCaseSpec``): the sampling box, constant faults."""
        s = self.sampling
        box = (("lam", (s.lam_lo, 1.0)), ("mass_scale", tuple(s.scale_range)), ("com_scale", tuple(s.scale_range)),
               ("inertia_scale", tuple(s.scale_range)), ("friction_scale", tuple(s.friction_range)))
        return WorstCaseSpec(starts=self.worst_case_starts, steps=self.worst_case_steps, seed=self.seed, box=box,
                             profile=self.profile)

    def trust_region(self) -> TrustRegion:
        return TrustRegion(self.tr_radius, self.tr_radius_max, self.tr_radius_min, self.tr_max_tries, self.tr_steps)

    def space(self) -> "GainSpace":
        return GainSpace.from_ranges(self.ranges, self.controller)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["sampling"] = dataclasses.asdict(self.sampling)
        if not self.worst_case_every:  # off: the file (and the fingerprint) of an ordinary run as it always was
            d = {k: v for k, v in d.items() if not k.startswith("worst_case_")}
        if not self.resample_every:  # likewise
            del d["resample_every"]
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


def _ranges(ranges, controller: str = "asmc") -> dict:
    fields = TUNED_FIELDS[controller]
    out = {k: DEFAULT_RANGES[k] for k in fields}
    if ranges is None:
        return out
    if not isinstance(ranges, dict) or set(ranges) - set(fields):
        raise InputError(f"tune.ranges: must be an object with keys from {list(fields)}"
                         + ("" if controller == "asmc" else f" (controller {controller!r})") + f", got {ranges!r}")
    for k, v in ranges.items():
        if (not isinstance(v, (list, tuple)) or len(v) != 2
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in v)
                or not 0 < v[0] < v[1]):
            raise InputError(f"tune.ranges.{k}: must be [lo, hi] with 0 < lo < hi, got {v!r}")
        out[k] = (float(v[0]), float(v[1]))
    return out


def _initial(initial, ranges, controller: str = "asmc") -> dict:
    """The tuned fields of the initial gains (tanh): the law's defaults, a gains source (``gains.load_gains``:
    ``paper``, a committed name or a path, whose held fields must be the law's defaults) or a dict of exactly
    the tuned fields; each inside its search range."""
    law = gm.LAWS[controller]
    fields = law.tuned
    if initial is None:
        g = gm.default_gains(controller, saturation="tanh").to_json()
    elif isinstance(initial, str):
        try:
            g = gm.load_gains(initial, controller=controller).to_json()
        except InputError as exc:
            raise InputError(f"tune.initial_gains: {exc}") from None
        held = gm.default_gains(controller).to_json()
        for k in law.held:
            if g[k] != held[k]:
                raise InputError(f"tune.initial_gains: {initial!r} has {k} = {g[k]}, but the tuner holds {k} at the "
                                 f"law's default {held[k]}")
    else:
        if not isinstance(initial, dict) or set(initial) != set(fields):
            raise InputError(f"tune.initial_gains: must be an object with exactly the keys {list(fields)}"
                             + ("" if controller == "asmc" else f" (controller {controller!r})"))
        for k in fields:  # the gains model would take the string "15" (np.asarray converts it) or a bool
            v = initial[k]
            items = v if isinstance(v, (list, tuple)) else [v]
            if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in items):
                raise InputError(f"tune.initial_gains.{k}: must be a number or a list of 3 numbers, got {v!r}")
        values = {**{k: law.defaults[k] for k in law.held}, **{k: initial[k] for k in fields}}
        g = gm.make(controller, values, "tanh", where="tune.initial_gains").to_json()
    for k in fields:
        lo, hi = ranges[k]
        if any(not lo <= x <= hi for x in g[k]):
            zero = " (a tuned gain is log-parametrised: 0 is not allowed)" if any(x == 0 for x in g[k]) else ""
            raise InputError(f"tune.initial_gains.{k}: must lie in the search range [{lo:g}, {hi:g}], got {g[k]}{zero}")
    return {k: g[k] for k in fields}


def config_file(source, where: str = "tune config") -> Path:
    """The file of a tuning config: ``source`` itself where it is a file, else the canonical config of that
    name (``tuning/configs/NAME.json``); anything else is a one-line error naming ``where``."""
    path = Path(source)
    if path.is_file():
        return path
    names = data.config_names()
    if str(source) not in names:
        raise InputError(f"{where} {str(source)!r} is neither a file nor one of {', '.join(names)}")
    return data.config_path(str(source))


def load_config(source, where: str = "tune config") -> TuneConfig:
    """The tuning config of ``source``: a config JSON file, or the name of a canonical config (``config_file``)."""
    return TuneConfig.from_json(read_json_input(config_file(source, where), "tune config"))
