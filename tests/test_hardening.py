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
    put("config_dtype.json", json.dumps({"dtype": ["float32"]}))
    put("config_horizon.json", json.dumps({"horizon": 1e12}))
    put("config_deep.json", "{\"a\": " * 50_000 + "1" + "}" * 50_000)
    put("model_latin1.xml", b"<mujoco model=\"\xe9\"><worldbody/></mujoco>")
    put("model_unclosed.xml", "<mujoco><worldbody><body></worldbody></mujoco>")
    return out


STEPS = "at most 1,000,000 (MAX_CONTROL_STEPS)"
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
