"""Scenarios: a fault and a plant perturbation, one format for every command.

A scenario file is a JSON list of objects
``{"name": str, "lambda": [3], "mass_scale": [3], "com_scale": [3], "inertia_scale": [3],
"friction_scale": float, "fault_time": float}``. A missing key means nominal: scales 1.0, lambda 1.0,
friction_scale 1.0 (Table 2 friction on; 0 turns it off), fault_time 0 s (lambda applies from the start).

Meaning of the scales, per link i (applied to the loaded MuJoCo model by ``asmc_jax.plants``):
  mass_scale     m_i -> s m_i;
  com_scale      the centre of mass measured from link i's own joint axis (the MuJoCo body origin),
                 r -> s r, all three components (only the in-plane part matters for this robot);
  inertia_scale  the inertia tensor about the centre of mass, I -> s I;
  friction_scale every Table 2 torque (tau_brk, tau_C, k_v) of every joint, times s.
``lambda`` is the per-joint torque fault of eq. (2), tau_a = Lambda tau_c, lambda_i in (0, 1].
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from asmc_jax.errors import InputError

VECTOR_FIELDS = ("lambda", "mass_scale", "com_scale", "inertia_scale")
SCALAR_FIELDS = ("friction_scale", "fault_time")
ALL_FIELDS = ("name",) + VECTOR_FIELDS + SCALAR_FIELDS


class ScenarioError(InputError):
    """A scenario or scenario file is malformed; the message names the scenario and the field."""


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One plant: fault lambda (3,), scales (3,) per link, friction scale, fault time (s)."""

    name: str = "nominal"
    lam: tuple[float, float, float] = (1.0, 1.0, 1.0)
    mass_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    com_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    inertia_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    friction_scale: float = 1.0
    fault_time: float = 0.0

    def __post_init__(self):
        where = f"scenario {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise ScenarioError(f"scenario: field 'name' must be a non-empty string, got {self.name!r}")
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

    def to_json(self) -> dict:
        return {"name": self.name, "lambda": list(self.lam), "mass_scale": list(self.mass_scale),
                "com_scale": list(self.com_scale), "inertia_scale": list(self.inertia_scale),
                "friction_scale": self.friction_scale, "fault_time": self.fault_time}

    @classmethod
    def from_json(cls, obj, index: int = 0) -> "Scenario":
        if not isinstance(obj, dict):
            raise ScenarioError(f"scenario #{index}: must be a JSON object, got {type(obj).__name__}")
        name = obj.get("name", f"scenario{index}")
        unknown = sorted(set(obj) - set(ALL_FIELDS))
        if unknown:
            raise ScenarioError(f"scenario {name!r}: unknown field(s) {unknown}; allowed: {list(ALL_FIELDS)}")
        kwargs = {"name": name}
        for key in VECTOR_FIELDS + SCALAR_FIELDS:
            if key in obj:
                kwargs["lam" if key == "lambda" else key] = obj[key]
        return cls(**kwargs)


def _bad_number(x) -> bool:
    return isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)) or not math.isfinite(x)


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
    if not path.is_file():
        raise ScenarioError(f"scenarios: file {str(path)!r} not found (or use 'paper')")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"scenarios: {path} is not valid JSON: {exc}") from None
    if not isinstance(data, list) or not data:
        raise ScenarioError(f"scenarios: {path} must hold a non-empty JSON list of scenario objects")
    scenarios = [Scenario.from_json(obj, i) for i, obj in enumerate(data)]
    names = [s.name for s in scenarios]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ScenarioError(f"scenarios: names must be unique, repeated: {dup}")
    return scenarios


def save_scenarios(scenarios: list[Scenario], path: str | Path) -> None:
    from asmc_jax.io import write_json_atomic

    write_json_atomic(path, [s.to_json() for s in scenarios])
