"""The plant's physics step, in both engines: the actuator's torque, the joint friction, the engine's step.

Per physics substep (every plant; with an interface profile, the torque commanded is the delayed, limited
and lagged command of ``asmc_jax.scenario.interface``):
  tau_a = Lambda(t) tau                         (eq. 2; Lambda = I before ``fault_time``)
  ctrl  = tau_a, the engine's step, and -tau_f(qdot), the Table 2 friction as a generalized force,
  integrated as below.

Friction integration. The Coulomb term tau_C tanh(w / w_Coul) has a slope of up to tau_C / w_Coul
= 29 N m s/rad (w_Coul = 0.001 rad/s): stiff against the small inertia of joint 3; max eig(M^-1 D) is
about 1e4 /s, so friction applied explicitly is linearly unstable above a 0.2 ms step. Modes:
``split`` (default): the engine's step of the rigid body without friction, then a linearly implicit
Euler step of the friction alone, (M + dt D) dv = -dt tau_f(v) with D = max(d tau_f / dw, 0), M at the
new configuration (``friction_velocity_step``); stable at any step and first order in it.
``explicit``: -tau_f(w) as an applied force held over the step. ``implicit``: D goes into the model's
``dof_damping`` and D w is added back to the applied force, so the net force is still -tau_f(w) but
MuJoCo's Euler (or implicitfast) integrator treats its linear part implicitly.

The engine's model for a run: ``configure`` (timestep, integrator, unused constraint stages off) and, for
MJX, ``put_model``. The plant's own mass properties come from ``asmc_jax.scenario.plants``.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax.model import friction as fr
from asmc_jax.model.robot import quiet_import

with quiet_import():
    from mujoco import mjx


FRICTION_MODES = ("split", "explicit", "implicit")


def configure(model: mujoco.MjModel, timestep: float, integrator: str) -> mujoco.MjModel:
    """A copy of ``model`` with the physics timestep (s) and integrator set, and the constraint stages of
    features it does not have disabled (``unused_constraints``)."""
    out = copy.deepcopy(model)
    out.opt.timestep = timestep
    out.opt.integrator = INTEGRATORS[integrator]
    out.opt.disableflags |= unused_constraints(out)
    return out


_D = mujoco.mjtDisableBit


def unused_constraints(model: mujoco.MjModel) -> int:
    """Disable bits of the constraint features ``model`` has none of, for both engines: contacts (no geom
    that can collide, no explicit pair), equality constraints, joint and tendon limits, dry friction
    (frictionloss), and the whole constraint stage where all of these are absent. The Serpent 1 MJCF has
    none: its geoms are display only and its friction is applied in code. Nothing it computes changes;
    MuJoCo then skips building constraint rows and the solver."""
    flags = 0
    if model.npair == 0 and not np.any((model.geom_contype != 0) | (model.geom_conaffinity != 0)):
        flags |= _D.mjDSBL_CONTACT
    if model.neq == 0:
        flags |= _D.mjDSBL_EQUALITY
    if not np.any(model.jnt_limited) and not np.any(model.tendon_limited):
        flags |= _D.mjDSBL_LIMIT
    if not np.any(model.dof_frictionloss > 0) and not np.any(model.tendon_frictionloss > 0):
        flags |= _D.mjDSBL_FRICTIONLOSS
    family = _D.mjDSBL_CONTACT | _D.mjDSBL_EQUALITY | _D.mjDSBL_LIMIT | _D.mjDSBL_FRICTIONLOSS
    if (flags | model.opt.disableflags) & family == family:
        flags |= _D.mjDSBL_CONSTRAINT
    return int(flags)


#: Passive-force and Euler-damping stages, disabled in MJX where the model has no springs and no damping
#: (``unused_passive``) and enabled again by the ``implicit`` friction, which puts its slope in dof_damping.
PASSIVE_FLAGS = int(_D.mjDSBL_SPRING | _D.mjDSBL_DAMPER | _D.mjDSBL_EULERDAMP)


def unused_passive(model: mujoco.MjModel) -> int:
    """``PASSIVE_FLAGS`` where ``model`` has no joint or tendon stiffness, no damping and no gravity
    compensation, else 0. MJX computes the passive forces and (Euler) refactors M + dt diag(damping)
    every step even when they are zero; C MuJoCo already skips zero damping, so this is for MJX only."""
    used = (np.any(model.jnt_stiffness != 0) or np.any(model.dof_damping != 0) or np.any(model.tendon_stiffness != 0)
            or np.any(model.tendon_damping != 0) or np.any(model.body_gravcomp != 0))
    return 0 if used else PASSIVE_FLAGS


INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
}


def put_model(model: mujoco.MjModel) -> mjx.Model:
    """The MJX (JAX implementation) version of a configured ``MjModel``, without the passive-force stages
    where the model has no passive forces (``unused_passive``), and with a sparse mass matrix unless the
    model asks for a dense one (``<option jacobian="dense"/>``).

    Sparse: MJX factorises M by its own L^T D L over the kinematic tree, as C MuJoCo always does, in
    elementwise operations. Dense (MJX's default below 60 dofs) calls a batched Cholesky and two triangular
    solves per evaluation (8 and 16 per control step under RK4), library kernels: on the CPU jaxlib's
    batched LAPACK splits a large batch over the thread pool its caller occupies and hangs (chunks of
    25,000 did); on a GPU each is a kernel of its own between the fused ones. With no constraints, the
    option changes nothing else in either engine."""
    model = copy.deepcopy(model)
    model.opt.disableflags |= unused_passive(model)
    if model.opt.jacobian == mujoco.mjtJacobian.mjJAC_AUTO:
        model.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
    with quiet_import():
        return mjx.put_model(model, impl="jax")


def actuator_torque(lam, fault_time, tau_c, t, xp=jnp):
    """tau_a = Lambda(t) tau_c of eq. (2), N m; Lambda = diag(lam) from ``fault_time`` (s) on, I before."""
    lam_t = xp.where(xp.expand_dims(t >= fault_time, -1), lam, xp.ones_like(lam))  # fault_time (...,), lam (..., 3)
    return lam_t * tau_c


def friction_forces(friction: fr.FrictionParams, qvel, mode: str, xp=jnp):
    """(applied generalized force, dof damping) realising -tau_f(qvel); see the module docstring."""
    tau_f = fr.friction_torque(friction, qvel, xp)
    if mode == "explicit":
        return -tau_f, xp.zeros_like(qvel)
    damping = xp.maximum(fr.friction_slope(friction, qvel, xp), 0.0)
    return -tau_f + damping * qvel, damping


def friction_velocity_step(mass_matrix, friction: fr.FrictionParams, qvel, dt, xp=jnp):
    """Linearly implicit Euler step of the friction alone: dv with (M + dt D) dv = -dt tau_f(v), D = max(tau_f', 0).

    Stable for any dt (the tangent map is (I + dt M^-1 D)^-1, a contraction), which the stiff Coulomb term
    needs: max eig(M^-1 D) is about 1e4 /s here, so explicit friction is linearly unstable above 0.2 ms.
    ``mass_matrix`` (..., 3, 3), ``qvel`` (..., 3); returns dv (..., 3), rad/s.
    """
    tau_f = fr.friction_torque(friction, qvel, xp)
    damping = xp.maximum(fr.friction_slope(friction, qvel, xp), 0.0)
    lhs = mass_matrix + dt * damping[..., :, None] * xp.eye(3)
    return spd_solve(lhs, -dt * tau_f, xp)


def spd_solve(a, b, xp=jnp):
    """x with a x = b for symmetric positive definite ``a`` (..., n, n), ``b`` (..., n), small static n.

    Cholesky and the two substitutions written out elementwise (unrolled over n at trace time), so that the
    closed loop calls no library kernel (see ``put_model``), with the same arithmetic in both engines
    (``xp`` numpy or jax.numpy).
    """
    n = a.shape[-1]
    low = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            acc = a[..., i, j] - sum((low[i][k] * low[j][k] for k in range(j)), xp.zeros_like(a[..., i, j]))
            low[i][j] = xp.sqrt(acc) if i == j else acc / low[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[..., i] - sum((low[i][k] * y[k] for k in range(i)), xp.zeros_like(b[..., i]))) / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((low[k][i] * x[k] for k in range(i + 1, n)), xp.zeros_like(b[..., i]))) / low[i][i]
    return xp.stack(x, axis=-1)


#: MuJoCo's RK4 tableau (mj_RungeKutta) as four evaluations: each one's a_{i,i-1} (the tableau has nothing
#: else below its diagonal; the first evaluation is at the step's start), so also its time c_i = sum_j a_ij
#: (in timesteps), and its weight b_i.
RK4_A = np.array([0.0, 0.5, 0.5, 1.0])
RK4_B = np.array([1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0])


def zero_like(x):
    """Zeros of ``x``'s shape and dtype that depend on ``x`` (a select on a constant false predicate, exactly
    zero whatever ``x`` holds). A scan's carry started from a constant zero is unbatched under ``vmap``; when the
    step makes it batched, the scan's batching rule traces the step again, once more per ``vmap`` level (the
    RK4 stages' sums, the substeps' applied torque). Started from this zero, it is batched wherever ``x`` is."""
    return jnp.where(False, x, jnp.zeros_like(x))


def engine_step(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """``mjx.step``, with MuJoCo's RK4 step evaluated in a loop of four.

    ``mjx.step`` runs the first evaluation (``mjx.forward``) and then unrolls the other three, so a program
    holds four copies of the forward pass per physics step; here one copy runs four times. Compiling a
    rollout then takes about half as long. The arithmetic is MuJoCo's: the stage state x0 + a dt k_{i-1},
    the weighted sums of the stages' velocities and accelerations, then qvel = qvel0 + dt sum b_i qacc_i
    and qpos = qpos0 + dt sum b_i qvel_i (hinge and slide joints). XLA fuses the two programs differently,
    so results move by round-off: 9e-17 rad in q over 1 s of the paper's cases in float64 (their float32
    series over 0.05 s did not move), amplified where the sampled sliding mode chatters. Other integrators,
    and models with free or ball joints or activations, go to ``mjx.step``.
    """
    if (model.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4 or model.na
            or not np.all(np.isin(np.asarray(model.jnt_type), (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)))):
        return mjx.step(model, data)
    d0 = data
    # Everything in the state's dtype: no constant may promote a float32 state (a process that has traced
    # under jax.enable_x64 otherwise gets float64 stage times); in float32 or float64 alone, these are the
    # values mjx.step computes with.
    dtype = d0.qvel.dtype
    dt = jnp.asarray(model.opt.timestep, dtype)
    stages = jnp.stack([jnp.asarray(RK4_A, dtype), jnp.asarray(RK4_B, dtype)], axis=1)

    def evaluation(carry, stage):
        qvel_sum, qacc_sum, kqvel, kqacc, d = carry
        a, b = stage
        kqpos = d0.qpos + dt * (a * kqvel)
        kqvel = d0.qvel + (a * kqacc) * dt
        d = mjx.forward(model, d.replace(qpos=kqpos, qvel=kqvel, time=d0.time + a * dt))
        return (qvel_sum + b * kqvel, qacc_sum + b * d.qacc, kqvel, d.qacc, d), None

    zero = zero_like(d0.qvel)  # the first evaluation's a is 0: it starts from (qpos0, qvel0) exactly
    (qvel_sum, qacc_sum, _, _, d1), _ = jax.lax.scan(evaluation, (zero, zero, d0.qvel, zero, d0), stages)
    return d1.replace(qpos=d0.qpos + dt * qvel_sum, qvel=d0.qvel + qacc_sum * dt, time=d0.time + dt,
                      qacc_warmstart=d1.qacc)


def mjx_substep(model: mjx.Model, friction: fr.FrictionParams, data: mjx.Data, tau_a, mode: str) -> mjx.Data:
    """One MJX physics step under actuator torque ``tau_a`` (N m) and joint friction.

    ``split``: the engine's step of the rigid body (no friction), then ``friction_velocity_step`` with the
    mass matrix at the new configuration; the velocity change also moves q by dt dv (first-order splitting).
    """
    if mode == "split":
        data = engine_step(model, data.replace(ctrl=tau_a, qfrc_applied=jnp.zeros_like(data.qvel)))
        pos = mjx.crb(model, mjx.com_pos(model, mjx.kinematics(model, data)))
        dt = model.opt.timestep
        dv = friction_velocity_step(mjx.full_m(model, pos), friction, data.qvel, dt)
        return data.replace(qvel=data.qvel + dv, qpos=data.qpos + dt * dv)
    qfrc, damping = friction_forces(friction, data.qvel, mode)
    opt = model.opt
    if mode == "implicit":  # its damping needs the passive and Euler-damping stages (put_model's flags off)
        opt = opt.replace(disableflags=type(opt.disableflags)(int(opt.disableflags) & ~PASSIVE_FLAGS))
    model = model.replace(dof_damping=damping, opt=opt)
    data = data.replace(ctrl=tau_a, qfrc_applied=qfrc)
    return engine_step(model, data)


def mujoco_split_step(models, datas, friction: fr.FrictionParams, active) -> None:
    """The C MuJoCo counterpart of one ``split`` physics step for a batch, in place.

    ``mj_step`` of each active scenario's rigid body, its mass matrix at the new configuration, then one
    batched ``friction_velocity_step`` (``friction`` holds (batch, 3) arrays).
    """
    idx = np.flatnonzero(active)
    mass = np.zeros((len(idx), 3, 3))
    for row, i in enumerate(idx):
        m, d = models[i], datas[i]
        mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_crb(m, d)
        mujoco.mj_fullM(m, d, mass[row])
    qvel = np.stack([datas[i].qvel for i in idx])
    rows = jax.tree_util.tree_map(lambda x: x[idx], friction)
    dt = models[idx[0]].opt.timestep if len(idx) else 0.0
    dv = friction_velocity_step(mass, rows, qvel, dt, xp=np)
    for row, i in enumerate(idx):
        datas[i].qvel[:] += dv[row]
        datas[i].qpos[:] += dt * dv[row]
