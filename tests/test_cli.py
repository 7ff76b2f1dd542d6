"""The command line end to end: asmc reproduce, and one-line errors before anything is compiled; the
parser itself: version, help, choices, flags that conflict, gains and configs by name, progress."""

import io
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from asmc_jax import cli, tuning
from asmc_jax.errors import InputError
from asmc_jax.scenario import scenarios
from asmc_jax.sim.step import SimConfig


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
        for key in ("ep_max", "ep_max_after_1s", "en_max", "iae_p", "tau_rms", "tau_tv"):
            assert isinstance(rec[key], float) and rec[key] >= 0
        assert rec["en_max_phase2"] is None  # its window (4-10 s) is beyond the 1.2 s run: missing, not 0
    with np.load(out / "case2_mjx.npz") as z:
        for key in ("t", "q", "qd", "q_des", "qd_des", "qdd_des", "p", "p_des", "tau_c", "tau_a", "z_hat"):
            assert key in z.files
        assert z["q"].shape == (1200, 3) and z["p"].shape == (1200, 2)
        np.testing.assert_allclose(z["tau_a"], 0.9 * z["tau_c"], rtol=1e-12, atol=1e-15)
    report = (out / "report.md").read_text()
    # a 1.2 s run is not the paper's 10 s set-up: its numbers are not set against the paper's
    assert content["paper_cases"] == [] and "| case2 | mjx | ep_max (m) |" not in report and "| case2 | mjx | " in report
    assert "no run to compare" in proc.stderr and "  case2: ep_max" not in proc.stderr
    assert "reproduce: engines agree on 3/3 cases" in proc.stderr
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert "case3_mjx_torques.png" in figs and "errors.png" in figs and len(figs) == 28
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
    # what it found, without a line of Python: the counts and a row per scenario, in the terminal and report.md
    err = capsys.readouterr().err
    lost = {e: sum(r["lost"] for r in content["runs"] if r["engine"] == e) for e in ("mjx", "mujoco")}
    assert f"validate: mujoco: {lost['mujoco']} lost," in err and "validate: engines agree on 2/2 scenarios" in err
    assert [line.split()[0] for line in err.splitlines() if line.endswith("rad)") and "agree (" in line] == ["weak2", "late"]
    assert err.splitlines()[-1] == f"wrote {out}/metrics.json (4 records), report.md"  # only what it wrote
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "report.md"]
    report = (out / "report.md").read_text()
    for r in content["runs"]:  # the 1 s window is beyond 0.3 s: a dash, not nan
        assert f"| {r['name']} | {r['engine']} | {r['ep_max'] * 1e3:.3g} | – |" in report
    assert "| weak2 | " in report.split("## MJX against C MuJoCo")[1] and "nan" not in report
    code = cli.main(["validate", "--engine", "mujoco", "--out", str(tmp_path / "c"), "--horizon", "0.1"])
    assert code == 0
    content = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert {r["engine"] for r in content["runs"]} == {"mujoco"} and "cross_engine" not in content


@pytest.mark.parametrize("argv,match", [
    (["validate", "--profile", "lab"], "argument --profile: invalid choice: 'lab' (choose from 'ideal', 'realistic')"),
    (["validate", "--controller", "pid"], "argument --controller: invalid choice: 'pid' (choose from 'asmc', 'basmc', 'smc', 'ctc')"),
    (["sweep", "--profile", "lab", "--n", "2"], "argument --profile: invalid choice: 'lab'"),
    (["envelope", "--controllers", "asmc", "pid"], "argument --controllers: invalid choice: 'pid'"),
    (["reproduce", "--profile", "realistic"], "unrecognized arguments: --profile realistic"),  # now --realistic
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
        # Tail counts per profile, from the table's flags and demand columns.
        for i, name in enumerate(("ideal", "realistic")):
            sel = slice(3 * i, 3 * i + 3)
            assert prof[name]["lost"] == int(z["lost"][sel].sum())
            assert prof[name]["not_recovered"] is None  # 0.05 s ends before the hold at A: no verdict
            assert prof[name]["infeasible"] == int((~z["feasible"][sel]).sum())
    assert (out / "envelope.png").is_file()
    report = (out / "report.md").read_text()  # 0.05 s: no window after 1 s, no recovery verdict, no nan
    assert "| ctc | ideal | – | – | – | – |" in report and "| ctc | realistic |" in report and "nan" not in report


ROOT = Path(__file__).resolve().parents[1]
#: The commands of the target CLI (docs' list), an independent reference for the registry.
COMMANDS = ("reproduce", "validate", "plot", "animate", "figures", "sweep", "envelope", "bench", "convergence", "accuracy",
            "scenarios", "worst-case", "identify", "tune", "tune-cmaes", "tune-report")


def test_version_is_the_pyproject_version():
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    proc = subprocess.run([sys.executable, "-m", "asmc_jax.cli", "--version"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"asmc {version}"


def test_every_command_has_help_with_its_example_and_formatter_defaults(capsys):
    parser = cli.build_parser()
    assert tuple(parser.command_parsers) == COMMANDS
    assert cli.main(["--help"]) == 0
    top = capsys.readouterr().out
    assert all(f"    {c}" in top for c in COMMANDS)
    for command in COMMANDS:
        assert cli.main([command, "--help"]) == 0
        out = capsys.readouterr().out
        assert f"example:\n  asmc {command} " in out, command
        for action in parser.command_parsers[command]._actions:
            # No default typed into a help text: the formatter shows each one, as typed on the command line.
            assert "default" not in (action.help or "").lower(), (command, action.dest, action.help)
            d = action.default
            if action.option_strings and d is not None and not isinstance(d, bool) and d != "==SUPPRESS==":
                shown = " ".join(map(str, d)) if isinstance(d, (list, tuple)) else str(d)
                assert f"(default: {shown})" in " ".join(out.split()), (command, action.dest)


def _one_line(code, err, *needles):
    assert code == 2, err
    assert err.startswith("asmc: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)


def test_bad_choice_names_the_flag(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "asmc_jax.cli", "reproduce", "--integrator", "rk5", "--out",
                           str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    _one_line(proc.returncode, proc.stderr, "argument --integrator: invalid choice: 'rk5'", "rk4", "implicitfast")
    assert proc.stdout == "" and not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv,needles", [
    (["bench", "--horizon", "1"], ["unrecognized arguments: --horizon 1", "asmc bench --help"]),
    (["bench", "--profiles", "both"], ["argument --profiles: invalid choice: 'both'"]),
    (["bench", "--profile", "ideal"], ["unrecognized arguments: --profile"]),  # no abbreviation of --profiles
    (["sweep", "--scenarios", "paper", "--seed", "3"], ["sweep: --seed not with --scenarios"]),
    (["sweep", "--scenarios", "paper", "--lam-lo", "0.5", "--friction-range", "0", "1"],
     ["--lam-lo, --friction-range not with --scenarios"]),
    (["tune"], ["asmc: error: tune: --config is required: a config file, or one of", "smoke", "realistic"]),
    (["tune-cmaes"], ["tune-cmaes: --config is required", "smoke"]),
    (["tune", "--config", "nosuch"], ["--config 'nosuch' is neither a file nor one of", "smoke"]),
    (["validate", "--gains", "nosuch"], ["gains: 'nosuch' is neither a file nor a gains name", "paper, asmc_cmaes, asmc_hybrid, basmc_cmaes, basmc_cmaes_tr48, basmc_cmaes_tv09, basmc_hybrid, basmc_tr_rs, smc_cmaes, smc_hybrid, tail_cpu, tuned"]),
    (["tune-report", "--gains", "tuned", "tuned"], ["label 'tuned' given twice"]),
    (["tune-report", "--gains", "paper"], ["'paper' is a baseline"]),
])
def test_conflicting_or_unknown_input_is_one_line(tmp_path, capsys, argv, needles):
    code, err = _run(argv + ["--out", str(tmp_path / "o")], capsys)
    _one_line(code, err, *needles)
    assert not (tmp_path / "o").exists()


def test_typed_control_period_against_the_scenarios(tmp_path, capsys):
    from asmc_jax.commands import arguments

    s = tmp_path / "s.json"
    s.write_text(json.dumps([{"name": "slow", "control_period": 0.002}]))
    code, err = _run(["validate", "--scenarios", str(s), "--control-period", "0.001", "--out", str(tmp_path / "o")],
                     capsys)
    _one_line(code, err, "--control-period 0.001 s conflicts with the scenarios' field 'control_period' 0.002 s")
    cases = scenarios.load_scenarios(s)
    for argv, period in ((["validate"], 0.002), (["validate", "--control-period", "0.002"], 0.002)):
        args = cli.build_parser().parse_args(argv)
        args.given_flags = cli._typed_flags(argv)
        assert arguments.resolve_sim(args, arguments.sim_from_args(args), cases).control_period == period


def test_gains_by_name():
    from asmc_jax.commands import arguments

    ref = json.loads((ROOT / "tuning" / "gains" / "tuned.json").read_text())
    gains = arguments.gains_from_args(cli.build_parser().parse_args(["validate", "--gains", "tuned"])).to_json()
    assert gains["saturation"] == ref["saturation"] and gains["controller"] == "asmc"
    for key in ("b", "h", "psi", "sigma"):
        assert gains[key] == ref[key], key


def test_config_by_name():
    from asmc_jax.commands import arguments

    args = cli.build_parser().parse_args(["tune", "--config", "smoke", "--seed", "7"])
    cfg = arguments.tune_config(args, "tune")
    ref = tuning.load_config(ROOT / "tuning" / "configs" / "smoke.json")
    assert cfg.seed == 7 and cfg.n_train == ref.n_train and cfg.iterations == ref.iterations
    assert tuning.load_config("smoke") == ref  # the library takes the name too
    with pytest.raises(InputError, match="tune config 'nope' is neither a file nor one of .*smoke"):
        tuning.load_config("nope")


@pytest.mark.parametrize("argv,make,message", [
    (["validate", "--horizon", "1e12"], lambda: SimConfig(horizon=1e12),
     "sim: horizon 1e+12 s / control_period 0.001 s = 1e+15 control steps; at most 1,000,000 (MAX_CONTROL_STEPS)"),
    (["scenarios", "--n", "2", "--seed", str(2**32)], lambda: scenarios.check_seed(2**32, "--seed"),
     "--seed: must be an integer in [0, 2^32), got 4294967296"),
    (["tune", "--config", "smoke", "--seed", "-1"], lambda: tuning.TuneConfig(seed=-1),
     "tune.seed: must be an integer in [0, 2^32), got -1"),
    (["tune-report", "--gains", "tuned", "--seed", "-1"], lambda: scenarios.check_seed(-1, "tune-report.seed"),
     "tune-report.seed: must be an integer in [0, 2^32), got -1"),
    (["tune-report", "--gains", "tuned", "--horizon", "2000"], lambda: SimConfig.check_steps(2000, 1e-3, "tune-report"),
     "tune-report: horizon 2000 s / control_period 0.001 s"),
])
def test_library_callers_get_the_command_errors(tmp_path, capsys, argv, make, message):
    """The rules on the values belong to the library's objects: the command and a caller from Python meet
    the same one-line error."""
    code, err = _run(argv + ["--out", str(tmp_path / "o.json" if argv[0] == "scenarios" else tmp_path / "o")], capsys)
    _one_line(code, err, message)
    with pytest.raises(InputError, match=re.escape(message)):
        make()


def test_scenario_seed_is_checked_by_the_same_rule():
    with pytest.raises(scenarios.ScenarioError, match=re.escape("scenario 'a': field 'seed' must be an integer in "
                                                                "[0, 2^32), got 4294967296")):
        scenarios.Scenario("a", seed=2**32)
    assert scenarios.Scenario("a", seed=np.int64(2**32 - 1)).seed == 2**32 - 1


def test_bench_profiles_and_out_folder(tmp_path, monkeypatch):
    """bench's --profiles: both listed is the old 'both'; --out is a folder (bench.json inside)."""
    from asmc_jax.experiments import bench

    calls = []
    monkeypatch.setattr(bench, "bench", lambda out, *a, **kw: calls.append((out, kw["profile"])))
    for profiles, expect in ((["ideal"], "ideal"), (["realistic"], "realistic"), (["realistic", "ideal"], "both")):
        assert cli.main(["bench", "--steps", "3", "--out", str(tmp_path), "--profiles", *profiles]) == 0
        assert calls.pop() == (str(tmp_path), expect)
    assert cli.build_parser().parse_args(["bench"]).out == "runs/bench"


def test_bench_writes_bench_json_in_its_folder(tmp_path, monkeypatch):
    from asmc_jax.experiments import bench

    monkeypatch.setattr(bench, "bench_mjx", lambda model, sim, b, profile: (100.0 * b, 0.5))
    monkeypatch.setattr(bench, "bench_bare_mjx", lambda model, sim, b, profile: (250.0 * b, 0.5, True))
    out = tmp_path / "b"
    record = bench.bench(out, None, [2, 4], 3, bench.SimConfig(), log=lambda m: None, profile="both", mjx_only=True)
    on_disk = json.loads((out / "bench.json").read_text())
    assert on_disk == json.loads(json.dumps(record)) and on_disk["profile"] == "both" and on_disk["batch"] == 4
    assert set(on_disk) >= {"mjx_closed_loop_steps_per_s", "mjx_by_batch", "realistic_cost", "grad_steps_per_s"}
    assert on_disk["bare_mjx_step_steps_per_s"] == 1000.0 and on_disk["closed_over_bare"] == 0.4  # at batch 4


def test_tune_report_takes_several_gains(tmp_path, monkeypatch, capsys):
    """--gains A B (space-separated, each [LABEL=]FILE|NAME), on a stand-in engine (no simulation)."""
    from asmc_jax.sim.metrics import ALL_METRICS
    from asmc_jax.tuning import report

    def fake_engine(engine, mj_model, scen, gains, sim, log=print):
        n = len(scen)
        res = {k: np.ones(n) for k in ALL_METRICS}
        res.update(iae_p=np.full(n, float(gains.b[0])), diverged=np.zeros(n, bool), recovered=np.ones(n, bool),
                   lost=np.zeros(n, bool), tau_osc=np.zeros(n), tau_osc_hz=np.full(n, np.nan), oscillating=np.zeros(n, bool))
        return res, None, 0.0

    monkeypatch.setattr(report, "run_engine", fake_engine)
    g = tmp_path / "run1" / "gains.json"
    g.parent.mkdir()
    g.write_text(json.dumps({"b": [30, 30, 30], "h": [0.1] * 3, "psi": [60] * 3, "sigma": [1] * 3, "saturation": "tanh"}))
    out = tmp_path / "r"
    assert cli.main(["tune-report", "--gains", "tuned", str(g), "mine=" + str(g), "--n", "2", "--horizon", "0.1",
                     "--out", str(out)]) == 0
    table = json.loads((out / "report.json").read_text())["table"]
    assert [r["gains"] for r in table if r["saturation"] == "tanh"] == ["paper", "smc", "tuned", "run1", "mine"]
    # the terminal says what it found: a row per set and saturation, the ratio to the paper's gains (b 30 / 15)
    err = capsys.readouterr().err
    rows = [line.split() for line in err.splitlines() if line.startswith("  mine ")]
    assert [r[1] for r in rows] == ["tanh", "sat"] and all(r[2] == "2.000" for r in rows), err
    tuned_b = json.loads((ROOT / "tuning" / "gains" / "tuned.json").read_text())["b"]
    assert [r["gain_values"]["b"][0] for r in table if r["saturation"] == "tanh"] == [15.0, 15.0, tuned_b[0], 30.0, 30.0]


def test_plain_progress_off_a_terminal(monkeypatch):
    from asmc_jax import progress

    err = io.StringIO()  # not a terminal
    monkeypatch.setattr(sys, "stderr", err)
    with progress.progress(1000, "sweep", "scenario") as bar:
        for _ in range(1000):
            bar.update(1)
        bar.set_postfix(loss="0.5")
    text = err.getvalue()
    assert "\r" not in text
    assert text.splitlines() == [text.splitlines()[0]] and text.startswith("sweep: 1000/1000 scenario (100%), ")
    assert text.rstrip().endswith("s elapsed, loss=0.5")
    err.truncate(0), err.seek(0)
    with progress.progress(4, "step", "step", interval=0.0) as bar:
        for _ in range(4):
            bar.update(1)
    # the last update said it all: close adds no second 4/4 line; a postfix set after it gets its line
    assert [line.split(",")[0] for line in err.getvalue().splitlines()] == [
        "step: 1/4 step (25%)", "step: 2/4 step (50%)", "step: 3/4 step (75%)", "step: 4/4 step (100%)"]
    err.truncate(0), err.seek(0)
    with progress.progress(2, "gen", "gen", interval=0.0) as bar:
        bar.update(2)
        bar.set_postfix(best="-1")
    assert [line.split(" s elapsed")[-1] for line in err.getvalue().splitlines()] == ["", ", best=-1"]


def test_tqdm_bar_on_a_terminal(monkeypatch):
    from asmc_jax import progress

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    err = Terminal()
    monkeypatch.setattr(sys, "stderr", err)
    with progress.progress(3, "tune", "it") as bar:
        bar.update(3)
    assert "\r" in err.getvalue() and "3/3" in err.getvalue()


@pytest.mark.parametrize("argv", [
    ["reproduce"], ["validate"], ["sweep", "--n", "2"], ["envelope", "--n", "2"], ["bench"], ["convergence"],
    ["tune", "--config", "smoke"], ["tune-cmaes", "--config", "smoke"], ["tune-report", "--gains", "tuned"],
])
def test_unwritable_out_fails_before_anything_runs(tmp_path, capsys, monkeypatch, argv):
    """--out below a file (or a file where a folder is wanted): one line naming --out, exit 2, before the
    command starts (its main is never called)."""
    blocker = tmp_path / "afile"
    blocker.write_text("not a folder")
    started = []
    for module in cli.COMMAND_MODULES:
        monkeypatch.setattr(module, "main", lambda args, m=module: started.append(m.COMMAND) or 0)
    for out, match in ((blocker / "x", "is a file, not a folder"), (blocker, "is a file; give a folder")):
        code, err = _run(argv + ["--out", str(out)], capsys)
        assert code == 2 and err.startswith(f"asmc: error: {argv[0]} --out: ") and match in err, err
        assert err.count("\n") == 1
    assert started == []
    code, _ = _run(argv + ["--out", str(tmp_path / "new" / "folder")], capsys)
    assert code == 0 and started == [argv[0]] and not (tmp_path / "new").exists()  # checked, not created


def test_scenarios_out_is_a_file(tmp_path, capsys):
    code, err = _run(["scenarios", "--n", "2", "--out", str(tmp_path)], capsys)
    assert code == 2 and "scenarios --out: " in err and "is a folder; give a file name" in err


def test_scenarios_are_drawn_under_the_profile_asked_for(tmp_path, capsys):
    """--profile realistic writes the same draw as without it, each scenario under the realistic profile."""
    assert cli.main(["scenarios", "--n", "3", "--seed", "4", "--out", str(tmp_path / "i.json")]) == 0
    assert cli.main(["scenarios", "--n", "3", "--seed", "4", "--profile", "realistic", "--out", str(tmp_path / "r.json")]) == 0
    assert "3 scenarios" in capsys.readouterr().err
    ideal = scenarios.load_scenarios(str(tmp_path / "i.json"))
    real = scenarios.load_scenarios(str(tmp_path / "r.json"))
    assert [s.profile for s in ideal] == ["ideal"] * 3 and [s.profile for s in real] == ["realistic"] * 3
    assert [s.with_interface("ideal") for s in real] == ideal


@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_while_compiling_stops_the_command_at_once(tmp_path, sig, code):
    """Ctrl-C or SIGTERM while XLA compiles (no compilation cache: a compile of tens of seconds) ends the
    command within a few seconds with 128 + the signal and the one line 'asmc: interrupted', not a crash in
    XLA's threads at the interpreter's teardown, and leaves --out as it was (here: not there)."""
    import os
    import signal
    import time

    scen = tmp_path / "s1.json"
    scen.write_text(json.dumps([{"name": "one", "lambda": [1, 0.5, 1]}]))
    out = tmp_path / "v"
    # the command with Python's default SIGINT handler, as from a terminal (a background job starts ignoring it)
    asmc = "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); " \
           "from asmc_jax import cli; sys.exit(cli.main())"
    proc = subprocess.Popen([sys.executable, "-c", asmc, "--no-compile-cache", "validate", "--engine", "mjx",
                             "--horizon", "0.1", "--scenarios", str(scen), "--out", str(out)],
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONFAULTHANDLER": "1"})
    try:
        for line in proc.stderr:
            if "compiling" in line:
                break
        time.sleep(1.0)  # inside XLA's compilation
        t0 = time.monotonic()
        proc.send_signal(getattr(signal, sig))
        assert proc.wait(timeout=30) == code
        assert time.monotonic() - t0 < 5
        err = proc.stderr.read()
        assert err == "asmc: interrupted\n", err
        assert not out.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
