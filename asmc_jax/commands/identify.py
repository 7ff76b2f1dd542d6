"""``asmc identify``: how much torque each drive has lost, and since when, fitted to a logged run
(``experiments.identify``)."""

from __future__ import annotations

import time
from pathlib import Path

import jax

from asmc_jax.commands import arguments as a
from asmc_jax.errors import InputError
from asmc_jax.experiments import identify as idn
from asmc_jax.io import read_json_input, write_json_atomic, write_text_atomic
from asmc_jax.model import robot
from asmc_jax.plots.identify import identify_figure
from asmc_jax.scenario import scenarios
from asmc_jax.scenario.scenarios import Scenario, ScenarioError

COMMAND = "identify"
HELP = "the torque each drive has lost (lambda), the fault's onset and the friction, fitted to a logged run"
DESCRIPTION = """\
Fits the fault lambda_i of each drive, the time the fault began, the friction
scale and the links' mass, centre-of-mass and inertia scales (within the
nominal model's declared tolerance, --plant-tolerance) so that the simulated
plant, driven by the logged torque commands through the declared interface
profile, reproduces the logged joint angles. Reads only what a real controller logs:
the sample times, the measured joint angles and the commanded torques.

LOG is a run saved by 'asmc validate --save-series' or 'asmc reproduce' (its
t, q_meas and tau_c), an .npz with arrays t (n,), q (n, 3) rad and tau (n, 3)
N m, or a CSV with the header t,q1,q2,q3,tau1,tau2,tau3. The interface profile
is the log's own (a saved run records it), else --profile, else ideal;
--interface FILE gives it in full (a JSON object with "profile" and any
interface field of the scenario format).

Writes identified.json (a scenario file: 'asmc validate --scenarios' and tune
configs read it), identify.json (estimates, 95% intervals, identifiability,
the fit), report.md and identify.png (measured against re-simulated angles).
A log to try it on: asmc validate --scenarios my_fault.json --engine mujoco
--profile realistic --save-series --out runs/log. See docs/identify.md for the
method and what it cannot see."""
EXAMPLE = "asmc identify runs/log/my_fault_mujoco.npz --out runs/identify"


def add_arguments(parser) -> None:
    d = idn.IdentifySpec()
    parser.add_argument("log", metavar="LOG", help="the log: a saved run (.npz), an .npz of t, q, tau, or a CSV")
    a.add_out(parser, COMMAND, "identified.json, identify.json, report.md, identify.png")
    parser.add_argument("--profile", choices=a.profile_names(), default=None,
                        help="the interface profile the log was recorded under; without it the log's own, else ideal")
    parser.add_argument("--interface", default=None, metavar="FILE",
                        help="the interface in full: a JSON object with 'profile' and interface fields "
                             "(delay_steps, torque_limit, actuator_time_constant, ...)")
    parser.add_argument("--start", type=float, default=None, metavar="S", help="use the log from this time on, s")
    parser.add_argument("--end", type=float, default=None, metavar="S", help="use the log up to this time, s")
    parser.add_argument("--window", type=float, default=d.window, metavar="S",
                        help="window length, s: each window restarts the simulation from its own fitted state")
    parser.add_argument("--plant-tolerance", type=float, default=d.plant_tolerance, metavar="F",
                        help="how far each link's mass, centre-of-mass and inertia scale may be from the nominal "
                             "model, relative (a prior of uniform 1 +- F); 0 takes the nominal plant as exact")
    parser.add_argument("--onset", default="search", metavar="search|S",
                        help="the fault's onset: searched, or a time in s from the start of the (cut) log")
    parser.add_argument("--iterations", type=int, default=d.iterations, metavar="N",
                        help="most Levenberg-Marquardt steps")
    a.add_precision(parser, "float64", "the windows' simulation and its Jacobian")
    a.add_sim(parser, horizon=False)


def declared_profile(args, name: str) -> Scenario | None:
    """The interface the user declares (--interface, else --profile), as a scenario holding only it; None: the log's."""
    if args.interface is not None:
        obj = read_json_input(Path(args.interface), "interface", ScenarioError)
        if not isinstance(obj, dict):
            raise ScenarioError(f"interface: {args.interface} must hold a JSON object of interface fields")
        bad = sorted(set(obj) - set(scenarios.INTERFACE_FIELDS))
        if bad:
            raise ScenarioError(f"interface: unknown field(s) {bad}; allowed: {list(scenarios.INTERFACE_FIELDS)}")
        return Scenario.from_json({"name": name, **obj})
    if args.profile is not None:
        return Scenario(name=name, profile=args.profile)
    return None


def main(args) -> int:
    onset = args.onset
    if onset != "search":
        try:
            onset = float(onset)
        except ValueError:
            raise InputError(f"identify --onset: must be 'search' or a time in s, got {args.onset!r}") from None
    spec = idn.IdentifySpec(window=args.window, plant_tolerance=args.plant_tolerance, onset=onset,
                            iterations=args.iterations)
    sim = a.sim_from_args(args)
    log = idn.read_log(args.log, declared_profile(args, Path(args.log).stem))
    if args.start is not None or args.end is not None:
        log = log.cut(args.start, args.end)
    model = robot.load_model(args.model)
    out = Path(args.out)
    a.log(f"identify: {len(log.t)} samples of {log.period * 1e3:g} ms ({log.t[0]:g} to {log.t[-1]:g} s), "
          f"{log.profile.profile} profile")
    started = time.perf_counter()
    with jax.enable_x64(args.precision == "float64"):
        result = idn.identify(model, log, spec, sim, log_fn=a.log)
    result["wall_s"] = time.perf_counter() - started
    found = idn.identified_scenario(result, log)
    series = result.pop("series")
    out.mkdir(parents=True, exist_ok=True)
    scenarios.save_scenarios([found], out / "identified.json")
    content = {"command": a.command_line(), "log": str(args.log), "profile": log.profile.to_json(),
               "spec": {"window": spec.window, "plant_tolerance": spec.plant_tolerance, "onset": spec.onset,
                        "iterations": spec.iterations, "confidence": spec.confidence},
               "sim": {k: v for k, v in sim.to_json().items() if k != "horizon"}, "precision": args.precision,
               **result, "identified": found.to_json()}
    write_json_atomic(out / "identify.json", content)
    write_text_atomic(out / "report.md", report(content))
    identify_figure(series, result, out / "identify.png")
    for line in findings(content):
        a.log(line)
    a.log(f"wrote {out}/identified.json, identify.json, report.md, identify.png")
    return 0


def _value(e: dict) -> str:
    tail = "" if e["identifiable"] else " (not identifiable from this log)"
    return f"{e['value']:.3f} +- {e['half_width']:.3f}{tail}"


def findings(content: dict) -> list[str]:
    """One line per estimate with its interval, then the onset and the fit."""
    conf = f"{content['confidence'] * 100:g}%"
    lines = [f"  {name}: {_value(e)} ({conf})" for name, e in content["estimates"].items()]
    o = content["onset"]
    if o["from_start"]:
        lines.append("  onset: no change in the drives' torque within the log: the fault (if any) is there from its start")
    else:
        tail = "" if o["interval_s"] is None else f" (interval {o['interval_s'][0]:.3f} to {o['interval_s'][1]:.3f} s)"
        lines.append(f"  onset: {o['value_s']:.3f} s from the log's start" + ("" if o["searched"] else ", given") + tail)
    if o["value_s"] < content["window_s"] and content["plant_tolerance"] > 0:  # too few healthy samples to fix it
        lines.append("  note: with the fault there from the log's start, lambda, the friction and the links' masses "
                     "and inertias are told apart only up to one common scale, which the declared plant tolerance "
                     f"(+-{content['plant_tolerance']:g}) alone sets: lambda's intervals carry it, and a log that "
                     "begins before the fault pins it (docs/identify.md)")
    lines.append(f"  fit: residual RMS {content['residual_rms_rad']:.3g} rad over {content['windows']} windows of "
                 f"{content['window_s']:g} s ({content['windows_left_out']} left out), {content['iterations']} LM steps, "
                 f"{content['wall_s']:.0f} s")
    if content["stalled"]:
        lines.append(f"  warning: the fit stalled at {content['residual_rms_rad']:.3g} rad, "
                     f"{content['residual_rms_rad'] / content['encoder_rms_rad']:.0f}x the encoder's rounding: the "
                     "values and intervals are not to be trusted (a joint sticking at the breakaway friction makes "
                     "the fit rough; docs/identify.md)")
    weak = [n for n, e in content["estimates"].items() if not e["identifiable"] and n not in idn.PLANT]
    if weak:
        lines.append(f"  warning: {', '.join(weak)} not identifiable from this log (interval wider than "
                     "+-0.1, or the log never exercised it); identified.json holds the fit's value")
    plant = [n for n in idn.PLANT if n in content["estimates"]]
    if plant:
        pinned = [n for n in plant if content["estimates"][n]["identifiable"]]
        lines.append(f"  plant: the log pins {', '.join(pinned) if pinned else 'none of its scales'} within +-0.1; "
                     f"the rest stay within the declared tolerance (+-{content['plant_tolerance']:g}), which "
                     "their intervals and lambda's carry")
    return lines


def report(content: dict) -> str:
    """report.md: the estimates with their intervals, the onset and the fit."""
    conf = f"{content['confidence'] * 100:g}%"
    lines = ["# asmc identify", "", f"Command: `{content['command']}`. Log `{content['log']}`, "
             f"{content['profile']['profile']} profile.", "",
             f"| value | estimate | {conf} interval | identifiable |", "|---|---|---|---|"]
    for name, e in content["estimates"].items():
        lines.append(f"| {name} | {e['value']:.4f} | {e['interval'][0]:.4f} to {e['interval'][1]:.4f} | "
                     f"{'yes' if e['identifiable'] else '**no**'} |")
    lines += ["", *[line.strip() for line in findings(content)[len(content["estimates"]):]], "",
              "Each interval is the wider of the white-noise and the window-robust (jackknife) one, with the plant's "
              "declared tolerance as a prior on its scales; neither sees a bias every window shares, such as a plant "
              "further from the nominal model than declared (docs/identify.md).", ""]
    return "\n".join(lines)
