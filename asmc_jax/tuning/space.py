"""The gain space: theta = log(gains), an array of shape (4, 3) (rows b, h, psi, sigma; columns the joints),
boxed in each gain's search range [lo, hi]; theta is clipped into [log lo, log hi] after every update, so a
gain that ends at a bound is visible (``GainSpace.pinned``: within ``PIN_TOL`` of a bound in log space,
i.e. within 1% of the bound's value).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from asmc_jax.control.controller import GAIN_FIELDS, Gains

#: Default search range [lo, hi] of each gain (same range on every joint).
#: b: sliding-surface slope, 1/s; h: boundary layer, rad/s; psi: adaptation rate, 1/s^2;
#: sigma: additive switching gain, rad/s^2. The paper's (15, 0.1, 60, 1) lies well inside each.
DEFAULT_RANGES = {"b": (1.0, 200.0), "h": (1e-3, 10.0), "psi": (1.0, 1e4), "sigma": (1e-2, 1e3)}
#: A gain counts as pinned at a bound when |log(gain) - log(bound)| <= PIN_TOL (within 1%).
PIN_TOL = 0.01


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

