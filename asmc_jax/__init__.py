"""asmc-jax: adaptive sliding mode control of a SCARA with degraded actuators, on MuJoCo MJX.

The package reads as the data flow, bottom to top (imports never run back up):
``model`` (robot parameters, MJCF, nominal dynamics, friction) → ``scenario`` (faults, perturbed plants,
the interface profile) → ``control`` (controllers, reference trajectory) → ``sim`` (the closed-loop
step, its scan, the metrics) → ``drivers`` (the MJX driver; C MuJoCo in lockstep) → ``experiments``
(reproduce, validate, sweep, envelope, bench, convergence) and ``tuning`` (config, loss, optimisers,
held-out report) → ``plots`` (figures: one run, sweeps and envelopes, tuning) → ``cli``.
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("asmc-jax")
except _metadata.PackageNotFoundError:  # imported from a checkout that was never installed
    __version__ = "0+unknown"
