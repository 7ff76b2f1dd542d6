"""ASMC (eqs. 9, 11, 13) against the paper's closed-loop identity (eq. 12) and its adaptation law."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.control import controller as ct
from asmc_jax.errors import InputError
from asmc_jax.model import dynamics, robot


def _random_case(rng):
    q, qd = rng.uniform(-2, 2, 3), rng.normal(size=3)
    ref = ct.Reference(q=jnp.asarray(q + rng.normal(scale=0.01, size=3)), qd=jnp.asarray(qd + rng.normal(scale=0.05, size=3)),
                       qdd=jnp.asarray(rng.normal(size=3)))
    return jnp.asarray(q), jnp.asarray(qd), ref


@pytest.mark.parametrize("saturation", ["sat", "tanh"])
def test_sliding_dynamics_on_exact_plant(saturation):
    """With the plant equal to the nominal model and lambda = 1, sdot = -(Z_hat + Sigma) sat(s / h) (eq. 12, w = 0)."""
    rng = np.random.default_rng(0)
    gains = ct.make_gains([15, 10, 20], [0.1, 0.05, 0.2], 60, [1, 2, 0.5], saturation)
    nominal = robot.NOMINAL
    with jax.enable_x64(True):
        for _ in range(10):
            q, qd, ref = _random_case(rng)
            state = ct.ControllerState(z_hat=jnp.asarray(rng.uniform(0, 3, 3)))
            tau, _ = ct.asmc_step(gains, nominal, state, q, qd, ref, 1e-3)
            # Plant: M qdd + C qd + G = tau (independent solve of the nominal dynamics).
            qdd = np.linalg.solve(np.asarray(dynamics.mass_matrix(nominal, q)),
                                  np.asarray(tau - dynamics.bias_forces(nominal, q, qd)))
            s, edot = ct.sliding_variable(gains, q, qd, ref)
            sdot = gains.b * edot + ref.qdd - qdd
            switch = np.clip(np.asarray(s) / gains.h, -1, 1) if saturation == "sat" else np.tanh(np.asarray(s) / gains.h)
            np.testing.assert_allclose(sdot, -(np.asarray(state.z_hat) + gains.sigma) * switch, rtol=1e-9, atol=1e-9)


def test_adaptation_law():
    gains = ct.paper_gains()
    with jax.enable_x64(True):
        q = jnp.zeros(3)
        ref = ct.Reference(q=jnp.array([0.001, -0.02, 0.0]), qd=jnp.zeros(3), qdd=jnp.zeros(3))
        state = ct.ControllerState(z_hat=jnp.array([0.5, 0.5, 0.5]))
        _, nxt = ct.asmc_step(gains, robot.NOMINAL, state, q, jnp.zeros(3), ref, 1e-3)
        s = 15 * np.array([0.001, -0.02, 0.0])
        expected = 0.5 + 1e-3 * 60 * s * np.clip(s / 0.1, -1, 1)  # psi s sat(s/h) = psi |s| outside the layer
        np.testing.assert_allclose(np.asarray(nxt.z_hat), expected, rtol=1e-12)
        assert np.all(np.asarray(nxt.z_hat) >= 0.5)


def test_paper_gains_and_json_round_trip(tmp_path):
    g = ct.paper_gains()
    assert g.to_json() == {"controller": "asmc", "b": [15.0] * 3, "h": [0.1] * 3, "psi": [60.0] * 3, "sigma": [1.0] * 3, "saturation": "sat"}
    path = tmp_path / "g.json"
    path.write_text(json.dumps(dict(g.to_json(), saturation="tanh")))
    back = ct.load_gains(path)
    assert back.saturation == "tanh" and back.to_json()["h"] == [0.1] * 3
    assert ct.load_gains("paper").to_json() == g.to_json()


@pytest.mark.parametrize("obj,match", [
    ({"b": [15, 15, -1], "h": [0.1] * 3, "psi": [60] * 3, "sigma": [1] * 3}, r"b: every entry must be finite and > 0"),
    ({"b": [15] * 3, "h": [0.0] * 3, "psi": [60] * 3, "sigma": [1] * 3}, r"\.h: every entry"),
    ({"b": [15] * 3, "h": [0.1] * 3, "psi": [60] * 3, "sigma": [1, 1]}, r"sigma: must be a list of 3 numbers"),
    ({"b": [15] * 3, "h": [0.1] * 3, "psi": [60] * 3}, r"missing field\(s\) \['sigma'\]"),
    ({"b": [15] * 3, "h": [0.1] * 3, "psi": [60] * 3, "sigma": [1] * 3, "saturation": "sign"}, r"saturation: must be one of"),
    ({"b": [15] * 3, "h": [0.1] * 3, "psi": [60] * 3, "sigma": [1] * 3, "gamma": 1}, r"unknown field\(s\) \['gamma'\]"),
])
def test_bad_gains_name_the_field(tmp_path, obj, match):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(InputError, match=match):
        ct.load_gains(path)


def test_gains_are_a_pytree_with_static_saturation():
    g = ct.paper_gains("tanh")
    leaves, treedef = jax.tree_util.tree_flatten(g)
    assert len(leaves) == 4
    assert jax.tree_util.tree_unflatten(treedef, leaves).saturation == "tanh"


def test_baseline_controllers_and_gains_files(tmp_path):
    """SMC: the ASMC law with z_hat frozen at 0; CTC: M (qdd_d + Kd edot + Kp e) + C qdot + G; gains files
    name their controller, and a mismatch with the asked-for controller is an error naming the field."""
    import jax

    from asmc_jax.errors import InputError
    from asmc_jax.model import dynamics

    with jax.enable_x64(True):
        nominal = robot.NOMINAL.astype(jnp.float64)
        q, qd = jnp.array([0.3, -0.5, 0.2]), jnp.array([0.1, 0.4, -0.2])
        ref = ct.Reference(q=jnp.array([0.31, -0.45, 0.1]), qd=jnp.array([0.0, 0.5, -0.1]), qdd=jnp.array([1.0, -2.0, 0.5]))
        smc = ct.default_gains("smc")
        tau, nxt = ct.step(smc, nominal, ct.init_state(jnp.float64), q, qd, ref, 1e-3)
        assert np.all(np.asarray(nxt.z_hat) == 0)
        s = smc.b * (ref.q - q) + (ref.qd - qd)
        acc = smc.b * (ref.qd - qd) + ref.qdd + smc.sigma * np.clip(s / smc.h, -1, 1)
        expected = dynamics.mass_matrix(nominal, q) @ acc + dynamics.bias_forces(nominal, q, qd)
        np.testing.assert_allclose(tau, expected, rtol=1e-12)
        ctc = ct.default_gains("ctc")
        np.testing.assert_array_equal(ctc.kp, 225.0)
        np.testing.assert_array_equal(ctc.kd, 30.0)
        tau, _ = ct.step(ctc, nominal, ct.init_state(jnp.float64), q, qd, ref, 1e-3)
        acc = ref.qdd + 30.0 * (ref.qd - qd) + 225.0 * (ref.q - q)
        np.testing.assert_allclose(tau, dynamics.mass_matrix(nominal, q) @ acc + dynamics.bias_forces(nominal, q, qd),
                                   rtol=1e-12)
    for g in (ct.default_gains("smc"), ct.default_gains("ctc"), ct.paper_gains()):
        path = tmp_path / f"{g.controller}.json"
        path.write_text(json.dumps(g.to_json()))
        back = ct.load_gains(path, controller=g.controller)
        assert back.controller == g.controller and back.to_json() == g.to_json()
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"b": [15] * 3, "h": [0.1] * 3, "psi": [60] * 3, "sigma": [1] * 3}))
    assert ct.load_gains(old).controller == "asmc"
    with pytest.raises(InputError, match="field 'controller' is 'asmc'"):
        ct.load_gains(old, controller="ctc")
    with pytest.raises(InputError, match="controller: must be one of"):
        ct.load_gains("paper", controller="pid")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"controller": "ctc", "kp": [1, 1, 1], "kd": [1, -1, 1]}))
    with pytest.raises(InputError, match="kd: every entry must be finite and > 0"):
        ct.load_gains(bad)
