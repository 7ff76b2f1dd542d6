"""asmc worst-case: bad input before compiling; the search's gradient against central differences (float64);
the ascent stays in the box and among feasible plants and finds worse plants than it started from;
the worst scenarios written, re-run in both engines, and found again by an independent run of the driver; the
Monte Carlo rival's worst confirmed by C MuJoCo."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax import cli
from asmc_jax.control import gains as gm
from asmc_jax.drivers import mjx
from asmc_jax.errors import InputError
from asmc_jax.plots import docs_figures
from asmc_jax.tuning import worst_case as wc
from asmc_jax.scenario import plants, scenarios
from asmc_jax.sim import demand
from asmc_jax.sim.step import SimConfig

#: One small problem for every compiled test here (one program, compiled once): the fault and the link masses
#: (6 values), the paper's gains, 1.2 s of semi-implicit Euler (the window of ep_max_after_1s is 1 to 1.2 s),
#: ideal profile. Its forward rollouts run in batches of 24 points (the search's differences at its 2 starts:
#: 2 x 2 x 6), the demand ratio in batches of 8 (the search's draws of starts: 4 x 2), each one program, so the
#: tests' own calls and the Monte Carlo draws (24) run the programs the command compiles.
SIM = SimConfig(horizon=1.2, integrator="euler")
PAPER = gm.paper_gains("sat")
ARGS = ["--gains", "paper", "--starts", "2", "--steps", "2", "--vary", "lam", "mass_scale", "--horizon", "1.2", "--integrator",
        "euler", "--profile", "ideal", "--precision", "float64", "--seed", "3", "--step-size", "0.2", "--monte-carlo", "24"]
#: The batch of the search's forward rollouts (``Problem.programs``): 2 starts x 2 directions x 6 values.
BATCH = 24


@pytest.mark.parametrize("over, message", [
    (dict(starts=0), "worst-case.starts: must be an integer >= 1, got 0"),
    (dict(steps=2.0), "worst-case.steps: must be an integer >= 1, got 2.0"),
    (dict(step_size=0.0), "worst-case.step_size: must be a finite number > 0, got 0.0"),
    (dict(margin=float("nan")), "worst-case.margin: must be a finite number > 0"),
    (dict(vary=("lam", "stiffness")), "worst-case.vary: must be distinct names among"),
    (dict(vary=()), "worst-case.vary: must be distinct names among"),
    (dict(box=(("lam", (0.5, 1.2)),)), "worst-case.box.lam: must be [lo, hi] with 0 < lo < hi <= 1, got [0.5, 1.2]"),
    (dict(vary=("friction_scale",), box=(("friction_scale", (-1.0, 2.0)),)),
     "worst-case.box.friction_scale: must be [lo, hi] with 0 <= lo < hi, got [-1.0, 2.0]"),
    (dict(fault_time=-1.0), "worst-case.fault_time: must be a finite number >= 0 s"),
    (dict(profile="lab"), "worst-case.profile"),
])
def test_bad_search_is_a_one_line_error(over, message):
    with pytest.raises(InputError) as exc:
        wc.WorstCaseSpec(**over)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_a_horizon_without_the_window_is_refused_before_compiling(mj_model):
    with pytest.raises(InputError, match="the horizon must exceed 1 s"):
        wc.Problem(mj_model, SimConfig(horizon=0.5), wc.WorstCaseSpec())


@pytest.fixture(scope="module")
def problem(mj_model):
    with jax.enable_x64(True):
        spec = wc.WorstCaseSpec(starts=2, steps=2, vary=("lam", "mass_scale"), profile="ideal", seed=3, step_size=0.2)
        yield wc.Problem(mj_model, SIM, spec, jnp.float64)


def test_gradient_matches_central_differences_float64(problem):
    """dJ/du of the forward-mode pass (the fault and the masses) against central differences of J, at two
    interior points (the 24 moved points in one batch of forward rollouts)."""
    with jax.enable_x64(True):
        u = jnp.asarray([[0.3, 0.6, 0.5, 0.2, 0.7, 0.5], [0.8, 0.2, 0.4, 0.6, 0.3, 0.9]])
        j, dj, _ = problem.value_and_grad(u, PAPER)
        eps = 1e-5
        moved = np.asarray(u)[:, None, None, :] + np.array([eps, -eps])[None, :, None, None] * np.eye(6)
        assert moved.size // 6 == BATCH
        jm = np.asarray(problem.value(jnp.asarray(moved.reshape(BATCH, 6)), PAPER)[0]).reshape(2, 2, 6)
        fd = (jm[:, 0] - jm[:, 1]) / (2 * eps)
        # J at u itself from the forward pass (u, padded to the batch with its last point)
        at = np.asarray(problem.value(jnp.concatenate([u, jnp.repeat(u[-1:], BATCH - 2, 0)]), PAPER)[0])[:2]
    np.testing.assert_allclose(np.asarray(j), at, rtol=1e-12)
    assert np.abs(np.asarray(dj) - fd).max() <= 1e-3 * np.abs(fd).max(), (np.asarray(dj), fd)


def test_demand_ratio_is_the_sweeps(problem, mj_model):
    """The search's traced demand ratio at a point equals sim.demand's for that point as a scenario."""
    with jax.enable_x64(True):
        u = np.array([[0.1, 0.9, 0.3, 0.0, 1.0, 0.6]])
        got = float(problem.ratio(jnp.asarray(np.repeat(u, 8, 0)))[0])  # the batch of the search's draws
    x = problem.point(u[0])
    s = scenarios.Scenario(name="p", lam=tuple(x[:3]), mass_scale=tuple(x[3:]), profile="ideal")
    assert got == pytest.approx(float(demand.demand(mj_model, [s], SIM)["demand_ratio"][0]), rel=1e-9)


def test_command_finds_worse_feasible_plants_and_both_engines_confirm_them(tmp_path, mj_model, capsys):
    out = tmp_path / "wc"
    assert cli.main(["worst-case", "--out", str(out)] + ARGS) == 0
    content = json.loads((out / "worst_case.json").read_text())
    lo, hi = np.r_[np.full(3, 0.3), np.full(3, 0.8)], np.r_[np.full(3, 1.0), np.full(3, 1.2)]
    for t in content["trace"]:  # projected: every iterate in the box
        pts = np.asarray(t["point"])
        assert np.all(pts >= lo - 1e-12) and np.all(pts <= hi + 1e-12)
    start_ep = content["trace"][0]["ep_max_after_1s"]
    assert all(b["demand_ratio"] <= 1.0 for b in content["best"])  # the worst feasible iterate of each start
    # the ascent found worse plants than it started from (two steps of 0.2 box widths)
    assert max(b["ep_max_after_1s"] / start_ep[b["start"]] for b in content["best"]) > 1.05
    # (steps + 1) x starts x varied values, and 2 x starts x values at each step that took differences
    rough_steps = sum("differences" in t["gradient"] for t in content["trace"])
    assert content["rollout_equivalents"] == 3 * 2 * 6 + rough_steps * 2 * 2 * 6
    written = scenarios.load_scenarios(str(out / "scenarios.json"))
    assert [s.name for s in written] == ["worst0", "worst1", "mc_worst"] and all(s.profile == "ideal" for s in written)
    worst = written[:2]
    # an independent run of the driver on the written scenarios finds what the search found (recorded, on all
    # three: the program of validate's MJX re-run)
    found = sorted(content["best"], key=lambda b: -b["ep_max_after_1s"])
    with jax.enable_x64(True):
        again, _ = mjx.simulate(mj_model, plants.plant_batch(mj_model, written, np.float64), gm.paper_gains("sat"), SIM,
                                record=True, dtype=jnp.float64)
    np.testing.assert_allclose(again["ep_max_after_1s"][:2], [b["ep_max_after_1s"] for b in found], rtol=1e-6)
    # re-run in both engines, which agree, and the findings said
    checked = json.loads((out / "validate" / "metrics.json").read_text())
    assert {r["engine"] for r in checked["runs"]} == {"mjx", "mujoco"} and checked["agreement"]["all_agree"]
    # the Monte Carlo rival: its worst is the largest of its feasible draws, and C MuJoCo, re-running that
    # plant, finds it (float64 both)
    mc = content["monte_carlo"]
    assert mc["n"] == 24 and len(mc["ep_max_after_1s"]) == 24
    feasible = [e for e, r in zip(mc["ep_max_after_1s"], mc["demand_ratio"]) if r <= 1.0]
    assert mc["n_feasible"] == len(feasible) and mc["worst"]["ep_max_after_1s"] == max(feasible)
    c_runs = {r["name"]: r for r in checked["runs"] if r["engine"] == "mujoco"}
    assert c_runs["mc_worst"]["ep_max_after_1s"] == pytest.approx(mc["worst"]["ep_max_after_1s"], rel=1e-6)
    err = capsys.readouterr().err
    assert "  worst0 (start " in err and "re-run (mujoco)" in err and "  Monte Carlo: 24 rollouts" in err
    assert "| worst0 |" in (out / "report.md").read_text()
    assert (out / "worst_case.png").stat().st_size > 10_000
    # asmc figures redraws it from the folder, with its manifest entry
    manifest = docs_figures.figures(tmp_path / "figs", worst_case=out)
    entry = manifest["files"]["worst_case_wc.png"]
    assert entry["inputs"]["worst_case.json"] == docs_figures.sha256(out / "worst_case.json")
    assert (tmp_path / "figs" / "worst_case_wc.png").stat().st_size > 10_000
