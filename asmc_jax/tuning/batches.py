"""The scenario batches of a tuning run: training, validation and held-out streams of one seed.

Each stream draws its scenarios and its per-scenario noise seeds from its own key, so the three never
share a scenario, and the same config always gives the same batches.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from asmc_jax.errors import InputError
from asmc_jax.scenario.scenarios import Scenario, sample
from asmc_jax.tuning.config import PROFILES, TuneConfig


def sample_batch(key, n: int, cfg: TuneConfig, prefix: str, start: int = 0) -> list[Scenario]:
    """n scenarios from ``cfg.sampling``: the first n - round(fault_fraction n) with faults from t = 0,
    the rest with abrupt faults at fault_time ~ U[fault_time_range] (each group its own stream of ``key``),
    named ``<prefix><start + i>``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(f"tune: a scenario batch must hold at least 1 scenario, got {n!r}")
    n_abrupt = int(round(cfg.fault_fraction * n))
    out = []
    if n - n_abrupt:
        base = dataclasses.replace(cfg.sampling, fault_time_range=(0.0, 0.0))
        out += sample(jax.random.fold_in(key, 0), n - n_abrupt, base, prefix, start)
    if n_abrupt:
        out += sample(jax.random.fold_in(key, 1), n_abrupt, cfg.sampling, prefix, start + n - n_abrupt)
    return out


def noise_seeds(seed: int, stream: int, n: int, draw: int = 0) -> list[int]:
    """Per-scenario noise seeds (distinct per stream: 0 training, 1 validation, 2 held-out, and per draw of
    the resampled training batches), as ints."""
    ss = np.random.SeedSequence([int(seed), int(stream)] + ([int(draw)] if draw else []))
    return [int(x) for x in ss.generate_state(n, np.uint32)]


#: Scenario streams of a seed: each batch draws its scenarios and noise seeds from its own stream.
STREAMS = {"train": 0, "val": 1, "heldout": 2}
#: The stream of the resampled training batches (``TuneConfig.resample_every``); 3 is min-max tuning's
#: searches (``gradient.WORST_CASE_STREAM``).
RESAMPLE_STREAM = 4


def profiled_batch(cfg: TuneConfig, stream: str, n: int) -> list[Scenario]:
    """The n scenarios of ``stream`` ("train", "val", "heldout") of ``cfg.seed``: drawn by ``sample_batch``
    from ``fold_in(key(seed), stream)``, named ``<stream><i>``, under ``cfg.profile`` with per-scenario
    noise seeds of the same stream (``noise_seeds``)."""
    k = STREAMS[stream]
    drawn = sample_batch(jax.random.fold_in(jax.random.key(cfg.seed), k), n, cfg, stream)
    return apply_profile(drawn, cfg.profile, noise_seeds(cfg.seed, k, n))


def training_batch(cfg: TuneConfig, draw: int) -> list[Scenario]:
    """The training batch of draw ``draw`` of a resampling run: draw 0 is ``profiled_batch(cfg, "train",
    cfg.n_train)``; draw d >= 1 holds n_train fresh scenarios from ``fold_in(fold_in(key(seed), RESAMPLE_STREAM),
    d)``, named ``train<d n_train + i>``, with noise seeds of the same draw, under ``cfg.profile``."""
    if isinstance(draw, bool) or not isinstance(draw, int) or draw < 0:
        raise ValueError(f"a batch draw is an integer >= 0, got {draw!r}")
    if draw == 0:
        return profiled_batch(cfg, "train", cfg.n_train)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(cfg.seed), RESAMPLE_STREAM), draw)
    drawn = sample_batch(key, cfg.n_train, cfg, "train", draw * cfg.n_train)
    return apply_profile(drawn, cfg.profile, noise_seeds(cfg.seed, RESAMPLE_STREAM, cfg.n_train, draw))


def apply_profile(scenarios: list[Scenario], profile: str, seeds: list[int]) -> list[Scenario]:
    """The one place where the tuning config's interface profile meets the scenarios.

    Every scenario gets ``profile`` ("ideal": no sensor or actuator effects; "realistic": the defaults of
    ``asmc_jax.scenario.interface.PROFILES``) and its own noise seed from ``seeds``.
    """
    if profile not in PROFILES:
        raise InputError(f"tune.profile: must be one of {list(PROFILES)}, got {profile!r}")
    if len(seeds) != len(scenarios):
        raise ValueError("one noise seed per scenario")
    return [dataclasses.replace(s, profile=profile, seed=int(k)) for s, k in zip(scenarios, seeds)]


def with_worst_cases(batch: list[Scenario], worst: list[Scenario]) -> list[Scenario]:
    """The training batch of min-max tuning: its first len(worst) scenarios (those of constant faults:
    ``sample_batch`` draws them first) replaced by ``worst``, each under the replaced one's profile and noise
    seed, so that only the plant changes."""
    if len(worst) > len(batch):
        raise ValueError("more worst cases than training scenarios")
    kept = [dataclasses.replace(w, profile=s.profile, seed=s.seed) for w, s in zip(worst, batch)]
    return kept + batch[len(worst):]
