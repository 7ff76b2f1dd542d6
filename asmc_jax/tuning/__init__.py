"""Gain tuning: config → gain space → scenario batches → loss → optimiser → held-out report.

- ``config``: ``TuneConfig``, the validated JSON config of a run.
- ``space``: theta = log(gains), (4, 3) for asmc, (7, 3) for basmc or (3, 3) for smc, boxed in each gain's search range.
- ``batches``: the training, validation and held-out scenario streams of a seed.
- ``loss``: the per-scenario terms, their transforms and reductions, and ``loss_and_grad``.
- ``gradient``: the Adam loop (``asmc tune``); ``cmaes``: the gradient-free baseline (``asmc tune-cmaes``);
  ``report``: tuned gains against the paper's on held-out scenarios in C MuJoCo (``asmc tune-report``).

The names below are the library's tuning API for scripts (``from asmc_jax import tuning``).
"""

from asmc_jax.tuning.batches import (
    STREAMS,
    apply_profile,
    noise_seeds,
    profiled_batch,
    sample_batch,
)
from asmc_jax.tuning.config import (
    DTYPES,
    PROFILES,
    REDUCTIONS,
    TRANSFORMS,
    TuneConfig,
    load_config,
)
from asmc_jax.tuning.loss import (
    LossData,
    LossSpec,
    evaluate,
    log_ratios,
    loss_and_grad,
    make_loss_data,
    n_worst,
    normalisation,
    reduce_losses,
    reduce_terms,
    reduce_weights,
    scenario_loss,
    scenario_terms,
)
from asmc_jax.tuning.space import (
    DEFAULT_RANGES,
    PIN_TOL,
    TUNED_FIELDS,
    GainSpace,
    gains_from_theta,
    gains_json,
    theta_from_gains,
)

__all__ = [
    "DEFAULT_RANGES", "DTYPES", "PIN_TOL", "PROFILES", "REDUCTIONS", "STREAMS", "TRANSFORMS", "TUNED_FIELDS", "GainSpace",
    "LossData", "LossSpec", "TuneConfig", "apply_profile", "evaluate", "gains_from_theta", "gains_json",
    "load_config", "log_ratios", "loss_and_grad", "make_loss_data", "n_worst", "noise_seeds", "normalisation",
    "profiled_batch", "reduce_losses", "reduce_terms", "reduce_weights", "sample_batch", "scenario_loss",
    "scenario_terms", "theta_from_gains",
]
