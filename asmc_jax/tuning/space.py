"""The gain space: theta = log(gains), an array of shape (n, 3) (one row per tuned field, ``TUNED_FIELDS``;
columns the joints), boxed in each gain's search range [lo, hi]; theta is clipped into [log lo, log hi] after
every update, so a gain that ends at a bound is visible (``GainSpace.pinned``: within ``PIN_TOL`` of a bound
in log space, i.e. within 1% of the bound's value).

  "asmc"   rows b, h, psi, sigma: shape (4, 3), the paper's law (``Gains``).
  "basmc"  rows b, h, psi, sigma, leak, dead_zone, backcalc: shape (7, 3), the bounded law (``BoundedGains``).
           Its other fields are held at ``controller.BOUNDED_DEFAULTS``: z_floor (0 rad/s^2: a floor the leak
           pulls z_hat towards; 0 cannot be log-parametrised), tau_max (the drive's rated torque, N m: a
           property of the hardware, not a tuning knob) and z_max (no bound by default: inf cannot be
           log-parametrised either; the freeze and the back-calculation bound z_hat already).
  "smc"    rows b, h, sigma: shape (3, 3), the fixed-gain baseline (``Gains`` with controller "smc", psi = 0):
           tuned by the same tuner, it is the fair comparison for the adaptive laws.

The controller is read from theta's number of rows where it is not given (3: smc, 4: asmc, 7: basmc).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from asmc_jax.control.controller import (
    BOUNDED_DEFAULTS,
    CONTROLLERS,
    GAIN_FIELDS,
    BoundedGains,
    Gains,
)

#: The rows of theta for each tunable controller (module doc).
TUNED_FIELDS = {"asmc": GAIN_FIELDS, "basmc": GAIN_FIELDS + ("leak", "dead_zone", "backcalc"),
                "smc": ("b", "h", "sigma")}
#: basmc's fields held at their defaults (``BOUNDED_DEFAULTS``), not tuned (module doc says why).
HELD_FIELDS = ("z_floor", "tau_max", "z_max")

#: Default search range [lo, hi] of each gain (same range on every joint).
#: b: sliding-surface slope, 1/s; h: boundary layer, rad/s; psi: adaptation rate, 1/s^2;
#: sigma: additive switching gain, rad/s^2. The paper's (15, 0.1, 60, 1) lies well inside each.
#: basmc only: leak l, 1/s (time constants 1 s to 10^4 s; default 0.005); dead_zone delta, rad/s
#: (default 0.001, the noise level of s; 0.05 rad/s is half the paper's boundary layer h); backcalc k, 1/s
#: (default 10: z_hat halves in 70 ms at twice the rated torque).
DEFAULT_RANGES = {"b": (1.0, 200.0), "h": (1e-3, 10.0), "psi": (1.0, 1e4), "sigma": (1e-2, 1e3),
                  "leak": (1e-4, 1.0), "dead_zone": (1e-5, 0.05), "backcalc": (0.1, 1e3)}
#: A gain counts as pinned at a bound when |log(gain) - log(bound)| <= PIN_TOL (within 1%).
PIN_TOL = 0.01


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """theta = log(gains), shape (n, 3) (rows: ``fields``), boxed in [lo, hi] (log, (n, 3) each)."""

    lo: np.ndarray
    hi: np.ndarray
    fields: tuple = GAIN_FIELDS

    @classmethod
    def from_ranges(cls, ranges: dict, controller: str = "asmc") -> "GainSpace":
        fields = TUNED_FIELDS[controller]
        lo = np.log(np.array([[ranges[k][0]] * 3 for k in fields]))
        hi = np.log(np.array([[ranges[k][1]] * 3 for k in fields]))
        return cls(lo, hi, fields)

    def project(self, theta):
        return jnp.clip(theta, jnp.asarray(self.lo, theta.dtype), jnp.asarray(self.hi, theta.dtype))

    def pinned(self, theta) -> dict:
        """Per gain name, a list of 3: "lo" / "hi" when within ``PIN_TOL`` of that bound, else None."""
        th = np.asarray(theta, np.float64)
        out = {}
        for r, k in enumerate(self.fields):
            out[k] = ["lo" if th[r, j] - self.lo[r, j] <= PIN_TOL else "hi" if self.hi[r, j] - th[r, j] <= PIN_TOL
                      else None for j in range(3)]
        return out


def controller_of(theta) -> str:
    """The controller of a theta, from its number of rows (3: "smc", 4: "asmc", 7: "basmc")."""
    rows = {len(v): k for k, v in TUNED_FIELDS.items()}
    n = np.shape(theta)[0]
    if n not in rows:
        raise ValueError(f"theta: {n} rows name no tunable controller (one of {sorted(rows)})")
    return rows[n]


def theta_from_gains(gains, controller: str | None = None) -> np.ndarray:
    """log of the tuned fields of a Gains or BoundedGains (or its JSON dict), shape (n, 3), float64.

    ``controller`` picks the rows; by default the gains' own (a dict: its "controller", else "basmc" where
    it holds "leak", else "asmc")."""
    if controller is None:
        if isinstance(gains, (Gains, BoundedGains)):
            controller = gains.controller
        else:
            controller = gains.get("controller", "basmc" if "leak" in gains else "asmc")
    d = gains.to_json() if isinstance(gains, (Gains, BoundedGains)) else gains
    return np.log(np.array([d[k] for k in TUNED_FIELDS[controller]], np.float64))


def gains_from_theta(theta, saturation: str = "tanh", controller: str | None = None):
    """exp(theta) as a (traceable) Gains pytree ("asmc") or BoundedGains ("basmc", z_floor and tau_max at
    ``BOUNDED_DEFAULTS``, in theta's dtype); ``controller`` defaults to ``controller_of(theta)``."""
    controller = controller or controller_of(theta)
    g = jnp.exp(theta)
    if controller == "asmc":
        return Gains(b=g[0], h=g[1], psi=g[2], sigma=g[3], saturation=saturation)
    if controller == "smc":
        return Gains(b=g[0], h=g[1], psi=jnp.zeros_like(g[0]), sigma=g[2], saturation=saturation, controller="smc")
    tuned = {k: g[r] for r, k in enumerate(TUNED_FIELDS["basmc"])}
    held = {k: jnp.broadcast_to(jnp.asarray(_held(k), g.dtype), (3,)) for k in HELD_FIELDS}
    return BoundedGains(**tuned, **held, saturation=saturation)


def _held(name):
    """A held field's default as a number or 3 numbers (None, no limit, as inf)."""
    value = BOUNDED_DEFAULTS[name]
    return np.inf if value is None else value


def gains_json(theta, saturation: str = "tanh", controller: str | None = None) -> dict:
    """The ``asmc validate`` gains format of theta (host side): asmc's as before (no "controller" key: the
    default), basmc's with "controller": "basmc" and the held fields (``controller.load_gains`` reads both)."""
    controller = controller or controller_of(theta)
    g = np.exp(np.asarray(theta, np.float64))
    fields = TUNED_FIELDS[controller]
    if controller == "asmc":
        out = {k: [float(x) for x in g[r]] for r, k in enumerate(fields)}
    elif controller == "smc":
        out = {"controller": "smc"} | {k: [float(x) for x in g[r]] for r, k in enumerate(fields)}
    else:
        values = {k: g[r] for r, k in enumerate(fields)}
        values.update({k: np.broadcast_to(np.asarray(_held(k), np.float64), (3,)) for k in HELD_FIELDS})
        out = {"controller": controller}  # BoundedGains.to_json's key order
        out.update({k: [float(x) if np.isfinite(x) else None for x in values[k]] for k in CONTROLLERS[controller]})
    out["saturation"] = saturation
    return out
