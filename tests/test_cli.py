"""The command line end to end: asmc reproduce, and one-line errors before anything is compiled."""

import json
import subprocess
import sys

import numpy as np
import pytest

from asmc_jax import cli


def test_reproduce_end_to_end(tmp_path):
    """The real command in a fresh process, on a 1.2 s horizon: files, schema, clean stdout."""
    out = tmp_path / "paper"
    proc = subprocess.run([sys.executable, "-m", "asmc_jax.cli", "reproduce", "--out", str(out), "--horizon", "1.2"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""  # logs and progress go to stderr; nothing stray (e.g. MJX's Warp notice) on stdout
    content = json.loads((out / "metrics.json").read_text())
    assert content["gains"] == {"controller": "asmc", "b": [15.0] * 3, "h": [0.1] * 3, "psi": [60.0] * 3, "sigma": [1.0] * 3, "saturation": "sat"}
    assert [(r["name"], r["engine"]) for r in content["runs"]] == [
        (c, e) for e in ("mjx", "mujoco") for c in ("case1", "case2", "case3")]
    assert all(c["agrees"] for c in content["cross_engine"])
    for rec in content["runs"]:
        assert rec["diverged"] is False
        for key in ("ep_max", "ep_max_after_1s", "en_max", "en_max_phase2", "iae_p", "tau_rms", "tau_tv"):
            assert isinstance(rec[key], float) and rec[key] >= 0
    with np.load(out / "case2_mjx.npz") as z:
        for key in ("t", "q", "qd", "q_des", "qd_des", "qdd_des", "p", "p_des", "tau_c", "tau_a", "z_hat"):
            assert key in z.files
        assert z["q"].shape == (1200, 3) and z["p"].shape == (1200, 2)
        np.testing.assert_allclose(z["tau_a"], 0.9 * z["tau_c"], rtol=1e-12, atol=1e-15)
    report = (out / "report.md").read_text()
    assert "| case2 | mjx | ep_max (m) |" in report and "ratio" in report
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert "case3_mjx_torques.png" in figs and "errors.png" in figs and len(figs) == 25
    assert (out / "case1_mujoco.npz").is_file()
    assert not list(out.rglob("*.tmp"))


def _run(argv, capsys):
    code = cli.main(argv)
    captured = capsys.readouterr()
    return code, captured.err


@pytest.mark.parametrize("argv,match", [
    (["--horizon", "-1"], "sim.horizon: must be a finite number > 0"),
    (["--control-period", "0"], "sim.control_period: must be a finite number > 0"),
    (["--substeps", "0"], "sim.physics_substeps: must be an integer >= 1"),
    (["--model", "nowhere.xml"], "model: file 'nowhere.xml' not found"),
])
def test_bad_options(tmp_path, capsys, argv, match):
    code, err = _run(["reproduce", "--out", str(tmp_path / "o")] + argv, capsys)
    assert code == 2
    assert err.startswith("asmc: error: ") and match in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_malformed_model(tmp_path, capsys):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><joint type='hinge'/></worldbody></mujoco>")
    code, err = _run(["reproduce", "--out", str(tmp_path / "o"), "--model", str(bad)], capsys)
    assert code == 2 and "is not valid MJCF" in err and err.count("\n") == 1
    two = tmp_path / "two.xml"
    two.write_text("<mujoco><worldbody><body><joint name='joint1' type='hinge' axis='0 0 1'/>"
                   "<geom size='0.1' mass='1'/></body></worldbody></mujoco>")
    code, err = _run(["reproduce", "--out", str(tmp_path / "o"), "--model", str(two)], capsys)
    assert code == 2 and "expected 3 degrees of freedom" in err


def test_bad_scenario_and_gains_files(tmp_path, capsys):
    s = tmp_path / "s.json"
    s.write_text(json.dumps([{"name": "weak", "lambda": [0.5, 1.5, 0.5]}]))
    code, err = _run(["reproduce", "--out", str(tmp_path / "o"), "--scenarios", str(s)], capsys)
    assert code == 2 and "scenario 'weak': field 'lambda' must lie in (0, 1]" in err
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"b": [15, 15, 15], "h": [0.1, 0.1, 0.1], "psi": [60, 60, 60], "sigma": [1, 0, 1]}))
    code, err = _run(["reproduce", "--out", str(tmp_path / "o"), "--gains", str(g)], capsys)
    assert code == 2 and "sigma: every entry must be finite and > 0" in err
    assert not (tmp_path / "o").exists()


def test_validate_end_to_end(tmp_path, capsys):
    scen = tmp_path / "s.json"
    scen.write_text(json.dumps([{"name": "weak2", "lambda": [1, 0.4, 1]}, {"name": "late", "lambda": [0.6] * 3,
                                                                          "fault_time": 0.1, "friction_scale": 0}]))
    gains = tmp_path / "g.json"
    gains.write_text(json.dumps({"b": [10, 12, 15], "h": [0.1, 0.1, 0.2], "psi": [50, 60, 70], "sigma": [1, 1, 2],
                                 "saturation": "tanh"}))
    out = tmp_path / "v"
    code = cli.main(["validate", "--gains", str(gains), "--scenarios", str(scen), "--engine", "both", "--out", str(out),
                     "--horizon", "0.3"])
    assert code == 0
    content = json.loads((out / "metrics.json").read_text())
    assert content["gains"]["saturation"] == "tanh" and content["gains"]["b"] == [10.0, 12.0, 15.0]
    assert [(r["name"], r["engine"]) for r in content["runs"]] == [("weak2", "mjx"), ("late", "mjx"),
                                                                    ("weak2", "mujoco"), ("late", "mujoco")]
    assert [c["name"] for c in content["cross_engine"]] == ["weak2", "late"]
    for c in content["cross_engine"]:
        assert c["q_maxdiff"] < 2e-5 and c["agrees"] is True and "tau_tv_rel_diff" in c
    assert content["agreement"]["all_agree"] is True
    code = cli.main(["validate", "--engine", "mujoco", "--out", str(tmp_path / "c"), "--horizon", "0.1"])
    assert code == 0
    content = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert {r["engine"] for r in content["runs"]} == {"mujoco"} and "cross_engine" not in content


@pytest.mark.parametrize("argv,match", [
    (["validate", "--profile", "lab"], "--profile: field 'profile' must be one of ['ideal', 'realistic']"),
    (["validate", "--controller", "pid"], "controller: must be one of ['asmc', 'ctc', 'smc']"),
    (["sweep", "--profile", "lab", "--n", "2"], "field 'profile' must be one of"),
    (["envelope", "--controllers", "asmc,pid"], "envelope.controllers: each must be one of"),
    (["reproduce", "--profile", "noisy"], "field 'profile' must be one of"),
])
def test_bad_profile_and_controller(tmp_path, capsys, argv, match):
    code, err = _run(argv + ["--out", str(tmp_path / "o")], capsys)
    assert code == 2 and match in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def test_gains_file_controller_mismatch(tmp_path, capsys):
    g = tmp_path / "ctc.json"
    g.write_text(json.dumps({"controller": "ctc", "kp": [225] * 3, "kd": [30] * 3}))
    code, err = _run(["validate", "--gains", str(g), "--controller", "smc", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "field 'controller' is 'ctc'" in err and "--controller smc" in err


def test_envelope_end_to_end(tmp_path):
    """CTC on 3 sampled plants, ideal and realistic in one batch, 0.05 s: files, curves, one compile."""
    out = tmp_path / "env"
    assert cli.main(["envelope", "--out", str(out), "--n", "3", "--controllers", "ctc", "--horizon", "0.05",
                     "--chunk-size", "6"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    prof = summary["controllers"]["ctc"]["profiles"]
    assert set(prof) == {"ideal", "realistic"} and all(p["diverged"] == 0 for p in prof.values())
    assert summary["controllers"]["ctc"]["gains"] == {"controller": "ctc", "kp": [225.0] * 3, "kd": [30.0] * 3}
    with np.load(out / "results.npz") as z:
        assert list(z["profile"]) == ["ideal"] * 3 + ["realistic"] * 3 and z["lam_min"].shape == (6,)
        # The same plants under the two profiles: the interface changes the errors.
        assert np.all(z["ep_max"][:3] != z["ep_max"][3:])
    assert (out / "envelope.png").is_file()
