"""Time: ``jax.lax.scan`` of the closed-loop step (``asmc_jax.sim.step.control_step``) over the reference.

``rollout`` scans one control step per reference row; ``checkpointed_rollout`` is the same scan cut into
``jax.checkpoint``-ed chunks, for reverse-mode gradients over long horizons. Neither is jit-compiled or
vmapped here: the driver (``asmc_jax.drivers.mjx``) and the tuning loss do that at the call site.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.scenario import plants
from asmc_jax.sim import physics
from asmc_jax.sim.step import Carry, Params, RefSample, SimConfig, control_step


def rollout(params: Params, sim: SimConfig, carry: Carry, ref: RefSample, record: bool = False, remat: bool = False):
    """Scan ``control_step`` over the reference rows ``ref`` (leading axis: time); returns (carry, records).

    ``remat``: wrap each control step in ``jax.checkpoint``, so that reverse-mode gradients store only
    the carry per step and recompute the step's internals (memory linear in the horizon at a small
    constant, about 1.5x the compute).
    """
    params = dataclasses.replace(params, model=plants.perturb(params.model, params.plant))
    step = lambda c, x: control_step(params, sim, c, x, record)
    if remat:
        step = jax.checkpoint(step)
    return jax.lax.scan(step, carry, ref)


def checkpointed_rollout(params: Params, sim: SimConfig, carry: Carry, ref: RefSample, chunk_steps: int,
                         remat_steps: bool = False) -> Carry:
    """``rollout`` over ``ref`` as a scan of ``jax.checkpoint``-ed chunks of ``chunk_steps`` rows; the final carry.

    Reverse mode then stores one carry per chunk boundary plus one chunk's internals. ``chunk_steps``
    must divide the number of rows (``chunk_length``). Each chunk calls ``rollout``, which applies the
    plant's mass properties to the model at its start: ``plants.perturb`` sets (does not scale) them, so
    doing it once per chunk gives the same model.
    """
    n = ref.t.shape[0]
    if n % chunk_steps:
        raise ValueError(f"chunk_steps {chunk_steps} must divide the {n} reference rows")
    rows = jax.tree_util.tree_map(lambda x: x.reshape((n // chunk_steps, chunk_steps) + x.shape[1:]), ref)

    @jax.checkpoint
    def chunk(p, c, r):
        c, _ = rollout(p, sim, c, r, record=False, remat=remat_steps)
        return c

    carry, _ = jax.lax.scan(lambda c, r: (chunk(params, c, r), None), carry, rows)
    return carry


def tangent_from_start(carry, x):
    """``carry``, unchanged in value, made to depend on ``x`` (a pytree of floats, differentiated in forward mode).

    A scan differentiated by ``jvp`` (and vmapped over tangents, as a forward-mode Jacobian is) finds by fixed
    point which parts of its carry have a tangent and which are batched: from an initial carry that does not
    depend on ``x`` it traces the step once to learn that the tangent becomes nonzero, and again to learn that
    it becomes batched. With the dependence there from the start it traces the step once, which halves the
    time to trace a Jacobian of the rollout. The dependence is a select on a constant false predicate: its
    value is exactly zero whatever ``x`` holds (no 0 * inf). Integer and boolean leaves depend on ``x`` too, so
    that under a ``vmap`` over ``x`` every leaf is batched from the start."""
    zero = physics.zero_like(sum(jnp.sum(leaf) for leaf in jax.tree_util.tree_leaves(x)))

    def tied(c):
        kind = jnp.result_type(c)
        return c | (zero != 0) if kind == jnp.bool_ else c + zero.astype(kind)

    return jax.tree_util.tree_map(tied, carry)


def forward_columns(f, primals: tuple):
    """``f(*primals)`` (which returns (out, aux)) and its derivative along every entry of ``primals`` (a tuple of
    1-D arrays, their entries in order): one ``jvp`` per entry, vmapped. The basis is tied to the primals
    (``tangent_from_start``), so that under a ``vmap`` over the primals (starts, windows) the tangents are
    batched from the start and the rollout's scans trace their steps once. Returns (out, columns (entries,
    ...) of d out, aux)."""
    sizes = [p.size for p in primals]
    basis = tangent_from_start(jnp.eye(sum(sizes), dtype=primals[0].dtype), primals)
    cuts = np.cumsum(sizes)[:-1].tolist()
    push = lambda b: jax.jvp(f, primals, tuple(jnp.split(b, cuts)), has_aux=True)  # noqa: E731
    return jax.vmap(push, out_axes=(None, 0, None))(basis)


def chunk_length(n_steps: int, target: int) -> int:
    """Largest divisor of ``n_steps`` not above ``target``: the length of a time chunk (the driver's
    progress chunks, the checkpointed chunks of the tuning rollout)."""
    for k in range(min(target, n_steps), 0, -1):
        if n_steps % k == 0:
            return k
    return n_steps
