"""The gains model (asmc_jax/control/gains.py): each law's fields, the file format, the loader, the tuning rows."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax import data
from asmc_jax import tuning as tn
from asmc_jax.control import gains as gm
from asmc_jax.errors import InputError

PAPER_JSON = {"controller": "asmc", "b": [15.0] * 3, "h": [0.1] * 3, "psi": [60.0] * 3, "sigma": [1.0] * 3,
              "saturation": "sat"}
#: Each law's defaults as its file holds them, in the order they are written.
DEFAULT_JSON = {
    "asmc": PAPER_JSON,
    "basmc": {"controller": "basmc", "b": [15.0] * 3, "h": [0.1] * 3, "psi": [60.0] * 3, "sigma": [1.0] * 3,
              "leak": [0.005] * 3, "z_floor": [0.0] * 3, "dead_zone": [0.001] * 3, "tau_max": [3.7, 0.92, 0.25],
              "backcalc": [10.0] * 3, "z_max": [None] * 3, "saturation": "sat"},
    "smc": {"controller": "smc", "b": [15.0] * 3, "h": [0.1] * 3, "sigma": [5.0, 20.0, 55.0], "saturation": "sat"},
    "ctc": {"controller": "ctc", "kp": [225.0] * 3, "kd": [30.0] * 3},
}


def _write(tmp_path, obj, name="g.json"):
    path = tmp_path / name
    path.write_text(json.dumps(obj))
    return path


def _arrays(g) -> dict:
    return {k: np.asarray(getattr(g, k)) for k in g.law.arrays}


def _same(a, b):
    assert type(a) is type(b) and a.controller == b.controller and getattr(a, "saturation", None) == getattr(b, "saturation", None)
    for k, x in _arrays(a).items():
        y = _arrays(b)[k]
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), k


@pytest.mark.parametrize("name", data.gains_names())
def test_every_committed_gains_file_round_trips(name, tmp_path):
    """Each committed file loads to exactly its numbers (absent fields: the mechanism off), and what the one
    serialiser writes loads back to the same arrays."""
    raw = json.loads(data.gains_path(name).read_text())
    g = gm.load_gains(name)
    assert g.controller == raw.get("controller", "asmc")
    for k in g.law.fields:
        expected = raw.get(k, [g.law.specs[k].absent] * 3)
        np.testing.assert_array_equal(_arrays(g)[k], [math.inf if x is None else x for x in expected])
    back = gm.load_gains(_write(tmp_path, g.to_json()), controller=g.controller)
    _same(g, back)
    assert back.to_json() == g.to_json() and list(g.to_json()) == list(g.law.keys)


@pytest.mark.parametrize("law", list(gm.LAWS))
def test_each_laws_defaults_round_trip(law, tmp_path):
    g = gm.default_gains(law)
    assert g.controller == law and isinstance(g, gm.LAWS[law].type)
    assert g.to_json() == DEFAULT_JSON[law] and list(g.to_json()) == list(DEFAULT_JSON[law])
    _same(gm.from_json(json.loads(json.dumps(g.to_json()))), g)
    _same(gm.load_gains("paper", controller=law), g)
    _same(gm.load_gains(_write(tmp_path, g.to_json()), controller=law), g)


def test_paper_names_and_constructors_agree():
    _same(gm.load_gains("paper"), gm.paper_gains())
    _same(gm.paper_gains("tanh"), gm.make_gains(15.0, 0.1, 60.0, 1.0, "tanh"))
    _same(gm.bounded_gains(), gm.make_bounded_gains(15.0, 0.1, 60.0, 1.0, 0.005, 0.0, 0.001, (3.7, 0.92, 0.25),
                                                    backcalc=10.0))
    _same(gm.default_gains("ctc"), gm.make_ctc_gains(225.0, 30.0))
    smc = gm.make_gains(15.0, 0.1, 99.0, (5.0, 20.0, 55.0), controller="smc")  # smc's psi is 0 whatever is given
    _same(smc, gm.default_gains("smc"))
    assert np.asarray(smc.psi).tobytes() == np.zeros(3).tobytes()
    assert gm.paper_gains(dtype=np.float32).b.dtype == np.float32


def test_older_formats_load_to_the_same_arrays(tmp_path):
    """No "controller": asmc; basmc without backcalc or z_max: off (0, no bound); null limits: inf."""
    old = {k: v for k, v in PAPER_JSON.items() if k != "controller"}
    _same(gm.load_gains(_write(tmp_path, old)), gm.paper_gains())
    old_b = {k: v for k, v in DEFAULT_JSON["basmc"].items() if k not in ("backcalc", "z_max")}
    g = gm.load_gains(_write(tmp_path, old_b))
    np.testing.assert_array_equal(g.backcalc, 0.0)
    assert np.all(np.isinf(g.z_max)) and g.to_json()["z_max"] == [None] * 3
    nolim = gm.make_bounded_gains(15, 0.1, 60, 1, 0, 0, 0, [1.0, None, np.inf], "tanh")
    path = _write(tmp_path, nolim.to_json())
    assert json.loads(path.read_text())["tau_max"] == [1.0, None, None]
    back = gm.load_gains(path, controller="basmc")
    _same(back, nolim)
    assert np.isinf(np.asarray(back.tau_max)[1])


def _bad_cases():
    """(law, file, expected message) for every field of every law: a bad entry, a wrong length, left out."""
    cases = []
    for name, law in gm.LAWS.items():
        good = DEFAULT_JSON[name]
        for k, f in law.specs.items():
            bad = -1.0 if f.zero else 0.0
            cases.append((name, {**good, k: [1.0, bad, 1.0]}, rf"\.{k}: every entry must be {_re(f.allowed())}, got "))
            cases.append((name, {**good, k: [1.0, math.nan, 1.0]}, rf"\.{k}: every entry must be {_re(f.allowed())}"))
            listed = "3 numbers \\(null: no limit\\)" if f.limit else "3 numbers"
            cases.append((name, {**good, k: [1.0, 1.0]}, rf"\.{k}: must be a list of {listed}, got "))
            if not f.limit:
                cases.append((name, {**good, k: [1.0, None, 1.0]}, rf"\.{k}: must be a list of 3 numbers, got "))
            if f.absent is None:
                cases.append((name, {kk: v for kk, v in good.items() if kk != k}, rf"missing field\(s\) \['{k}'\]"))
        cases.append((name, {**good, "gamma": 1}, r"unknown field\(s\) \['gamma'\]"))
        if law.saturated:
            cases.append((name, {**good, "saturation": "sign"}, r"\.saturation: must be one of \['sat', 'tanh'\]"))
    cases.append(("asmc", {**PAPER_JSON, "controller": "pid"}, r"\.controller: must be one of \['asmc', 'basmc'"))
    cases.append(("ctc", {**DEFAULT_JSON["ctc"], "saturation": "sat"}, r"unknown field\(s\) \['saturation'\]"))
    cases.append(("smc", {**DEFAULT_JSON["smc"], "psi": [1.0] * 3}, r"unknown field\(s\) \['psi'\]"))
    return cases


def _re(text):
    return text.replace("(", r"\(").replace(")", r"\)")


@pytest.mark.parametrize("law,obj,match", _bad_cases())
def test_each_bad_field_is_one_line_naming_it(tmp_path, law, obj, match):
    path = _write(tmp_path, obj, "bad.json")
    with pytest.raises(InputError, match=match) as err:
        gm.load_gains(path)
    assert "\n" not in str(err.value) and str(err.value).startswith("gains bad.json")


def test_loader_sources_and_their_errors(tmp_path, monkeypatch):
    with pytest.raises(InputError, match=r"gains: 'nosuch' is neither a file nor a gains name \(one of paper, "):
        gm.load_gains("nosuch")
    with pytest.raises(InputError, match=r"^controller: must be one of"):
        gm.load_gains("paper", controller="pid")
    with pytest.raises(InputError, match=r"field 'controller' is 'asmc' \(default 'asmc'\), but --controller ctc"):
        gm.load_gains("tuned", controller="ctc")
    with pytest.raises(InputError, match=r"^gains: must be a JSON object with keys \['controller', 'b'"):
        gm.from_json([1, 2, 3])
    # an existing file of a committed name wins over the committed one
    (tmp_path / "tuned").write_text(json.dumps(DEFAULT_JSON["ctc"]))
    monkeypatch.chdir(tmp_path)
    assert gm.load_gains("tuned").controller == "ctc"


def test_gains_are_pytrees_with_the_law_and_saturation_static():
    for name, n in (("asmc", 4), ("smc", 4), ("basmc", 10), ("ctc", 2)):
        g = gm.default_gains(name, saturation="tanh")
        leaves, treedef = jax.tree_util.tree_flatten(g)
        assert len(leaves) == n
        back = jax.tree_util.tree_unflatten(treedef, leaves)
        assert back.controller == name and getattr(back, "saturation", "tanh") == "tanh"
    # one compilation per law and saturation, any values
    traces = []

    @jax.jit
    def f(g):
        traces.append(g.controller)
        return jnp.sum(g.b)

    f(gm.paper_gains())
    f(gm.make_gains(20.0, 0.2, 30.0, 2.0))
    f(gm.default_gains("smc"))
    assert traces == ["asmc", "smc"]


def test_the_tuning_space_rows_come_from_the_model():
    assert tn.TUNED_FIELDS == {"asmc": ("b", "h", "psi", "sigma"),
                               "basmc": ("b", "h", "psi", "sigma", "leak", "dead_zone", "backcalc"),
                               "smc": ("b", "h", "sigma")}
    for name, fields in tn.TUNED_FIELDS.items():
        law = gm.LAWS[name]
        assert fields == tuple(k for k, f in law.specs.items() if f.tuned)
        assert set(law.held) == set(law.fields) - set(fields)
        space = tn.GainSpace.from_ranges(tn.DEFAULT_RANGES, name)
        assert space.controller == name and space.fields == fields and space.lo.shape == (len(fields), 3)
        d = gm.default_gains(name, saturation="tanh")
        theta = tn.theta_from_gains(d)
        np.testing.assert_array_equal(theta, np.log([np.asarray(getattr(d, k), np.float64) for k in fields]))
        traced = space.gains(jnp.asarray(theta))
        assert type(traced) is law.type and traced.controller == name and traced.saturation == "tanh"
        for k in law.held:  # the held fields at the law's defaults
            np.testing.assert_array_equal(getattr(traced, k), np.asarray(getattr(d, k), np.float32))
        g = space.gains_json(theta)
        assert g == tn.gains_json(theta, "tanh", name) and list(g) == list(law.keys) and g["controller"] == name
        back = gm.from_json(g)  # exp(log(x)) is x to a few ulps
        assert back.controller == name and back.saturation == "tanh"
        for k in law.fields:
            np.testing.assert_allclose(getattr(back, k), getattr(d, k), rtol=1e-14)
    assert np.all(np.asarray(tn.gains_from_theta(jnp.zeros((3, 3)), controller="smc").psi) == 0)


def test_a_theta_is_read_under_its_named_law_only():
    theta = tn.theta_from_gains(gm.bounded_gains())
    assert theta.shape == (7, 3)
    with pytest.raises(ValueError, match=r"theta: 7 rows, but controller 'asmc' tunes 4 \(b, h, psi, sigma\)"):
        tn.gains_json(theta)
    with pytest.raises(ValueError, match=r"controller: must be one of \['asmc', 'basmc', 'smc'\]"):
        tn.gains_from_theta(jnp.zeros((2, 3)), controller="ctc")
    # a dict of gains is asmc's unless it names its law (as a file without "controller" is)
    d = DEFAULT_JSON["basmc"]
    assert tn.theta_from_gains({k: v for k, v in d.items() if k != "controller"}).shape == (4, 3)
    assert tn.theta_from_gains(d).shape == (7, 3)


def test_tuner_initial_gains_from_the_loader(tmp_path):
    cfg = tn.TuneConfig(initial_gains="tuned")
    raw = json.loads(data.gains_path("tuned").read_text())
    assert cfg.initial_gains == {k: raw[k] for k in ("b", "h", "psi", "sigma")}
    b = tn.TuneConfig(controller="basmc", initial_gains="paper")
    assert b.initial_gains == tn.TuneConfig(controller="basmc").initial_gains
    other = _write(tmp_path, {**DEFAULT_JSON["basmc"], "tau_max": [1.0, 1.0, 1.0]})
    with pytest.raises(InputError, match=r"tune.initial_gains: .* has tau_max = \[1.0, 1.0, 1.0\], but the tuner holds"):
        tn.TuneConfig(controller="basmc", initial_gains=str(other))
    with pytest.raises(InputError, match=r"^tune.initial_gains: gains tuned.json: field 'controller' is 'asmc'"):
        tn.TuneConfig(controller="basmc", initial_gains="tuned")
