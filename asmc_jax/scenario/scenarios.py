"""Scenarios: a fault and a plant perturbation, one format for every command.

A scenario file is a JSON list of objects
``{"name": str, "lambda": [3], "mass_scale": [3], "com_scale": [3], "inertia_scale": [3],
"friction_scale": float, "fault_time": float}``. A missing key means nominal: scales 1.0, lambda 1.0,
friction_scale 1.0 (Table 2 friction on; 0 turns it off), fault_time 0 s (lambda applies from the start).

Meaning of the scales, per link i (applied to the loaded MuJoCo model by ``asmc_jax.scenario.plants``):
  mass_scale     m_i -> s m_i;
  com_scale      the centre of mass measured from link i's own joint axis (the MuJoCo body origin),
                 r -> s r, all three components (only the in-plane part matters for this robot);
  inertia_scale  the inertia tensor about the centre of mass, I -> s I;
  friction_scale every Table 2 torque (tau_brk, tau_C, k_v) of every joint, times s.
``lambda`` is the per-joint torque fault of eq. (2), tau_a = Lambda tau_c, lambda_i in (0, 1].

Interface profile (``asmc_jax.scenario.interface``): ``"profile": "ideal" | "realistic"`` (default ideal: the
paper's assumptions) and any field overriding it: ``control_period`` (s), ``delay_steps`` (samples),
``encoder_counts`` (per revolution), ``noise_std`` (rad), ``velocity_cutoff_hz`` (Hz), ``torque_limit``
([3] N m), ``actuator_time_constant`` (s); ``null`` switches a stage off. ``seed`` (integer in [0, 2^32))
draws the measurement noise; by default it is the CRC-32 of the scenario's name, so a scenario is
reproducible on its own and differently named scenarios draw independent noise.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.errors import InputError
from asmc_jax.io import file_name_error, read_json_input, shown_integer, write_json_atomic
from asmc_jax.scenario import interface

VECTOR_FIELDS = ("lambda", "mass_scale", "com_scale", "inertia_scale")
SCALAR_FIELDS = ("friction_scale", "fault_time")
INTERFACE_FIELDS = ("profile",) + interface.FIELDS + ("seed",)
ALL_FIELDS = ("name",) + VECTOR_FIELDS + SCALAR_FIELDS + INTERFACE_FIELDS


class ScenarioError(InputError):
    """A scenario or scenario file is malformed; the message names the scenario and the field."""


#: Seeds (of a scenario's noise, of sampled scenarios, of tuning batches): integers in [0, 2^32).
#: jax.random.key takes these exactly whether float64 is on or off; with it off, a larger seed would be cut
#: to its low 32 bits (2^32 would draw what 0 draws), and beyond the int64 range it does not convert at all.
SEED_LIMIT = 2**32


def seed_error(seed) -> str | None:
    """Why ``seed`` is not a seed (an integer in [0, 2^32), ``SEED_LIMIT``), or None where it is one."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        return f"must be an integer in [0, 2^32), got {seed!r}"
    if 0 <= seed < SEED_LIMIT:
        return None
    return f"must be an integer in [0, 2^32), got {shown_integer(str(seed))}"


def check_seed(seed, where: str) -> int:
    """``seed`` as an int, or a one-line error ``"{where}: must be an integer in [0, 2^32), got ..."``."""
    error = seed_error(seed)
    if error is not None:
        raise InputError(f"{where}: {error}")
    return int(seed)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One plant: fault lambda (3,), scales (3,) per link, friction scale, fault time (s), interface profile.

    ``overrides``: the interface fields set explicitly (a dict on input, kept as sorted (field, value)
    pairs); ``seed``: None for the name's CRC-32 (``interface.name_seed``).
    """

    name: str = "nominal"
    lam: tuple[float, float, float] = (1.0, 1.0, 1.0)
    mass_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    com_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    inertia_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    friction_scale: float = 1.0
    fault_time: float = 0.0
    profile: str = "ideal"
    overrides: tuple = ()
    seed: int | None = None

    def __post_init__(self):
        where = f"scenario {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise ScenarioError(f"scenario: field 'name' must be a non-empty string, got {self.name!r}")
        bad_name = file_name_error(self.name)  # a run's files are named after it (``series.path``)
        if bad_name is not None:
            raise ScenarioError(f"{where}: field 'name' {bad_name}")
        for field, key in (("lam", "lambda"), ("mass_scale",) * 2, ("com_scale",) * 2, ("inertia_scale",) * 2):
            vec = _vector(getattr(self, field), where, key)
            if key == "lambda":
                if any(not 0.0 < x <= 1.0 for x in vec):
                    raise ScenarioError(f"{where}: field 'lambda' must lie in (0, 1] for every joint, got {list(vec)}")
            elif any(x <= 0.0 for x in vec):
                raise ScenarioError(f"{where}: field {key!r} must be > 0 for every link, got {list(vec)}")
            object.__setattr__(self, field, vec)
        fs = _scalar(self.friction_scale, where, "friction_scale")
        if fs < 0:
            raise ScenarioError(f"{where}: field 'friction_scale' must be >= 0 (0 turns friction off), got {fs}")
        ft = _scalar(self.fault_time, where, "fault_time")
        if ft < 0:
            raise ScenarioError(f"{where}: field 'fault_time' must be >= 0 s, got {ft}")
        object.__setattr__(self, "friction_scale", fs)
        object.__setattr__(self, "fault_time", ft)
        if not isinstance(self.profile, str):  # a list or object: not a name (check_profile would not hash it)
            raise ScenarioError(f"{where}: field 'profile' must be one of {sorted(interface.PROFILES)}, "
                                f"got {self.profile!r}")
        try:
            interface.check_profile(self.profile, where)
            items = dict(self.overrides)
            unknown = sorted(set(items) - set(interface.FIELDS))
            if unknown:
                raise ScenarioError(f"{where}: unknown interface field(s) {unknown}; allowed: {list(interface.FIELDS)}")
            checked = tuple(sorted((k, interface.check_field(k, v, where)) for k, v in items.items()))
            if self.seed is not None:
                error = seed_error(self.seed)
                if error is not None:
                    raise ScenarioError(f"{where}: field 'seed' {error}")
                object.__setattr__(self, "seed", int(self.seed))
        except ScenarioError:
            raise
        except InputError as exc:
            raise ScenarioError(str(exc)) from None
        object.__setattr__(self, "overrides", checked)

    def interface_values(self) -> dict:
        """The resolved interface profile (``asmc_jax.scenario.interface.PROFILES`` with the overrides)."""
        return interface.resolve(self.profile, dict(self.overrides))

    @property
    def noise_seed(self) -> int:
        return interface.name_seed(self.name) if self.seed is None else self.seed

    def with_interface(self, profile: str | None = None, **overrides) -> "Scenario":
        """A copy with another profile and/or more overrides (its own overrides kept; ``None`` switches a stage off)."""
        merged = dict(self.overrides)
        merged.update(overrides)
        return dataclasses.replace(self, profile=self.profile if profile is None else profile, overrides=merged)

    def to_json(self) -> dict:
        out = {"name": self.name, "lambda": list(self.lam), "mass_scale": list(self.mass_scale),
               "com_scale": list(self.com_scale), "inertia_scale": list(self.inertia_scale),
               "friction_scale": self.friction_scale, "fault_time": self.fault_time, "profile": self.profile}
        for k, v in self.overrides:
            out[k] = list(v) if isinstance(v, tuple) else v
        if self.seed is not None:
            out["seed"] = self.seed
        return out

    @classmethod
    def from_json(cls, obj, index: int = 0) -> "Scenario":
        if not isinstance(obj, dict):
            raise ScenarioError(f"scenario #{index}: must be a JSON object, got {type(obj).__name__}")
        name = obj.get("name", f"scenario{index}")
        unknown = sorted(set(obj) - set(ALL_FIELDS))
        if unknown:
            raise ScenarioError(f"scenario {name!r}: unknown field(s) {unknown}; allowed: {list(ALL_FIELDS)}")
        kwargs = {"name": name}
        for key in VECTOR_FIELDS + SCALAR_FIELDS + ("profile", "seed"):
            if key in obj:
                kwargs["lam" if key == "lambda" else key] = obj[key]
        kwargs["overrides"] = {k: obj[k] for k in interface.FIELDS if k in obj}
        return cls(**kwargs)


def _bad_number(x) -> bool:
    """Not a finite number: a bool, a non-number, inf or NaN, or an integer beyond +-2^63 (which float64
    and int64 arrays cannot hold as given)."""
    if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)):
        return True
    if isinstance(x, (int, np.integer)):
        return not -2**63 < x < 2**63
    return not math.isfinite(x)


def _vector(value, where, key) -> tuple[float, float, float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * 3
    if not isinstance(value, (list, tuple, np.ndarray)) or len(value) != 3:
        raise ScenarioError(f"{where}: field {key!r} must be a list of 3 numbers, got {value!r}")
    if any(_bad_number(x) for x in value):
        raise ScenarioError(f"{where}: field {key!r} must hold 3 finite numbers, got {list(value)!r}")
    return tuple(float(x) for x in value)


def _scalar(value, where, key) -> float:
    if _bad_number(value):
        raise ScenarioError(f"{where}: field {key!r} must be a finite number, got {value!r}")
    return float(value)


def paper_cases() -> list[Scenario]:
    """The paper's three cases (Section 5).

    case1: nominal plant, no friction, lambda = 1. case2: the eq. (24) parameters deviated by +10% (the
    paper gives no direction; +10% on masses, centre-of-mass offsets and inertias), Table 2 friction on,
    lambda = 0.9. case3: as case2 with lambda = 0.5.
    """
    dev = (1.1, 1.1, 1.1)
    return [
        Scenario("case1", friction_scale=0.0),
        Scenario("case2", lam=(0.9,) * 3, mass_scale=dev, com_scale=dev, inertia_scale=dev),
        Scenario("case3", lam=(0.5,) * 3, mass_scale=dev, com_scale=dev, inertia_scale=dev),
    ]


def load_scenarios(source: str | Path) -> list[Scenario]:
    """Scenarios from a JSON file, or the paper's three cases for the name ``paper``."""
    if str(source) == "paper":
        return paper_cases()
    path = Path(source)
    data = read_json_input(path, "scenarios", ScenarioError)
    if not isinstance(data, list) or not data:
        raise ScenarioError(f"scenarios: {path} must hold a non-empty JSON list of scenario objects")
    scenarios = [Scenario.from_json(obj, i) for i, obj in enumerate(data)]
    counts = collections.Counter(s.name for s in scenarios)  # linear (names.count per name was quadratic)
    dup = sorted(n for n, c in counts.items() if c > 1)
    if dup:
        raise ScenarioError(f"scenarios: names must be unique, repeated: {dup}")
    return scenarios


def check_fault_times(horizon: float, cases=(), fault_time_range=None,
                      where: str = "sampling.fault_time_range") -> None:
    """Refuse a fault that cannot act within a run of ``horizon`` seconds: a scenario of ``cases`` with a fault
    (a lambda below 1) whose fault_time is at or after the horizon, or a ``fault_time_range`` (of sampled
    scenarios, named ``where``) that reaches it. Such a run would report a healthy plant as the faulty one."""
    for s in cases:
        if s.fault_time >= horizon and any(x < 1.0 for x in s.lam):
            raise ScenarioError(f"scenario {s.name!r}: field 'fault_time' {s.fault_time:g} s is not before the horizon "
                                f"{horizon:g} s, so the fault never acts; give a fault_time below {horizon:g} s")
    if fault_time_range is not None and fault_time_range[1] >= horizon:
        lo, hi = fault_time_range
        raise ScenarioError(f"{where}: [{lo:g}, {hi:g}] s reaches the horizon {horizon:g} s, so a "
                            f"fault drawn there never acts; keep hi below {horizon:g} s")


def save_scenarios(scenarios: list[Scenario], path: str | Path) -> None:
    write_json_atomic(path, [s.to_json() for s in scenarios])


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    """Distribution of random scenarios (uniform, independent per joint or link).

    Attributes:
      lam_lo: lambda_i ~ U[lam_lo, 1] per joint, lam_lo in (0, 1].
      scale_range: mass, com and inertia scales ~ U[lo, hi] per link, 0 < lo <= hi.
      friction_range: friction_scale ~ U[lo, hi], 0 <= lo <= hi.
      fault_time_range: fault_time ~ U[lo, hi] s, 0 <= lo <= hi (default: faults from the start).
    """

    lam_lo: float = 0.3
    scale_range: tuple[float, float] = (0.8, 1.2)
    friction_range: tuple[float, float] = (0.0, 2.0)
    fault_time_range: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        if _bad_number(self.lam_lo) or not 0.0 < self.lam_lo <= 1.0:
            raise ScenarioError(f"sampling.lam_lo: must lie in (0, 1], got {self.lam_lo!r}")
        for name, lo_min in (("scale_range", None), ("friction_range", 0.0), ("fault_time_range", 0.0)):
            rng = getattr(self, name)
            if not isinstance(rng, (tuple, list)) or len(rng) != 2 or any(_bad_number(x) for x in rng):
                raise ScenarioError(f"sampling.{name}: must be two finite numbers [lo, hi], got {rng!r}")
            lo, hi = rng
            if lo > hi or (lo_min is None and lo <= 0) or (lo_min is not None and lo < lo_min):
                bound = "0 < lo <= hi" if lo_min is None else "0 <= lo <= hi"
                raise ScenarioError(f"sampling.{name}: must satisfy {bound}, got [{lo}, {hi}]")


@dataclasses.dataclass(frozen=True)
class ScenarioBatch:
    """Sampled scenarios as columns, one array per field and no Python object per scenario: what a sweep
    draws and converts, so host memory does not grow with the chunk size.

    Scenario i of the batch is named ``f"{prefix}{start + i}"``, has the interface ``profile`` (no overrides)
    and its own noise ``seed``; ``scenario(i)`` is the same ``Scenario`` that ``sample`` returns.

    Attributes:
      lam: (n, 3) torque fault of eq. (2), in (0, 1].
      mass_scale, com_scale, inertia_scale: (n, 3) per link.
      friction_scale: (n,); fault_time: (n,) s; seed: (n,) int64 in [0, 2^32).
    """

    lam: np.ndarray
    mass_scale: np.ndarray
    com_scale: np.ndarray
    inertia_scale: np.ndarray
    friction_scale: np.ndarray
    fault_time: np.ndarray
    seed: np.ndarray
    start: int = 0
    prefix: str = "s"
    profile: str = "ideal"

    def __post_init__(self):
        interface.check_profile(self.profile, "sampling")

    def __len__(self) -> int:
        return len(self.lam)

    def names(self) -> np.ndarray:
        """(n,) the scenarios' names, ``PREFIX<index>`` (a NumPy string array: no Python object per name)."""
        return np.char.add(self.prefix, np.arange(self.start, self.start + len(self)).astype(str))

    def interface_values(self) -> dict:
        """The resolved interface profile every scenario of the batch shares."""
        return interface.resolve(self.profile, {})

    def scenario(self, i: int) -> Scenario:
        return Scenario(
            name=f"{self.prefix}{self.start + i}", lam=tuple(float(x) for x in self.lam[i]),
            mass_scale=tuple(float(x) for x in self.mass_scale[i]),
            com_scale=tuple(float(x) for x in self.com_scale[i]),
            inertia_scale=tuple(float(x) for x in self.inertia_scale[i]),
            friction_scale=float(self.friction_scale[i]), fault_time=float(self.fault_time[i]),
            profile=self.profile, seed=int(self.seed[i]))

    def scenarios(self) -> list[Scenario]:
        return [self.scenario(i) for i in range(len(self))]


#: The per-scenario columns of ``columns`` (``Scenario`` attribute names).
COLUMNS = ("lam", "mass_scale", "com_scale", "inertia_scale", "friction_scale", "fault_time")


def columns(scenarios) -> dict[str, np.ndarray]:
    """``COLUMNS`` and ``seed`` as float64 / int64 arrays (leading axis: scenario) of a ``ScenarioBatch`` (its
    own arrays) or of a list of ``Scenario``."""
    if isinstance(scenarios, ScenarioBatch):
        out = {k: np.asarray(getattr(scenarios, k), np.float64) for k in COLUMNS}
        out["seed"] = np.asarray(scenarios.seed, np.int64)
        return out
    out = {k: np.array([getattr(s, k) for s in scenarios], np.float64) for k in COLUMNS}
    out["seed"] = np.array([s.noise_seed for s in scenarios], np.int64)
    return out


def interface_rows(scenarios) -> list[dict]:
    """The resolved interface profile of each scenario, or, for a ``ScenarioBatch``, the one row its
    scenarios share (``interface.params_batch`` broadcasts it)."""
    if isinstance(scenarios, ScenarioBatch):
        return [scenarios.interface_values()]
    return [s.interface_values() for s in scenarios]


def sample_batch(key, n: int, cfg: SamplingConfig = SamplingConfig(), prefix: str = "s", start: int = 0,
                 profile: str = "ideal") -> ScenarioBatch:
    """Scenarios ``start`` .. ``start + n - 1`` drawn from ``cfg`` with the JAX PRNG key ``key``, as columns.

    Scenario i is drawn from ``fold_in(key, i)`` alone (reproducible, no hidden state), so any slice of
    a sweep can be drawn on its own and equals the same slice of a larger draw. Each gets the interface
    ``profile`` and its own noise ``seed``, a 32-bit draw from its own key.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ScenarioError(f"sampling: n must be an integer >= 1, got {n!r}")

    def one(k):
        k_lam, k_m, k_c, k_i, k_f, k_t, k_s = jax.random.split(k, 7)
        lo, hi = cfg.scale_range
        return dict(
            lam=jax.random.uniform(k_lam, (3,), minval=cfg.lam_lo, maxval=1.0),
            mass_scale=jax.random.uniform(k_m, (3,), minval=lo, maxval=hi),
            com_scale=jax.random.uniform(k_c, (3,), minval=lo, maxval=hi),
            inertia_scale=jax.random.uniform(k_i, (3,), minval=lo, maxval=hi),
            friction_scale=jax.random.uniform(k_f, (), minval=cfg.friction_range[0], maxval=cfg.friction_range[1]),
            fault_time=jax.random.uniform(k_t, (), minval=cfg.fault_time_range[0], maxval=cfg.fault_time_range[1]),
            seed=jax.random.bits(k_s, (), jnp.uint32),
        )

    with jax.enable_x64(True):
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(np.arange(start, start + n))
        draws = jax.tree_util.tree_map(np.asarray, jax.vmap(one)(keys))
    return ScenarioBatch(
        lam=np.clip(draws["lam"], np.nextafter(0.0, 1.0), 1.0),  # U[lo, 1) stays in (0, 1]
        mass_scale=draws["mass_scale"], com_scale=draws["com_scale"], inertia_scale=draws["inertia_scale"],
        friction_scale=draws["friction_scale"], fault_time=draws["fault_time"],
        seed=draws["seed"].astype(np.int64), start=start, prefix=prefix, profile=profile)


def sample(key, n: int, cfg: SamplingConfig = SamplingConfig(), prefix: str = "s", start: int = 0,
           profile: str = "ideal") -> list[Scenario]:
    """The scenarios of ``sample_batch``, one ``Scenario`` each (for scenario files and small batches)."""
    return sample_batch(key, n, cfg, prefix, start, profile).scenarios()
