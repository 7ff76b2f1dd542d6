"""ASMC (eqs. 9, 11, 13) against the paper's closed-loop identity (eq. 12) and its adaptation law."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.control import controller as ct
from asmc_jax.control import gains as gm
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
    gains = gm.make_gains([15, 10, 20], [0.1, 0.05, 0.2], 60, [1, 2, 0.5], saturation)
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
    gains = gm.paper_gains()
    with jax.enable_x64(True):
        q = jnp.zeros(3)
        ref = ct.Reference(q=jnp.array([0.001, -0.02, 0.0]), qd=jnp.zeros(3), qdd=jnp.zeros(3))
        state = ct.ControllerState(z_hat=jnp.array([0.5, 0.5, 0.5]))
        _, nxt = ct.asmc_step(gains, robot.NOMINAL, state, q, jnp.zeros(3), ref, 1e-3)
        s = 15 * np.array([0.001, -0.02, 0.0])
        expected = 0.5 + 1e-3 * 60 * s * np.clip(s / 0.1, -1, 1)  # psi s sat(s/h) = psi |s| outside the layer
        np.testing.assert_allclose(np.asarray(nxt.z_hat), expected, rtol=1e-12)
        assert np.all(np.asarray(nxt.z_hat) >= 0.5)


def test_baseline_controllers():
    """SMC: the ASMC law with z_hat frozen at 0; CTC: M (qdd_d + Kd edot + Kp e) + C qdot + G (their gains
    files: tests/test_gains.py)."""
    with jax.enable_x64(True):
        nominal = robot.NOMINAL.astype(jnp.float64)
        q, qd = jnp.array([0.3, -0.5, 0.2]), jnp.array([0.1, 0.4, -0.2])
        ref = ct.Reference(q=jnp.array([0.31, -0.45, 0.1]), qd=jnp.array([0.0, 0.5, -0.1]), qdd=jnp.array([1.0, -2.0, 0.5]))
        smc = gm.default_gains("smc")
        tau, nxt = ct.step(smc, nominal, ct.init_state(jnp.float64), q, qd, ref, 1e-3)
        assert np.all(np.asarray(nxt.z_hat) == 0)
        s = smc.b * (ref.q - q) + (ref.qd - qd)
        acc = smc.b * (ref.qd - qd) + ref.qdd + smc.sigma * np.clip(s / smc.h, -1, 1)
        expected = dynamics.mass_matrix(nominal, q) @ acc + dynamics.bias_forces(nominal, q, qd)
        np.testing.assert_allclose(tau, expected, rtol=1e-12)
        ctc = gm.default_gains("ctc")
        np.testing.assert_array_equal(ctc.kp, 225.0)
        np.testing.assert_array_equal(ctc.kd, 30.0)
        tau, _ = ct.step(ctc, nominal, ct.init_state(jnp.float64), q, qd, ref, 1e-3)
        acc = ref.qdd + 30.0 * (ref.qd - qd) + 225.0 * (ref.q - q)
        np.testing.assert_allclose(tau, dynamics.mass_matrix(nominal, q) @ acc + dynamics.bias_forces(nominal, q, qd),
                                   rtol=1e-12)


# ---- bounded ASMC ("basmc") -------------------------------------------------------------------------

def _fixed_input():
    nominal = robot.NOMINAL.astype(jnp.float64)
    q, qd = jnp.array([0.3, -0.5, 0.2]), jnp.array([0.1, 0.4, -0.2])
    ref = ct.Reference(q=jnp.array([0.31, -0.45, 0.1]), qd=jnp.array([0.0, 0.5, -0.1]), qdd=jnp.array([1.0, -2.0, 0.5]))
    return nominal, q, qd, ref, ct.ControllerState(z_hat=jnp.array([0.5, 2.0, 7.0]))


@pytest.mark.parametrize("saturation", ["sat", "tanh"])
def test_asmc_step_is_eqs_11_and_13(saturation):
    """The paper's law: exactly the same jnp operations written out by hand (both eager, one process), and
    an independent NumPy float64 evaluation to a few ulps (NumPy and XLA may sum the 3x3 product in another
    order, so bits may differ there without any change to the law)."""
    with jax.enable_x64(True):
        nominal, q, qd, ref, st = _fixed_input()
        g = gm.paper_gains(saturation)
        tau, nxt = ct.step(g, nominal, st, q, qd, ref, 1e-3)
        sat = gm.SATURATIONS[saturation]
        s = g.b * (ref.q - q) + (ref.qd - qd)
        sw = sat(s / g.h)
        m, bias = dynamics.mass_matrix(nominal, q), dynamics.bias_forces(nominal, q, qd)
        tau_hand = m @ (g.b * (ref.qd - qd) + ref.qdd + (st.z_hat + g.sigma) * sw) + bias
        np.testing.assert_array_equal(tau, tau_hand)
        np.testing.assert_array_equal(nxt.z_hat, st.z_hat + 1e-3 * g.psi * s * sw)
        s_np = 15.0 * (np.asarray(ref.q) - np.asarray(q)) + (np.asarray(ref.qd) - np.asarray(qd))
        sw_np = np.clip(s_np / 0.1, -1, 1) if saturation == "sat" else np.tanh(s_np / 0.1)
        acc = 15.0 * (np.asarray(ref.qd) - np.asarray(qd)) + np.asarray(ref.qdd) + (np.asarray(st.z_hat) + 1.0) * sw_np
        np.testing.assert_allclose(tau, np.asarray(m) @ acc + np.asarray(bias), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(nxt.z_hat, np.asarray(st.z_hat) + 1e-3 * 60.0 * s_np * sw_np, rtol=1e-14)


@pytest.mark.parametrize("saturation", ["sat", "tanh"])
def test_basmc_with_its_mechanisms_off_is_asmc(saturation):
    """delta 0, tau_max inf, leak 0, backcalc 0, z_max inf: bit for bit the paper's law, eagerly, under jit and
    both in one compiled program, over many steps."""
    rng = np.random.default_rng(1)
    off = gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, None, saturation)
    paper = gm.paper_gains(saturation)

    @jax.jit
    def both(ga, gb, nominal, sa, sb, q, qd, ref):
        return ct.step(ga, nominal, sa, q, qd, ref, 1e-3), ct.step(gb, nominal, sb, q, qd, ref, 1e-3)

    with jax.enable_x64(True):
        nominal = robot.NOMINAL.astype(jnp.float64)
        sa = sb = ct.init_state(jnp.float64)
        for _ in range(20):
            q, qd, ref = _random_case(rng)
            (ta, sa), (tb, sb) = both(paper, off, nominal, sa, sb, q, qd, ref)
            np.testing.assert_array_equal(ta, tb)
            np.testing.assert_array_equal(sa.z_hat, sb.z_hat)
        for fn in (ct.step, jax.jit(ct.step)):
            sa = sb = ct.init_state(jnp.float64)
            for _ in range(20):
                q, qd, ref = _random_case(rng)
                ta, sa = fn(paper, nominal, sa, q, qd, ref, 1e-3)
                tb, sb = fn(off, nominal, sb, q, qd, ref, 1e-3)
                np.testing.assert_array_equal(ta, tb)
                np.testing.assert_array_equal(sa.z_hat, sb.z_hat)
            assert np.all(np.asarray(sa.z_hat) > 0)


def _at_s(s_target, z_hat, gains):
    """A sample at q = qd = 0 whose sliding variable is s_target (e = s/b, edot = 0)."""
    with jax.enable_x64(True):
        nominal = robot.NOMINAL.astype(jnp.float64)
        s_target = jnp.asarray(s_target, jnp.float64)
        ref = ct.Reference(q=s_target / jnp.asarray(gains.b), qd=jnp.zeros(3), qdd=jnp.zeros(3))
        return _jit_step(gains, nominal, ct.ControllerState(z_hat=jnp.asarray(z_hat, jnp.float64)), jnp.zeros(3),
                         jnp.zeros(3), ref, 1e-3)


_jit_step = jax.jit(ct.step)


@pytest.mark.parametrize("saturation", ["sat", "tanh"])
def test_basmc_dead_zone(saturation):
    """No growth for |s| <= delta; above it, growth by the shrunk s_dz (hard: |s| - delta)."""
    g = gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.02, None, saturation)
    z0 = [1.0, 2.0, 3.0]
    with jax.enable_x64(True):
        _, nxt = _at_s([0.02, -0.019, 0.0], z0, g)
        np.testing.assert_array_equal(nxt.z_hat, z0)
        _, nxt = _at_s([0.05, -0.07, 0.3], z0, g)
        s_dz = np.array([0.03, -0.05, 0.28]) if saturation == "sat" else np.array([0.02, -0.04, 0.27])  # C1: |s| - 1.5 delta
        sw = np.clip(s_dz / 0.1, -1, 1) if saturation == "sat" else np.tanh(s_dz / 0.1)
        np.testing.assert_allclose(nxt.z_hat, np.array(z0) + 1e-3 * 60 * s_dz * sw, rtol=1e-10)


def test_basmc_leakage_decays_to_the_floor():
    """s = 0: z_hat - z0 shrinks by (1 - l dt) per step (forward Euler of exp(-l t)); z_hat >= 0 always."""
    g = gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, [0.5, 2.0, 50.0], [1.0, 0.0, 4.0], 0.0, None)
    with jax.enable_x64(True):
        z = np.array([10.0, 3.0, 0.0])
        for k in range(1, 1001):
            _, nxt = _at_s([0.0, 0.0, 0.0], z, g)
            z = np.asarray(nxt.z_hat)
        expected = np.array([1.0, 0.0, 4.0]) + (np.array([10.0, 3.0, 0.0]) - [1.0, 0.0, 4.0]) \
            * (1 - 1e-3 * np.array([0.5, 2.0, 50.0])) ** 1000
        np.testing.assert_allclose(z, expected, rtol=1e-10)
        np.testing.assert_allclose(z[:2], [1 + 9 * np.exp(-0.5), 3 * np.exp(-2.0)], rtol=3e-3)  # exp(-l t), to O(l dt)
        big = gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 2000.0, 0.0, 0.0, None)  # l dt = 2: the clamp
        _, nxt = _at_s([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], big)
        np.testing.assert_array_equal(nxt.z_hat, 0.0)


@pytest.mark.parametrize("saturation", ["sat", "tanh"])
def test_basmc_conditional_integration(saturation):
    """No growth on any joint while some |tau_c,j| >= tau_max,j; full growth with every joint below (hard) or
    below 0.9 tau_max (smooth)."""
    z0 = [5.0, 5.0, 5.0]
    s = [0.3, -0.3, 0.3]
    paper = gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, None, saturation)
    tau, free = _at_s(s, z0, paper)
    tau = np.abs(np.asarray(tau))
    for lim in ([tau[0], tau[1] * 2, tau[2] * 2], [tau[0] * 2, tau[1] * 0.5, tau[2] * 2]):  # at, above the limit
        _, nxt = _at_s(s, z0, gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, lim, saturation))
        np.testing.assert_array_equal(nxt.z_hat, z0)
    _, nxt = _at_s(s, z0, gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, tau / 0.89, saturation))
    np.testing.assert_array_equal(nxt.z_hat, free.z_hat)  # every joint below 0.9 of its limit
    assert np.all(np.asarray(free.z_hat) > z0)


def test_basmc_bounded_under_persistent_error():
    """A constant error that drives the command to the limit: eq. (13) grows without bound; the leak alone
    bounds z_hat by z0 + psi |s| sat(|s|/h) / l; the freeze alone stalls it (tau_c = a + M diag(sat) z_hat
    with M invertible: the z_hat >= 0 keeping every |tau_c,j| < tau_max,j form a bounded set) within one
    step's growth of the first limit reached, |tau_c,i| < tau_max,i + sum_j |M_ij| dt psi_j |s_j|."""
    s = np.array([0.2, -0.3, 0.25])
    n = 3000
    with jax.enable_x64(True):
        nominal = robot.NOMINAL.astype(jnp.float64)
        m = np.abs(np.asarray(dynamics.mass_matrix(nominal, jnp.zeros(3))))

        @jax.jit
        def run(g):
            """n controller steps at the sample of ``_at_s``, scanned: (tau_c (n, 3), z_hat (n, 3))."""
            zero = jnp.zeros(3, jnp.float64)
            ref = ct.Reference(q=jnp.asarray(s) / jnp.asarray(g.b), qd=zero, qdd=zero)

            def one(state, _):
                tau, nxt = ct.step(g, nominal, state, zero, zero, ref, 1e-3)
                return nxt, (tau, nxt.z_hat)

            _, out = jax.lax.scan(one, ct.ControllerState(z_hat=zero), None, length=n)
            return out

        _, z_paper = map(np.asarray, run(gm.paper_gains()))
        np.testing.assert_allclose(z_paper[-1], 1e-3 * n * 60 * np.abs(s), rtol=1e-9)  # linear growth, no bound
        leak = np.array([2.0, 1.0, 4.0])
        _, z_leak = map(np.asarray, run(gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, leak, 0.5, 0.0, None)))
        bound = 0.5 + 60 * np.abs(s) / leak
        assert np.all(z_leak <= bound + 1e-12)
        np.testing.assert_allclose(z_leak[-1], bound - bound * (1 - 1e-3 * leak) ** n, rtol=1e-9)  # from 0 to it
        tau_max = np.array([0.5, 0.2, 0.05])
        taus, z_frz = map(np.asarray, run(gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, tau_max)))
        np.testing.assert_array_equal(z_frz[-1], z_frz[n // 2])  # stalled
        assert np.all(np.abs(taus) < tau_max + m @ (1e-3 * 60 * np.abs(s)))
        assert np.any(np.abs(taus[-1]) >= tau_max)
        assert np.all(z_frz[-1] < 0.01 * z_paper[-1])


@pytest.mark.parametrize("saturation", ["sat", "tanh"])
def test_basmc_back_calculation_undoes_windup(saturation):
    """Above the rated torque, z_hat_i shrinks by dt k r_i z_hat_i (r_i: joint i's own excess, hard; the C1 ramp
    x^2 / 2w, x - w/2 for smooth) on top of the frozen growth; below every limit it does nothing."""
    z0 = np.array([5.0, 5.0, 5.0])
    s = [0.3, -0.3, 0.3]
    off = gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, None, saturation)
    tau, free = _at_s(s, z0, off)
    tau = np.abs(np.asarray(tau))
    k = np.array([10.0, 20.0, 40.0])
    lim = np.array([tau[0] / 1.5, tau[1] * 2, tau[2] / 1.05])  # joint 1: 50% over, 2: below, 3: 5% over
    _, nxt = _at_s(s, z0, gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, lim, saturation, backcalc=k))
    x = tau / lim - 1
    r = np.maximum(x, 0) if saturation == "sat" else np.where(x <= 0, 0, np.where(x < 0.1, x * x / 0.2, x - 0.05))
    np.testing.assert_allclose(nxt.z_hat, z0 - 1e-3 * k * r * z0, rtol=1e-12)  # growth frozen (a joint is over)
    assert nxt.z_hat[1] == z0[1] and nxt.z_hat[0] < nxt.z_hat[2] < z0[2]
    _, below = _at_s(s, z0, gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, tau * 2, "sat", backcalc=k))
    _, plain = _at_s(s, z0, gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, tau * 2, "sat"))
    np.testing.assert_array_equal(below.z_hat, plain.z_hat)


def test_basmc_projection_caps_z_hat():
    """z_hat never exceeds z_max: growth that would pass it stops there; below it the law is unchanged."""
    s, z0 = [0.3, -0.3, 0.3], np.array([5.0, 5.0, 5.0])
    _, free = _at_s(s, z0, gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, None))
    grown = np.asarray(free.z_hat)
    assert np.all(grown > z0)
    cap = np.array([z0[0], (z0[1] + grown[1]) / 2, grown[2] * 2])
    _, nxt = _at_s(s, z0, gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.0, 0.0, 0.0, None, z_max=cap))
    np.testing.assert_array_equal(nxt.z_hat, [z0[0], cap[1], grown[2]])


def _mechanism_loss(fields, q0, refs):
    """sum z_hat + sum tau_c over the steps of ``refs`` from (q0, at rest), under tanh basmc gains with the
    bounded mechanisms' ``fields`` (a dict of them)."""
    nominal = robot.NOMINAL.astype(jnp.float64)
    g = gm.BoundedGains(b=jnp.full(3, 15.0), h=jnp.full(3, 0.1), psi=jnp.full(3, 60.0), sigma=jnp.ones(3), **fields,
                        saturation="tanh")

    def step(st, r):
        tau, st = ct.step(g, nominal, st, q0, jnp.zeros(3), r, 1e-3)
        return st, jnp.sum(st.z_hat) + jnp.sum(tau)

    _, terms = jax.lax.scan(step, ct.ControllerState(z_hat=jnp.array([1.0, 2.0, 0.5])), refs)
    return jnp.sum(terms)


# One compiled loss and one compiled gradient (with respect to every field at once) for all six fields.
_mechanism_value = jax.jit(_mechanism_loss)
_mechanism_grad = jax.jit(jax.grad(_mechanism_loss))


@pytest.mark.parametrize("field", ["leak", "z_floor", "dead_zone", "tau_max", "backcalc", "z_max"])
def test_basmc_gradients_match_finite_differences(field):
    """tanh: d(sum z_hat + sum tau_c over 30 steps)/d(field) against central differences, float64, with
    every mechanism active (s crossing the dead-zone edge, tau_c in the freeze band)."""
    base = dict(leak=np.array([0.3, 0.5, 0.2]), z_floor=np.array([0.5, 1.0, 0.2]),
                dead_zone=np.array([0.02, 0.03, 0.01]), tau_max=np.array([0.3, 0.08, 0.02]),
                backcalc=np.array([0.5, 1.0, 2.0]), z_max=np.array([0.9, 1.5, 50.0]))
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        q0 = jnp.asarray(rng.uniform(-1, 1, 3))
        k = np.arange(30)
        refs = ct.Reference(q=q0 + 0.004 * (k[:, None] % 7 - 3) * jnp.array([1.0, -1.0, 0.5]),
                            qd=jnp.asarray(0.1 * np.sin(k)[:, None] * np.ones(3)), qdd=jnp.zeros((30, 3)))
        fields = {name: jnp.asarray(v) for name, v in base.items()}
        x0 = fields[field]

        def value(x):
            return _mechanism_value({**fields, field: x}, q0, refs)

        grad = np.asarray(_mechanism_grad(fields, q0, refs)[field])
        assert np.all(np.isfinite(grad))
        eps = 1e-6 * np.maximum(np.abs(np.asarray(x0)), 1e-3)
        fd = np.array([(value(x0.at[i].add(eps[i])) - value(x0.at[i].add(-eps[i]))) / (2 * eps[i]) for i in range(3)])
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-8)
        assert np.any(np.abs(grad) > 1e-6)


def test_basmc_gradients_finite_at_s_zero_and_dead_zone_edge():
    with jax.enable_x64(True):
        def f(s, delta):
            return jnp.sum(ct.dead_zone(s, delta, True) * jnp.tanh(ct.dead_zone(s, delta, True) / 0.1))
        for s in (jnp.zeros(3), jnp.array([0.02, -0.02, 0.04])):
            for delta in (jnp.zeros(3), jnp.full(3, 0.02)):
                gs, gd = jax.grad(f, argnums=(0, 1))(s, delta)
                assert np.all(np.isfinite(gs)) and np.all(np.isfinite(gd))
        g = jax.grad(lambda t, m: jnp.sum(ct.growth_gate(t, m, True)), argnums=(0, 1))(
            jnp.array([0.0, 0.95, 2.0]), jnp.array([jnp.inf, 1.0, 1.0]))
        assert all(np.all(np.isfinite(x)) for x in g)
