"""asmc validate's findings: why two engines part (``parting``) on hand-built series whose cause is known, and
the report's rows and counts on a hand-built metrics file (no simulation); the files a run with saved series
writes are the ones its log names."""

import numpy as np
import pytest

from asmc_jax.control.gains import paper_gains
from asmc_jax.experiments import validate as va
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import metrics as mt
from asmc_jax.sim import series as sr
from asmc_jax.sim.step import SimConfig

STEP = 2 * np.pi / 2**17  # one count of the realistic profile's encoders, rad
T = np.arange(1000) * 1e-3


def _runs(q_offset, read_offset=None, tau=None):
    """Two runs (mjx, mujoco) of 1 s whose angles differ by ``q_offset`` (1000, 3) and readings by ``read_offset``."""
    q = np.tile(np.linspace(0.0, 1.0, T.size)[:, None], (1, 3))
    tau = np.ones((T.size, 3)) if tau is None else tau
    a = {"t": T, "q": q, "q_meas": q, "tau_c": tau}
    b = {"t": T, "q": q + q_offset, "q_meas": q + (q_offset if read_offset is None else read_offset), "tau_c": tau}
    return a, b


def _grow(start, joint=1, size=1e-3):
    """An offset zero before sample ``start`` and growing linearly to ``size`` rad at the end, on ``joint``."""
    off = np.zeros((T.size, 3))
    off[start:, joint] = np.linspace(0.0, size, T.size - start)
    return off


def test_engines_that_never_part_have_no_reason():
    a, b = _runs(np.full((T.size, 3), 1e-12))
    assert va.parting(a, b, False, False, STEP) == {"t_part": None, "reason": ""}


def test_divergence_is_named_by_engine():
    a, b = _runs(np.zeros((T.size, 3)))
    assert va.parting(a, b, False, True, STEP)["reason"] == "diverged in mujoco only"
    assert va.parting(a, b, True, True, STEP)["reason"] == "diverged in both"


def test_an_encoder_flip_before_the_angles_part_is_named_with_its_time_and_joint():
    off = _grow(600, joint=1)  # q parts by 1e-4 rad at sample 600 + 400 / 10 = 640
    read = np.zeros((T.size, 3))
    read[500:, 1] = STEP  # one count apart from 0.5 s on, while q was still identical
    a, b = _runs(off, read)
    got = va.parting(a, b, False, False, STEP)
    k = np.flatnonzero(np.abs(off[:, 1]) > va.Q_MAXDIFF_TOL)[0]
    assert got["t_part"] == pytest.approx(T[k])
    assert got["reason"] == "an encoder count flip at t = 0.500 s (joint 2)"
    # the same flip on an exact-position plant (no encoder): not a count flip
    assert "encoder" not in va.parting(a, b, False, False, 0.0)["reason"]


def test_chattering_before_the_angles_part_is_named():
    tau = np.ones((T.size, 3))
    tau[:, 2] = np.where(np.arange(T.size) % 2, 1.0, -1.0)  # joint 3 switches sign every sample
    a, b = _runs(_grow(600), tau=tau)
    assert va.parting(a, b, False, False, STEP)["reason"].startswith("chattering: tau_c of joint 3 changes sign on 100%")


def test_round_off_growth_without_switching_says_how_far_and_when():
    a, b = _runs(_grow(600, size=2e-3))
    reason = va.parting(a, b, False, False, STEP)["reason"]
    assert reason.startswith("round-off grows to 0.002 rad by t = 1.00 s") and "joint 2" in reason


def _record(name, engine, **over):
    rec = {k: 1e-4 for k in mt.ALL_METRICS}
    rec.update(name=name, engine=engine, diverged=False, recovered=True, lost=False, ep_max_after_1s=2e-3)
    rec.update(over)
    return rec


def test_report_lists_every_run_and_counts_lost_and_not_recovered():
    runs = [_record("a", "mjx"), _record("b", "mjx", lost=True, recovered=False, ep_max_after_1s=0.05),
            _record("c", "mjx", ep_max_after_1s=float("nan"))]
    content = {"gains": {"controller": "asmc"}, "sim": {"horizon": 0.5}, "precision": "float64", "wall_s": {"mjx": 1.0},
               "scenarios": [{"profile": "ideal"}] * 3, "runs": runs}
    md = va.markdown(content)
    assert "| b | mjx | 0.1 | 50 | 0.0001 |" in md and "| **yes** | no | no | – |" in md
    assert "| c | mjx | 0.1 | – |" in md  # the 1 s window is not reached: missing, not nan
    assert "- mjx: 1 lost, 1 not recovered, 0 diverged, 0 oscillating of 3" in md and "nan" not in md
    lines = va.summary_lines(content)
    assert lines[0] == "validate: mjx: 1 lost, 1 not recovered, 0 diverged, 0 oscillating of 3"
    assert any(line.split()[:2] == ["b", "50"] and line.endswith("lost") for line in lines)


def test_saved_series_are_the_files_the_log_names(mj_model, tmp_path):
    """With save_series, the last line names the series beside metrics.json, and they are the files written."""
    lines = []
    scen = [Scenario(name="a", lam=(0.6, 0.8, 0.5)), Scenario(name="b")]
    va.validate(tmp_path, mj_model, scen, paper_gains(), SimConfig(horizon=0.05), engine="mujoco", save_series=True,
                log=lines.append)
    assert lines[-1] == f"wrote {tmp_path}/metrics.json (2 records), report.md, 2 time series (a_mujoco.npz, ...)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_mujoco.npz", "b_mujoco.npz", "metrics.json", "report.md"]
    assert sr.load(tmp_path / "b_mujoco.npz")["q"].shape == (50, 3)
