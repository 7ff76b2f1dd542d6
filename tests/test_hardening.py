"""Hostile input: every bad file or value is one line ``asmc: error: ...`` naming the field and the allowed
range, exit 2, before anything is compiled (the commands' work is stubbed out: reaching it fails the test)."""

import json
import re

import pytest

from asmc_jax import cli, io
from asmc_jax.errors import InputError

PAPER_GAINS = {"b": [15, 15, 15], "h": [0.1, 0.1, 0.1], "psi": [60, 60, 60], "sigma": [1, 1, 1]}


def _files(tmp):
    """name -> path of the bad input files."""
    out = {}

    def put(name, data):
        path = tmp / name
        (path.write_bytes if isinstance(data, bytes) else path.write_text)(data)
        out[name] = str(path)

    put("latin1.json", '[{"name": "caf\u00e9"}]'.encode("latin-1"))
    put("deep.json", "[" * 100_000 + "]" * 100_000)
    put("int400.json", json.dumps([{"name": "a"}])[:-2] + ', "friction_scale": ' + "9" * 400 + "}]")
    put("int5000.json", '[{"name": "a", "fault_time": ' + "9" * 5000 + "}]")
    put("int_lambda.json", '[{"name": "a", "lambda": [0.5, ' + "1" * 30 + ", 0.5]}]")
    put("profile_list.json", json.dumps([{"name": "a", "profile": ["ideal"]}]))
    put("period_tiny.json", json.dumps([{"name": "a", "control_period": 1e-320}]))
    put("gains_controller.json", json.dumps({**PAPER_GAINS, "controller": ["asmc"]}))
    put("gains_saturation.json", json.dumps({**PAPER_GAINS, "saturation": {"sat": 1}}))
    put("gains_int400.json", json.dumps(PAPER_GAINS).replace("[15, 15, 15]", "[15, " + "7" * 400 + ", 15]"))
    put("gains_latin1.json", b"{\"b\": \"\xe9\"}")
    put("gains_h_tiny.json", json.dumps({**PAPER_GAINS, "h": [0.1, 1e-300, 0.1]}))
    put("friction_tiny.json", json.dumps([{"name": "a", "friction_scale": 1e-50}]))
    put("config_dtype.json", json.dumps({"dtype": ["float32"]}))
    put("config_horizon.json", json.dumps({"horizon": 1e12}))
    put("config_substeps.json", json.dumps({"horizon": 0.5, "physics_substeps": 10**6}))
    put("config_deep.json", "{\"a\": " * 50_000 + "1" + "}" * 50_000)
    put("model_latin1.xml", b"<mujoco model=\"\xe9\"><worldbody/></mujoco>")
    put("model_unclosed.xml", "<mujoco><worldbody><body></worldbody></mujoco>")
    return out


STEPS = "at most 1,000,000 (MAX_CONTROL_STEPS)"
PHYSICS = "at most 10,000,000 (MAX_PHYSICS_STEPS) per run"
CASES = [  # argv (FILE:name is replaced by the file's path), the text the one line must hold
    (["validate", "--scenarios", "FILE:latin1.json"], "scenarios: ", "is not UTF-8 text (byte 14"),
    (["validate", "--scenarios", "FILE:deep.json"], "scenarios: ", "nested too deeply"),
    (["validate", "--scenarios", "FILE:int400.json"], "field '[0].friction_scale' must be a number within +-2^63",
     "(400 digits)"),
    (["validate", "--scenarios", "FILE:int5000.json"], "field '[0].fault_time' must be a number within +-2^63",
     "(5000 digits)"),
    (["sweep", "--scenarios", "FILE:int_lambda.json"], "field '[0].lambda[1]' must be a number within +-2^63",
     "got 111111111111... (30 digits)"),
    (["validate", "--scenarios", "FILE:profile_list.json"], "field '[0].profile' must be a name (a string)",
     "got a list"),
    (["validate", "--scenarios", "FILE:period_tiny.json"], "scenario 'a': horizon 10 s / control_period", STEPS),
    (["validate", "--gains", "FILE:gains_controller.json"], "field 'controller' must be a name (a string)",
     'got a list: ["asmc"]'),
    (["reproduce", "--gains", "FILE:gains_saturation.json"], "field 'saturation' must be a name", "got an object"),
    (["validate", "--gains", "FILE:gains_int400.json"], "field 'b[1]' must be a number within +-2^63",
     "got 777777777777... (400 digits)"),
    (["validate", "--gains", "FILE:gains_latin1.json"], "gains: ", "is not UTF-8 text"),
    (["tune", "--config", "FILE:config_dtype.json"], "tune config: ", "field 'dtype' must be a name (a string)"),
    (["tune", "--config", "FILE:config_horizon.json"], "tune: horizon 1e+12 s / control_period 0.001 s", STEPS),
    (["tune-cmaes", "--config", "FILE:config_deep.json"], "tune config: ", "nested too deeply"),
    (["validate", "--model", "FILE:model_latin1.xml"], "model: ", "is not UTF-8 text (byte 15"),
    # MuJoCo's message is two lines; the second says what is wrong, and where
    (["validate", "--model", "FILE:model_unclosed.xml"], "is not valid MJCF: XML parse error",
     "XML_ERROR_MISMATCHED_ELEMENT ErrorID=14 (0xe) Line number=1"),
    (["sweep", "--n", "2", "--seed", str(2**64)], "argument --seed: must be an integer in [0, 2^32)",
     "got 18446744073709551616"),
    (["envelope", "--n", "2", "--seed", "-1"], "argument --seed: must be an integer in [0, 2^32)", "got -1"),
    (["scenarios", "--n", "2", "--seed", str(2**32)], "argument --seed: must be an integer in [0, 2^32)",
     "got 4294967296"),
    (["tune", "--config", "smoke", "--seed", str(2**64)], "tune.seed: must be an integer in [0, 2^32)",
     "got 18446744073709551616"),
    (["validate", "--control-period", "1e-300"], "sim: horizon 10 s / control_period 1e-300 s", STEPS),
    (["reproduce", "--horizon", "1e12"], "sim: horizon 1e+12 s / control_period 0.001 s", STEPS),
    (["sweep", "--n", "2", "--horizon", "1e12"], "control steps", STEPS),
    # the physics steps of one run: control steps x substeps
    (["validate", "--engine", "mujoco", "--horizon", "0.2", "--substeps", "100000000"],
     "sim: horizon 0.2 s / control_period 0.001 s x 100,000,000 physics substeps = 2e+10 physics steps", PHYSICS),
    (["bench", "--steps", "1000000", "--substeps", "1000", "--mjx-only"], "= 1e+09 physics steps", PHYSICS),
    (["tune", "--config", "FILE:config_substeps.json"], "tune: horizon 0.5 s / control_period 0.001 s x 1,000,000", PHYSICS),
    # a flag of bench's other mode would be ignored
    (["bench", "--tune-batch", "8"], "bench: --tune-batch not with the closed-loop benchmark (no --tuning)", "drop it"),
    (["bench", "--tuning", "--batch", "4", "--substeps", "4"], "bench: --batch, --substeps not with --tuning", "drop them"),
    # values the run's precision cannot hold (0 or a subnormal in float32, which C MuJoCo's float64 keeps)
    (["validate", "--precision", "float32", "--gains", "FILE:gains_h_tiny.json"],
     "gains.h: 1e-300 cannot be held in float32", "1.18e-38 to 3.4e+38"),
    (["validate", "--precision", "float32", "--engine", "mjx", "--scenarios", "FILE:friction_tiny.json"],
     "plants.friction.", "cannot be held in float32"),
]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return _files(tmp_path_factory.mktemp("bad"))


@pytest.mark.parametrize("argv,first,second", CASES, ids=[" ".join(c[0][:3]) for c in CASES])
def test_bad_input_is_one_line(files, tmp_path, capsys, monkeypatch, argv, first, second):
    from asmc_jax.drivers import mjx, mujoco_c

    def reached(*a, **k):
        raise AssertionError("the command started running")

    for fn in ("simulate", "submit", "run"):
        monkeypatch.setattr(mjx.MJXDriver, fn, reached, raising=False)
    monkeypatch.setattr(mjx, "simulate", reached)
    monkeypatch.setattr(mujoco_c, "simulate", reached)
    argv = [files[a[5:]] if a.startswith("FILE:") else a for a in argv]
    out = tmp_path / ("o.json" if argv[0] == "scenarios" else "o")
    code = cli.main(argv + ["--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("asmc: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    assert first and second  # an empty fragment is in every message
    assert first in err and second in err, err
    assert len(err) < 400, err  # a 5000-digit number is not echoed whole
    assert not out.exists()


def test_values_a_precision_holds_pass_its_check():
    """The check of what float32 can hold passes every ordinary value: the committed gains, no-limit entries
    (inf), stages off (0), integer keys; and a value float64 holds passes in float64."""
    import numpy as np

    from asmc_jax.control import gains as gm
    from asmc_jax.drivers.mjx import check_representable
    from asmc_jax.model import robot
    from asmc_jax.scenario import plants, scenarios

    for name in ("paper", "basmc_cmaes_tv09"):
        check_representable(gm.load_gains(name), np.float32, "gains")
    check_representable(gm.bounded_gains(), np.float32, "gains")  # z_max = inf: no bound
    cases = scenarios.paper_cases() + [scenarios.Scenario.from_json({"name": "off", "friction_scale": 0.0,
                                                                       "profile": "realistic"})]
    check_representable(plants.plant_batch(robot.load_model(), cases, np.float64), np.float32, "plants")
    tiny = gm.make_gains([15] * 3, [0.1, 1e-300, 0.1], [60] * 3, [1] * 3)
    check_representable(tiny, np.float64, "gains")
    with pytest.raises(InputError, match=re.escape("gains.h: 1e-300 cannot be held in float32")):
        check_representable(tiny, np.float32, "gains")


def test_tune_config_numbers_beyond_float_range():
    """Integer fields of the tune config take ints, and an int too large for a float is an error, not an
    OverflowError (the config file's reader refuses them first; the dataclass refuses them too)."""
    from asmc_jax.tuning.config import TuneConfig

    for field, value, match in (("iterations", 10**400, "tune.iterations: must be an integer >= 1, got 1000"),
                                ("lr", 10**400, "tune.lr: must be a finite number > 0"),
                                ("seed", 2**32, "tune.seed: must be an integer in [0, 2^32), got 4294967296"),
                                ("time_chunk_steps", 50.0, "tune.time_chunk_steps: must be an integer >= 1")):
        with pytest.raises(InputError, match=re.escape(match)):
            TuneConfig(**{field: value})


def test_json_reader_keeps_ordinary_input(tmp_path):
    """Ordinary numbers, names and a BOM pass the reader unchanged."""
    p = tmp_path / "ok.json"
    p.write_bytes("\ufeff".encode() + json.dumps([{"name": "a", "seed": 2**32 - 1, "lambda": [1, 0.5, 2**62]}]).encode())
    assert io.read_json_input(p, "scenarios") == [{"name": "a", "seed": 2**32 - 1, "lambda": [1, 0.5, 2**62]}]


@pytest.mark.parametrize("horizon,missing", [(0.5, {"ep_max_after_1s", "en_max_phase2"}), (1.001, {"en_max_phase2"}),
                                             (4.001, set())])
def test_windowed_metrics_the_run_does_not_reach_are_missing(horizon, missing):
    """ep_max_after_1s of a run shorter than 1 s and en_max_phase2 of one shorter than 4 s are NaN (null in
    JSON), on the fly and from a series, never 0; a run that reaches the window reports it."""
    import numpy as np

    from asmc_jax.sim import metrics
    from asmc_jax.sim.step import SimConfig

    sim = SimConfig(horizon=horizon, integrator="euler", physics_substeps=1)
    n = sim.n_steps
    t = sim.times()
    series = {"t": t, "p_des": np.zeros((n, 2)), "p": np.full((n, 2), 1e-3), "phi_des": np.zeros(n),
              "phi": np.full(n, 1e-3), "v_des": np.zeros((n, 2)), "v": np.zeros((n, 2)), "acc_des": np.zeros((n, 2)),
              "acc": np.zeros((n, 2)), "tau_c": np.ones((n, 3))}
    ref = metrics.from_series(series, sim)
    on_the_fly = metrics.finalize(metrics.init(), sim)
    for key in metrics.WINDOWED:
        assert bool(np.isnan(ref[key])) == (key in missing), key
        assert bool(np.isnan(on_the_fly[key])) == (key in missing), key
    assert json.loads(json.dumps(io._clean({"m": ref["ep_max_after_1s"]}))) == {
        "m": None if "ep_max_after_1s" in missing else pytest.approx(np.sqrt(2) * 1e-3)}
    assert not metrics.flags(ref | {"diverged": False}, sim, xp=np)["lost"]  # a missing window loses nothing


# ------------------------------------------------------------------ files: nothing written outside --out


@pytest.fixture
def no_work(monkeypatch):
    """Every engine and run loop stubbed: a command that reaches one fails the test (its checks come first)."""
    from asmc_jax.drivers import mjx, mujoco_c
    from asmc_jax.experiments import sweep, validate
    from asmc_jax.tuning import cmaes, gradient

    def reached(*a, **k):
        raise AssertionError("the command started running")

    for fn in ("simulate", "submit", "run"):
        monkeypatch.setattr(mjx.MJXDriver, fn, reached, raising=False)
    for module, fn in ((mjx, "simulate"), (mujoco_c, "simulate"), (validate, "evaluate"), (sweep, "run_sweep"),
                       (gradient, "run"), (cmaes, "run")):
        monkeypatch.setattr(module, fn, reached)


def _one_line(argv, capsys, *fragments):
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("asmc: error: ") and err.count("\n") == 1, err
    for fragment in fragments:
        assert fragment in err, err
    return err


@pytest.mark.parametrize("name", ["/abs/path", "../X", "sub/x", "a\\b", "..", ".hidden", "tab\there", "x" * 201])
def test_a_scenario_name_that_is_not_a_file_name_is_refused(tmp_path, capsys, no_work, name):
    """A scenario's name becomes its runs' file names: a path separator, a leading dot or a control character
    would write outside --out (or hide the file), so it is refused before anything runs, and nothing is
    written anywhere."""
    from asmc_jax.sim import series

    scen = tmp_path / "s.json"
    scen.write_text(json.dumps([{"name": name, "lambda": [1, 0.5, 1]}]))
    before = sorted(p.name for p in tmp_path.iterdir())
    _one_line(["validate", "--engine", "mujoco", "--save-series", "--scenarios", scen, "--out", tmp_path / "o"],
              capsys, "field 'name' must")
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    with pytest.raises(ValueError, match="must"):
        series.path(tmp_path, name, "mjx")
    assert series.path(tmp_path, "case 1+noise", "mjx") == tmp_path / "case 1+noise_mjx.npz"  # a label is fine


def test_reproduce_refuses_scenarios_whose_series_would_share_a_file(tmp_path, capsys, no_work):
    """Scenario "a" under the realistic profile is saved as a_realistic_<engine>.npz: beside a scenario named
    "a_realistic" one run would replace the other's file."""
    scen = tmp_path / "s.json"
    scen.write_text(json.dumps([{"name": "a"}, {"name": "a_realistic"}]))
    _one_line(["reproduce", "--realistic", "--scenarios", scen, "--out", tmp_path / "o"], capsys,
              "scenario 'a_realistic' and scenario 'a' under the realistic profile", "a_realistic_<engine>.npz")
    assert not (tmp_path / "o").exists()


def _results_folder(folder, marker):
    folder.mkdir()
    name, content = marker
    (folder / name).write_text(json.dumps(content))
    return folder


FOLDERS = {  # a file another command leaves in its folder -> that command
    "reproduce": ("metrics.json", {"command": "reproduce", "runs": []}),
    "validate": ("metrics.json", {"command": "validate", "runs": []}),
    "sweep": ("sweep.json", {}),
    "tune": ("history.json", {}),
    "envelope": ("run.json", {"command": "envelope", "fingerprint": {}}),
    "bench": ("bench.json", {}),
    "tune-report": ("report.json", {}),
}
COMMANDS_WITH_OUT = [  # argv (the folder follows --out), the folder of another command it is given
    (["validate"], "reproduce"), (["reproduce"], "validate"), (["tune", "--config", "smoke", "--resume"], "sweep"),
    (["tune-cmaes", "--config", "smoke", "--resume"], "tune"), (["sweep", "--n", "2"], "tune"),
    (["envelope", "--n", "2"], "sweep"), (["accuracy", "--n", "2"], "envelope"), (["bench"], "validate"),
    (["convergence"], "bench"), (["worst-case"], "tune-report"), (["tune-report", "--gains", "paper"], "tune"), (["figures"], "reproduce"),
]


@pytest.mark.parametrize("argv,other", COMMANDS_WITH_OUT, ids=[a[0] for a, _ in COMMANDS_WITH_OUT])
def test_a_folder_of_another_command_is_refused_by_every_command(tmp_path, capsys, no_work, argv, other):
    """A folder holding another command's results is refused by every command with --out, before anything
    runs, naming the file and its command; the folder is left as it was."""
    folder = _results_folder(tmp_path / "o", FOLDERS[other])
    name = FOLDERS[other][0]
    _one_line(argv + ["--out", folder], capsys, f"{folder / name} belongs to a run of asmc {other}, not {argv[0]}")
    assert [p.name for p in folder.iterdir()] == [name]


def test_validate_and_reproduce_name_their_command_in_metrics_json(tmp_path, monkeypatch):
    """metrics.json says which command wrote it (both write one), so that the other refuses the folder; the
    library refuses it too (a caller from Python, or figures running the reproduction into --work)."""
    from asmc_jax.control import gains as gm
    from asmc_jax.experiments import reproduce, validate
    from asmc_jax.scenario import scenarios
    from asmc_jax.sim.step import SimConfig

    cases, sim = [scenarios.Scenario("one")], SimConfig(horizon=0.01)
    monkeypatch.setattr(validate, "evaluate", lambda *a, **k: ([], None, {"mujoco": {}}, {"mujoco": 0.0}))
    monkeypatch.setattr(validate, "write_series", lambda *a, **k: None)
    monkeypatch.setattr(validate, "markdown", lambda content: "")
    monkeypatch.setattr(validate, "summary_lines", lambda content: [])
    validate.validate(tmp_path / "v", None, cases, gm.paper_gains(), sim, engine="mujoco")
    assert json.loads((tmp_path / "v" / "metrics.json").read_text())["command"] == "validate"
    with pytest.raises(InputError, match="metrics.json belongs to a run of asmc validate, not reproduce"):
        reproduce.reproduce(tmp_path / "v", None, cases, gm.paper_gains(), sim)
    monkeypatch.setattr(reproduce, "report_markdown", lambda *a, **k: "")
    reproduce.reproduce(tmp_path / "r", None, cases, gm.paper_gains(), sim, engines=("mujoco",))
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["command"] == "reproduce"
    with pytest.raises(InputError, match="metrics.json belongs to a run of asmc reproduce, not validate"):
        validate.validate(tmp_path / "r", None, cases, gm.paper_gains(), sim, engine="mujoco")


def _heavy_model(tmp_path):
    """The packaged robot with link 1's mass times 3."""
    from asmc_jax.model import robot

    text = robot.DEFAULT_MJCF.read_text()
    assert text.count('mass="3.529"') == 1
    path = tmp_path / "heavy.xml"
    path.write_text(text.replace('mass="3.529"', 'mass="10.587"'))
    return path


def test_resume_on_another_robot_is_refused(tmp_path, capsys, no_work):
    """The robot (its content hash) is part of every resumable run's fingerprint: a stopped tune, tune-cmaes,
    accuracy or envelope run resumed with another --model is refused, naming the field, before anything runs."""
    import dataclasses

    import numpy as np

    from asmc_jax import data, tuning
    from asmc_jax.control import gains as gm
    from asmc_jax.experiments import accuracy, envelope
    from asmc_jax.model import robot
    from asmc_jax.scenario.scenarios import SamplingConfig
    from asmc_jax.sim.step import SimConfig
    from asmc_jax.tuning import cmaes, gradient

    heavy = _heavy_model(tmp_path)
    nominal, other = robot.load_model(), robot.load_model(heavy)
    assert robot.model_digest(nominal) == robot.model_digest(robot.load_model())  # the same file, the same hash
    assert robot.model_digest(nominal) != robot.model_digest(other)
    smoke = tuning.load_config(data.config_path("smoke"))
    gradient.folder(tmp_path / "t", smoke, nominal).write_checkpoint({"outcome": "interrupted"})
    cmaes.folder(tmp_path / "c", smoke, nominal, 60, None, 0.3).write_checkpoint({"outcome": "interrupted"})
    for command, folder in (("tune", "t"), ("tune-cmaes", "c")):
        _one_line([command, "--config", "smoke", "--resume", "--model", heavy, "--out", tmp_path / folder], capsys,
                  "differs in model_sha256")
    sim, sampling = SimConfig(horizon=0.1), SamplingConfig()
    envelope.folder(tmp_path / "e", nominal, 3, 0, sampling, sim, ["asmc"], ["ideal"]).write_record()
    with pytest.raises(InputError, match="differs in model_sha256"):
        envelope.envelope(tmp_path / "e", other, 3, 0, sampling, sim, ["asmc"], ["ideal"], resume=True)
    spec = {"n": 3, "seed": 0, "sampling": dataclasses.asdict(sampling), "sim": dataclasses.asdict(sim),
            "gains": gm.paper_gains().to_json(), "model_sha256": robot.model_digest(nominal), "profile": "ideal",
            "setting": "rk4:8:split", "precision": "float64"}
    accuracy.write_npz_atomic(tmp_path / "a" / "parts" / "ideal_rk4_8_split_float64.npz",
                              spec=np.array(json.dumps(spec)), compile_s=0.0, run_s=0.0)
    with pytest.raises(InputError, match="differs in model_sha256"):
        accuracy.accuracy(tmp_path / "a", other, sim, gm.paper_gains(), n=3, seed=0, sampling=sampling,
                          profiles=("ideal",), resume=True)


def test_an_out_that_cannot_be_made_is_refused_before_the_run(tmp_path, capsys, no_work):
    """--out a symbolic link to nothing fails at once (mkdir would fail only after the run), and --out a link
    to a file is refused rather than replaced by the atomic write."""
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    _one_line(["validate", "--out", dangling], capsys, "is a symbolic link to", "which does not exist")
    _one_line(["validate", "--out", dangling / "sub"], capsys, "is a symbolic link to")
    target = tmp_path / "kept.json"
    target.write_text("[]")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    _one_line(["scenarios", "--n", "2", "--out", link], capsys, "is a symbolic link")
    assert link.is_symlink() and target.read_text() == "[]"
    assert not (tmp_path / "nowhere").exists()


def _reproduce_like(folder, names):
    """A folder as asmc reproduce --realistic leaves it, records only (no series)."""
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps({"command": "reproduce", "realistic": {"runs": []},
                                                     "scenarios": [{"name": n} for n in names],
                                                     "runs": [{"name": n, "engine": "mjx"} for n in names]}))
    return folder


def test_figures_checks_its_reproduce_folder_before_it_draws_or_makes_out(tmp_path, capsys):
    """figures --from a folder it cannot draw from (not a reproduce folder; one without case 3; one lacking a
    series) fails at once in one line, and leaves no --out folder behind."""
    out = tmp_path / "figs"
    (tmp_path / "empty").mkdir()
    _one_line(["figures", "--from", tmp_path / "empty", "--out", out], capsys, "no metrics.json")
    other = _reproduce_like(tmp_path / "other", ["one"])
    _one_line(["figures", "--from", other, "--out", out], capsys, "no scenario 'case3'")
    paper = _reproduce_like(tmp_path / "paper", ["case3"])
    _one_line(["figures", "--from", paper, "--out", out], capsys, "no case3_mjx.npz")
    assert not out.exists()


# ------------------------------------------------------------------ input checks


def test_a_fault_after_the_horizon_is_refused(tmp_path, capsys, no_work, monkeypatch):
    """A fault that starts at or after the run's end never acts: a scenario's fault_time, a sampled
    --fault-time-range or a tune config's sampling range that reaches the horizon is refused, naming the field;
    a healthy scenario's fault_time does not matter."""
    from asmc_jax import data, tuning
    from asmc_jax.tuning import gradient

    scen = tmp_path / "s.json"
    scen.write_text(json.dumps([{"name": "one", "lambda": [1, 0.5, 1], "fault_time": 50}]))
    _one_line(["validate", "--horizon", "0.2", "--scenarios", scen, "--out", tmp_path / "o"], capsys,
              "scenario 'one': field 'fault_time' 50 s is not before the horizon 0.2 s")
    _one_line(["sweep", "--n", "2", "--horizon", "0.2", "--fault-time-range", "0.1", "5", "--out", tmp_path / "o"],
              capsys, "--fault-time-range: [0.1, 5] s reaches the horizon 0.2 s")
    from asmc_jax.scenario import scenarios

    scenarios.check_fault_times(0.2, [scenarios.Scenario("healthy", fault_time=50.0)])  # no fault: nothing to act
    cfg = dataclasses_replace(tuning.load_config(data.config_path("smoke")),
                              sampling=scenarios.SamplingConfig(fault_time_range=(0.1, 100.0)))

    def reached(*a, **k):
        raise AssertionError("the batches were drawn")

    monkeypatch.setattr(tuning, "profiled_batch", reached)
    with pytest.raises(InputError, match=re.escape("tune.sampling.fault_time_range: [0.1, 100] s reaches the horizon 0.5 s")):
        gradient.prepare(cfg, None)


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


@pytest.mark.parametrize("what,argv", [("scenarios", ["validate", "--scenarios"]), ("gains", ["validate", "--gains"]),
                                       ("tune config", ["tune", "--config"])])
def test_a_key_given_twice_is_refused(tmp_path, capsys, no_work, what, argv):
    """JSON keeps the last of two equal keys silently: an input file that gives one twice is refused."""
    path = tmp_path / "twice.json"
    body = {"scenarios": '[{"name": "a", "lambda": [1, 0.5, 1], "lambda": [1, 1, 1]}]',
            "gains": '{"b": 15, "h": 0.1, "psi": 60, "sigma": 1, "b": 30}',
            "tune config": '{"seed": 1, "seed": 2}'}[what]
    path.write_text(body)
    key = {"scenarios": "lambda", "gains": "b", "tune config": "seed"}[what]
    _one_line(argv + [path, "--out", tmp_path / "o"], capsys, f"key '{key}' appears twice")


def test_only_the_papers_cases_as_it_ran_them_are_set_against_its_numbers():
    """A scenario named case1 with another plant, other gains, or another horizon is not the paper's case 1:
    reproduce compares only the paper's cases with the paper's gains on its 1 ms, 10 s set-up."""
    import dataclasses

    from asmc_jax.control import gains as gm
    from asmc_jax.experiments import reproduce
    from asmc_jax.scenario import scenarios
    from asmc_jax.sim.step import SimConfig

    paper, gains, sim = scenarios.paper_cases(), gm.paper_gains(), SimConfig()
    assert reproduce.paper_runs(paper, gains, sim) == ["case1", "case2", "case3"]
    other = [dataclasses.replace(paper[0], lam=(0.3, 0.3, 0.3))] + paper[1:]
    assert reproduce.paper_runs(other, gains, sim) == ["case2", "case3"]
    assert reproduce.paper_runs(paper, gm.paper_gains("tanh"), sim) == []
    assert reproduce.paper_runs(paper, gains, SimConfig(horizon=1.2)) == []
    assert reproduce.paper_runs([paper[2].with_interface("realistic")], gains, sim) == []
    rec = {"name": "case1", "engine": "mujoco", **{k: 1e-3 for k in reproduce.mt.METRICS}, "diverged": False}
    report = reproduce.report_markdown([rec], gains, sim, {"mujoco": 1.0}, paper_names=[])
    assert "| case1 | mujoco | ep_max (m) |" not in report and "| case1 | mujoco | 0.001 |" in report
    assert "| case1 | mujoco | ep_max (m) |" in reproduce.report_markdown([rec], gains, sim, {"mujoco": 1.0},
                                                                           paper_names=["case1"])
    lines = reproduce.summary_lines({"runs": [rec], "paper_cases": []})
    assert "no run to compare" in lines[1] and not any("case1:" in line for line in lines)
    assert "  case1: ep_max 0.001 m (90.91x, outside)" in reproduce.summary_lines({"runs": [rec],
                                                                                 "paper_cases": ["case1"]})[1]


def test_a_comparison_folder_that_cannot_be_read_is_refused_before_the_run(tmp_path, capsys, no_work):
    """tune-cmaes --compare D reads D/history.json before it runs: an empty object or a history without its
    iterations is one line naming the field, not a KeyError after the whole run."""
    compare = tmp_path / "d"
    compare.mkdir()
    for body, field in (({}, "'config'"), ({"config": {}, "n_train": 4}, "'history'"),
                        ({"config": {}, "n_train": 4, "history": [{"iteration": 0}, {"loss": 1.0}]},
                         "'history[1].iteration'")):
        (compare / "history.json").write_text(json.dumps(body))
        _one_line(["tune-cmaes", "--config", "smoke", "--compare", compare, "--out", tmp_path / "o"], capsys,
                  f"{compare / 'history.json'}: field {field} must be")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("value", ["inf", "nan", "0", "-1", "1e9"])
def test_cmaes_step_size_out_of_range_is_refused(tmp_path, capsys, no_work, value):
    _one_line(["tune-cmaes", "--config", "smoke", "--sigma0", value, "--out", tmp_path / "o"], capsys,
              "tune-cmaes.sigma0: must be a number in (0, 10]")


def test_a_chunk_larger_than_the_sweep_is_cut_to_it(tmp_path, capsys, monkeypatch):
    """sweep --chunk-size beyond --n would pad every chunk to it (1e8 scenarios: out of memory): the chunk is
    the whole sweep, said in the log."""
    import jax

    from asmc_jax.experiments import sweep

    seen = []

    def stop(out, spec, *a, **k):
        seen.append(spec.chunk_size)
        raise InputError("stopped")

    monkeypatch.setattr(sweep, "run_sweep", stop)
    capsys.readouterr()
    assert cli.main(["sweep", "--n", "2", "--chunk-size", "100000000", "--horizon", "0.1", "--out", str(tmp_path / "o")]) == 2
    n_dev = jax.device_count()
    assert seen == [-(-2 // n_dev) * n_dev]
    assert (f"sweep: --chunk-size 100000000 is more than the sweep's 2 scenarios; chunks of {seen[0]}"
            in capsys.readouterr().err)


@pytest.mark.parametrize("flags,match", [(["--dpi", "0"], "--dpi must be an integer in [20, 600], got 0"),
                                         (["--dpi", "100000"], "--dpi must be an integer in [20, 600]"),
                                         (["--speed", "1e-9"], "frames of this 20 s run; at most 20,000"),
                                         (["--fps", "inf"], "--fps and --speed must be finite numbers > 0"),
                                         (["--dpi", "600"], "a GIF of 400 frames at --dpi 600")])
def test_animate_refuses_a_clip_it_cannot_draw(tmp_path, capsys, flags, match):
    """A dpi out of range, a frame count beyond the bound (a 30 GiB allocation at --speed 1e-9) or a GIF too
    large to hold in memory is one line before anything is drawn."""
    from test_animate import _run

    run = _run(tmp_path / "r.npz", n=400, horizon=20.0)
    _one_line(["animate", run, "--out", tmp_path / "c.gif", "--fps", "20"] + flags, capsys, match)
    assert not (tmp_path / "c.gif").exists()
