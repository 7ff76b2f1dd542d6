"""The cost of one tuning iteration: seconds per value-and-gradient step of the tuning loss, by gradient
mode, batch and horizon (``asmc bench --tuning``).

One iteration is what ``asmc tune`` compiles and runs per Adam step: ``loss.loss_and_grad`` over the
training batch. Reported per measurement:

  compile_and_first_s        the first call: tracing, compilation and one run
  s_per_iteration            the best of ``repeats`` later calls
  scenario_s_per_s           scenario-seconds of gradient per second of wall time: batch x horizon / s_per_iteration
  physics_steps_per_s        batch x physics steps of the horizon / s_per_iteration (primal steps; the
                             forward mode's tangents and the reverse sweep come on top)

The batch is the config's training stream at the requested size and horizon, normalised by 1 (the
normalisation changes the loss's value, not its cost).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp

from asmc_jax.tuning.batches import profiled_batch
from asmc_jax.tuning.config import DTYPES, TuneConfig
from asmc_jax.tuning.gradient import replicate
from asmc_jax.tuning.loss import LossSpec, loss_and_grad, make_loss_data
from asmc_jax.tuning.space import theta_from_gains


def measure(mj_model, cfg: TuneConfig, gradient: str, batch: int, horizon: float, repeats: int = 2,
            log=lambda msg: None) -> dict:
    """One measurement (module doc) of ``cfg``'s loss with ``gradient`` mode, ``batch`` training
    scenarios and ``horizon`` seconds."""
    cfg = dataclasses.replace(cfg, gradient=gradient, n_train=batch, horizon=horizon)
    spec = LossSpec.from_config(cfg)
    dtype = DTYPES[cfg.dtype]
    data = make_loss_data(mj_model, profiled_batch(cfg, "train", batch), spec, dtype,
                          (cfg.w_e, cfg.w_tau, cfg.w_c))
    theta = replicate(jnp.asarray(theta_from_gains(cfg.initial_gains, cfg.controller), dtype), data)
    step = jax.jit(loss_and_grad, static_argnames="spec")
    t0 = time.perf_counter()
    loss, grad, aux = jax.block_until_ready(step(theta, data, spec))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(step(theta, data, spec))
        best = min(best, time.perf_counter() - t0)
    physics = spec.sim.n_steps * spec.sim.physics_substeps
    record = {"gradient": gradient, "controller": cfg.controller, "batch": batch, "horizon_s": horizon,
              "integrator": cfg.integrator, "physics_substeps": cfg.physics_substeps, "dtype": cfg.dtype,
              "chunk_steps": spec.chunk_steps, "compile_and_first_s": first, "s_per_iteration": best,
              "scenario_s_per_s": batch * horizon / best, "physics_steps_per_s": batch * physics / best,
              "grad_finite": bool(jnp.all(jnp.isfinite(grad))),
              "n_diverged": int(aux["bad"].sum())}
    log(f"  tuning, {gradient} mode, {batch} x {horizon:g} s: {best:.3g} s per iteration "
        f"({record['scenario_s_per_s']:,.0f} scenario-s of gradient per s; compile + first {first:.1f} s)")
    return record


def measure_all(mj_model, cfg: TuneConfig, gradients, batches, horizon: float, repeats: int = 2,
                log=lambda msg: None) -> list[dict]:
    """``measure`` at every (gradient, batch) pair, in this process (comparable timings)."""
    return [measure(mj_model, cfg, g, b, horizon, repeats, log) for g in gradients for b in batches]
