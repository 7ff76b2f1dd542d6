"""Nominal analytic dynamics of the Serpent 1, the controller's model (paper eqs. 6-8 and 25).

All functions are pure JAX and take a ``RobotParams`` pytree, so the same code runs in float32 (GPU
default) or float64 (tests, under ``jax.enable_x64``). No friction and no fault enter here: the
controller does not know them.

Kinematics: joint i turns about the vertical axis; link i's body frame is rotated by q1 + ... + qi about z
and its origin is joint i. The end-effector point of eq. (25) is the origin of DH frame 2 (joint 3's axis).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asmc_jax.model.robot import RobotParams


def _rot_z(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    z, o = jnp.zeros_like(angle), jnp.ones_like(angle)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def joint_origins(params: RobotParams, q: jax.Array) -> jax.Array:
    """Positions of joints 1, 2, 3 and of DH frame 3 in the base frame, shape (4, 3), m."""
    phi = jnp.cumsum(q)
    steps = params.a[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi), jnp.zeros_like(phi)], axis=-1)
    return jnp.concatenate([jnp.zeros((1, 3), q.dtype), jnp.cumsum(steps, axis=0)], axis=0)


def end_effector(params: RobotParams, q: jax.Array) -> jax.Array:
    """End-effector point p of eq. (25) in the plane, (x, y), m: a1 c1 + a2 c12, a1 s1 + a2 s12."""
    return joint_origins(params, q)[2, :2]


def orientation_angle(q: jax.Array) -> jax.Array:
    """Angle of vector n (q123 = q1 + q2 + q3), rad."""
    return jnp.sum(q)


def com_positions(params: RobotParams, q: jax.Array) -> jax.Array:
    """Centres of mass of the three links in the base frame, shape (3, 3), m."""
    origins = joint_origins(params, q)[:3]
    rots = jax.vmap(_rot_z)(jnp.cumsum(q))
    return origins + jnp.einsum("ijk,ik->ij", rots, params.com)


def mass_matrix(params: RobotParams, q: jax.Array) -> jax.Array:
    """Generalized inertia matrix M(q), eq. (6), shape (3, 3), kg m^2.

    M = sum_i m_i J_Ti^T J_Ti + J_Ri^T I_i J_Ri, with J_Ti the Jacobian of link i's centre of mass and
    J_Ri its rotational Jacobian (all axes vertical, so column j of J_Ri is z for j <= i and 0 after;
    z is the same in the base and body axes).
    """
    n = q.shape[0]
    jt = jax.jacfwd(lambda qq: com_positions(params, qq))(q)  # (link, xyz, joint)
    ez = jnp.array([0.0, 0.0, 1.0], q.dtype)
    lower = (jnp.arange(n)[None, :] <= jnp.arange(n)[:, None]).astype(q.dtype)  # [link, joint]
    jr = ez[None, :, None] * lower[:, None, :]  # (link, xyz, joint)
    trans = jnp.einsum("i,iaj,iak->jk", params.mass, jt, jt)
    rot = jnp.einsum("iaj,iab,ibk->jk", jr, params.inertia, jr)
    return trans + rot


def mass_matrix_jacobian(params: RobotParams, q: jax.Array) -> jax.Array:
    """M_q = dM/dq^T = [dM/dq1, ..., dM/dqn], shape (n, n*n), as used in eq. (7)."""
    n = q.shape[0]
    dm = jax.jacfwd(lambda qq: mass_matrix(params, qq))(q)  # [i, j, k] = dM_ij / dq_k
    return jnp.transpose(dm, (0, 2, 1)).reshape(n, n * n)


def coriolis_matrix(params: RobotParams, q: jax.Array, qd: jax.Array) -> jax.Array:
    """Coriolis/centrifugal matrix C(q, qdot) of eq. (7), the skew-symmetric Kronecker form, N m s.

    C = 1/2 [M_q (1_n (x) qdot) + M_q (qdot (x) 1_n) - (M_q (1_n (x) qdot))^T], which is the
    Christoffel-symbol matrix; M_q (qdot (x) 1_n) = dM/dt, so dM/dt - 2C is skew-symmetric.
    """
    n = q.shape[0]
    mq = mass_matrix_jacobian(params, q)
    eye = jnp.eye(n, dtype=q.dtype)
    a = mq @ jnp.kron(eye, qd[:, None])
    mdot = mq @ jnp.kron(qd[:, None], eye)
    return 0.5 * (a + mdot - a.T)


def potential_energy(params: RobotParams, q: jax.Array) -> jax.Array:
    """Gravitational potential energy P(q) of the three links, J."""
    return -jnp.sum(params.mass * (com_positions(params, q) @ params.gravity))


def gravity_vector(params: RobotParams, q: jax.Array) -> jax.Array:
    """G(q) = dP/dq, eq. (8), N m. Zero for this horizontal robot (computed, not assumed)."""
    return jax.grad(lambda qq: potential_energy(params, qq))(q)


def bias_forces(params: RobotParams, q: jax.Array, qd: jax.Array) -> jax.Array:
    """C(q, qdot) qdot + G(q), N m."""
    return coriolis_matrix(params, q, qd) @ qd + gravity_vector(params, q)
