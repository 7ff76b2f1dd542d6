"""Scenario files: round trip, paper cases, and the error messages."""

import json

import pytest

from asmc_jax.errors import InputError
from asmc_jax.scenario import scenarios as sc


def test_paper_cases():
    c1, c2, c3 = sc.paper_cases()
    assert (c1.lam, c1.friction_scale, c1.mass_scale) == ((1.0,) * 3, 0.0, (1.0,) * 3)
    assert c2.lam == (0.9,) * 3 and c3.lam == (0.5,) * 3
    for c in (c2, c3):
        assert c.mass_scale == c.com_scale == c.inertia_scale == (1.1,) * 3 and c.friction_scale == 1.0
    assert [s.name for s in sc.load_scenarios("paper")] == ["case1", "case2", "case3"]


def test_round_trip_and_defaults(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps([{"name": "a", "lambda": [0.7, 1, 0.3]}, {"name": "b", "friction_scale": 0}]))
    a, b = sc.load_scenarios(path)
    assert a.lam == (0.7, 1.0, 0.3) and a.mass_scale == (1.0,) * 3 and a.friction_scale == 1.0 and a.fault_time == 0.0
    assert b.lam == (1.0,) * 3 and b.friction_scale == 0.0
    out = tmp_path / "out.json"
    sc.save_scenarios([a, b], out)
    assert sc.load_scenarios(out) == [a, b]


@pytest.mark.parametrize("obj,match", [
    ({"name": "x", "lambda": [0.5, 0.5, 0.0]}, r"scenario 'x': field 'lambda' must lie in \(0, 1\]"),
    ({"name": "x", "lambda": [0.5, 1.2, 0.5]}, r"'lambda' must lie in \(0, 1\]"),
    ({"name": "x", "lambda": [0.5, 0.5]}, r"'lambda' must be a list of 3 numbers"),
    ({"name": "x", "mass_scale": [1, 0, 1]}, r"'mass_scale' must be > 0"),
    ({"name": "x", "inertia_scale": [1, 1, float("nan")]}, r"'inertia_scale' must hold 3 finite numbers"),
    ({"name": "x", "friction_scale": -0.5}, r"'friction_scale' must be >= 0"),
    ({"name": "x", "friction_scale": "high"}, r"'friction_scale' must be a finite number"),
    ({"name": "x", "fault_time": -1}, r"'fault_time' must be >= 0"),
    ({"name": "x", "lamda": [1, 1, 1]}, r"scenario 'x': unknown field\(s\) \['lamda'\]"),
])
def test_bad_scenarios_name_scenario_and_field(tmp_path, obj, match):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps([obj]).replace("NaN", "NaN"))
    with pytest.raises(InputError, match=match):
        sc.load_scenarios(path)


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        sc.load_scenarios(tmp_path / "missing.json")
    (tmp_path / "a.json").write_text("[{")
    with pytest.raises(InputError, match="not valid JSON"):
        sc.load_scenarios(tmp_path / "a.json")
    (tmp_path / "b.json").write_text("[]")
    with pytest.raises(InputError, match="non-empty JSON list"):
        sc.load_scenarios(tmp_path / "b.json")
    (tmp_path / "c.json").write_text('[{"name": "a"}, {"name": "a"}]')
    with pytest.raises(InputError, match="unique"):
        sc.load_scenarios(tmp_path / "c.json")


def test_load_is_linear_and_names_the_duplicates(tmp_path):
    """Loading time grows linearly in the number of scenarios (the per-name list.count check made it quadratic:
    26 s for 40,000), and the duplicate check still names each repeated name once, on one line.

    Judged by the ratio of the best of two timings at 40,000 and at 10,000 scenarios, not by a wall-clock
    bound: linear gives about 4, the quadratic check about 13."""
    import time

    def best_load_seconds(n):
        path = tmp_path / f"many{n}.json"
        path.write_text(json.dumps([{"name": f"s{i}"} for i in range(n)]))
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            loaded = sc.load_scenarios(path)
            times.append(time.perf_counter() - t0)
        assert [s.name for s in loaded] == [f"s{i}" for i in range(n)]
        return min(times)

    small, large = best_load_seconds(10_000), best_load_seconds(40_000)
    assert large / small < 8.0, f"40,000 scenarios took {large:.2f} s, 10,000 took {small:.2f} s"
    n = 40_000

    (tmp_path / "dup.json").write_text('[{"name": "a"}, {"name": "a"}]')
    with pytest.raises(InputError) as exc:
        sc.load_scenarios(tmp_path / "dup.json")
    assert str(exc.value) == "scenarios: names must be unique, repeated: ['a']"
    names = [f"s{i}" for i in range(n)] + ["s7", "s3", "s7"]
    (tmp_path / "dups.json").write_text(json.dumps([{"name": x} for x in names]))
    with pytest.raises(InputError) as exc:
        sc.load_scenarios(tmp_path / "dups.json")
    assert str(exc.value) == "scenarios: names must be unique, repeated: ['s3', 's7']"


def test_sampling_is_seeded_and_in_range():
    import jax

    cfg = sc.SamplingConfig(lam_lo=0.4, scale_range=(0.85, 1.15), friction_range=(0.5, 2.0), fault_time_range=(0.0, 3.0))
    a = sc.sample(jax.random.key(7), 200, cfg)
    assert sc.sample(jax.random.key(7), 10, cfg) == a[:10]  # prefix-stable: scenario i depends on (key, i) only
    assert sc.sample(jax.random.key(8), 10, cfg) != a[:10]
    lam = [x for s in a for x in s.lam]
    assert 0.4 <= min(lam) and max(lam) <= 1.0 and max(lam) - min(lam) > 0.5
    assert all(0.85 <= x <= 1.15 for s in a for x in s.mass_scale + s.com_scale + s.inertia_scale)
    assert all(0.5 <= s.friction_scale <= 2.0 and 0.0 <= s.fault_time <= 3.0 for s in a)
    assert len({s.name for s in a}) == 200


@pytest.mark.parametrize("kwargs,match", [(dict(lam_lo=0.0), "lam_lo"), (dict(scale_range=(1.2, 0.8)), "scale_range"),
                                          (dict(scale_range=(0.0, 1.0)), "scale_range"),
                                          (dict(friction_range=(-1.0, 1.0)), "friction_range")])
def test_bad_sampling_config(kwargs, match):
    with pytest.raises(InputError, match=f"sampling.{match}"):
        sc.SamplingConfig(**kwargs)


def test_sampling_slices_equal_the_full_draw():
    import jax

    full = sc.sample(jax.random.key(3), 12)
    assert sc.sample(jax.random.key(3), 5, start=7) == full[7:]
