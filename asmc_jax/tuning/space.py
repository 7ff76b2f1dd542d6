"""The gain space: theta = log(gains), an array of shape (n, 3) (one row per tuned field of the law;
columns the joints), boxed in each gain's search range [lo, hi]; theta is clipped into [log lo, log hi] after
every update, so a gain that ends at a bound is visible (``GainSpace.pinned``: within ``PIN_TOL`` of a bound
in log space, i.e. within 1% of the bound's value).

The rows are the law's tuned fields (``gains.LAWS``, ``Field.tuned``); its held fields stay at the law's
defaults. A theta is always read with its law named (``GainSpace.controller``, or the ``controller``
argument: default "asmc", as a gains file without "controller" is asmc's):

  "asmc"   rows b, h, psi, sigma: shape (4, 3), the paper's law (``Gains``).
  "basmc"  rows b, h, psi, sigma, leak, dead_zone, backcalc: shape (7, 3), the bounded law (``BoundedGains``).
           Held: z_floor (0 rad/s^2: a floor the leak pulls z_hat towards; 0 cannot be log-parametrised),
           tau_max (the drive's rated torque, N m: a property of the hardware, not a tuning knob) and z_max
           (no bound by default: inf cannot be log-parametrised either; the freeze and the back-calculation
           bound z_hat already).
  "smc"    rows b, h, sigma: shape (3, 3), the fixed-gain baseline (``Gains`` with controller "smc", psi = 0):
           tuned by the same tuner, it is the fair comparison for the adaptive laws.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from asmc_jax.control import gains as gm

#: The rows of theta for each tunable law (``gains.LAWS``).
TUNED_FIELDS = {name: law.tuned for name, law in gm.LAWS.items() if law.tunable}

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
    """theta = log(gains) of law ``controller``, shape (n, 3) (rows: ``fields``), boxed in [lo, hi] (log,
    (n, 3) each)."""

    lo: np.ndarray
    hi: np.ndarray
    controller: str = "asmc"

    @property
    def fields(self) -> tuple[str, ...]:
        return TUNED_FIELDS[self.controller]

    @classmethod
    def from_ranges(cls, ranges: dict, controller: str = "asmc") -> "GainSpace":
        fields = TUNED_FIELDS[controller]
        lo = np.log(np.array([[ranges[k][0]] * 3 for k in fields]))
        hi = np.log(np.array([[ranges[k][1]] * 3 for k in fields]))
        return cls(lo, hi, controller)

    def gains(self, theta, saturation: str = "tanh"):
        """``gains_from_theta`` under this space's law."""
        return gains_from_theta(theta, saturation, self.controller)

    def gains_json(self, theta, saturation: str = "tanh") -> dict:
        """``gains_json`` under this space's law."""
        return gains_json(theta, saturation, self.controller)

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


def _rows(theta, controller: str) -> tuple[str, ...]:
    """The law's tuned fields, checked against theta's rows."""
    if controller not in TUNED_FIELDS:
        raise ValueError(f"controller: must be one of {list(TUNED_FIELDS)} (the tunable laws), got {controller!r}")
    fields = TUNED_FIELDS[controller]
    if np.shape(theta)[0] != len(fields):
        raise ValueError(f"theta: {np.shape(theta)[0]} rows, but controller {controller!r} tunes {len(fields)} "
                         f"({', '.join(fields)})")
    return fields


def theta_from_gains(gains, controller: str | None = None) -> np.ndarray:
    """log of the tuned fields of a gains set (or of a dict of them, such as ``TuneConfig.initial_gains``),
    shape (n, 3), float64.

    ``controller`` picks the rows: by default a gains set's own law, a dict's "controller" (absent: "asmc")."""
    d = gains if isinstance(gains, dict) else gm.to_json(gains)
    controller = controller or d.get("controller", "asmc")
    return np.log(np.array([d[k] for k in TUNED_FIELDS[controller]], np.float64))


def gains_from_theta(theta, saturation: str = "tanh", controller: str = "asmc"):
    """exp(theta) as a (traceable) gains pytree of law ``controller``, in theta's dtype: the tuned fields from
    theta's rows, the law's fixed and held fields at its values (``gains.LAWS``)."""
    fields = _rows(theta, controller)
    law = gm.LAWS[controller]
    g = jnp.exp(theta)
    values = {k: g[r] for r, k in enumerate(fields)}
    values.update({k: jnp.full_like(g[0], law.fixed[k]) for k in law.fixed})
    values.update({k: jnp.broadcast_to(jnp.asarray(law.defaults[k], g.dtype), (3,)) for k in law.held})
    return law.type(**values, saturation=saturation, controller=controller)


def gains_json(theta, saturation: str = "tanh", controller: str = "asmc") -> dict:
    """The gains file of theta (host side, float64; ``gains.to_json``'s, read by ``gains.load_gains``)."""
    fields = _rows(theta, controller)
    law = gm.LAWS[controller]
    g = np.exp(np.asarray(theta, np.float64))
    values = {k: g[r] for r, k in enumerate(fields)}
    values.update({k: np.full(3, law.fixed[k], np.float64) for k in law.fixed})
    values.update({k: np.broadcast_to(np.asarray(law.defaults[k], np.float64), (3,)) for k in law.held})
    return gm.to_json(law.type(**values, saturation=saturation, controller=controller))
