"""Gradient-based gain tuning through the MJX rollout (Adam on log-gains, optax): ``run``, the loop of
``asmc tune`` (``asmc_jax.commands.tune``).

Writes into ``out_dir``, as it goes (atomically: every ``--checkpoint-every`` iterations, or sooner once
30 s have passed, on Ctrl-C and SIGTERM) and at the end:
  gains.json       the best gains so far, in the gains format of ``asmc validate`` (tanh saturation): those
                   of the evaluated iteration with the lowest validation loss (the later on a tie; by the
                   training loss where no validation loss is finite; the initial gains where no loss is)
  last_gains.json  the last good gains (after the last update, or before the first non-finite step)
  history.json     the config, the normalisation, and per iteration: loss, gradient norm, diverged count,
                   gains, the worst training scenario (name, loss) and the median scenario loss (and the
                   validation loss where evaluated); the outcome (finished / non-finite stop / time budget /
                   interrupted, or "in progress" while running), which iteration gains.json holds, the
                   pinned-gain and validation-rise checks, timings
  checkpoint.npz   the optimiser's state after the last completed iteration: theta, the Adam state's
                   leaves, the iteration, the history so far, and the config it was made with
``asmc tune`` then draws loss.png from the record (``asmc_jax.plots.tuning.loss_figure``).

``--resume`` continues the run in ``--out`` from its checkpoint, bitwise as if never stopped on the same
machine (the same history, timings aside, and the same gains); a checkpoint made with another config is
refused, naming the differing field, and a folder holding a run is refused without ``--resume``.

Reproducible from the config's seed: the scenarios, noise seeds and the optimisation are deterministic
(tested: the same config twice gives the same history, timings aside).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from asmc_jax import tuning as tn
from asmc_jax.tuning import trust_region as tr
from asmc_jax.tuning import worst_case as wc
from asmc_jax.tuning.batches import training_batch, with_worst_cases
from asmc_jax.compile_cache import compile_together, distinct_calls
from asmc_jax.control.gains import paper_gains
from asmc_jax.errors import InputError
from asmc_jax.io import git_commit, read_json_input, write_json_atomic
from asmc_jax.model.robot import model_digest
from asmc_jax.progress import progress
from asmc_jax.run_folder import CHECKPOINT, Run, stop_on_signals
from asmc_jax.scenario.scenarios import Scenario

#: Relative tolerance of "the validation loss does not rise over the last fifth".
VAL_RISE_TOL = 1e-3

#: The run's name in its checkpoint (which it must match to be resumed) and in its errors.
RUN_NAME = "tune"
#: Save every this many iterations, or sooner once this many seconds have passed since the last save.
CHECKPOINT_EVERY = 5
CHECKPOINT_SECONDS = 30.0
#: Outcomes of a complete run; "interrupted", "in progress" (killed hard) and "time budget" can be resumed.
COMPLETE = ("finished", "non-finite", "converged")
GAINS_NOTE = ("gains.json: the gains of the evaluated iteration with the lowest validation loss (training "
              "loss where none has a finite one; the later on a tie); last_gains.json: the last good gains")


def make_optimizer(lr: float, clip: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))


def _train_step(theta, opt_state, data, lo, hi, spec, lr, clip):
    loss, grad, aux = tn.loss_and_grad(theta, data, spec)
    aux = dict(aux, grad=grad)
    opt = make_optimizer(lr, clip)
    updates, opt_state = opt.update(grad, opt_state, theta)
    theta_next = jnp.clip(optax.apply_updates(theta, updates), lo, hi)
    return theta_next, opt_state, loss, optax.global_norm(grad), aux


@functools.cache
def compiled(name: str):
    """The jit-compiled ``"eval"`` or ``"train"`` step, built on first use (one per process, so the prepare
    pass, the loop and the memory estimate share their compilations)."""
    if name == "eval":
        return jax.jit(tn.evaluate, static_argnames=("spec",))
    if name == "grad":
        return jax.jit(tn.loss_and_grad, static_argnames=("spec",))
    return jax.jit(_train_step, static_argnames=("spec", "lr", "clip"))


def eval_fn(theta, data, spec):
    """Forward loss of a batch: dict of J, per-scenario losses, terms and bad flags (``tuning.evaluate``)."""
    return compiled("eval")(theta, data, spec)


def train_step(theta, opt_state, data, lo, hi, spec, lr, clip):
    """(theta, opt_state) -> (theta', opt_state', loss at theta, |grad| at theta, aux); aux holds the
    per-scenario losses, terms and bad flags, and the gradient dJ/dtheta (theta's shape) itself."""
    return compiled("train")(theta, opt_state, data, lo, hi, spec, lr, clip)


#: The trust-region method's rollout count (%d: the entries of theta).
ROLLOUTS_TRUST = ("forward-rollout equivalents spent when the entry's loss is known: a Jacobian pass costs the "
                  "training scenarios x the %d entries of theta (one tangent each), every scored candidate the "
                  "training scenarios")


def init_state(cfg: tn.TuneConfig, theta, prob: "Problem"):
    """The optimiser's state at the start: Adam's (optax, on the devices), or the trust region's (host
    float64 scalars: the radius and the rollouts spent so far)."""
    if cfg.method == "trust-region":
        return {"radius": np.asarray(cfg.tr_radius, np.float64), "rollouts": np.asarray(0.0, np.float64),
                "restarted": np.asarray(0.0, np.float64)}
    return replicate(make_optimizer(cfg.lr, cfg.clip).init(theta), prob.train)


def trust_step(theta, state: dict, prob: "Problem", lo, hi):
    """One trust-region iteration (``trust_region.step``) in the shape of ``train_step``'s outputs, plus the
    record's extra fields (radius, every candidate tried, accepted or not)."""
    cfg, spec = prob.cfg, prob.spec
    loss, grad, aux = compiled("grad")(theta, prob.train, spec)
    radius = float(state["radius"])
    evaluate = lambda th: eval_fn(replicate(jnp.asarray(th, prob.dtype), prob.train), prob.train, spec)  # noqa: E731
    res = tr.step(np.asarray(theta), radius, aux["all_terms"], aux["bad"], aux["jac"], float(loss), prob.train,
                  spec, prob.space.lo, prob.space.hi, cfg.trust_region(), evaluate, prob.train_names)
    scored = sum("loss" in t for t in res.tries)  # a try whose model predicted no decrease ran nothing
    at_loss = float(state["rollouts"]) + cfg.n_train * prob.theta0.size  # the Jacobian pass at theta done
    spent = at_loss + cfg.n_train * scored
    taken = [t for t in res.tries if t["accepted"]]
    extra = {"rollouts": at_loss, "radius": radius, "next_radius": res.radius, "accepted": res.accepted, "n_steps": len(taken),
             "tries": res.tries, "predicted_decrease": sum(t["predicted"] for t in taken) if taken else None,
             "actual_decrease": sum(t["actual"] for t in taken) if taken else None}
    theta_next = replicate(jnp.asarray(res.theta, prob.dtype), prob.train) if res.accepted else theta
    radius_next, restarted = res.radius, 0.0
    if not res.accepted and res.radius <= cfg.tr_radius_min:
        # the region collapsed (the loss is rough at that scale, or the secant steps took it down): once, the
        # next iteration starts again from the initial radius; a second collapse in a row is convergence
        extra["converged"] = bool(state["restarted"])
        radius_next, restarted = cfg.tr_radius, 1.0
    state = {"radius": np.asarray(radius_next, np.float64), "rollouts": np.asarray(spent, np.float64),
             "restarted": np.asarray(restarted, np.float64)}
    return theta_next, state, loss, optax.global_norm(grad), aux, extra


def loop_programs(prob: "Problem") -> list:
    """The calls ``run``'s loop makes, as ``prepare``'s ``programs``: the evaluations (validation, the trust
    region's candidates) and the trust region's Jacobian pass or Adam's step, at the initial gains."""
    cfg, spec = prob.cfg, prob.spec
    lo, hi = replicate((jnp.asarray(prob.space.lo, prob.dtype), jnp.asarray(prob.space.hi, prob.dtype)), prob.train)
    theta = replicate(prob.space.project(jnp.asarray(prob.theta0, prob.dtype)), prob.train)
    calls = [(compiled("eval"), (theta, prob.val, spec)), (compiled("eval"), (theta, prob.train, spec))]
    if prob.adversary is not None:
        calls += prob.adversary.programs(prob.space.gains(np.asarray(prob.theta0)))
    if cfg.method == "trust-region":
        return calls + [(compiled("grad"), (theta, prob.train, spec))]
    step = (theta, init_state(cfg, theta, prob), prob.train, lo, hi, spec, cfg.lr, cfg.clip)
    return calls + [(compiled("train"), step)]


@dataclasses.dataclass
class Problem:
    """A prepared tuning problem: spec, training and validation data (normalised), theta0, box; ``norm``
    (3,) is the training batch's mean normalisation (for the record)."""

    cfg: tn.TuneConfig
    spec: tn.LossSpec
    dtype: object
    train: tn.LossData
    val: tn.LossData
    theta0: np.ndarray
    space: tn.GainSpace
    norm: np.ndarray
    train_names: list
    val_names: list
    #: the training batch as drawn (min-max tuning replaces its first scenarios, ``face_worst``)
    train_scenarios: list = dataclasses.field(default_factory=list)
    #: the worst-case search of min-max tuning (``cfg.worst_case_every``), compiled with the loop's programs
    adversary: wc.Problem | None = None


def paper_reference(spec: tn.LossSpec, dtype, data: tn.LossData):
    """(theta, spec) of the reference every loss is normalised at: the paper's ASMC gains, under either
    controller (a basmc run is measured against it), placed with ``data``."""
    theta = replicate(jnp.asarray(tn.theta_from_gains(paper_gains("tanh")), dtype), data)
    return theta, dataclasses.replace(spec, controller="asmc")


def prepare(cfg: tn.TuneConfig, mj_model, log=lambda msg: None, programs=None) -> Problem:
    """Sample and profile the batches, build the data, normalise at the paper's gains (one forward run).

    ``programs``: a function of the problem (its data not yet normalised: the same shapes) to the calls the
    caller will make, [(jit-compiled function, arguments)], compiled together with the normalisation's
    (``compile_cache.compile_together``: on several cores the compilations overlap)."""
    cfg.check_fault_times()
    spec = tn.LossSpec.from_config(cfg)
    dtype = tn.DTYPES[cfg.dtype]
    train_sc = tn.profiled_batch(cfg, "train", cfg.n_train)
    val_sc = tn.profiled_batch(cfg, "val", cfg.n_val)
    weights = (cfg.w_e, cfg.w_tau, cfg.w_c)
    # The MJX driver commits the data to the devices (make_loss_data); every other input is committed
    # alongside it, as the outputs are: otherwise a second call, fed outputs of the first, compiles again.
    train = tn.make_loss_data(mj_model, train_sc, spec, dtype, weights)
    val = tn.make_loss_data(mj_model, val_sc, spec, dtype, weights)
    theta_paper, spec_paper = paper_reference(spec, dtype, train)
    theta0 = tn.theta_from_gains(cfg.initial_gains, cfg.controller)
    names = [s.name for s in train_sc], [s.name for s in val_sc]
    adversary = wc.Problem(mj_model, cfg.sim(), cfg.worst_case_spec(), dtype) if cfg.worst_case_every else None
    calls = [(compiled("eval"), (theta_paper, train, spec_paper))]
    if cfg.transform == "log":
        calls.append((compiled("eval"), (theta_paper, val, spec_paper)))
    if programs is not None:
        norm0 = np.zeros(3)
        calls += programs(Problem(cfg, spec, dtype, train, val, theta0, cfg.space(), norm0, *names, train_sc, adversary))
    calls = distinct_calls(calls)
    log(f"tune: compiling {len(calls)} program(s) of the rollout"
        + (" at once" if len(calls) > 1 else "") + f", then normalising at the paper's gains on {cfg.n_train} "
        f"training scenarios x {cfg.horizon:g} s...")
    compile_together(calls)
    ref = eval_fn(theta_paper, train, spec_paper)
    try:
        norm_train = tn.normalisation(ref["terms"], ref["bad"], cfg.transform)
    except RuntimeError:
        raise RuntimeError("tune: every training scenario diverges under the paper's gains; cannot normalise") from None
    if cfg.transform == "log":
        # each validation scenario is normalised by its own terms at the paper's gains
        ref_val = eval_fn(theta_paper, val, spec_paper)
        norm_val = tn.normalisation(ref_val["terms"], ref_val["bad"], "log")
    else:
        # the validation batch is measured in the training batch's units
        norm_val = np.broadcast_to(norm_train[0], (cfg.n_val, 3))
    train, val = train.with_norm(norm_train), val.with_norm(norm_val)
    norm = norm_train.mean(axis=0)
    return Problem(cfg, spec, dtype, train, val, theta0, cfg.space(), norm, *names, train_sc, adversary)


#: The PRNG stream of min-max tuning's searches (beside the batches' ``batches.STREAMS``).
WORST_CASE_STREAM = 3


def face_worst(prob: Problem, mj_model, theta, iteration: int, worst: list[Scenario] | None = None,
               log=lambda msg: None) -> tuple[Problem, dict]:
    """Min-max tuning's inner step: the worst feasible scenarios of the gains ``theta`` (``worst_case.search``
    from starts of ``fold_in(key(seed), 3, iteration)``) replace the first ``worst_case_count`` training
    scenarios (``batches.with_worst_cases``); the returned problem trains on that batch, each new scenario
    normalised at the paper's gains as the others were (its own terms under "log"; the batch's units,
    unchanged, under "linear"). ``worst``: the scenarios to put in without searching (a resumed run's).
    Returns the problem and the record of the search (empty where none ran)."""
    cfg = prob.cfg
    record = {}
    if worst is None:
        key = jax.random.fold_in(jax.random.fold_in(jax.random.key(cfg.seed), WORST_CASE_STREAM), iteration)
        found = wc.search(prob.adversary, prob.space.gains(np.asarray(theta, np.float64)), key=key)
        worst = wc.worst_scenarios(found, prob.adversary.spec, cfg.worst_case_count)
        if not worst:
            log(f"tune: the worst-case search at iteration {iteration} kept no feasible plant; the batch stays")
        best = wc.ranked(found)
        record = {"rollouts": found["rollout_equivalents"], "scenarios": [w.to_json() for w in worst],
                  "ep_max_after_1s": [b["ep_max_after_1s"] for b in best[:len(worst)]],
                  "ep_max_after_1s_at_start": [found["trace"][0]["ep_max_after_1s"][b["start"]] for b in best[:len(worst)]]}
        log(f"tune: iteration {iteration}: the worst-case search found ep_max_after_1s "
            + ", ".join(f"{e * 1e3:.3g}" for e in record["ep_max_after_1s"]) + " mm; training on them")
    if not worst:
        return prob, record
    return with_batch(prob, mj_model, with_worst_cases(prob.train_scenarios, worst)), record


def with_batch(prob: Problem, mj_model, batch: list[Scenario]) -> Problem:
    """``prob`` training on ``batch`` (as many scenarios as its batch: the compiled programs are reused), each
    scenario normalised at the paper's gains as the first batch's were: by its own terms there under "log",
    in the training batch's units, unchanged, under "linear"."""
    cfg = prob.cfg
    data = tn.make_loss_data(mj_model, batch, prob.spec, prob.dtype, (cfg.w_e, cfg.w_tau, cfg.w_c))
    if cfg.transform == "log":
        theta_paper, spec_paper = paper_reference(prob.spec, prob.dtype, data)
        ref = eval_fn(theta_paper, data, spec_paper)
        try:
            data = data.with_norm(tn.normalisation(ref["terms"], ref["bad"], "log"))
        except RuntimeError:
            raise RuntimeError(f"tune: every scenario of the training batch {batch[0].name}..{batch[-1].name} diverges "
                               "under the paper's gains; cannot normalise") from None
    else:
        data = data.with_norm(prob.train.norm)
    return dataclasses.replace(prob, train=data, train_names=[s.name for s in batch])


def resampled(prob: Problem, mj_model, draw: int) -> Problem:
    """``prob`` training on the batch of ``draw`` (``batches.training_batch``; scenario resampling)."""
    batch = training_batch(prob.cfg, draw)
    return dataclasses.replace(with_batch(prob, mj_model, batch), train_scenarios=batch)


def draw_rollouts(cfg: tn.TuneConfig, iteration: int) -> int:
    """Rollouts spent normalising the resampled batches drawn up to ``iteration`` (included): n_train per
    draw under "log" (each scenario at the paper's gains), none under "linear"."""
    if not cfg.resample_every or cfg.transform != "log":
        return 0
    return (iteration // cfg.resample_every) * cfg.n_train


def replicate(x, data: tn.LossData | None):
    """``x`` committed to the devices of ``data``, replicated (as the driver placed its weights); to the
    default device where there is no data."""
    return jax.device_put(x, jax.devices()[0] if data is None else data.weights.sharding)


def val_rise(history: list[dict], iterations: int) -> dict:
    """Item 6: does the validation loss rise over the last fifth of the iterations?

    Compares the last validation loss with the one at the latest evaluation at or before 80% of the
    iterations (both finite); rises when last > that * (1 + VAL_RISE_TOL).
    """
    pts = [(h["iteration"], h["val_loss"]) for h in history if h.get("val_loss") is not None]
    start = 0.8 * iterations
    before = [p for p in pts if p[0] <= start]
    if not before or not pts or pts[-1][0] <= before[-1][0]:
        return {"checked": False, "rises": None}
    (i0, v0), (i1, v1) = before[-1], pts[-1]
    return {"checked": True, "from_iteration": i0, "to_iteration": i1, "val_loss_from": v0, "val_loss_to": v1,
            "rises": bool(v1 > v0 * (1 + VAL_RISE_TOL))}


def _finite(*xs) -> bool:
    return all(math.isfinite(float(x)) for x in xs)


def best_entry(history: list[dict]) -> tuple[dict | None, str | None]:
    """The history entry whose gains ``gains.json`` holds, and the loss it was chosen by: the lowest
    validation loss among the entries with a finite training and validation loss (the later one on a tie);
    where no such entry exists, the lowest finite training loss; (None, None) where no entry has a finite
    loss (then the initial gains stand)."""
    good = [h for h in history if h.get("loss") is not None and math.isfinite(h["loss"])]
    validated = [h for h in good if h.get("val_loss") is not None and math.isfinite(h["val_loss"])]
    key = "val_loss" if validated else "loss"
    best = None
    for h in validated or good:
        if best is None or h[key] <= best[key]:
            best = h
    return best, key if best is not None else None


def folder(out_dir, cfg: tn.TuneConfig, mj_model) -> Run:
    """The run folder of a tuning run: its checkpoint must hold the same config (its comment aside) and robot
    (``robot.model_digest`` of ``mj_model``) to be resumed; the optimiser's state (``CHECKPOINT``) is saved as
    the run goes, what ``--resume`` continues from."""
    return Run(out_dir, RUN_NAME, fingerprint(cfg, mj_model), ignore=("comment",))


def fingerprint(cfg: tn.TuneConfig, mj_model) -> dict:
    """What a tuning run's results depend on: its config and the robot it runs on (its content hash)."""
    return {**cfg.to_json(), "model_sha256": model_digest(mj_model)}


@dataclasses.dataclass(frozen=True)
class _Done:
    """The state after the completed iterations: replaced in one assignment, so that an interrupt finds
    either the previous one or this one, never a mix."""

    next_iteration: int
    theta: object
    opt_state: object
    good_theta: np.ndarray
    n_history: int
    worst_cases: tuple = ()  # min-max tuning: the scenarios (JSON) in the training batch at next_iteration


def run(cfg: tn.TuneConfig, mj_model, out_dir, log=lambda msg: None, problem: Problem | None = None, command=None,
        max_seconds: float | None = None, resume: bool = False,
        checkpoint_every: int = CHECKPOINT_EVERY, checkpoint_seconds: float = CHECKPOINT_SECONDS,
        on_iteration=None) -> dict:
    """The tuning loop; returns (and writes) the history record.

    ``max_seconds``: a wall-clock budget for the loop (of this process: a resumed run starts it afresh);
    when it is spent the run stops after the current iteration, keeps its gains, and records the outcome
    "time budget" with the iterations done (``resume`` continues it).
    ``resume``: continue the run saved in ``out_dir`` (``folder``: a folder of another run or command is
    refused); a complete one is returned as it is.
    The state is saved every ``checkpoint_every`` iterations, or sooner once ``checkpoint_seconds`` have
    passed since the last save, and on KeyboardInterrupt or SIGTERM (outcome "interrupted", then the
    interrupt goes on). ``on_iteration(i)``: called after iteration ``i`` is complete (a test's hook).
    """
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    run_folder = folder(out_dir, cfg, mj_model)
    saved = run_folder.checkpointed("history.json", resume)
    run_folder.clean(log=log)
    if saved is not None and saved["state"]["outcome"] in COMPLETE:
        # its history.json is returned as it is; where that is missing or another, the end is recomputed
        try:
            previous = json.loads((out_dir / "history.json").read_text())
        except (OSError, ValueError):
            previous = None
        if isinstance(previous, dict) and previous.get("outcome") == saved["state"]["outcome"]:
            run_folder.finished(f"outcome {previous['outcome']}", log)
            return previous
    prob = problem or prepare(cfg, mj_model, log, programs=loop_programs)
    spec, dtype = prob.spec, prob.dtype
    device = jax.devices()[0]
    lo, hi = replicate((jnp.asarray(prob.space.lo, dtype), jnp.asarray(prob.space.hi, dtype)), prob.train)
    theta = replicate(prob.space.project(jnp.asarray(prob.theta0, dtype)), prob.train)
    trust = cfg.method == "trust-region"
    opt_state = init_state(cfg, theta, prob)
    record = {
        "config": cfg.to_json(), "model_sha256": model_digest(mj_model), "command": command, "commit": git_commit(),
        "device": f"{device.platform}: {device.device_kind}", "n_train": cfg.n_train, "n_val": cfg.n_val,
        "transform": cfg.transform,
        "norm": {"ise_p_m2s": float(prob.norm[0]), "tau_sq_N2m2s": float(prob.norm[1]), "tau_tv_Nm": float(prob.norm[2])},
        "norm_note": ("batch means at the paper's gains" if cfg.transform == "linear" else
                      "mean over the training scenarios of each one's own terms at the paper's gains"),
        "method": cfg.method, "chunk_steps": spec.chunk_steps,
        "rollouts_per_iteration": None if trust else cfg.n_train,
        "rollout_cost_note": (ROLLOUTS_TRUST % prob.theta0.size if trust else
                              "one value-and-gradient rollout per training scenario per iteration counts as one rollout"),
        "gains_note": GAINS_NOTE, "resumed_at_iterations": [],
    }
    history = []
    done = _Done(0, theta, opt_state, np.asarray(theta, np.float64), 0)
    if saved is not None:
        st, arr = saved["state"], saved["arrays"]
        history = list(st["history"])
        record["resumed_at_iterations"] = list(st.get("resumed_at_iterations", [])) + [st["next_iteration"]]
        if st.get("device") != record["device"]:
            log(f"tune: resuming on {record['device']}, saved on {st.get('device')}: not bitwise the run it continues")
        theta = replicate(jnp.asarray(_restore(arr["theta"], theta)), prob.train)
        template, treedef = jax.tree_util.tree_flatten(opt_state)
        if len(template) != sum(k.startswith("opt_") for k in arr):
            raise InputError(f"tune --resume: {out_dir / CHECKPOINT} holds another optimiser state; "
                             "start afresh in a new --out")
        # the trust region's state is host float64 (a device array would be float32 without x64)
        leaves = [_restore(arr[f"opt_{i}"], t) if trust else jnp.asarray(_restore(arr[f"opt_{i}"], t))
                  for i, t in enumerate(template)]
        opt_state = jax.tree_util.tree_unflatten(treedef, leaves)
        opt_state = opt_state if trust else replicate(opt_state, prob.train)
        if cfg.resample_every and st["next_iteration"] // cfg.resample_every:
            prob = resampled(prob, mj_model, st["next_iteration"] // cfg.resample_every)
        worst_cases = tuple(st.get("worst_cases", ()))
        if worst_cases:
            prob, _ = face_worst(prob, mj_model, theta, st["next_iteration"],
                                 worst=[Scenario.from_json(w, i) for i, w in enumerate(worst_cases)])
        done = _Done(st["next_iteration"], theta, opt_state, np.asarray(arr["good_theta"], np.float64), len(history),
                     worst_cases)
        log(f"tune: resuming {out_dir} at iteration {done.next_iteration} of {cfg.iterations}")
    start = done.next_iteration
    last_save = time.perf_counter()
    # wall time of the tuning so far, compilation included, continued across resumes (from the last entry saved)
    elapsed0 = next((e["elapsed_s"] for e in reversed(history[:done.n_history]) if "elapsed_s" in e), 0.0)
    elapsed = lambda: elapsed0 + time.perf_counter() - t_start  # noqa: E731

    def save(outcome: str, stopped_at=None, final_entry=None, final_theta=None, n_iter=None, timing=None) -> dict:
        """The checkpoint (the loop's state, ``done``), then history.json (``done``'s history and the
        ``final_entry``: the final evaluation or the non-finite iteration), gains.json and last_gains.json
        (``final_theta`` where the final evaluation was good, else ``done``'s last good gains)."""
        hist = history[:done.n_history]
        run_folder.write_checkpoint({"outcome": outcome, "next_iteration": done.next_iteration, "history": hist,
                                     "device": record["device"], "resumed_at_iterations": record["resumed_at_iterations"],
                                     "worst_cases": list(done.worst_cases)},
                                    theta=np.asarray(done.theta), good_theta=done.good_theta,
                                    **{f"opt_{i}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(done.opt_state))})
        hist = hist + ([final_entry] if final_entry else [])
        best, by = best_entry(hist)
        last_theta = done.good_theta if final_theta is None else final_theta
        last = prob.space.gains_json(last_theta)
        pinned = prob.space.pinned(last_theta)
        rec = dict(record, history=hist, outcome=outcome, stopped_at_iteration=stopped_at,
                   final_gains=best["gains"] if best else last, last_gains=last,
                   best={"iteration": best["iteration"], "by": by,
                         "loss": best["loss"], "val_loss": best.get("val_loss")} if best else None,
                   pinned=pinned, any_pinned=any(x is not None for v in pinned.values() for x in v),
                   val_check=val_rise(hist, done.next_iteration if n_iter is None else n_iter), timing_s=timing)
        write_json_atomic(out_dir / "history.json", rec)
        write_json_atomic(out_dir / "gains.json", rec["final_gains"])
        write_json_atomic(out_dir / "last_gains.json", last)
        return rec

    stopped = None
    budget_stop = converged = None
    worst_cases = done.worst_cases
    # rollouts of min-max tuning's searches so far, counted in every entry's "rollouts"
    searched = sum(h.get("worst_case", {}).get("rollouts", 0) for h in history[:done.n_history])
    final_entry = final_theta = None
    t_loop = time.perf_counter()
    first_step_s = None
    try:
        with stop_on_signals():
            val_loss = float(eval_fn(theta, prob.val, spec)["loss"]) if start == 0 else None
            with progress(cfg.iterations, "tune", "it", initial=start) as bar:
                for it in range(start, cfg.iterations):
                    t0 = time.perf_counter()
                    faced = {}
                    if cfg.resample_every and it > start and it % cfg.resample_every == 0:
                        prob = resampled(prob, mj_model, it // cfg.resample_every)
                    if cfg.worst_case_every and it % cfg.worst_case_every == 0:
                        prob, faced = face_worst(prob, mj_model, theta, it, log=log)
                        worst_cases = tuple(faced["scenarios"]) or worst_cases
                    if trust:
                        theta_next, opt_next, loss, gnorm, aux, extra = trust_step(theta, opt_state, prob, lo, hi)
                        spent = extra.pop("rollouts")
                    else:
                        theta_next, opt_next, loss, gnorm, aux = train_step(theta, opt_state, prob.train, lo, hi, spec,
                                                                            cfg.lr, cfg.clip)
                        extra, spent = {}, it * cfg.n_train
                    searched += faced.get("rollouts", 0)
                    spent += searched + draw_rollouts(cfg, it)
                    loss, gnorm = float(loss), float(gnorm)
                    if first_step_s is None:
                        first_step_s = time.perf_counter() - t0
                    entry = {"iteration": it, "rollouts": spent, "loss": loss, "grad_norm": gnorm,
                             "n_diverged": int(np.asarray(aux["bad"]).sum()),
                             "n_scenario_clipped": int(np.asarray(aux.get("clipped", np.zeros(1))).sum()),
                             "gains": prob.space.gains_json(np.asarray(theta))}
                    if "losses" in aux and prob.train_names:
                        losses_i = np.asarray(aux["losses"], np.float64)
                        worst = int(np.argmax(losses_i))
                        entry["worst_scenario"] = {"name": prob.train_names[worst], "loss": float(losses_i[worst]),
                                                   "median_loss": float(np.median(losses_i))}
                    entry.update(extra)
                    if faced:
                        entry["worst_case"] = faced
                    if cfg.resample_every:
                        entry["batch_draw"] = it // cfg.resample_every
                    if it % cfg.val_every == 0:
                        entry["val_loss"] = val_loss if it == 0 else float(eval_fn(theta, prob.val, spec)["loss"])
                    entry["elapsed_s"] = elapsed()
                    if not _finite(loss, gnorm):
                        entry["loss"] = None if not math.isfinite(loss) else loss
                        final_entry = entry  # recorded, not checkpointed: a resume recomputes it
                        stopped = it
                        log(f"tune: loss or gradient non-finite at iteration {it}; stopping with "
                            + (f"the last good gains (iteration {it - 1})" if it else "the initial gains"))
                        break
                    history[done.n_history:] = [entry]
                    done = _Done(it + 1, theta_next, opt_next, np.asarray(theta, np.float64), len(history), worst_cases)
                    theta, opt_state = theta_next, opt_next
                    if trust:
                        bar.set_postfix(loss=f"{loss:.4g}", radius=f"{entry['radius']:.3g}",
                                        tries=len(entry["tries"]), diverged=entry["n_diverged"])
                    else:
                        bar.set_postfix(loss=f"{loss:.4g}", grad=f"{gnorm:.3g}", diverged=entry["n_diverged"],
                                        clipped=entry["n_scenario_clipped"])
                    bar.update(1)
                    if trust and entry.get("converged"):
                        converged = it + 1
                        log(f"tune: no step accepted down to the smallest radius {cfg.tr_radius_min:g}, twice in a "
                            f"row, after iteration {it}; stopping (converged)")
                        break
                    if it + 1 < cfg.iterations and ((it + 1) % checkpoint_every == 0
                                                    or time.perf_counter() - last_save >= checkpoint_seconds):
                        save("in progress")
                        last_save = time.perf_counter()
                    if on_iteration is not None:
                        on_iteration(it)
                    if (max_seconds is not None and time.perf_counter() - t_start > max_seconds
                            and it + 1 < cfg.iterations):
                        budget_stop = it + 1
                        log(f"tune: time budget of {max_seconds:.0f} s spent after {budget_stop} iterations; stopping")
                        break
            n_done = budget_stop or converged or cfg.iterations
            if stopped is None:
                final = eval_fn(theta, prob.train, spec)
                final_loss = float(final["loss"])
                if _finite(final_loss):
                    # the final gains (theta after the last update) are the last good ones
                    final_theta = np.asarray(theta, np.float64)
                    final_entry = {"iteration": n_done,
                                   "rollouts": (float(done.opt_state["rollouts"]) if trust else n_done * cfg.n_train)
                                   + searched + draw_rollouts(cfg, n_done - 1),
                                   "loss": final_loss,
                                   "grad_norm": None, "n_diverged": int(np.asarray(final["bad"]).sum()),
                                   "gains": prob.space.gains_json(final_theta),
                                   "val_loss": float(eval_fn(theta, prob.val, spec)["loss"]), "elapsed_s": elapsed()}
                else:
                    stopped = cfg.iterations
                    log(f"tune: loss non-finite after the last update (iteration {cfg.iterations}); "
                        "keeping the last good gains")
    except KeyboardInterrupt:
        save("interrupted", stopped_at=done.next_iteration,
                   timing={"total": time.perf_counter() - t_start, "loop": time.perf_counter() - t_loop})
        log(f"tune: interrupted after {done.next_iteration} of {cfg.iterations} iterations; wrote {out_dir}/"
            f"history.json, gains.json, last_gains.json, {CHECKPOINT}; continue with --resume")
        raise
    loop_s = time.perf_counter() - t_loop
    n_here = done.n_history - len(saved["state"]["history"]) if saved is not None else done.n_history
    timing = {"total": time.perf_counter() - t_start, "loop": loop_s, "first_iteration_with_compile": first_step_s,
              "per_iteration_after_first": (loop_s - (first_step_s or 0)) / max(1, n_here - 1)}
    outcome = ("non-finite" if stopped is not None else "time budget" if budget_stop else
               "converged" if converged else "finished")
    record = save(outcome, stopped_at=stopped if stopped is not None else budget_stop or converged, final_entry=final_entry,
                  final_theta=final_theta, n_iter=n_done, timing=timing)
    return record


def read_history(folder, where: str) -> dict:
    """The history.json record of an ``asmc tune`` folder, with what a comparison or a figure reads from it: a
    "config" object, "n_train" (an integer >= 1) and a "history" list of iterations, each with an integer
    "iteration" and a "loss" (a number, or null where it was not finite). Anything else is a one-line
    InputError naming ``where``, the file and the field, before a run that compares with it starts."""
    path = Path(folder) / "history.json"
    if not path.is_file():
        raise InputError(f"{where}: {folder}: no history.json there (an asmc tune output folder)")
    rec = read_json_input(path, where)

    def bad(field, want):
        return InputError(f"{where}: {path}: field {field!r} must be {want} (an asmc tune history.json)")

    if not isinstance(rec, dict):
        raise bad("(top level)", "an object")
    if not isinstance(rec.get("config"), dict):
        raise bad("config", "an object")
    n_train = rec.get("n_train")
    if isinstance(n_train, bool) or not isinstance(n_train, int) or n_train < 1:
        raise bad("n_train", "an integer >= 1")
    history = rec.get("history")
    if not isinstance(history, list):
        raise bad("history", "a list of iterations")
    for i, entry in enumerate(history):
        if not isinstance(entry, dict):
            raise bad(f"history[{i}]", "an object")
        it, loss = entry.get("iteration"), entry.get("loss")
        if isinstance(it, bool) or not isinstance(it, int) or it < 0:
            raise bad(f"history[{i}].iteration", "an integer >= 0")
        if loss is not None and (isinstance(loss, bool) or not isinstance(loss, (int, float))):
            raise bad(f"history[{i}].loss", "a number or null")
        if rec.get("method") == "trust-region" and not isinstance(entry.get("rollouts"), (int, float)):
            raise bad(f"history[{i}].rollouts", "a number (a trust-region run counts its rollouts)")
    return rec


def _restore(saved: np.ndarray, like) -> np.ndarray:
    """A saved array, checked against the shape and dtype of the array it replaces."""
    like = np.asarray(like)
    if saved.shape != like.shape or saved.dtype != like.dtype:
        raise InputError(f"tune --resume: the checkpoint holds a {saved.dtype}{list(saved.shape)} array where this "
                         f"run has {like.dtype}{list(like.shape)}; start afresh in a new --out")
    return saved


def tail_terms(cfg: dict) -> list[str]:
    """The names of the tail terms a config (as recorded, ``TuneConfig.to_json``) adds to the loss: with
    any of them on, J is no longer 0 (log transform) or 1 per term (linear) at the paper's gains."""
    return [name for name, key in (("lost-path penalty", "lost_weight"), ("CVaR tail term", "tail_weight"))
            if cfg.get(key)]


def memory_estimate(cfg: tn.TuneConfig, mj_model) -> dict:
    """Compiled memory of one train step (XLA's memory_analysis, where the backend reports it)."""
    spec = tn.LossSpec.from_config(cfg)
    dtype = tn.DTYPES[cfg.dtype]
    data = tn.make_loss_data(mj_model, tn.profiled_batch(cfg, "train", cfg.n_train), spec, dtype)
    theta = jnp.asarray(tn.theta_from_gains(cfg.initial_gains, cfg.controller), dtype)
    opt_state = make_optimizer(cfg.lr, cfg.clip).init(theta)
    lo = hi = theta
    executable = compiled("train").lower(theta, opt_state, data, lo, hi, spec, cfg.lr, cfg.clip).compile()
    out = {"n_train": cfg.n_train, "horizon_s": cfg.horizon, "chunk_steps": spec.chunk_steps,
           "remat_steps": cfg.remat_steps, "dtype": cfg.dtype}
    try:
        ma = executable.memory_analysis()
        out.update({k: int(getattr(ma, k)) for k in ("temp_size_in_bytes", "argument_size_in_bytes",
                                                       "output_size_in_bytes", "generated_code_size_in_bytes")})
    except Exception as exc:  # not every backend reports it
        out["error"] = repr(exc)
    return out

