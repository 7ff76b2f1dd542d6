"""Torque demand of a scenario before any controller runs: can the faulty drives follow the path at all?

For a scenario, the torque the actuators must deliver to follow the desired trajectory exactly is the TRUE
perturbed plant's inverse dynamics along the reference table (``control.trajectory.reference_table``):

  tau_needed(t) = mj_inverse(perturbed model; q_d, qdot_d, qddot_d)(t) + tau_f(qdot_d(t))   (N m)

(C MuJoCo's ``qfrc_inverse`` on the model of ``plants.perturb_mujoco``, plus the scenario's friction at
the desired speed, ``physics.friction_forces``). The degraded servos deliver lambda_i(t) of what they are
asked (lambda_i after the fault time, 1 before) and the command is limited to tau_limit,i, so

  demand_ratio      = max over t >= settle_time (1 s) and joints i of |tau_needed,i(t)| / (lambda_i(t) tau_limit,i)
  demand_ratio_full = the same max over the whole run
  feasible          = demand_ratio <= 1

The window is that of ``ep_max_after_1s`` and of the flag ``lost``, the window where tracking is judged.
The whole run's maximum sits at t = 0 for most plants: the path leaves O at full extension, where
qddot_d ~ t^-0.5 (``control.trajectory``: the singular start), so over the first few milliseconds the
reference asks for more torque than any finite drive gives (case 3 of the paper: 1.18 at t = 0, 0.13 from
2 ms on, against the realistic limit); it is reported as ``demand_ratio_full`` and does not decide
``feasible``. A ratio above 1 means no controller can track the path through that interface: the loss of tracking is
the plant's, not the gains'. tau_limit is the scenario's interface torque limit
(``interface.REALISTIC_TORQUE_LIMIT`` in the realistic profile). Ideal plants, and profiles whose limit is
switched off, have no limit; they are measured against the realistic profile's limit, the drives the
gains would meet in a real cell (so an ideal sweep still says which plants real drives could not follow).

Vectorised over time and scenarios. Rigid-body inverse dynamics is linear in each body's inertial
parameters (m, m c, I about the body origin); a scenario scales body b's mass by s_m, its centre of mass by
s_c and its principal inertia by s_I (``plants.plant_batch``), so

  tau(t) = tau_0(t) + sum_b [(s_m - 1) A_b(t) + (s_m s_c - 1) B_b(t) + (s_I - 1) C_b(t) + (s_m s_c^2 - 1) D_b(t)]

with tau_0 the unperturbed model's inverse dynamics and A..D from four perturbed models per body (13 passes
of mj_inverse over the time grid in all, once per model and grid: ``InverseBasis``); each scenario then
costs a small matrix product. Friction scales linearly with ``friction_scale`` too (Table 2's torques and
viscous coefficient are scaled, the Stribeck speed is not). Both are tested against mj_inverse on
``perturb_mujoco``'s model sample by sample.
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax.control.trajectory import TrajectoryConfig, reference_table
from asmc_jax.model import friction as fr
from asmc_jax.model.robot import body_ids
from asmc_jax.scenario import interface as itf
from asmc_jax.scenario import scenarios as scn
from asmc_jax.sim import physics

#: Scale settings (s_m, s_c, s_I) of one body whose responses, minus tau_0, give A..D (``_PHI``: the
#: parameter vector (s_m, s_m s_c, s_I, s_m s_c^2) of each, an invertible system).
_SETTINGS = ((2.0, 1.0, 1.0), (1.0, 2.0, 1.0), (1.0, 3.0, 1.0), (1.0, 1.0, 2.0))


def _phi(sm, sc, si, xp=np):
    return xp.stack([sm, sm * sc, si, sm * sc**2], axis=-1)


def coefficients(mass_scale, com_scale, inertia_scale, xp=np):
    """(batch, nbody * 4) the scale parameters of ``InverseBasis.basis``, minus 1, of scenarios with these
    (batch, nbody) scales (``xp``: numpy, or jax.numpy where they are traced)."""
    coef = _phi(mass_scale, com_scale, inertia_scale, xp) - 1.0  # (batch, nbody, 4)
    return coef.reshape(coef.shape[0], -1)


def ratios(coef, scale, lam, fault, limit, basis, tau0, friction0, times, judged):
    """(demand_ratio_full, demand_ratio) of a block of scenarios (module doc), in JAX: ``coef`` (b, nbody * 4),
    ``scale`` (b,) friction scales, ``lam`` (b, 3), ``fault`` (b,) s, ``limit`` (b, 3) N m; the rest the
    ``InverseBasis`` (basis reshaped to (nbody * 4, n * 3)) and ``judged`` (n,) the samples of the window.
    Differentiable in the scenario's values (a max over time and joints)."""
    b, (n, nv) = coef.shape[0], tau0.shape
    tau = tau0 + (coef @ basis).reshape(b, n, nv) + scale[:, None, None] * friction0
    lam_t = jnp.where(times[None, :, None] >= fault[:, None, None], lam[:, None, :], 1.0)  # physics.actuator_torque
    r = jnp.max(jnp.abs(tau) / (lam_t * limit[:, None, :]), axis=2)  # (block, n)
    return jnp.max(r, axis=1), jnp.max(jnp.where(judged, r, 0.0), axis=1)


def inverse_dynamics(model: mujoco.MjModel, q, qd, qdd) -> np.ndarray:
    """qfrc_inverse of ``model`` at each row of (q, qd, qdd), (n, nv) N m (one mj_inverse per row)."""
    data = mujoco.MjData(model)
    out = np.empty((len(q), model.nv))
    for k in range(len(q)):
        data.qpos[:], data.qvel[:], data.qacc[:] = q[k], qd[k], qdd[k]
        mujoco.mj_inverse(model, data)
        out[k] = data.qfrc_inverse
    return out


@dataclasses.dataclass(frozen=True)
class InverseBasis:
    """The responses that give any scenario's inverse dynamics along one reference (see the module docstring).

    Attributes:
      times: (n,) s.
      qd_des: (n, 3) desired joint speed, rad/s.
      tau0: (n, 3) unperturbed inverse dynamics, N m.
      basis: (nbody, 4, n, 3) A_b, B_b, C_b, D_b, N m.
      friction0: (n, 3) Table 2 friction torque at qd_des (friction_scale 1), N m.
    """

    times: np.ndarray
    qd_des: np.ndarray
    tau0: np.ndarray
    basis: np.ndarray
    friction0: np.ndarray

    @classmethod
    def build(cls, mj_model: mujoco.MjModel, times, traj: TrajectoryConfig | None = None) -> "InverseBasis":
        times = np.asarray(times, np.float64)
        table = reference_table(traj or TrajectoryConfig(), times)
        q, qd, qdd = table["q_des"], table["qd_des"], table["qdd_des"]
        tau0 = inverse_dynamics(mj_model, q, qd, qdd)
        ids = body_ids(mj_model)
        basis = np.empty((len(ids), 4, len(times), mj_model.nv))
        inv = np.linalg.inv(_phi(*np.array(_SETTINGS).T) - 1.0)  # rows: settings, cols: parameters
        for j, b in enumerate(ids):
            responses = []
            for sm, sc, si in _SETTINGS:
                m = copy.deepcopy(mj_model)
                m.body_mass[b] *= sm
                m.body_ipos[b] *= sc
                m.body_inertia[b] *= si
                responses.append(inverse_dynamics(m, q, qd, qdd) - tau0)
            basis[j] = np.einsum("ps,snj->pnj", inv, np.stack(responses))
        friction0 = -physics.friction_forces(fr.TABLE2, qd, "explicit", xp=np)[0]
        return cls(times=times, qd_des=qd, tau0=tau0, basis=basis, friction0=friction0)

    def needed_torque(self, scenarios) -> np.ndarray:
        """tau_needed of each scenario, (batch, n, 3) N m: inverse dynamics plus friction at qd_des."""
        cols = scn.columns(scenarios)
        coef = _coefficients(cols)
        n = self.tau0.shape[0]
        mixed = (coef @ self.basis.reshape(-1, n * 3)).reshape(-1, n, 3)
        return self.tau0 + mixed + cols["friction_scale"][:, None, None] * self.friction0


def _coefficients(cols) -> np.ndarray:
    """(batch, nbody * 4) the scale parameters of ``InverseBasis.basis``, minus 1, of each scenario."""
    return coefficients(cols["mass_scale"], cols["com_scale"], cols["inertia_scale"])


def torque_limits(scenarios) -> np.ndarray:
    """(batch, 3) the limit each scenario's demand is measured against, N m: its interface's torque limit,
    or ``interface.REALISTIC_TORQUE_LIMIT`` where it has none (ideal plants)."""
    one = lambda v: itf.REALISTIC_TORQUE_LIMIT if v["torque_limit"] is None else v["torque_limit"]
    limits = np.asarray([one(v) for v in scn.interface_rows(scenarios)], np.float64).reshape(-1, 3)
    return np.broadcast_to(limits, (len(scenarios), 3)).copy()  # a batch's one shared row, broadcast


@functools.cache
def _ratios_program():
    """The demand ratios of a block of scenarios, one compiled program (float64; XLA fuses the basis product
    with the max over time, so a block costs one pass over its (block, n, 3) torques, on the default device)."""
    return jax.jit(ratios)


def demand(mj_model: mujoco.MjModel, scenarios, sim, traj: TrajectoryConfig | None = None,
           basis: InverseBasis | None = None, block: int = 512) -> dict:
    """{"demand_ratio": (batch,), "demand_ratio_full": (batch,), "feasible": (batch,) bool} of the scenarios
    (a ``ScenarioBatch`` or a list) on ``sim``'s time grid (``sim.settle_time``: the window's start).

    ``basis``: a prebuilt ``InverseBasis`` for ``mj_model`` and that grid (built here when None; build it
    once and pass it when calling per chunk). Scenarios are processed in blocks of ``block`` (padded to one
    shape: one compilation) to bound memory, in float64 whatever the sweep's precision.
    """
    if basis is None:
        basis = InverseBasis.build(mj_model, sim.times(), traj)
    cols = scn.columns(scenarios)
    count = len(cols["lam"])
    per = {"coef": _coefficients(cols), "scale": cols["friction_scale"], "lam": cols["lam"],
           "fault": cols["fault_time"], "limit": torque_limits(scenarios)}
    n = basis.tau0.shape[0]
    size = min(block, 1 << max(0, count - 1).bit_length())  # small batches: the next power of two
    judged = basis.times >= sim.settle_time - 1e-9
    ratios, full = np.empty(count), np.empty(count)
    with jax.enable_x64(True):
        shared = (basis.basis.reshape(-1, n * 3), basis.tau0, basis.friction0, basis.times, judged)
        program = _ratios_program()
        for start in range(0, count, size):
            stop = min(count, start + size)
            part = {k: np.concatenate([v[start:stop], np.repeat(v[stop - 1:stop], size - (stop - start), 0)])
                    for k, v in per.items()}  # the last block padded with its last scenario
            f, r = program(part["coef"], part["scale"], part["lam"], part["fault"], part["limit"], *shared)
            full[start:stop], ratios[start:stop] = np.asarray(f)[:stop - start], np.asarray(r)[:stop - start]
    return {"demand_ratio": ratios, "demand_ratio_full": full, "feasible": ratios <= 1.0}
