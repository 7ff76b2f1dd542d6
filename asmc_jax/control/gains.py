"""The gains model: the gains of each control law, their file format, one serialiser and one loader.

A gains set is a frozen dataclass pytree. Its arrays (one per field, each per joint, shape (3,)) are
traced; the law it is for (``controller``) and the saturation function (``saturation``) are static, so a
jitted rollout compiles once per law and saturation and takes any values of that law's gains.

  law      type            fields (a file's keys, in this order)          the law (controller.py)
  "asmc"   Gains           b, h, psi, sigma                                the paper's ASMC, eqs. (9), (11), (13)
  "smc"    Gains           b, h, sigma (psi is 0: no adaptation)           fixed-gain sliding mode control
  "basmc"  BoundedGains    asmc's, then leak, z_floor, dead_zone,          bounded ASMC, (B1)-(B5)
                           tau_max, backcalc, z_max
  "ctc"    CTCGains        kp, kd                                          computed-torque PD

Each field is declared once, on its type (``_gain``): its unit, its allowed range, the value it takes
where a file leaves it out (only where that means "this mechanism off") and whether the tuner tunes it
or holds it at the law's default. ``LAWS`` names each law's type, the fields it fixes and its defaults.

Defaults (``default_gains``), per joint:
  asmc   the paper's (Section 5): b = 15 1/s, h = 0.1 rad/s, psi = 60 1/s^2, sigma = 1 rad/s^2.
  smc    its Sigma must cover the fault from the start: the switching gain ASMC's adaptation reaches in
         case 3 (z_hat at 10 s, 3.5 / 18.3 / 51.3 rad/s^2) plus the paper's sigma = 1, rounded up:
         sigma = (5, 20, 55) rad/s^2; b and h the paper's.
  basmc  the paper's b, h, psi, sigma; dead_zone = 0.001 rad/s; tau_max = (3.7, 0.92, 0.25) N m (each
         drive's rated torque, the realistic profile's servo limit); leak = 0.005 1/s; z_floor = 0;
         backcalc = 10 1/s; z_max = inf (docs/design.md, "Bounded ASMC", says why).
  ctc    Kp = b^2, Kd = 2 b with b = 15 (225 1/s^2, 30 1/s): a critically damped double pole at -b, the
         closed-loop bandwidth of ASMC's sliding surface s = B e + edot.

File format: ``{"controller": LAW, FIELD: [3 numbers], ..., "saturation": "sat" | "tanh"}`` (ctc has no
saturation), written by ``to_json`` and read by ``from_json``; ``load_gains`` resolves ``paper``, a
committed gains name or a path. ``to_json`` always writes "controller". Older files load to the same
arrays: without "controller" a file is asmc's; a basmc file without backcalc or z_max has that mechanism
off (0; no bound); a null entry of tau_max or z_max is no limit (inf).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import data
from asmc_jax.errors import InputError
from asmc_jax.io import read_json_input
from asmc_jax.scenario.interface import REALISTIC_TORQUE_LIMIT

#: Saturation functions replacing sgn(.) in eqs. (11) and (13). ``sat`` is the paper's hard
#: saturation clip(x, -1, 1); ``tanh`` is the smooth one used for gradients.
SATURATIONS = {
    "sat": lambda x: jnp.clip(x, -1.0, 1.0),
    "tanh": jnp.tanh,
}


@dataclasses.dataclass(frozen=True)
class Field:
    """What a gain field is: unit, allowed range, its value where a file omits it, tuned or held.

    Attributes:
      unit: physical unit of every entry.
      zero: entries may be 0 (>= 0); otherwise > 0.
      limit: entries may be inf (a limit; written null, "no limit"); otherwise finite.
      absent: the value where a file leaves the field out (that mechanism off); None: required.
      tuned: a row of the tuner's theta = log(gains); otherwise held at the law's default.
    """

    unit: str
    zero: bool = False
    limit: bool = False
    absent: float | None = None
    tuned: bool = True

    def allowed(self) -> str:
        """The allowed range, as the one-line errors state it."""
        if self.limit:
            return ">= 0 (inf or null: no limit)" if self.zero else "> 0 (inf or null: no limit)"
        return ">= 0 and finite" if self.zero else "finite and > 0"

    def check(self, name: str, value, where: str, dtype) -> np.ndarray:
        """A scalar or 3-vector of this field as a (3,) array of ``dtype``; None (or a None entry) of a limit is inf."""
        if self.limit:
            if value is None:
                value = math.inf
            elif isinstance(value, (list, tuple)):
                value = [math.inf if x is None else x for x in value]
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(3, float(arr))
        if arr.shape != (3,):
            raise InputError(f"{where}.{name}: must be a number or a list of 3 numbers, got shape {arr.shape}")
        ok = ~np.isnan(arr) & (np.isfinite(arr) | (self.limit & (arr > 0))) & ((arr >= 0) if self.zero else (arr > 0))
        if not np.all(ok):
            raise InputError(f"{where}.{name}: every entry must be {self.allowed()}, got {arr.tolist()}")
        return np.asarray(arr, dtype)


def _gain(unit: str, **spec):
    """A gain field of a gains type: an array (traced), described by ``Field(unit, **spec)``."""
    return dataclasses.field(metadata={"gain": Field(unit, **spec)})


def _static(default: str):
    return dataclasses.field(default=default, metadata=dict(static=True))


class _GainsSet:
    """What every gains type shares: its law and its file form."""

    @property
    def law(self) -> "Law":
        return LAWS[self.controller]

    def to_json(self) -> dict:
        return to_json(self)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, kw_only=True)
class Gains(_GainsSet):
    """ASMC gains ("asmc"), or SMC's ("smc": the same law with psi = 0), each per joint (3,).

    Attributes:
      b: sliding-surface slopes B = diag(b) of eq. (9), 1/s.
      h: boundary-layer widths of sat(s / h), rad/s.
      psi: adaptation rates Psi = diag(psi) of eq. (13), 1/s^2 (z_hat is in rad/s^2); smc: 0.
      sigma: additive switching gains Sigma = diag(sigma), rad/s^2.
      saturation: static, "sat" (hard, the paper's) or "tanh" (smooth).
      controller: static, "asmc" or "smc".
    """

    b: jax.Array = _gain("1/s")
    h: jax.Array = _gain("rad/s")
    psi: jax.Array = _gain("1/s^2")
    sigma: jax.Array = _gain("rad/s^2")
    saturation: str = _static("sat")
    controller: str = _static("asmc")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, kw_only=True)
class BoundedGains(Gains):
    """Bounded ASMC ("basmc") gains: ``Gains``' fields, then the bounded adaptation's, each per joint (3,).

    Attributes:
      leak: sigma-modification rate l of (B3), 1/s (0: no leakage): z_hat relaxes to z_floor with time
        constant 1/l.
      z_floor: z0, the value z_hat relaxes to under the leak, rad/s^2 (held by the tuner: 0 is not
        log-parametrisable).
      dead_zone: delta of (B1), rad/s: no adaptation while |s_i| <= delta_i, the measurement-noise level
        of s (0: no dead-zone).
      tau_max: the drive's rated torque of (B2), N m: z_hat stops growing (every joint) while any
        |tau_c,j| >= tau_max_j (inf: never frozen; held by the tuner: a property of the hardware). A
        controller setting, not the plant's interface limit.
      backcalc: back-calculation rate k of (B3), 1/s: z_hat_i shrinks at k r_i while |tau_c,i| exceeds
        tau_max_i by the fraction r_i (0: off; a file without it: off).
      z_max: the projection's upper bound of (B4), rad/s^2 (inf: none; a file without it: none; held by
        the tuner: inf is not log-parametrisable).
      saturation: static, "sat" (hard forms B1, B2, B5) or "tanh" (smooth forms B1', B2', B5').
      controller: static, "basmc".
    """

    leak: jax.Array = _gain("1/s", zero=True)
    z_floor: jax.Array = _gain("rad/s^2", zero=True, tuned=False)
    dead_zone: jax.Array = _gain("rad/s", zero=True)
    tau_max: jax.Array = _gain("N m", limit=True, tuned=False)
    backcalc: jax.Array = _gain("1/s", zero=True, absent=0.0)
    z_max: jax.Array = _gain("rad/s^2", limit=True, absent=math.inf, tuned=False)
    controller: str = _static("basmc")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, kw_only=True)
class CTCGains(_GainsSet):
    """Computed-torque PD gains ("ctc"), per joint (3,): kp (1/s^2) and kd (1/s); no saturation."""

    kp: jax.Array = _gain("1/s^2")
    kd: jax.Array = _gain("1/s")
    controller: str = _static("ctc")


def _fields(cls) -> dict[str, Field]:
    """A gains type's array fields, in order, and what each is."""
    return {f.name: f.metadata["gain"] for f in dataclasses.fields(cls) if "gain" in f.metadata}


#: The paper's gains (Section 5), on every joint.
PAPER = dict(b=15.0, h=0.1, psi=60.0, sigma=1.0)


@dataclasses.dataclass(frozen=True)
class Law:
    """A control law's gains: its type, the fields it fixes (not in its files), its defaults.

    Attributes:
      name: the law, as "controller" names it.
      type: its gains type.
      defaults: its default gains (``default_gains``); the tuner holds its held fields at these.
      fixed: fields the law sets itself, with their value (smc: psi = 0).
      tunable: whether the tuner takes this law (``tuning.space``).
    """

    name: str
    type: type
    defaults: dict
    fixed: dict = dataclasses.field(default_factory=dict)
    tunable: bool = True

    @property
    def arrays(self) -> tuple[str, ...]:
        """Every array of its gains type, the fixed ones included, in the pytree's order."""
        return tuple(_fields(self.type))

    @property
    def specs(self) -> dict[str, Field]:
        """Its fields (a file's keys, in order) and what each is."""
        return {k: f for k, f in _fields(self.type).items() if k not in self.fixed}

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self.specs)

    @property
    def tuned(self) -> tuple[str, ...]:
        """The rows of the tuner's theta (none where the law is not tunable)."""
        return tuple(k for k, f in self.specs.items() if f.tuned) if self.tunable else ()

    @property
    def held(self) -> tuple[str, ...]:
        """The fields the tuner holds at ``defaults``."""
        return tuple(k for k, f in self.specs.items() if not f.tuned) if self.tunable else ()

    @property
    def saturated(self) -> bool:
        """Whether its gains name a saturation function (a "saturation" key)."""
        return "saturation" in {f.name for f in dataclasses.fields(self.type)}

    @property
    def keys(self) -> tuple[str, ...]:
        """The keys of its file, in the order ``to_json`` writes them."""
        return ("controller",) + self.fields + (("saturation",) if self.saturated else ())


#: The control laws behind ``controller.step``, by name, with their defaults (the module docstring says
#: how each was chosen).
LAWS = {
    "asmc": Law("asmc", Gains, PAPER),
    "basmc": Law("basmc", BoundedGains, {**PAPER, "leak": 0.005, "z_floor": 0.0, "dead_zone": 0.001,
                                         "tau_max": REALISTIC_TORQUE_LIMIT, "backcalc": 10.0, "z_max": math.inf}),
    "smc": Law("smc", Gains, dict(b=15.0, h=0.1, sigma=(5.0, 20.0, 55.0)), fixed={"psi": 0.0}),
    "ctc": Law("ctc", CTCGains, dict(kp=15.0**2, kd=2 * 15.0), tunable=False),
}
#: Every key a gains file may hold, under some law.
KEYS = tuple(dict.fromkeys((("controller",) + sum((law.fields for law in LAWS.values()), ()) + ("saturation",))))


def law(name, where: str = "controller") -> Law:
    """The law of that name; another value is a one-line error naming ``where``."""
    if not isinstance(name, str) or name not in LAWS:
        raise InputError(f"{where}: must be one of {sorted(LAWS)}, got {name!r}")
    return LAWS[name]


def make(controller: str, values: dict, saturation: str = "sat", dtype=np.float64, where: str = "gains"):
    """Gains of law ``controller`` from ``values`` (field: a number or 3, each checked against its range).

    A field left out takes its ``Field.absent`` value where it has one (else it is an error); a field the
    law fixes takes the law's value (smc's psi: 0) whatever is given. The arrays are NumPy (host side,
    float64 by default); the rollout casts them to its dtype.
    """
    spec = law(controller, f"{where}.controller")
    if spec.saturated and saturation not in SATURATIONS:
        raise InputError(f"{where}.saturation: must be one of {sorted(SATURATIONS)}, got {saturation!r}")
    unknown = sorted(set(values) - set(spec.fields) - set(spec.fixed))
    if unknown:
        raise InputError(f"{where}: unknown field(s) {unknown} for controller {controller!r}; "
                         f"allowed: {list(spec.fields)}")
    missing = [k for k, f in spec.specs.items() if k not in values and f.absent is None]
    if missing:
        raise InputError(f"{where}: missing field(s) {missing}")
    arrays = {}
    for k in spec.arrays:
        if k in spec.fixed:
            arrays[k] = np.full(3, spec.fixed[k], dtype)
        else:
            f = spec.specs[k]
            arrays[k] = f.check(k, values.get(k, f.absent), where, dtype)
    static = dict(saturation=saturation) if spec.saturated else {}
    return spec.type(**arrays, **static, controller=controller)


def to_json(gains) -> dict:
    """The file form of any gains set: "controller", the law's fields in order (floats; an infinite entry of
    a limit as null), "saturation" where the law has one. The one serialiser (``from_json`` reads it)."""
    spec = LAWS[gains.controller]
    out = {"controller": spec.name}
    for k, f in spec.specs.items():
        arr = np.asarray(getattr(gains, k), np.float64)
        out[k] = [None if f.limit and not np.isfinite(x) else float(x) for x in arr]
    if spec.saturated:
        out["saturation"] = gains.saturation
    return out


def from_json(obj, where: str = "gains", dtype=np.float64):
    """Gains from their file form (``to_json``'s, or an older one: module docstring); a bad field is a one-line
    error naming it and its allowed range."""
    if not isinstance(obj, dict):
        raise InputError(f"{where}: must be a JSON object with keys {list(KEYS)}")
    name = obj.get("controller", "asmc")
    spec = law(name, f"{where}.controller")
    unknown = sorted(set(obj) - set(spec.keys))
    if unknown:
        raise InputError(f"{where}: unknown field(s) {unknown} for controller {name!r}; allowed: {list(spec.keys)}")
    missing = [k for k, f in spec.specs.items() if k not in obj and f.absent is None]
    if missing:
        raise InputError(f"{where}: missing field(s) {missing}")
    for k, f in spec.specs.items():
        v = obj.get(k, [])
        if k not in obj:
            continue
        ok = isinstance(v, list) and len(v) == 3 and all(
            (isinstance(x, (int, float)) and not isinstance(x, bool)) or (x is None and f.limit) for x in v)
        if not ok:
            what = "3 numbers (null: no limit)" if f.limit else "3 numbers"
            raise InputError(f"{where}.{k}: must be a list of {what}, got {v!r}")
    values = {k: obj[k] for k in spec.fields if k in obj}
    return make(name, values, obj.get("saturation", "sat"), dtype, where)


def default_gains(controller: str = "asmc", dtype=np.float64, saturation: str = "sat"):
    """The law's default gains (``LAWS``): the paper's for asmc."""
    spec = law(controller)
    return make(spec.name, spec.defaults, saturation, dtype)


def paper_gains(saturation: str = "sat", dtype=np.float64) -> Gains:
    """The paper's gains (Section 5): b = 15, h = 0.1, psi = 60, sigma = 1 on every joint."""
    return default_gains("asmc", dtype, saturation)


def bounded_gains(saturation: str = "sat", dtype=np.float64) -> BoundedGains:
    """basmc's defaults: the paper's b, h, psi, sigma and the bounded law's (``LAWS["basmc"]``)."""
    return default_gains("basmc", dtype, saturation)


def make_gains(b, h, psi, sigma, saturation: str = "sat", dtype=np.float64, where: str = "gains",
               controller: str = "asmc") -> Gains:
    """asmc gains, each a positive finite scalar or 3-vector; ``controller`` "smc" ignores ``psi`` (0)."""
    if controller not in ("asmc", "smc"):
        raise InputError(f"{where}.controller: make_gains builds 'asmc' or 'smc' gains, got {controller!r}")
    return make(controller, dict(b=b, h=h, psi=psi, sigma=sigma), saturation, dtype, where)


def make_bounded_gains(b, h, psi, sigma, leak, z_floor, dead_zone, tau_max, saturation: str = "sat",
                       dtype=np.float64, where: str = "gains", backcalc=0.0, z_max=None) -> BoundedGains:
    """basmc gains (each field's range: ``BoundedGains``); backcalc 0 and z_max None (inf), the defaults
    here, leave those mechanisms off."""
    values = dict(b=b, h=h, psi=psi, sigma=sigma, leak=leak, z_floor=z_floor, dead_zone=dead_zone, tau_max=tau_max,
                  backcalc=backcalc, z_max=z_max)
    return make("basmc", values, saturation, dtype, where)


def make_ctc_gains(kp, kd, dtype=np.float64, where: str = "gains") -> CTCGains:
    """Computed-torque gains, each a positive finite scalar or 3-vector."""
    return make("ctc", dict(kp=kp, kd=kd), dtype=dtype, where=where)


def load_gains(source, dtype=np.float64, controller: str | None = None):
    """Gains from ``source``: the name ``paper`` (the paper's hard sat ASMC gains, or with ``controller``
    given that law's ``default_gains``), a JSON file, or the name of a committed gains file
    (``tuning/gains/NAME.json``, ``asmc_jax.data.gains_names()``; an existing file of that name wins).
    A file naming another law than ``controller`` is an error."""
    if controller is not None:
        law(controller)
    if str(source) == "paper":
        return default_gains(controller or "asmc", dtype)
    if not Path(source).is_file():
        names = data.gains_names()
        if str(source) not in names:
            raise InputError(f"gains: {str(source)!r} is neither a file nor a gains name (one of "
                             f"{', '.join(['paper'] + names)})")
        source = data.gains_path(str(source))
    gains = from_json(read_json_input(source, "gains"), f"gains {Path(source).name}", dtype)
    if controller is not None and gains.controller != controller:
        raise InputError(f"gains {Path(source).name}: field 'controller' is {gains.controller!r} (default 'asmc'), "
                         f"but --controller {controller} was asked for")
    return gains
