"""``asmc worst-case``: the faults and plant errors inside a box that hurt a gains set most, found by gradient
ascent through the MJX rollout (``tuning.worst_case``), then re-run in MJX and C MuJoCo."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from asmc_jax.commands import arguments as a
from asmc_jax.drivers.mjx import DTYPES
from asmc_jax.errors import InputError
from asmc_jax.experiments import validate
from asmc_jax.tuning import worst_case as wc
from asmc_jax.io import write_json_atomic, write_text_atomic
from asmc_jax.model import robot
from asmc_jax.scenario import scenarios

COMMAND = "worst-case"
HELP = "the feasible faults and plant errors that hurt a gains set most, by gradient ascent through the rollout"
DESCRIPTION = """\
Searches the box of faults and plant errors a user must tolerate (by default the
sweep's: lambda_i in [0.3, 1], mass scales in [0.8, 1.2], friction scale in
[0, 2]) for the plants on which these gains track worst: projected Adam ascent
on log ep_max_after_1s from --starts random points at once (vmapped), with
forward-mode gradients through the MJX rollout. Only plants that the drives
can physically track count (demand ratio <= --margin): the search says where
these gains fail, not where any controller must. The worst point of each
start is written to scenarios.json (the format of --scenarios) and to
worst_case.json with the search's trace, then re-run in MJX and in C MuJoCo
(validate/: metrics.json, report.md and the series, both engines) and
reported in report.md and worst_case.png (each start's ep_max after 1 s per
step, the worst start's path through the box, the worst run's error and
torques in both engines). Each step costs about one rollout per varied value
and start. Where a start's tangent is rough (non-finite, or steeper than a
slope of 1000 per box width: a chattering loop's chaotic sensitivity), central
differences at --smoothing replace it, at two rollouts per value.

--monte-carlo N draws N plants uniformly from the same box and runs each once
(one rollout each): the search's rival at equal cost when N is the search's
rollout-equivalents (printed at the start). Its worst feasible draw is re-run
in both engines beside the search's, and written to scenarios.json with them,
as mc_worst."""
EXAMPLE = "asmc worst-case --gains basmc_hybrid --starts 8 --steps 10 --horizon 10"


def add_arguments(parser) -> None:
    d = wc.WorstCaseSpec()
    a.add_out(parser, COMMAND, "worst_case.json, scenarios.json, report.md, validate/")
    a.add_gains(parser)
    a.add_controller(parser)
    parser.add_argument("--starts", type=int, default=d.starts, metavar="N", help="starts searched at once")
    parser.add_argument("--steps", type=int, default=d.steps, metavar="N", help="ascent steps")
    parser.add_argument("--step-size", type=float, default=d.step_size, metavar="X",
                        help="Adam's step, as a fraction of each value's box width")
    a.add_seed(parser, d.seed, "PRNG seed of the starts")
    parser.add_argument("--vary", nargs="+", choices=tuple(wc.SIZES), default=list(d.vary),
                        help="the scenario values searched (the others stay at 1)")
    parser.add_argument("--lam-range", type=float, nargs=2, default=list(wc.DEFAULT_BOX["lam"]), metavar=("LO", "HI"),
                        help="the box of every lambda_i")
    parser.add_argument("--scale-range", type=float, nargs=2, default=list(wc.DEFAULT_BOX["mass_scale"]),
                        metavar=("LO", "HI"), help="the box of every varied scale (mass, com, inertia)")
    parser.add_argument("--friction-range", type=float, nargs=2, default=list(wc.DEFAULT_BOX["friction_scale"]),
                        metavar=("LO", "HI"), help="the box of the friction scale")
    parser.add_argument("--margin", type=float, default=d.margin, metavar="R",
                        help="the largest demand ratio a plant may have (1: its drives can just follow the path)")
    parser.add_argument("--fault-time", type=float, default=d.fault_time, metavar="S",
                        help="when the fault starts, s (0: a constant fault); not searched")
    a.add_profile(parser, "searched scenario")
    parser.add_argument("--monte-carlo", type=int, default=0, metavar="N",
                        help="also draw N plants uniformly from the box, one rollout each, and compare their worst "
                             "feasible one with the search's (0: off)")
    parser.add_argument("--chunk", type=int, default=wc.MONTE_CARLO_CHUNK, metavar="N",
                        help="Monte Carlo draws per compiled call (on a GPU: as many as fit, it is latency-bound)")
    parser.add_argument("--smoothing", type=float, default=d.smoothing, metavar="X",
                        help="half-step of the central differences that replace a rough start's tangent, as a "
                             "fraction of each value's box width")
    parser.add_argument("--no-figures", action="store_true", help="skip worst_case.png")
    parser.add_argument("--engine", choices=("both", "mjx"), default="both",
                        help="re-run the worst scenarios in both engines, or in MJX only")
    a.add_precision(parser, "float32", "the search and the MJX re-run (C MuJoCo is always float64)")
    a.add_sim(parser)


def main(args) -> int:
    sim = a.sim_from_args(args)
    box = (("lam", tuple(args.lam_range)), ("mass_scale", tuple(args.scale_range)),
           ("com_scale", tuple(args.scale_range)), ("inertia_scale", tuple(args.scale_range)),
           ("friction_scale", tuple(args.friction_range)))
    spec = wc.WorstCaseSpec(starts=args.starts, steps=args.steps, step_size=args.step_size, seed=args.seed,
                            vary=tuple(args.vary), box=box, margin=args.margin, fault_time=args.fault_time, smoothing=args.smoothing,
                            profile=args.profile or wc.WorstCaseSpec.profile)
    if isinstance(args.monte_carlo, bool) or args.monte_carlo < 0:
        raise InputError(f"worst-case.monte_carlo: must be an integer >= 0, got {args.monte_carlo}")
    if args.fault_time >= sim.horizon:
        raise InputError(f"worst-case.fault_time: must be before the horizon {sim.horizon:g} s, got {args.fault_time:g}")
    gains = a.gains_from_args(args)
    model = robot.load_model(args.model)
    out = Path(args.out)
    d = spec.bounds()[0].size
    forward, differenced = spec.step_cost()
    a.log(f"worst-case: {spec.starts} starts x {spec.steps} steps over {d} values ({', '.join(spec.vary)}), "
          f"{sim.horizon:g} s each, {spec.profile} profile: about {(spec.steps + 1) * forward:,} "
          f"rollout-equivalents, up to {spec.steps * differenced:,} more where tangents are rough; "
          "compiling the forward-mode rollout...")
    start = time.perf_counter()
    dtype = DTYPES[args.precision]
    with jax.enable_x64(args.precision == "float64"):
        problem = wc.Problem(model, sim, spec, dtype)
        result = wc.search(problem, gains, log=a.log)
        result["wall_s"] = time.perf_counter() - start
        mc = None
        if args.monte_carlo:
            a.log(f"worst-case: Monte Carlo: {args.monte_carlo:,} plants drawn uniformly from the box, one rollout each")
            t_mc = time.perf_counter()
            mc = wc.monte_carlo(problem, gains, args.monte_carlo, jax.random.fold_in(jax.random.key(spec.seed), 1),
                                log=a.log, chunk=args.chunk)
            mc["wall_s"] = time.perf_counter() - t_mc
    worst = wc.worst_scenarios(result, spec)
    if not worst:
        raise InputError("worst-case: no start kept a feasible iterate (every one left the margin)")
    rerun = worst + ([wc.scenario_at(spec, mc["worst"]["point"], "mc_worst")] if mc and mc["worst"] else [])
    out.mkdir(parents=True, exist_ok=True)
    scenarios.save_scenarios(rerun, out / "scenarios.json")
    content = {"spec": spec.to_json(), "sim": sim.to_json(), "gains": gains.to_json(), "command": a.command_line(),
               "precision": args.precision, **result, "worst": [s.to_json() for s in worst], "monte_carlo": mc,
               "rerun": []}
    write_json_atomic(out / "worst_case.json", content)  # the search kept, whatever becomes of the re-run
    a.log(f"worst-case: searched in {result['wall_s']:.0f} s; re-running the {len(worst)} worst in "
          + ("MJX and C MuJoCo" if args.engine == "both" else "MJX"))
    # MJX at the search's precision: a process that traced MJX's RK4 step in one precision cannot lower it in
    # the other (its cached tril), and the re-run is to confirm what the search saw
    checked = validate.validate(out / "validate", model, rerun, gains, sim, engine=args.engine, precision=args.precision,
                                save_series=True, log=a.log)
    content["rerun"] = checked["runs"]
    write_json_atomic(out / "worst_case.json", content)
    write_text_atomic(out / "report.md", report(content))
    wrote = ["worst_case.json", "scenarios.json", "report.md", "validate/"]
    if not args.no_figures:
        from asmc_jax.plots import worst_case as wc_plots  # deferred: matplotlib loads only when a figure is drawn

        wc_plots.worst_case_figure(content, out / "validate", out / "worst_case.png")
        wrote.append("worst_case.png")
    for line in findings(content):
        a.log(line)
    a.log(f"wrote {out}/" + ", ".join(wrote))
    return 0


def _rerun(content: dict, engine: str) -> dict:
    return {r["name"]: r for r in content["rerun"] if r["engine"] == engine}


def findings(content: dict) -> list[str]:
    """Per worst scenario: where the search started and what it reached, and the re-run's ep_max_after_1s."""
    trace, lines = content["trace"], []
    c, m = _rerun(content, "mujoco"), _rerun(content, "mjx")
    order = wc.ranked(content)
    for k, b in enumerate(order):
        name = f"worst{k}"
        first = trace[0]["ep_max_after_1s"][b["start"]]
        again = c.get(name) or m.get(name)
        lines.append(f"  {name} (start {b['start']}, step {b['step']}): ep_max_after_1s {first * 1e3:.3g} -> "
                     f"{b['ep_max_after_1s'] * 1e3:.3g} mm in the search, {again['ep_max_after_1s'] * 1e3:.3g} mm "
                     f"re-run ({again['engine']}), demand ratio {b['demand_ratio']:.2f}"
                     + (", lost" if again["lost"] else ""))
    lines += monte_carlo_lines(content)
    return lines


def monte_carlo_lines(content: dict) -> list[str]:
    """The Monte Carlo rival against the search: cost and the worst feasible plant of each."""
    mc = content.get("monte_carlo")
    if not mc:
        return []
    found = max((b["ep_max_after_1s"] for b in content["best"] if b is not None), default=float("nan"))
    eps = np.asarray(mc["ep_max_after_1s"])
    feasible = np.asarray(mc["demand_ratio"]) <= content["spec"]["margin"]
    ok = eps[feasible & np.isfinite(eps)]
    if mc["worst"] is None:
        return [f"  Monte Carlo: none of {mc['n']:,} draws feasible and finite"]
    again = _rerun(content, "mujoco").get("mc_worst") or _rerun(content, "mjx").get("mc_worst")
    rerun = f", {again['ep_max_after_1s'] * 1e3:.3g} mm re-run ({again['engine']})" if again else ""
    return [f"  Monte Carlo: {mc['n']:,} rollouts ({mc['n_feasible']:,} feasible, {mc['n_diverged']} diverged): worst "
            f"{mc['worst']['ep_max_after_1s'] * 1e3:.3g} mm{rerun}, p99 {np.percentile(ok, 99) * 1e3:.3g} mm, median "
            f"{np.median(ok) * 1e3:.3g} mm; the search: {found * 1e3:.3g} mm in {content['rollout_equivalents']:,} "
            "rollout-equivalents"]


def report(content: dict) -> str:
    """report.md: the search, the worst point of each start and its re-run in both engines."""
    spec, trace = content["spec"], content["trace"]
    c, m = _rerun(content, "mujoco"), _rerun(content, "mjx")
    lines = ["# asmc worst-case", "", f"Command: `{content['command']}`. Gains `{content['gains']}`.", "",
             f"{spec['starts']} starts x {spec['steps']} steps of projected Adam (step {spec['step_size']:g} of each box "
             f"width) on log ep_max_after_1s over {', '.join(spec['vary'])} in the box {spec['box']}, demand ratio <= "
             f"{spec['margin']:g}; {spec['profile']} profile, fault from {spec['fault_time']:g} s, "
             f"{content['sim']['horizon']:g} s runs; {content['rollout_equivalents']:,} rollout-equivalents in "
             f"{content['wall_s']:.0f} s.", "",
             "| scenario | start | step | ep_max after 1 s at the start (mm) | found (mm) | MJX re-run (mm) | C MuJoCo (mm) | "
             "lost (C) | demand ratio | lambda | friction scale |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    order = wc.ranked(content)
    cell = lambda r: "–" if r is None else f"{r['ep_max_after_1s'] * 1e3:.3g}"  # noqa: E731
    for k, (b, s) in enumerate(zip(order, content["worst"])):
        name = f"worst{k}"
        lost = "–" if name not in c else ("**yes**" if c[name]["lost"] else "no")
        lines.append(f"| {name} | {b['start']} | {b['step']} | {trace[0]['ep_max_after_1s'][b['start']] * 1e3:.3g} | "
                     f"{b['ep_max_after_1s'] * 1e3:.3g} | {cell(m.get(name))} | {cell(c.get(name))} | {lost} | "
                     f"{b['demand_ratio']:.2f} | {', '.join(f'{x:.2f}' for x in s['lambda'])} | {s['friction_scale']:.2f} |")
    eps = np.array([t["ep_max_after_1s"] for t in trace]) * 1e3
    lines += ["", "## The search, per step (ep_max after 1 s, mm)", "",
              "| step | " + " | ".join(f"start {i}" for i in range(eps.shape[1])) + " |",
              "|---|" + "---|" * eps.shape[1]]
    lines += [f"| {t['step']} | " + " | ".join(f"{x:.3g}" for x in row) + " |" for t, row in zip(trace, eps)]
    mc = monte_carlo_lines(content)
    if mc:
        lines += ["", "## Against Monte Carlo in the same box", "", mc[0].strip(), ""]
        if content["monte_carlo"]["worst"] is not None:
            lines.append(f"The Monte Carlo worst (`mc_worst`, demand ratio "
                         f"{content['monte_carlo']['worst']['demand_ratio']:.2f}) is re-run in validate/ beside the search's.")
    return "\n".join(lines) + "\n"
