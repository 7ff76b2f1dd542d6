"""Gradients through the MJX rollout: finite at stick (split friction) and equal to finite differences."""

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import controller, plants, robot, rollout, scenarios
from asmc_jax.trajectory import TrajectoryConfig


def _loss_fn(mj_model, sim, scenario):
    model = rollout.put_configured(mj_model, sim)
    ref = rollout.make_reference(TrajectoryConfig(), sim, jnp.float64)
    carry0 = rollout.init_carry(model, jnp.float64)
    plant = jax.tree_util.tree_map(jnp.asarray, plants.plant_params(mj_model, scenario, np.float64))
    nominal = robot.NOMINAL.astype(jnp.float64)

    def loss(b):
        g = controller.Gains(b=b, h=jnp.full(3, 0.1), psi=jnp.full(3, 60.0), sigma=jnp.ones(3), saturation="tanh")
        carry, _ = rollout.rollout(rollout.Params(model, plant, g, nominal), sim, carry0, ref, remat=True)
        return carry.acc.ise_p * 1e6  # mm^2 s

    return loss


def test_gradient_matches_central_differences_through_stiff_friction(mj_model):
    """Case 3 (friction on, lambda = 0.5) from rest: the joints stick, the stiffest regime of the plant."""
    sim = rollout.SimConfig(horizon=0.06)
    with jax.enable_x64(True):
        loss = _loss_fn(mj_model, sim, scenarios.paper_cases()[2])
        b = jnp.array([15.0, 15.0, 15.0])
        vg = jax.jit(jax.value_and_grad(loss))  # one compilation serves the gradient and the differences
        f = lambda x: vg(x)[0]
        grad = np.asarray(vg(b)[1])
        assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
        for j in range(3):
            h = 1e-4 * float(b[j])
            e = jnp.zeros(3).at[j].set(h)
            fd = (float(f(b + e)) - float(f(b - e))) / (2 * h)
            assert abs(grad[j] - fd) <= 1e-3 * np.abs(grad).max(), (j, grad[j], fd)
