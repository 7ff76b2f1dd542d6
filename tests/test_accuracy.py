"""``asmc accuracy``: the statistics, differences and choice against NumPy computed here, and one tiny run
whose float64 reference agrees with the C engine and whose float32 twin of it is within round-off."""

import json

import numpy as np
import pytest

from asmc_jax.control import gains as gm
from asmc_jax.errors import InputError
from asmc_jax.experiments import accuracy as acc
from asmc_jax.sim import metrics as mt


def _result(rng, n, diverged=()):
    res = {m: rng.uniform(1.0, 2.0, n) for m in acc.STAT_METRICS}
    res["diverged"] = np.zeros(n, bool)
    res["diverged"][list(diverged)] = True
    res["lost"] = res["ep_max_after_1s"] > 1.9
    return res


def test_statistics_follow_the_sweep_rules():
    rng = np.random.default_rng(0)
    res = _result(rng, 50, diverged=(3, 7))
    res["iae_p"][5] = np.nan  # a missing value is left out, as in the sweep's summary
    ok = ~res["diverged"]
    stats = acc.statistics(res)
    for m in acc.STAT_METRICS:
        vals = res[m][ok & np.isfinite(res[m])]
        for p in (50, 90, 99):
            assert stats[f"{m}_p{p}"] == np.percentile(vals, p)
    assert stats["lost"] == int(res["lost"].sum()) and stats["diverged"] == 2
    assert list(stats) == acc.stat_keys()


def test_relative_differences_are_signed_with_floors():
    ref = {k: 2.0 for k in acc.stat_keys()}
    ref.update(lost=0, diverged=4, iae_p_p50=1e-12)
    val = dict(ref, ep_max_after_1s_p90=1.9, lost=1, diverged=5, iae_p_p50=3e-12, tau_tv_p99=float("nan"))
    rel = acc.relative_differences(val, ref)
    assert rel["ep_max_after_1s_p90"] == pytest.approx(-0.05)
    assert rel["lost"] == 1.0  # a count against at least 1
    assert rel["diverged"] == pytest.approx(0.25)
    assert rel["iae_p_p50"] == pytest.approx(2e-12 / mt.ROUNDOFF_FLOOR["iae_p"])  # against the round-off floor
    assert rel["tau_tv_p99"] == np.inf and rel["tau_rms_p50"] == 0.0


def _row(setting, profile, run_s, **rel):
    return {"setting": setting, "label": setting, "profile": profile, "run_s": run_s,
            "rel": {k: rel.get(k, 0.0) for k in acc.stat_keys()}}


def test_the_cheapest_setting_within_tolerance_is_chosen():
    rows = [_row("a", "ideal", 5.0), _row("a", "realistic", 5.0),
            _row("b", "ideal", 1.0), _row("b", "realistic", 1.0, tau_tv_p99=0.03),  # cheapest, one profile out
            _row("c", "ideal", 3.0, iae_p_p50=-0.019), _row("c", "realistic", 3.0)]
    out = acc.assess(rows)
    assert out["chosen"] == "c" and out["deciding"] is None
    by = {s["setting"]: s for s in out["settings"]}
    assert not by["b"]["passed"] and by["b"]["failing"] == ["realistic tau_tv_p99"]
    assert by["b"]["worst_stat"] == "realistic tau_tv_p99" and by["c"]["run_s"] == 6.0


def test_where_none_passes_the_most_common_failure_decides():
    rows = [_row("a", "ideal", 1.0, lost=1.0, tau_tv_p99=0.5), _row("b", "ideal", 2.0, lost=0.5),
            _row("c", "ideal", 3.0, tau_tv_p99=0.03, lost=-1.0)]
    out = acc.assess(rows)
    assert out["chosen"] is None and out["deciding"] == "ideal lost"


def test_statistics_the_reference_does_not_reproduce_at_the_precision_are_left_out():
    rows = [_row("ref", "ideal", 9.0), _row("ref", "realistic", 9.0, tau_rms_p90=-0.2, lost=0.05),
            _row("a", "ideal", 1.0, tau_rms_p90=0.03), _row("a", "realistic", 1.0, tau_rms_p90=0.4, lost=-0.1),
            _row("b", "ideal", 2.0), _row("b", "realistic", 2.0, tau_rms_p90=0.5, iae_p_p50=0.021)]
    excluded = acc.unreproducible(rows, "ref")
    assert excluded == {"ideal": [], "realistic": ["tau_rms_p90", "lost"]}
    out = acc.assess(rows, excluded=excluded)
    by = {s["setting"]: s for s in out["settings"]}
    assert by["a"]["failing"] == ["ideal tau_rms_p90"]  # judged on the ideal profile, where it is reproducible
    assert by["b"]["failing"] == ["realistic iae_p_p50"] and by["ref"]["passed"]
    assert out["chosen"] == "ref" and out["excluded"] == excluded
    floor = acc.assess(rows, excluded=excluded, floor="ref")  # the reference's own twin is never chosen
    assert floor["chosen"] is None and floor["deciding"] == "ideal tau_rms_p90"  # one each: the larger deviation


@pytest.mark.parametrize("text,match", [("rk4:2:implicit", "needs integrator"), ("euler:x:split", "INTEGRATOR:SUBSTEPS"),
                                        ("rk5:2:split", "sim.integrator"), ("euler:0:split", "physics_substeps")])
def test_bad_settings_are_one_line_errors(text, match):
    with pytest.raises(InputError, match=match):
        acc.Setting.parse(text)


def test_tiny_run_reference_matches_c_engine_and_float32_twin(tmp_path, mj_model, monkeypatch):
    """The float64 reference (MJX) against C MuJoCo on the same scenarios, statistic by statistic; the same
    setting in float32 within round-off of it (the float32 floor, never itself chosen). Implicit friction at the Table 2
    level (friction_scale 1): with split friction at 1 ms, or twice the friction, the engines' round-off
    grows at the stiff Coulomb term's stick-slip transitions to ~0.4% of tau_tv (tests/test_mujoco_c.py).
    Then the folder as a run folder: refused without --resume, every part reused on --resume (nothing
    runs), another seed refused naming the field before anything runs."""
    from asmc_jax.drivers import mujoco_c
    from asmc_jax.scenario.scenarios import SamplingConfig
    from asmc_jax.sim.step import SimConfig

    base = SimConfig(horizon=1.1)
    setting, sampling = "euler:1:implicit", SamplingConfig(friction_range=(1.0, 1.0))
    rec = acc.accuracy(tmp_path, mj_model, base, gm.paper_gains(), n=3, seed=5, sampling=sampling, profiles=("ideal",),
                       settings=(setting,), reference=setting, log=lambda m: None, command="test")
    pb = acc.draw_plants(mj_model, 3, 5, sampling, "ideal", np.float64)
    c_res, _ = mujoco_c.simulate(mj_model, pb, gm.paper_gains(), acc.Setting.parse(setting).sim(base))
    c_stats = acc.statistics(c_res)
    # 1e-4: round-off differences of the engines, grown over 1.1 s of the semi-implicit Euler loop at 1 ms
    # (seen: 1.3e-5 on ep_max_after_1s)
    for k, v in rec["reference"][0]["stats"].items():
        assert v == pytest.approx(c_stats[k], rel=1e-4, abs=1e-12), k
    # float32 against float64: round-off, except in tau_tv, the torque's total variation, where the
    # controller's switching amplifies it (seen on the median of these 3 runs: 1.4% with MJX's dense mass
    # matrix, 3.2% with the sparse one; 5e-5 at most elsewhere)
    rel = rec["rows"][0]["rel"]
    assert max(abs(v) for k, v in rel.items() if not k.startswith("tau_tv")) < 1e-4
    # what the reference's own twin does not reproduce within the tolerance is left out of the judgement,
    # only that, and here only tau_tv; the twin sets the float32 floor and is no candidate
    outside = [k for k, v in rel.items() if abs(v) > acc.TOLERANCE]
    assert all(k.startswith("tau_tv") for k in outside)
    assert rec["floor"] == setting and rec["excluded"] == {"ideal": outside} and rec["chosen"] is None
    on_disk = json.loads((tmp_path / "accuracy.json").read_text())
    text = (tmp_path / "accuracy.md").read_text()
    assert on_disk["floor"] == setting and "| euler 1 ms implicit | ideal | 1 (1) |" in text and "the floor" in text
    with np.load(tmp_path / "metrics.npz") as z:
        np.testing.assert_array_equal(z[f"ideal/{setting}/float64/iae_p"] > 0, True)
    kw = dict(n=3, sampling=sampling, profiles=("ideal",), settings=(setting,), reference=setting, log=lambda m: None,
              command="test")
    with pytest.raises(InputError, match=r"already holds a run \(2 of 2 runs in parts/\); pass --resume"):
        acc.accuracy(tmp_path, mj_model, base, gm.paper_gains(), seed=5, **kw)
    monkeypatch.setattr(acc, "run_setting", lambda *a: pytest.fail("a finished part ran again"))
    acc.accuracy(tmp_path, mj_model, base, gm.paper_gains(), seed=5, resume=True, **kw)
    again = json.loads((tmp_path / "accuracy.json").read_text())
    assert {k: v for k, v in again.items() if k != "commit"} == {k: v for k, v in on_disk.items() if k != "commit"}
    with pytest.raises(InputError, match=r"belongs to another run \(made with another configuration: differs in seed\)"):
        acc.accuracy(tmp_path, mj_model, base, gm.paper_gains(), seed=6, resume=True, **kw)
