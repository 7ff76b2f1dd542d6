"""Plants: the Serpent 1 MJCF with a scenario's perturbation, fault and friction applied.

Host side, before tracing: ``plant_params`` turns a ``Scenario`` into the arrays that vary across a
batch (``PlantParams``: body masses, centres of mass, inertias, fault, friction). Nothing else of the
MuJoCo model is batched. ``perturb`` writes those arrays into an ``mjx.Model`` with ``.replace`` (traced,
so one compiled rollout serves every scenario); ``perturb_mujoco`` writes them into a C ``MjModel``. The
physics step that uses them (fault, friction, the engine's step) is ``asmc_jax.sim.physics``.
"""

from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax.model import friction as fr
from asmc_jax.model.robot import body_ids, quiet_import
from asmc_jax.scenario import interface as itf
from asmc_jax.scenario import scenarios as scn
from asmc_jax.scenario.scenarios import Scenario

with quiet_import():
    from mujoco import mjx


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlantParams:
    """What varies between plants (add a leading batch axis for a batch).

    Attributes:
      body_mass: (nbody,) kg.
      body_ipos: (nbody, 3) centres of mass in body frames, m.
      body_inertia: (nbody, 3) principal inertias about the centre of mass, kg m^2.
      lam: (3,) torque fault of eq. (2), in (0, 1].
      fault_time: () time from which ``lam`` applies (1 before), s.
      friction: Table 2 friction scaled by the scenario's ``friction_scale``.
      interface: the traced interface profile (``asmc_jax.scenario.interface.InterfaceParams``), or None when every
        plant of the batch is ideal (no interface stage is traced: the paper's set-up, bitwise as before).
    """

    body_mass: jax.Array
    body_ipos: jax.Array
    body_inertia: jax.Array
    lam: jax.Array
    fault_time: jax.Array
    friction: fr.FrictionParams
    interface: itf.InterfaceParams | None = None


def cast_floats(tree, dtype, xp=jnp):
    """``tree`` with its floating-point leaves cast to ``dtype`` (integer leaves, e.g. PRNG keys, kept)."""
    def cast(x):
        x = xp.asarray(x)
        return xp.asarray(x, dtype) if np.issubdtype(x.dtype, np.floating) else x

    return jax.tree_util.tree_map(cast, tree)


def plant_params(model: mujoco.MjModel, scenario: Scenario, dtype=np.float32) -> PlantParams:
    """The scenario's plant arrays for ``model`` (NumPy, host side)."""
    return jax.tree_util.tree_map(lambda x: x[0], plant_batch(model, [scenario], dtype))


def plant_batch(model: mujoco.MjModel, scenarios, dtype=np.float32) -> PlantParams:
    """The plant arrays of a ``ScenarioBatch`` or a list of scenarios, leading axis the scenario (NumPy,
    vectorised: a batch is converted column by column, never one object per scenario)."""
    ids = body_ids(model)
    cols = scn.columns(scenarios)
    b = len(cols["lam"])
    mass, ipos, inertia = inertial(np.array(model.body_mass, np.float64), np.array(model.body_ipos, np.float64),
                                   np.array(model.body_inertia, np.float64), ids, cols["mass_scale"],
                                   cols["com_scale"], cols["inertia_scale"], xp=np)
    friction = jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x), (b, 3)),
                                      scaled_friction(fr.TABLE2, cols["friction_scale"][:, None]))
    cast = lambda x: np.ascontiguousarray(x, dtype)
    values = scn.interface_rows(scenarios)
    iface = None
    if not all(itf.is_ideal(v) for v in values):
        iface = itf.params_batch(values, cols["seed"], dtype)
    return PlantParams(
        body_mass=cast(mass), body_ipos=cast(ipos), body_inertia=cast(inertia),
        lam=cast(cols["lam"]), fault_time=cast(cols["fault_time"]),
        friction=jax.tree_util.tree_map(cast, friction), interface=iface,
    )


def per_body(scale, nbody: int, ids, xp=jnp):
    """(..., nbody) factors: ``scale`` (..., 3) on the link bodies ``ids``, exactly 1 on the others. A gather
    and a select, not a scaled scatter (which jvp has no rule for), so it is differentiable in ``scale``."""
    link_of, is_link = np.zeros(nbody, np.int64), np.zeros(nbody, bool)
    link_of[np.asarray(ids)] = np.arange(len(ids))
    is_link[np.asarray(ids)] = True
    return xp.where(is_link, scale[..., link_of], 1.0)


def inertial(body_mass, body_ipos, body_inertia, ids, mass_scale, com_scale, inertia_scale, xp=jnp):
    """The scenario's mass properties (``Scenario`` doc: each link's mass, centre of mass and inertia scaled),
    from the model's ``body_mass`` (nbody,), ``body_ipos`` and ``body_inertia`` (nbody, 3) and scales (..., 3):
    (mass (..., nbody), ipos (..., nbody, 3), inertia (..., nbody, 3)). NumPy or traced (``xp``)."""
    n = body_mass.shape[-1]
    return (body_mass * per_body(mass_scale, n, ids, xp), body_ipos * per_body(com_scale, n, ids, xp)[..., None],
            body_inertia * per_body(inertia_scale, n, ids, xp)[..., None])


def scaled_friction(table: fr.FrictionParams, scale) -> fr.FrictionParams:
    """Table 2 friction with every torque (tau_brk, tau_C, k_v) times ``scale``; the breakaway speed kept."""
    return fr.FrictionParams(table.tau_brk * scale, table.w_brk, table.tau_c * scale, table.k_v * scale)


def perturb(model: mjx.Model, plant: PlantParams) -> mjx.Model:
    """``model`` with the plant's mass properties (traced, no recompilation per scenario)."""
    return model.replace(body_mass=plant.body_mass, body_ipos=plant.body_ipos, body_inertia=plant.body_inertia)


def perturb_mujoco(model: mujoco.MjModel, plant: PlantParams) -> mujoco.MjModel:
    """A copy of a C ``MjModel`` with the plant's mass properties."""
    out = copy.deepcopy(model)
    out.body_mass[:] = np.asarray(plant.body_mass, np.float64)
    out.body_ipos[:] = np.asarray(plant.body_ipos, np.float64)
    out.body_inertia[:] = np.asarray(plant.body_inertia, np.float64)
    return out
