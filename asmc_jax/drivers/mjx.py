"""The MJX driver: every batched MJX run goes through ``MJXDriver``.

The batched rollout is written once, ``batched_rollout``: ``vmap`` over the scenarios of a batch of one
scenario's ``asmc_jax.sim.scan.rollout`` (or its checkpointed form), a pure function. The driver
jit-compiles it (``MJXDriver.program``) with the batch axis sharded over a 1-D ``jax.sharding.Mesh`` of
the devices (one CPU, one GPU or eight: the same code); the tuning loss differentiates it under its own
``jit``. The driver owns what a batch of rollouts needs on the devices (the configured MJX model, the
nominal model, the reference table, the initial carry: ``inputs``) and its options:

- ``run``: one batch, optionally in time chunks (the carry threaded between them, so a progress bar can
  follow) and with the time series recorded; used by reproduce, validate and convergence (``simulate``:
  one batch through a fresh driver).
- ``submit``: a fixed-size chunk of scenarios, metrics only (reduced inside the compiled scan, so memory
  per scenario is the carried state, not its time series), dispatched asynchronously so the host can
  prepare the next chunk; a short chunk is padded with copies of its last scenario, so every chunk has
  the same shape and nothing recompiles. Used by sweep, envelope and bench.
- ``program`` / ``inputs`` / ``lower``: the compiled rollout itself and its arguments, for callers that
  time, compile or inspect it (accuracy, bench, the profile script, the tests).
- ``put_plants`` / ``initial_carry`` / ``replicate``: the same device placement for callers that
  transform the rollout themselves (the tuning loss, the gradient benchmark).

Multi-host: call ``jax.distributed.initialize()`` on every host before building the driver (one process
per host); ``jax.devices()`` then lists the devices of all hosts, the mesh spans them, and each process
must feed the same chunk (the sweeps do, as chunks are drawn from the seed).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from asmc_jax import compile_cache
from asmc_jax.control.gains import Gains
from asmc_jax.control.trajectory import TrajectoryConfig
from asmc_jax.errors import InputError
from asmc_jax.model.robot import NOMINAL, RobotParams, model_digest
from asmc_jax.scenario import interface as itf
from asmc_jax.scenario import plants
from asmc_jax.sim import metrics
from asmc_jax.sim.scan import checkpointed_rollout, chunk_length, rollout
from asmc_jax.sim.step import (
    Params,
    RefSample,
    SimConfig,
    init_carry,
    make_reference,
    put_configured,
)

#: Per-device chunk caps: a CPU gains nothing from huge batches (and small chunks make resumption finer);
#: a GPU needs tens of thousands of scenarios to fill.
MAX_CHUNK_PER_DEVICE = {"cpu": 1024, "gpu": 65536}
#: Working memory per scenario, as a multiple of its carried state (temporaries of one step).
MEMORY_FACTOR = 16
#: The driver's float dtypes by name (a run's ``precision``, a tuning config's ``dtype``).
DTYPES = {"float32": jnp.float32, "float64": jnp.float64}


def batched_rollout(params: Params, sim: SimConfig, carry, ref: RefSample, *, record: bool = False,
                    finalize: bool = False, batched_carry: bool = False, batched_gains: bool = False,
                    chunk_steps: int | None = None, remat: bool = False):
    """The rollouts of a batch of scenarios: ``vmap`` over the leading axis of ``params.plant`` (and of
    ``params.gains`` where ``batched_gains``, of ``carry`` where ``batched_carry``; otherwise one value
    broadcast to every scenario) of ``rollout`` over the reference rows ``ref``. Pure and not jit-compiled:
    ``MJXDriver.program`` compiles it, the tuning loss differentiates it.

    ``chunk_steps``: None, one scan over the rows; else ``checkpointed_rollout`` in ``jax.checkpoint``-ed
    chunks of that many rows (reverse-mode memory bounded by a carry per chunk; no records). ``remat``:
    ``jax.checkpoint`` each control step as well.

    Returns:
      (final, records): final the run metrics (``metrics.finalize``, each with a leading batch axis) where
      ``finalize``, else the final carry (batched); records the time series where ``record``, else None.
    """
    if record and chunk_steps is not None:
        raise ValueError("batched_rollout: a checkpointed rollout (chunk_steps) records no series")

    def one(params, plant, gains, carry, ref):
        params = dataclasses.replace(params, plant=plant, gains=gains)
        if chunk_steps is None:
            carry, out = rollout(params, sim, carry, ref, record, remat)
        else:
            carry, out = checkpointed_rollout(params, sim, carry, ref, chunk_steps, remat), None
        return (metrics.finalize(carry.acc, sim) if finalize else carry), out

    if not batched_carry:
        # Every scenario's own copy from the start: scan's batching rule then finds its carry batched on the
        # first pass, instead of tracing the step a second time once the scenario axis reaches it.
        n = jax.tree_util.tree_leaves(params.plant)[0].shape[0]
        carry = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), carry)
    axes = (None, 0, 0 if batched_gains else None, 0, None)
    return jax.vmap(one, in_axes=axes)(dataclasses.replace(params, plant=None, gains=None), params.plant,
                                       params.gains, carry, ref)


class MJXDriver:
    """Batched, sharded MJX rollouts of one robot model under one ``SimConfig`` (host NumPy in, NumPy out).

    Args:
      mj_model: the robot (``asmc_jax.model.robot.load_model``); configured with ``sim``'s timestep and
        integrator.
      sim: time grid and physics (static: one driver, one compiled function per option set).
      traj: the reference trajectory (default the paper's O -> A -> B).
      nominal: the controller's model (default the paper's nominal parameters).
      dtype: float32 (the GPU default) or float64 (under ``jax.enable_x64``).
      devices: devices of the mesh (default ``jax.devices()``).
      delay_buffer: the least delay-buffer length of the carry: the largest ``delay_steps`` of all the
        batches to come, so that every batch has the same shapes and nothing recompiles.
      programs: the folder where each traced rollout is kept for later processes
        (``compile_cache.cached_program``); "auto" (default): the persistent compilation cache's
        ``programs/`` while that cache is on; None: trace in every process.

    ``identity``: what a kept program is traced from besides its arguments (the model's digest, ``sim``,
    the dtype, the devices): part of its key in ``programs``.
    """

    def __init__(self, mj_model: mujoco.MjModel, sim: SimConfig, traj: TrajectoryConfig | None = None,
                 nominal: RobotParams | None = None, dtype=jnp.float32, devices=None, delay_buffer: int = 0,
                 programs="auto"):
        self.devices = list(devices or jax.devices())
        self.sim, self.dtype, self.delay_buffer = sim, dtype, int(delay_buffer)
        self.programs = compile_cache.programs_dir() if programs == "auto" else programs
        self.identity = {"model": model_digest(mj_model), "sim": sim.to_json(), "dtype": jnp.dtype(dtype).name,
                         "devices": [f"{d.platform}:{d.device_kind}" for d in self.devices]}
        self.mesh = Mesh(np.array(self.devices), ("batch",))
        self.replicated = NamedSharding(self.mesh, PartitionSpec())
        self.batch_sharding = NamedSharding(self.mesh, PartitionSpec("batch"))
        self.model = self.replicate(put_configured(mj_model, sim))
        self.nominal = self.replicate((nominal or NOMINAL).astype(dtype))
        self.ref = self.replicate(make_reference(traj or TrajectoryConfig(), sim, dtype))
        self._carry0 = {}
        self._compiled = {}

    @property
    def n_devices(self) -> int:
        return len(self.devices)

    # ------------------------------------------------------------------------------- device placement

    def replicate(self, tree):
        """Commit a pytree to every device of the mesh (replicated). Every input of the compiled function
        is committed, as its outputs are: otherwise a second call, fed outputs of the first, compiles again."""
        return jax.device_put(tree, self.replicated)

    def padded_size(self, n: int) -> int:
        """The least multiple of the device count that holds ``n`` scenarios."""
        return -(-n // self.n_devices) * self.n_devices

    def host_plants(self, plant_batch: plants.PlantParams, size: int | None = None) -> plants.PlantParams:
        """Host arrays of the batch in the driver's float dtype, padded with copies of the last scenario to
        ``size`` (default: the next multiple of the device count)."""
        n = np.asarray(plant_batch.lam).shape[0]
        size = self.padded_size(n) if size is None else size
        if not 0 < n <= size:
            raise ValueError(f"a batch holds 1 to {size} plants, got {n}")
        np_dtype = jnp.dtype(self.dtype)
        check_representable(plant_batch, np_dtype, "plants")
        pad = size - n

        def prep(x):
            x = np.asarray(x)
            x = x.astype(np_dtype) if np.issubdtype(x.dtype, np.floating) else x
            return np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]) if pad else x

        return jax.tree_util.tree_map(prep, plant_batch)

    def put_plants(self, host: plants.PlantParams):
        """The (padded) host plants on the devices, the batch axis sharded over the mesh."""
        return jax.device_put(host, self.batch_sharding)

    def initial_carry(self, host: plants.PlantParams):
        """One scenario's carry at rest (replicated; vmapped rollouts broadcast it), cached by the interface's
        delay-buffer length (None: ideal plants)."""
        key = None if host.interface is None else max(self.delay_buffer, itf.buffer_length(host.interface))
        if key not in self._carry0:
            carry = init_carry(self.model, self.dtype, host, min_buffer=self.delay_buffer)
            self._carry0[key] = self.replicate(carry)
        return self._carry0[key]

    def gains(self, gains: Gains) -> Gains:
        """The gains in the driver's dtype, replicated (``check_representable`` first)."""
        check_representable(gains, jnp.dtype(self.dtype), "gains")
        return self.replicate(jax.tree_util.tree_map(lambda x: jnp.asarray(x, self.dtype), gains))

    # ------------------------------------------------------------------------------- the compiled rollout

    def program(self, record: bool = False, finalize: bool = True, batched_carry: bool = False):
        """``jit(batched_rollout)`` with these options (one per option set, built once), called as
        ``program(params, carry, ref)`` on ``inputs``. The defaults are the chunk program of ``submit``
        (metrics only, every scenario starting from the one replicated carry); ``run`` scans
        ``record=..., finalize=False, batched_carry=True`` over its time chunks."""
        key = (record, finalize, batched_carry)
        if key not in self._compiled:
            sim = self.sim

            def batched(params, carry, ref):
                return batched_rollout(params, sim, carry, ref, record=record, finalize=finalize,
                                       batched_carry=batched_carry)

            self._compiled[key] = jax.jit(batched)
        return self._compiled[key]

    def inputs(self, plant_batch: plants.PlantParams, gains: Gains, size: int | None = None,
               batched_carry: bool = False) -> tuple[Params, Any, RefSample]:
        """(params, carry, ref): the arguments of ``program`` for a batch of plants (padded to ``size``,
        ``host_plants``) under ``gains``, placed on the devices. The carry is one scenario's at rest
        (replicated), or with ``batched_carry`` a copy of it per scenario, sharded like the plants."""
        host = self.host_plants(plant_batch, size)
        carry = self.initial_carry(host)
        if batched_carry:
            carry = self._broadcast(carry, host.lam.shape[0])
        params = Params(model=self.model, plant=self.put_plants(host), gains=self.gains(gains), nominal=self.nominal)
        return params, carry, self.ref

    def lower(self, plant_batch: plants.PlantParams, gains: Gains, size: int | None = None, record: bool = False,
              finalize: bool = True, batched_carry: bool = False) -> jax.stages.Lowered:
        """``program(record, finalize, batched_carry)`` lowered for ``inputs(plant_batch, gains, size)``
        (``.as_text()``: its StableHLO; ``.compile()``: the executable, called on the same inputs)."""
        args = self.inputs(plant_batch, gains, size, batched_carry)
        return self.program(record, finalize, batched_carry).lower(*args)

    def _call(self, flags: tuple, params: Params, carry, ref):
        """``program(*flags)`` on these arguments, through the program kept on disk where there is a folder
        for it (``programs``): one program per argument shapes, looked up once per process."""
        fn = self.program(*flags)
        if self.programs is None:
            return fn(params, carry, ref)
        leaves, treedef = jax.tree_util.tree_flatten((params, carry, ref))
        key = (flags, treedef, tuple((x.shape, x.dtype, x.sharding) for x in leaves))
        if key not in self._compiled:
            identity = {**self.identity, "flags": list(flags)}
            self._compiled[key] = compile_cache.cached_program(fn, (params, carry, ref), identity, self.programs,
                                                               log=lambda m: print(f"asmc: {m}", file=sys.stderr))
        return self._compiled[key](params, carry, ref)

    def submit(self, plant_batch: plants.PlantParams, gains: Gains, size: int | None = None) -> "PendingChunk":
        """Start a chunk of up to ``size`` plants (full horizon, metrics only) and return at once (JAX
        dispatch is asynchronous); ``.result()`` waits for it and drops the padding."""
        n = np.asarray(plant_batch.lam).shape[0]
        out, _ = self._call((False, True, False), *self.inputs(plant_batch, gains, size))
        return PendingChunk(out, n)

    def run(self, plant_batch: plants.PlantParams, gains: Gains, record: bool = False,
            chunk_seconds: float | None = None, progress=None):
        """Run a batch of plants (leading axis of ``plant_batch``) over the whole horizon.

        ``chunk_seconds``: scan in time chunks of about that length (the largest divisor of the horizon's
        steps not above it; one compilation, the carry threaded between chunks), calling ``progress``
        with the number of control steps just done after each; None: one chunk.

        Returns:
          (metrics, series): metrics a dict of NumPy arrays with a leading batch axis; series None, or when
          ``record`` a dict of NumPy arrays (batch, n_steps, ...).
        """
        sim = self.sim
        n = np.asarray(plant_batch.lam).shape[0]
        params, carry, _ = self.inputs(plant_batch, gains, batched_carry=True)
        k = sim.n_steps if chunk_seconds is None else chunk_length(
            sim.n_steps, max(1, int(round(chunk_seconds / sim.control_period))))
        pieces = []
        for start in range(0, sim.n_steps, k):
            ref_chunk = jax.tree_util.tree_map(lambda x: x[start:start + k], self.ref)
            carry, out = self._call((record, False, True), params, carry, ref_chunk)
            # back in the sharding it went in with: a program returns it replicated on one device, and a kept
            # program (``programs``) keyed on the new sharding would be traced and kept a second time
            carry = jax.device_put(carry, self.batch_sharding)
            jax.block_until_ready(carry.acc.n)
            if record:
                pieces.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], out))
            if progress is not None:
                progress(k)
        result = {name: np.asarray(v)[:n] for name, v in metrics.finalize(carry.acc, sim).items()}
        series = None
        if record:
            series = {name: np.concatenate([p[name] for p in pieces], axis=1) for name in pieces[0]}
        return result, series

    def _broadcast(self, carry, size: int):
        """The replicated carry as a batch of ``size`` identical carries, sharded like the plants (one compiled
        broadcast per size, kept with the rollouts, not a new jit per call)."""
        key = ("broadcast", size)
        if key not in self._compiled:
            self._compiled[key] = jax.jit(
                lambda c: jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (size,) + x.shape), c),
                out_shardings=self.batch_sharding)
        return self._compiled[key](carry)


@dataclasses.dataclass
class PendingChunk:
    """A chunk in flight: device arrays of metrics for ``n`` plants (padding dropped by ``result``)."""

    out: dict
    n: int

    def result(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v)[:self.n] for k, v in self.out.items()}


def simulate(mj_model: mujoco.MjModel, plant_batch: plants.PlantParams, gains: Gains, sim: SimConfig,
             traj: TrajectoryConfig | None = None, nominal: RobotParams | None = None, record: bool = False,
             chunk_seconds: float = 1.0, progress=None, dtype=jnp.float32):
    """One batch through a fresh ``MJXDriver`` (``MJXDriver.run``), in time chunks of ``chunk_seconds``."""
    return MJXDriver(mj_model, sim, traj, nominal, dtype).run(plant_batch, gains, record=record, chunk_seconds=chunk_seconds, progress=progress)


def check_representable(tree, dtype, where: str) -> None:
    """A one-line error where a finite nonzero value of ``tree`` (host arrays, e.g. gains or plants) cannot be
    held in ``dtype``: it would become 0 or inf (h = 1e-300 passes "finite and > 0" and is 0 in float32,
    so every MJX run divides by it) or a subnormal (flushed to 0 by XLA on CPU). Integer leaves (keys) and
    inf or 0 themselves (a limit off, a stage off) pass."""
    dtype = np.dtype(dtype)
    if not np.issubdtype(dtype, np.floating):
        return
    info = np.finfo(dtype)
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        x = np.asarray(leaf)
        if not np.issubdtype(x.dtype, np.floating) or np.finfo(x.dtype).bits <= info.bits:
            continue
        x = x.astype(np.float64)
        size = np.abs(x)
        bad = np.isfinite(x) & (x != 0) & ((size < info.tiny) | (size > info.max))
        if bad.any():
            value = float(x[bad][0])
            field = jax.tree_util.keystr(path).lstrip(".")
            raise InputError(f"{where}.{field}: {value:g} cannot be held in {dtype.name} (its numbers lie within "
                             f"{float(info.tiny):.3g} to {float(info.max):.3g} in magnitude; 0 where a field may be "
                             "off); give another value or --precision float64")


# ------------------------------------------------------------------------------------ memory and sizes


def carry_bytes_per_scenario(mj_model: mujoco.MjModel, sim: SimConfig, dtype=jnp.float32) -> int:
    """Bytes of one scenario's carried state (MJX data, controller state, metric accumulators)."""
    model = put_configured(mj_model, sim)
    shapes = jax.eval_shape(lambda: init_carry(model, dtype))
    return int(sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(shapes)))


def device_memory_bytes(device) -> int | None:
    """Free memory of a device in bytes (GPU memory stats; physical RAM for the CPU), None if unknown."""
    stats = None
    try:
        stats = device.memory_stats()
    except Exception:  # some backends do not implement it
        pass
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    if device.platform == "cpu":
        try:
            return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
        except (ValueError, OSError):
            return None
    return None


def auto_chunk_size(n: int, mj_model: mujoco.MjModel, sim: SimConfig, devices=None, dtype=jnp.float32) -> int:
    """Chunk size fitted to the devices: at most half their free memory at ``MEMORY_FACTOR`` x the carried
    state per scenario, at most ``MAX_CHUNK_PER_DEVICE`` per device, balanced so the last chunk is not
    mostly padding, and a multiple of the device count."""
    devices = list(devices or jax.devices())
    n_dev = len(devices)
    platform = "gpu" if devices[0].platform in ("gpu", "cuda", "rocm") else "cpu"
    per_dev_cap = MAX_CHUNK_PER_DEVICE[platform]
    mem = device_memory_bytes(devices[0])
    if mem is not None:
        per_scenario = MEMORY_FACTOR * carry_bytes_per_scenario(mj_model, sim, dtype)
        per_dev_cap = max(1, min(per_dev_cap, int(0.5 * mem / per_scenario)))
    cap = per_dev_cap * n_dev
    n_chunks = math.ceil(n / cap)
    k = math.ceil(n / n_chunks)
    return int(math.ceil(k / n_dev) * n_dev)
