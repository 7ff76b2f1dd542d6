"""asmc identify: the fault, its onset and the friction fitted to logs from the C engine (an independent
simulator of the same plant), recovered exactly where the log is exact; a drive the log never exercised reported
as such; malformed logs refused in one line."""

from __future__ import annotations

import json

import jax
import mujoco
import numpy as np
import pytest

from asmc_jax import cli
from asmc_jax.commands.identify import findings
from asmc_jax.control.gains import paper_gains
from asmc_jax.drivers import engines
from asmc_jax.experiments import identify as idn
from asmc_jax.scenario import plants
from asmc_jax.scenario.scenarios import Scenario
from asmc_jax.sim import physics
from asmc_jax.sim import series as sr
from asmc_jax.sim.step import SimConfig

FAULT = dict(lam=(0.6, 0.8, 0.5), friction_scale=1.5)


@pytest.fixture(scope="module")
def closed_loop_log(mj_model, tmp_path_factory):
    """A C MuJoCo run of the paper's controller, ideal profile (exact angles), the fault from 0.3 s on, saved as
    ``asmc validate --save-series`` saves it."""
    sc = Scenario("abrupt", fault_time=0.3, **FAULT)
    _, series, _ = engines.run_engine("mujoco", mj_model, [sc], paper_gains(), SimConfig(horizon=0.8), record=True)
    path = tmp_path_factory.mktemp("log") / "abrupt_mujoco.npz"
    sr.save(path, sr.run_of(series, 0), {"profile": np.array("ideal")})
    return path


def test_exact_recovery_and_the_onset_from_a_noise_free_log(closed_loop_log, tmp_path, capsys):
    out = tmp_path / "id"
    assert cli.main(["identify", str(closed_loop_log), "--out", str(out)]) == 0
    got = json.loads((out / "identify.json").read_text())
    est = {k: v["value"] for k, v in got["estimates"].items()}
    np.testing.assert_allclose([est["lambda1"], est["lambda2"], est["lambda3"]], FAULT["lam"], atol=1e-6)
    assert est["friction_scale"] == pytest.approx(FAULT["friction_scale"], abs=1e-6)
    assert got["onset"]["value_s"] == pytest.approx(0.3, abs=1e-9)  # the control sample the C engine switched at
    assert got["residual_rms_rad"] < 1e-9
    found = json.loads((out / "identified.json").read_text())[0]
    assert found["fault_time"] == pytest.approx(0.3) and found["lambda"] == pytest.approx(list(FAULT["lam"]), abs=1e-6)
    assert (out / "identify.png").stat().st_size > 0 and "lambda1" in (out / "report.md").read_text()
    err = capsys.readouterr().err
    assert "lambda3: 0.500 +- 0.000" in err
    assert "common scale" not in err  # the healthy samples before the onset pin it


def open_loop_log(mj_model, scenario: Scenario, tau: np.ndarray, sim: SimConfig) -> idn.Log:
    """Exact angles of the C engine's plant under held commands ``tau`` (n, 3), ideal drives (no interface)."""
    plant = plants.plant_params(mj_model, scenario, np.float64)
    model = plants.perturb_mujoco(physics.configure(mj_model, sim.physics_timestep, sim.integrator), plant)
    data = mujoco.MjData(model)
    friction = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], plant.friction)
    t = np.arange(len(tau)) * sim.control_period
    q = np.zeros((len(tau), 3))
    for k in range(len(tau)):
        q[k] = data.qpos
        data.ctrl[:] = physics.actuator_torque(plant.lam, plant.fault_time, tau[k], t[k], xp=np)
        for _ in range(sim.physics_substeps):
            physics.mujoco_split_step([model], [data], friction, np.array([True]))
    return idn.check_log(t, q, tau, Scenario(name="open"), "open")


def test_a_drive_never_commanded_is_not_identifiable(mj_model):
    """Joint 3 gets no command (only dragged by the others): its lambda has no effect on the log and is
    reported as not identifiable; the other two are still recovered exactly. The plant is known here: with it
    uncertain and the fault there from the start, no lambda is pinned within +-0.1
    (``test_an_uncertain_plant_widens_the_intervals_to_cover_it``)."""
    sim = SimConfig()
    t = np.arange(800) * sim.control_period
    tau = np.stack([0.6 * np.sin(2 * np.pi * t), 0.15 * np.sin(3 * np.pi * t + 0.5), np.zeros_like(t)], axis=1)
    log = open_loop_log(mj_model, Scenario("held", lam=(0.7, 0.9, 0.4), friction_scale=0.5), tau, sim)
    with jax.enable_x64(True):
        got = idn.identify(mj_model, log, idn.IdentifySpec(onset=0.0, plant_tolerance=0.0))["estimates"]
    assert not got["lambda3"]["identifiable"]
    assert got["lambda1"]["identifiable"] and got["lambda2"]["identifiable"]
    np.testing.assert_allclose([got["lambda1"]["value"], got["lambda2"]["value"]], [0.7, 0.9], atol=1e-6)


@pytest.mark.parametrize("arrays, message", [
    (dict(q=np.zeros((10, 3)), tau=np.zeros((10, 3))), "missing field(s) ['t']"),
    (dict(t=np.arange(10) * 1e-3, q=np.zeros((10, 2)), tau=np.zeros((10, 3))), "field 'q' must have shape (10, 3)"),
    (dict(t=np.r_[0, 1, 2, 4, 5] * 1e-3, q=np.zeros((5, 3)), tau=np.zeros((5, 3))), "field 't' must increase with one spacing"),
    (dict(t=np.arange(5) * 1e-3, q=np.zeros((5, 3)), tau=np.full((5, 3), np.nan)), "field 'tau' must be finite"),
])
def test_a_malformed_log_is_a_one_line_error_naming_the_field(tmp_path, arrays, message, capsys):
    path = tmp_path / "log.npz"
    np.savez(path, **arrays)
    assert cli.main(["identify", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("value", ["-0.1", "1", "nan"])
def test_a_bad_plant_tolerance_is_a_one_line_error_naming_it(tmp_path, value, capsys):
    path = tmp_path / "log.npz"
    np.savez(path, t=np.arange(10) * 1e-3, q=np.zeros((10, 3)), tau=np.zeros((10, 3)))
    assert cli.main(["identify", str(path), "--plant-tolerance", value, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "identify.plant_tolerance: must lie in [0, 1)" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_a_csv_log_reads_like_the_npz(tmp_path):
    t = np.arange(4) * 1e-3
    rows = ["t,q1,q2,q3,tau1,tau2,tau3"] + [f"{x},{x},0,0,1,2,3" for x in t]
    (tmp_path / "log.csv").write_text("\n".join(rows) + "\n")
    log = idn.read_log(tmp_path / "log.csv")
    np.testing.assert_allclose(log.q[:, 0], t)
    np.testing.assert_allclose(log.tau[1], [1, 2, 3])
    (tmp_path / "bad.csv").write_text("time,a\n0,1\n")
    with pytest.raises(idn.LogError, match="the header must be t,q1,q2,q3,tau1,tau2,tau3"):
        idn.read_log(tmp_path / "bad.csv")


NAMES = ("lambda1", "lambda2", "lambda3", "friction_scale")


def test_the_interval_shrinks_with_more_data(mj_model):
    """The same drive under measurement noise (2e-5 rad, seeded), logged for 0.4 s and for 0.8 s: the estimates
    lie within three half-widths of the truth, and every interval of the longer log is narrower (twice the
    windows; by sqrt(2) where each window is as informative as the first ones). The plant is known: with it
    uncertain, lambda's interval stops shrinking at the plant's own uncertainty."""
    sim = SimConfig()
    t = np.arange(800) * sim.control_period
    tau = np.stack([0.6 * np.sin(2 * np.pi * t), 0.3 * np.sin(3 * np.pi * t + 0.5), 0.05 * np.sin(5 * np.pi * t)],
                   axis=1)
    truth = Scenario("noisy", lam=(0.7, 0.9, 0.6), friction_scale=1.2)
    exact = open_loop_log(mj_model, truth, tau, sim)
    noisy = idn.check_log(exact.t, exact.q + np.random.default_rng(0).normal(0.0, 2e-5, exact.q.shape), tau,
                          exact.profile, "noisy")
    width = {}
    with jax.enable_x64(True):
        for n in (400, 800):  # 4 and 8 windows: one compiled program (padded to idn.BATCH)
            got = idn.identify(mj_model, noisy.cut(end=float(t[n - 1])),
                               idn.IdentifySpec(onset=0.0, plant_tolerance=0.0))["estimates"]
            assert got["lambda1"]["identifiable"] and got["friction_scale"]["identifiable"]
            for name, value in zip(NAMES, (*truth.lam, truth.friction_scale)):
                lo, hi = got[name]["interval"]
                assert lo - (hi - lo) < value < hi + (hi - lo), (n, name, got[name])  # within 3 half-widths
            width[n] = np.array([got[k]["interval"][1] - got[k]["interval"][0] for k in NAMES])
    ratio = width[800] / width[400]
    assert np.all(ratio < 1.0), ratio


def test_an_uncertain_plant_widens_the_intervals_to_cover_it(mj_model):
    """A plant 10% heavier than the nominal model in every link's mass and inertia, the fault there from the start,
    noisy angles (2e-5 rad, seeded): taking the nominal plant as exact, lambda comes out biased (the torque
    balance scaled) with an interval that misses the truth on some joint; with the plant's tolerance declared
    (+-20%), every lambda's interval covers the truth and stays finite, and the findings say that the tolerance
    alone sets lambda's common scale."""
    sim = SimConfig()
    t = np.arange(800) * sim.control_period
    tau = np.stack([0.6 * np.sin(2 * np.pi * t), 0.3 * np.sin(3 * np.pi * t + 0.5), 0.05 * np.sin(5 * np.pi * t)],
                   axis=1)
    truth = Scenario("heavy", lam=(0.7, 0.9, 0.6), friction_scale=1.2, mass_scale=(1.1,) * 3, inertia_scale=(1.1,) * 3)
    exact = open_loop_log(mj_model, truth, tau, sim)
    log = idn.check_log(exact.t, exact.q + np.random.default_rng(1).normal(0.0, 2e-5, exact.q.shape), tau,
                        exact.profile, "heavy")
    covered, noted = {}, {}
    with jax.enable_x64(True):
        for tolerance in (0.0, 0.2):
            result = idn.identify(mj_model, log, idn.IdentifySpec(onset=0.0, plant_tolerance=tolerance))
            got = result["estimates"]
            lo, hi = np.array([got[f"lambda{j}"]["interval"] for j in (1, 2, 3)]).T
            covered[tolerance] = (lo <= np.array(truth.lam)) & (np.array(truth.lam) <= hi)
            assert np.all(hi - lo < 0.6), (tolerance, lo, hi)
            noted[tolerance] = any("common scale" in line for line in findings({**result, "wall_s": 0.0}))
    assert not covered[0.0].all(), covered
    assert covered[0.2].all(), covered
    # the report says why: no healthy sample, so only the declared tolerance sets lambda's common scale
    assert noted == {0.0: False, 0.2: True}


def test_window_robust_deviations_are_the_full_problems_jackknife_and_wider_than_its_sandwich():
    """A linear problem of 12 windows, each with its own 6 nuisance columns, smooth sensitivities and
    AR(1)-correlated errors: the window-robust deviations equal the jackknife of the full problem, refitted by
    least squares without each window (its rows and its nuisance columns) in turn. With errors this correlated
    they are wider than the cluster-robust sandwich (J^T J)^-1 (sum_w J_w^T r_w r_w^T J_w) (J^T J)^-1, which is
    in turn wider than the white-noise deviations."""
    rng = np.random.default_rng(1)
    g, m, nt = 12, 60, 4
    # smooth sensitivities, as a simulated response's are, on columns of very different scales
    jt = np.cumsum(rng.normal(size=(g, m, nt)), axis=1) * np.array([1.0, 1e-3, 1e4, 1.0])
    jx = rng.normal(size=(g, m, 6))
    jac = np.zeros((g * m, nt + 6 * g))
    jac[:, :nt] = jt.reshape(-1, nt)
    for w in range(g):
        jac[w * m:(w + 1) * m, nt + 6 * w:nt + 6 * (w + 1)] = jx[w]
    e = np.zeros((g, m))
    for k in range(1, m):  # errors correlated along each window
        e[:, k] = 0.95 * e[:, k - 1] + rng.normal(size=g)
    y = jac @ rng.normal(size=jac.shape[1]) + e.reshape(-1)
    x, *_ = np.linalg.lstsq(jac, y, rcond=None)
    r = (y - jac @ x).reshape(g, m)
    dropped = []
    for w in range(g):
        rows = np.repeat(np.arange(g) != w, m)
        cols = np.concatenate([np.ones(nt, bool), np.repeat(np.arange(g) != w, 6)])
        dropped.append(np.linalg.lstsq(jac[rows][:, cols], y[rows], rcond=None)[0][:nt])
    dropped = np.array(dropped)
    jackknife = np.sqrt((g - 1) / g * ((dropped - dropped.mean(axis=0)) ** 2).sum(axis=0))
    got = idn.window_robust_deviations(jt, jx, r)
    np.testing.assert_allclose(got, jackknife, rtol=1e-6)
    h_inv = np.linalg.inv(jac.T @ jac)
    scores = np.stack([jac[w * m:(w + 1) * m].T @ r[w] for w in range(g)])
    sandwich = np.sqrt(np.diag(h_inv @ (scores.T @ scores) @ h_inv)[:nt])
    white = idn.standard_deviations(jac, float((r * r).sum()) / (g * m - jac.shape[1]))[:nt]
    assert np.all(got > sandwich) and np.all(sandwich > 2 * white), (got / sandwich, sandwich / white)
    # a column the windows never move is infinitely uncertain
    jt[..., 2] = 0.0
    assert np.isinf(idn.window_robust_deviations(jt, jx, r)[2])


def test_the_windows_lambdas_split_where_the_drives_changed_despite_stuck_windows():
    """Windows' own lambdas (``window_lambdas``) of a fault from window 9 on: near 1 before, near (0.5, 0.7, 0.9)
    after, with small scatter, a blended window at the change and three windows a sticking joint threw far off
    (as the logs show: lambdas of -2 to 3). The least-absolute-deviation split is the change itself; a least
    squares split on the same sequence is pulled to the wild windows, which is why the medians are used."""
    rng = np.random.default_rng(3)
    lam = np.concatenate([np.ones((9, 3)), np.tile([0.5, 0.7, 0.9], (14, 1))]) + rng.normal(0, 0.01, (23, 3))
    lam[9] = (0.8, 0.9, 1.0)  # the window the onset falls in: partly healthy
    lam[[3, 19, 21]] = ((-2.0, 3.0, 0.2), (2.7, -1.5, 2.8), (3.0, 2.5, -2.0))
    assert idn.window_change(lam) in (9, 10)
    squares = [((lam[:c] - lam[:c].mean(0)) ** 2).sum() + ((lam[c:] - lam[c:].mean(0)) ** 2).sum()
               for c in range(1, len(lam))]
    assert int(np.argmin(squares)) + 1 not in (9, 10)
    # no change at all: every split is as good as any, and the fit at the proposal decides (identify)
    assert 1 <= idn.window_change(np.ones((5, 3))) <= 4


def test_windows_run_on_several_threads_as_they_do_one_at_a_time(mj_model):
    """``Windows.jacobians`` shares its rows among the CPU's cores in chunks of ``BATCH``, padded: each row's
    residual and derivatives equal those of the row simulated alone, on one thread, to round-off (the chunks and
    their padding do not mix rows; a row's place in the batch can move its last bit)."""
    sim = SimConfig()
    t = np.arange(400) * sim.control_period
    tau = np.stack([0.5 * np.sin(2 * np.pi * t), 0.2 * np.cos(3 * np.pi * t), 0.05 * np.sin(4 * np.pi * t)], axis=1)
    log = open_loop_log(mj_model, Scenario("open", lam=(0.7, 0.9, 0.6)), tau, sim)
    with jax.enable_x64(True):
        win = idn.Windows(mj_model, log, idn.IdentifySpec(plant_tolerance=0.1), sim)
        rng = np.random.default_rng(0)
        rows = rng.integers(0, len(win.starts), 2 * idn.BATCH + 3)  # three chunks, the last padded
        theta = 1.0 + 0.1 * rng.standard_normal((len(rows), win.n_theta))
        x0, onsets = win.x0[rows] + 1e-4 * rng.standard_normal((len(rows), 6)), rng.uniform(0.0, 0.4, len(rows))
        win.workers = 2
        together = win.jacobians(theta, x0, onsets, rows)
        win.workers = 1
        for k in range(len(rows)):
            alone = win.jacobians(theta[k:k + 1], x0[k:k + 1], onsets[k:k + 1], rows[k:k + 1])
            for a, b in zip(together, alone):
                np.testing.assert_allclose(a[k], b[0], rtol=1e-12, atol=1e-12 * np.abs(b).max())
        residuals = win.jacobians(theta, x0, onsets, rows, derivatives=False)
    np.testing.assert_allclose(residuals, together[0], rtol=1e-12, atol=1e-12 * np.abs(residuals).max())


@pytest.mark.parametrize("walk", [idn.WALK, 0])
def test_the_onset_profile_moves_its_scan_to_an_onset_windows_away(closed_loop_log, mj_model, monkeypatch, walk):
    """``onset_profile`` of a fit at the true values with the onset held 0.3 s (three windows) late, on the exact
    log: its scan moves window by window to within 20 ms (the onset target) of the C engine's switch at 0.3 s (the
    fit resumed there takes it the rest of the way). Scoring only the fit's own window and its two neighbours (no
    moves), it stops a window short of the truth."""
    monkeypatch.setattr(idn, "WALK", walk)
    log = idn.read_log(closed_loop_log)
    with jax.enable_x64(True):
        win = idn.Windows(mj_model, log, idn.IdentifySpec(), SimConfig())
        theta = np.concatenate([FAULT["lam"], [FAULT["friction_scale"]], np.ones(win.n_theta - 4)])
        t0 = float(log.t[0])
        fit = {"theta": theta, "x0": win.x0, "onset": t0 + 0.6, "s2": 1e-20}
        got = idn.onset_profile(win, fit, z=2.0)["onset"] - t0
    if walk:
        assert got == pytest.approx(0.3, abs=0.02)
    else:
        assert got >= 0.4 - 1e-9


def test_a_log_cut_from_a_longer_one_drives_the_plant_as_the_whole_log_does(closed_loop_log):
    """The realistic profile delays each command a period and lags it through the current loop: cut at 0.25 s, a
    log's drive inputs (the held command, the lag's state and its mean output) equal the whole log's from that
    sample on, since the commands before the cut are kept; the same samples as a log of their own (the drive
    taken from rest) differ at the start."""
    whole = idn.read_log(closed_loop_log, Scenario(name="log", profile="realistic"))
    cut = whole.cut(0.25)
    k = int(np.argmax(whole.t >= 0.25 - 1e-9))
    sim = SimConfig()
    expected = idn.drive_inputs(whole, sim)
    for got, want in zip(idn.drive_inputs(cut, sim), expected):
        np.testing.assert_array_equal(got, want[k:])
    alone = idn.drive_inputs(idn.check_log(cut.t, cut.q, cut.tau, cut.profile, "alone"), sim)
    assert np.abs(alone[0][0] - expected[0][k]).max() > 1e-3  # the delayed command of the first period
