"""Batched, sharded MJX execution: one compiled rollout per chunk of scenarios, over all visible devices.

``BatchRunner`` compiles ``vmap(rollout)`` once for a fixed chunk size K and runs chunks of K plants with
the batch axis sharded over a 1-D ``jax.sharding.Mesh`` of ``jax.devices()`` (one CPU, one GPU or eight:
the same code). Only the run metrics come back (reduced inside the compiled scan), so memory per scenario
is the carried state, not its time series. A short last chunk is padded with copies of its last
scenario and the copies are dropped, so every chunk has the same shape and nothing recompiles.

Multi-host: call ``jax.distributed.initialize()`` on every host before building the runner (one process
per host, see the README); ``jax.devices()`` then lists the devices of all hosts, the mesh spans them,
and each process must feed the same chunk (this module does, as chunks are drawn from the seed).
"""

from __future__ import annotations

import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from asmc_jax import interface as itf
from asmc_jax import metrics, plants
from asmc_jax.controller import Gains
from asmc_jax.robot import NOMINAL, RobotParams
from asmc_jax.rollout import Params, SimConfig, init_carry, make_reference, put_configured, rollout
from asmc_jax.trajectory import TrajectoryConfig

#: Per-device chunk caps: a CPU gains nothing from huge batches (and small chunks make resumption finer);
#: a GPU needs tens of thousands of scenarios to fill.
MAX_CHUNK_PER_DEVICE = {"cpu": 1024, "gpu": 65536}
#: Working memory per scenario, as a multiple of its carried state (temporaries of one step).
MEMORY_FACTOR = 16


def _run_chunk(params: Params, carry0, ref, sim: SimConfig):
    def one(plant):
        p = dataclasses.replace(params, plant=plant)
        carry, _ = rollout(p, sim, carry0, ref, record=False)
        return metrics.finalize(carry.acc, sim)

    return jax.vmap(one)(params.plant)


class BatchRunner:
    """Compiled, sharded MJX rollout for chunks of ``chunk_size`` plants (host NumPy in, metrics out)."""

    def __init__(self, mj_model: mujoco.MjModel, gains: Gains, sim: SimConfig, chunk_size: int,
                 traj: TrajectoryConfig | None = None, nominal: RobotParams | None = None, dtype=jnp.float32,
                 devices=None, delay_buffer: int = 0):
        """``delay_buffer``: the least delay-buffer length of the carry (the largest ``delay_steps`` of all the
        chunks to come, so that every chunk has the same shapes and nothing recompiles)."""
        self.devices = list(devices or jax.devices())
        n_dev = len(self.devices)
        if chunk_size < 1 or chunk_size % n_dev:
            raise ValueError(f"chunk size {chunk_size} must be a positive multiple of the device count {n_dev}")
        self.chunk_size, self.sim, self.dtype = chunk_size, sim, dtype
        self.mesh = Mesh(np.array(self.devices), ("batch",))
        rep = NamedSharding(self.mesh, PartitionSpec())
        self.batch_sharding = NamedSharding(self.mesh, PartitionSpec("batch"))
        model = put_configured(mj_model, sim)
        traj = traj or TrajectoryConfig()
        consts = dict(
            model=model,
            gains=jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), gains),
            nominal=(nominal or NOMINAL).astype(dtype),
        )
        self._consts = jax.device_put(consts, rep)
        self._rep, self._model, self.delay_buffer = rep, model, int(delay_buffer)
        self._carry0 = {}
        self._ref = jax.device_put(make_reference(traj, sim, dtype), rep)
        self._fn = jax.jit(lambda c, plant, carry0, ref: _run_chunk(
            Params(model=c["model"], plant=plant, gains=c["gains"], nominal=c["nominal"]), carry0, ref, sim))

    def __call__(self, plant_chunk: plants.PlantParams) -> dict[str, np.ndarray]:
        """Metrics of up to ``chunk_size`` plants (leading axis), as NumPy arrays of that length."""
        return self.submit(plant_chunk).result()

    def submit(self, plant_chunk: plants.PlantParams) -> "PendingChunk":
        """Start a chunk on the devices and return at once (JAX dispatch is asynchronous), so the host can
        prepare the next chunk, or write the last one, while this one runs; ``.result()`` waits for it."""
        n = np.asarray(plant_chunk.lam).shape[0]
        if not 0 < n <= self.chunk_size:
            raise ValueError(f"a chunk holds 1 to {self.chunk_size} plants, got {n}")
        pad = self.chunk_size - n
        np_dtype = np.dtype(jnp.dtype(self.dtype).name)

        def prep(x):
            x = np.asarray(x)
            x = x.astype(np_dtype) if np.issubdtype(x.dtype, np.floating) else x
            if pad:
                x = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)])
            return x

        host = jax.tree_util.tree_map(prep, plant_chunk)
        plant = jax.device_put(host, self.batch_sharding)
        return PendingChunk(self._fn(self._consts, plant, self._initial_carry(host), self._ref), n)

    def _initial_carry(self, plant):
        """The carry at rest (replicated), cached by its interface shape (None: ideal plants)."""
        key = None if plant.interface is None else max(self.delay_buffer, itf.buffer_length(plant.interface))
        if key not in self._carry0:
            carry = init_carry(self._model, self.dtype, plant, min_buffer=self.delay_buffer)
            self._carry0[key] = jax.device_put(carry, self._rep)
        return self._carry0[key]


@dataclasses.dataclass
class PendingChunk:
    """A chunk in flight: device arrays of metrics for ``n`` plants (padding dropped by ``result``)."""

    out: dict
    n: int

    def result(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v)[:self.n] for k, v in self.out.items()}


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
