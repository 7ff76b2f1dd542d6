"""The oscillation metric against signals whose tone is known: a synthetic 7 Hz limit cycle on top of a slow
torque found with its amplitude and frequency, a ringing that dies out counted for the time it lasts, and a
clean run not flagged."""

import math

import numpy as np
import pytest

from asmc_jax.scenario.interface import REALISTIC_TORQUE_LIMIT
from asmc_jax.sim import oscillation as osc

T = np.arange(10_000) * 1e-3  # 10 s at the 1 ms control period


def _run(tau, e=None):
    """A recorded run: tau_c (10000, 3) and an error q_des - q = ``e`` (default 0)."""
    q_des = np.tile(np.sin(0.5 * T)[:, None], (1, 3))
    return {"t": T, "tau_c": tau, "q_des": q_des, "q": q_des - (np.zeros_like(tau) if e is None else e)}


def _slow():
    """The torque a path asks for: slow (0.15-0.6 Hz) and large against the oscillations below."""
    return np.stack([1.5 * np.sin(2 * np.pi * 0.15 * T), 0.4 * np.cos(2 * np.pi * 0.3 * T) + 0.1 * T,
                     0.1 * np.sin(2 * np.pi * 0.6 * T)], axis=1)


@pytest.mark.parametrize("freq, amp", [(7.0, 0.05), (7.3, 0.02), (23.0, 0.03)])
def test_a_sustained_tone_is_found_with_its_amplitude_and_frequency(freq, amp):
    tau = _slow()
    tau[:, 1] += amp * np.sin(2 * np.pi * freq * T + 0.7)  # on the elbow (rated 0.92 N m)
    e = np.zeros_like(tau)
    e[:, 1] = 1e-4 * np.sin(2 * np.pi * freq * T)
    got = osc.from_series(_run(tau, e))
    assert got["tau_osc_hz"] == pytest.approx(freq, abs=0.02)
    assert got["tau_osc"] == pytest.approx(amp, rel=0.05)
    assert got["e_osc"] == pytest.approx(1e-4, rel=0.05) and got["e_osc_hz"] == pytest.approx(freq, abs=0.02)
    assert got["oscillating"] == (amp >= osc.OSC_TOL * REALISTIC_TORQUE_LIMIT[1])


def test_the_path_alone_is_not_an_oscillation():
    got = osc.from_series(_run(_slow()))
    assert got["tau_osc"] < 1e-3 * 1.5 and not got["oscillating"]


def test_a_ringing_that_dies_out_counts_for_the_time_it_lasts():
    """A 7 Hz ringing of 0.1 N m decaying in 0.3 s after a fault at 5 s counts, in the 2 s window that holds it,
    about as 0.1 x 0.3 / 2 = 0.015 N m, not at its peak."""
    ring = np.where(T >= 5, 0.1 * np.exp(-(T - 5) / 0.3) * np.sin(2 * np.pi * 7 * (T - 5)), 0.0)
    tau = _slow()
    tau[:, 1] += ring
    assert 0.01 < osc.from_series(_run(tau))["tau_osc"] < 0.02


def test_a_burst_of_a_few_seconds_counts_at_its_amplitude():
    """A 25 Hz limit cycle of 0.4 N m on the shoulder from 4 to 6.5 s (as the paper's gains show under the
    realistic profile after a saturation): found at its amplitude, where one window over the whole run would
    average it down to a third."""
    tau = _slow()
    tau[:, 0] += np.where((T >= 4) & (T < 6.5), 0.4 * np.sin(2 * np.pi * 25 * T), 0.0)
    got = osc.from_series(_run(tau))
    assert got["tau_osc"] == pytest.approx(0.4, rel=0.05) and got["tau_osc_hz"] == pytest.approx(25, abs=0.05)
    assert got["oscillating"]  # 11% of the shoulder's 3.7 N m


def test_each_drive_is_judged_against_its_rated_torque():
    """0.02 N m is 8% of the wrist's 0.25 N m rating (oscillating) and 0.5% of the shoulder's 3.7 N m (not)."""
    for joint, flagged in ((2, True), (0, False)):
        tau = _slow()
        tau[:, joint] += 0.02 * np.sin(2 * np.pi * 9 * T)
        got = osc.from_series(_run(tau))
        assert got["oscillating"] is flagged
        assert got["tau_osc"] == pytest.approx(0.02, rel=0.05) and got["tau_osc_hz"] == pytest.approx(9, abs=0.02)


def test_undefined_where_it_cannot_be_measured():
    assert osc.tone(T[:5], np.zeros(5)) == (0.0, pytest.approx(math.nan, nan_ok=True))
    amp, hz = osc.tone(T[:200], np.sin(2 * np.pi * 7 * T[:200]))  # 0.2 s cannot resolve 2 Hz
    assert amp == 0.0 and math.isnan(hz)
    assert all(math.isnan(x) for x in osc.tone(T, np.where(T > 3, np.nan, 0.0)))
    short = {k: v[:3000] for k, v in _run(_slow()).items()}  # 3 s: one window after the first second
    assert np.isfinite(osc.from_series(short)["tau_osc"])
    short = {k: v[:1500] for k, v in _run(_slow()).items()}
    got = osc.from_series(short)  # 1.5 s: no whole window after 1 s (the paper cases at 1.2 s, say)
    assert math.isnan(got["tau_osc"]) and not got["oscillating"]
