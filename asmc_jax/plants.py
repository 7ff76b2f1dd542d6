"""Plants: the Serpent 1 MJCF with a scenario's perturbation, fault and friction applied.

Host side, before tracing: ``plant_params`` turns a ``Scenario`` into the arrays that vary across a
batch (``PlantParams``: body masses, centres of mass, inertias, fault, friction). Nothing else of the
MuJoCo model is batched. ``perturb`` writes those arrays into an ``mjx.Model`` with ``.replace`` (traced,
so one compiled rollout serves every scenario); ``perturb_mujoco`` writes them into a C ``MjModel``.

One physics substep (every plant):
  tau_a = Lambda(t) tau_c                       (eq. 2; Lambda = I before ``fault_time``)
  qfrc  = -tau_f(qdot)                          (Table 2 friction as a generalized force)
  ctrl  = tau_a, then the engine's step.

Friction integration. The Coulomb term tau_C tanh(w / w_Coul) has a slope of up to tau_C / w_Coul
= 29 N m s/rad (w_Coul = 0.001 rad/s): stiff against the small inertia of joint 3. With
``friction="implicit"`` (default) the slope D = max(d tau_f / dw, 0) at the current velocity is put in
the model's ``dof_damping`` and D w is added back to the applied force, so the net force is still
exactly -tau_f(w) but MuJoCo's Euler integrator treats its linear part implicitly (linearly implicit
Euler). ``friction="explicit"`` applies -tau_f(w) as it is. ``asmc convergence`` measures both.
"""

from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax import friction as fr
from asmc_jax.robot import body_ids, quiet_import
from asmc_jax.scenarios import Scenario

with quiet_import():
    from mujoco import mjx

FRICTION_MODES = ("implicit", "explicit")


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
    """

    body_mass: jax.Array
    body_ipos: jax.Array
    body_inertia: jax.Array
    lam: jax.Array
    fault_time: jax.Array
    friction: fr.FrictionParams


def plant_params(model: mujoco.MjModel, scenario: Scenario, dtype=np.float32) -> PlantParams:
    """The scenario's plant arrays for ``model`` (NumPy, host side)."""
    ids = body_ids(model)
    mass = np.array(model.body_mass, np.float64)
    ipos = np.array(model.body_ipos, np.float64)
    inertia = np.array(model.body_inertia, np.float64)
    mass[ids] *= np.asarray(scenario.mass_scale)
    ipos[ids] *= np.asarray(scenario.com_scale)[:, None]
    inertia[ids] *= np.asarray(scenario.inertia_scale)[:, None]
    friction = fr.TABLE2.scaled(scenario.friction_scale)
    cast = lambda x: np.asarray(x, dtype)
    return PlantParams(
        body_mass=cast(mass), body_ipos=cast(ipos), body_inertia=cast(inertia),
        lam=cast(scenario.lam), fault_time=cast(scenario.fault_time),
        friction=jax.tree_util.tree_map(cast, friction),
    )


def stack(plants: list[PlantParams]) -> PlantParams:
    """Stack plants along a new leading batch axis."""
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *plants)


def configure(model: mujoco.MjModel, timestep: float, integrator: str) -> mujoco.MjModel:
    """A copy of ``model`` with the physics timestep (s) and integrator set."""
    out = copy.deepcopy(model)
    out.opt.timestep = timestep
    out.opt.integrator = INTEGRATORS[integrator]
    return out


INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
}


def put_model(model: mujoco.MjModel) -> mjx.Model:
    """The MJX (JAX implementation) version of a configured ``MjModel``."""
    with quiet_import():
        return mjx.put_model(model, impl="jax")


def perturb(model: mjx.Model, plant: PlantParams) -> mjx.Model:
    """``model`` with the plant's mass properties (traced, no recompilation per scenario)."""
    return model.replace(body_mass=plant.body_mass, body_ipos=plant.body_ipos, body_inertia=plant.body_inertia)


def actuator_torque(lam, fault_time, tau_c, t):
    """tau_a = Lambda(t) tau_c of eq. (2), N m; Lambda = diag(lam) from ``fault_time`` (s) on, I before."""
    lam_t = jnp.where(t >= fault_time, lam, jnp.ones_like(lam))
    return lam_t * tau_c


def friction_forces(friction: fr.FrictionParams, qvel, mode: str, xp=jnp):
    """(applied generalized force, dof damping) realising -tau_f(qvel); see the module docstring."""
    tau_f = fr.friction_torque(friction, qvel, xp)
    if mode == "explicit":
        return -tau_f, xp.zeros_like(qvel)
    damping = xp.maximum(fr.friction_slope(friction, qvel, xp), 0.0)
    return -tau_f + damping * qvel, damping


def mjx_substep(model: mjx.Model, friction: fr.FrictionParams, data: mjx.Data, tau_a, mode: str) -> mjx.Data:
    """One MJX physics step under actuator torque ``tau_a`` (N m) and joint friction."""
    qfrc, damping = friction_forces(friction, data.qvel, mode)
    model = model.replace(dof_damping=damping)
    data = data.replace(ctrl=tau_a, qfrc_applied=qfrc)
    return mjx.step(model, data)


def perturb_mujoco(model: mujoco.MjModel, plant: PlantParams) -> mujoco.MjModel:
    """A copy of a C ``MjModel`` with the plant's mass properties."""
    out = copy.deepcopy(model)
    out.body_mass[:] = np.asarray(plant.body_mass, np.float64)
    out.body_ipos[:] = np.asarray(plant.body_ipos, np.float64)
    out.body_inertia[:] = np.asarray(plant.body_inertia, np.float64)
    return out
