"""The gradient-free baseline, CMA-ES (``cma``) on the same loss and training batch: ``run``, the loop of
``asmc tune-cmaes`` (``asmc_jax.commands.tune_cmaes``).

Same config, same training scenarios, same normalisation and the same box (``cma``'s ``bounds`` on
theta = log gains) as ``asmc tune``. Each generation evaluates the whole population in ONE compiled
forward call, ``vmap`` over candidates of the batch's ``vmap`` over scenarios.

Rollouts spent: candidates x scenarios per generation, and the start's scenarios once (the best so far starts
at the start, so a run never keeps gains worse than those it began from). For the gradient method one value-and-gradient
rollout of a scenario counts as one rollout (its wall time is a few forward rollouts; both records carry
``elapsed_s`` per iteration / generation, so the wall-clock comparison is drawn too).

Writes ``cmaes.json`` (the start's training and validation loss; per generation: rollouts, best and mean loss of the generation, best so far and its
validation loss (evaluated whenever the best changes), the best gains, the wall time so far; the outcome),
``gains.json`` (of the best-so-far candidates, the one with the lowest validation loss: ``selected`` in
cmaes.json, beside ``final_gains``, the best by training loss), ``checkpoint.npz`` (the pickled strategy, with its own random
stream, the generation count and the config); with ``compare`` (a gradient run's folder) the record holds
the rollout ratio of the tuning target, and ``asmc tune-cmaes`` draws ``loss_vs_rollouts.png`` from it
(``asmc_jax.plots.tuning.curve_figure``). The three are written as the run goes (every
``--checkpoint-every`` generations or 30 s, on Ctrl-C and SIGTERM); ``--resume`` continues a stopped run
bitwise, and refuses a checkpoint made with another config or strategy setting, as ``asmc tune`` does.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pickle
import time
from pathlib import Path

import cma
import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import tuning as tn
from asmc_jax.errors import InputError
from asmc_jax.io import git_commit, write_json_atomic
from asmc_jax.model.robot import model_digest
from asmc_jax.run_folder import CHECKPOINT, Run, stop_on_signals
from asmc_jax.progress import progress
from asmc_jax.tuning import gradient as tune

#: The run's name in its checkpoint (which it must match to be resumed) and in its errors.
RUN_NAME = "tune-cmaes"
#: The largest initial step size, in log-gain units: a factor e^10 (about 2e4) on every gain, already beyond
#: any gain's search range.
SIGMA0_MAX = 10.0


def _population_losses(thetas, data, spec):
    out = jax.vmap(lambda th: tn.evaluate(th, data, spec))(thetas)
    return out["loss"], jnp.sum(out["bad"], axis=-1)


@functools.cache
def _compiled_population():
    return jax.jit(_population_losses, static_argnames=("spec",))


def population_losses(thetas, data, spec):
    """Loss J of each candidate, thetas (P, n, 3) -> (P,), and diverged counts (P,) (compiled on first use)."""
    return _compiled_population()(thetas, data, spec)


@dataclasses.dataclass(frozen=True)
class _Done:
    """The state after the completed generations (``es``: the pickled strategy, its random stream inside),
    replaced in one assignment, so that an interrupt finds either the previous one or this one."""

    next_generation: int
    es: bytes
    best: float
    best_x: np.ndarray
    n_generations: int


def default_popsize(n: int) -> int:
    """cma's default population for ``n`` parameters, 4 + floor(3 ln n)."""
    return 4 + int(3 * math.log(n))


def check_settings(generations: int, popsize: int | None, sigma0: float) -> None:
    """The strategy's settings, or a one-line InputError naming the one out of range."""
    if isinstance(generations, bool) or not isinstance(generations, int) or generations < 1:
        raise InputError(f"tune-cmaes.generations: must be an integer >= 1, got {generations}")
    if popsize is not None and (isinstance(popsize, bool) or not isinstance(popsize, int) or popsize < 2):
        raise InputError(f"tune-cmaes.popsize: must be an integer >= 2, got {popsize}")
    if not (isinstance(sigma0, (int, float)) and math.isfinite(sigma0) and 0 < sigma0 <= SIGMA0_MAX):
        raise InputError(f"tune-cmaes.sigma0: must be a number in (0, {SIGMA0_MAX:g}] (log-gain units), got {sigma0}")


def folder(out_dir, cfg: tn.TuneConfig, mj_model, generations: int, popsize: int | None, sigma0: float) -> Run:
    """The run folder of a CMA-ES run: what a ``--resume`` must match is the tuning run's fingerprint (the
    config, its comment aside, and the robot: ``gradient.fingerprint``) and the strategy's settings."""
    return Run(out_dir, RUN_NAME, {**tune.fingerprint(cfg, mj_model), "generations": generations, "popsize": popsize,
                                   "sigma0": sigma0}, ignore=("comment",))


def run(cfg: tn.TuneConfig, mj_model, out_dir, generations: int = 60, popsize: int | None = None,
        sigma0: float = 0.3, compare: Path | None = None, log=lambda msg: None, command=None, resume: bool = False,
        checkpoint_every: int = tune.CHECKPOINT_EVERY, checkpoint_seconds: float = tune.CHECKPOINT_SECONDS,
        on_generation=None) -> dict:
    """CMA-ES over ``generations``; returns (and writes) the record of ``cmaes.json``.

    The state (the pickled strategy, with its own random stream, and the generations so far) is saved every
    ``checkpoint_every`` generations, or sooner once ``checkpoint_seconds`` have passed, and on
    KeyboardInterrupt or SIGTERM (outcome "interrupted", then the interrupt goes on); ``resume`` continues
    it bitwise (``folder``: a folder of another run or command is refused). ``on_generation(g)``: called after generation ``g`` (a test's hook).
    """
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    check_settings(generations, popsize, sigma0)
    if cfg.worst_case_every:
        raise InputError(f"tune-cmaes: worst_case_every: min-max tuning is asmc tune's; must be 0 for CMA-ES, "
                         f"got {cfg.worst_case_every}")
    if cfg.resample_every:
        raise InputError(f"tune-cmaes: resample_every: scenario resampling is asmc tune's; must be 0 for CMA-ES, "
                         f"got {cfg.resample_every}")
    run_folder = folder(out_dir, cfg, mj_model, generations, popsize, sigma0)
    saved = run_folder.checkpointed("cmaes.json", resume)
    # read now: a comparison that cannot be made fails before the run, not after it
    grad = None if compare is None else tune.read_history(compare, "tune-cmaes: --compare")
    run_folder.clean(log=log)
    if saved is not None and saved["state"]["outcome"] == "finished":
        try:
            previous = json.loads((out_dir / "cmaes.json").read_text())
        except (OSError, ValueError):
            previous = None
        if isinstance(previous, dict) and previous.get("outcome") == "finished":
            run_folder.finished("outcome finished", log)
            return previous

    def programs(prob) -> list:
        """The generations' population program and the validation's, compiled with the normalisation's."""
        theta = prob.space.project(jnp.asarray(prob.theta0, prob.dtype))
        n = default_popsize(theta.size) if popsize is None else popsize
        thetas = tune.replicate(jnp.broadcast_to(theta, (n,) + theta.shape), prob.train)
        return [(_compiled_population(), (thetas, prob.train, prob.spec)),
                (tune.compiled("eval"), (tune.replicate(theta, prob.val), prob.val, prob.spec))]

    prob = tune.prepare(cfg, mj_model, log, programs=programs)
    dtype, spec = prob.dtype, prob.spec
    x0 = np.clip(prob.theta0, prob.space.lo, prob.space.hi).ravel()
    device = jax.devices()[0]  # for the record
    record = {"config": cfg.to_json(), "model_sha256": model_digest(mj_model), "command": command, "commit": git_commit(),
              "device": f"{device.platform}: {device.device_kind}", "sigma0": sigma0,
              "rollout_cost_note": "rollouts = (candidates per generation + the start once) x training scenarios (forward only)",
              "resumed_at_generations": []}
    if saved is None:
        # the strategy's own random stream (seeded as cma seeds the global one, so the same samples): it
        # travels in the strategy's pickle, whatever else draws from numpy's global stream
        opts = {"bounds": [prob.space.lo.ravel().tolist(), prob.space.hi.ravel().tolist()], "seed": float("nan"),
                "randn": np.random.RandomState(cfg.seed + 1).randn, "verbose": -9, "maxiter": generations}
        if popsize is not None:
            opts["popsize"] = popsize
        es = cma.CMAEvolutionStrategy(x0.tolist(), sigma0, opts)
        gens = []
        done = _Done(0, pickle.dumps(es), float("inf"), x0, 0)
    else:
        st, arr = saved["state"], saved["arrays"]
        gens = list(st["generations"])
        best = float("inf") if st["best"] is None else float(st["best"])
        done = _Done(st["next_generation"], arr["es"].tobytes(), best, np.asarray(arr["best_x"], np.float64), len(gens))
        es = pickle.loads(done.es)
        record["resumed_at_generations"] = list(st.get("resumed_at_generations", [])) + [done.next_generation]
        if st.get("device") != record["device"]:
            log(f"cma-es: resuming on {record['device']}, saved on {st.get('device')}: not bitwise the run it continues")
        log(f"cma-es: resuming {out_dir} at generation {done.next_generation} of {generations}")
    shape = prob.theta0.shape

    def save(outcome: str, extra: dict | None = None) -> dict:
        """The checkpoint (``done``), then cmaes.json and gains.json (``selected``: of the best-so-far
        candidates, the one with the lowest validation loss)."""
        hist = gens[:done.n_generations]
        run_folder.write_checkpoint({"outcome": outcome, "next_generation": done.next_generation, "generations": hist,
                                     "best": done.best, "device": record["device"],
                                     "initial_loss": record["initial_loss"],
                                     "initial_val_loss": record["initial_val_loss"],
                                     "resumed_at_generations": record["resumed_at_generations"]},
                                    es=np.frombuffer(done.es, np.uint8), best_x=done.best_x)
        theta_best = done.best_x.reshape(shape)
        rec = dict(record, outcome=outcome, popsize=hist[0]["popsize"] if hist else es.popsize, generations=hist,
                   final_best_loss=done.best if hist else None, final_gains=prob.space.gains_json(theta_best),
                   pinned=prob.space.pinned(theta_best), wall_s=time.perf_counter() - t_start, **(extra or {}))
        rec["selected"] = selected(hist, rec["final_gains"])
        write_json_atomic(out_dir / "cmaes.json", rec)
        write_json_atomic(out_dir / "gains.json", rec["selected"]["gains"])
        return rec

    last_save = time.perf_counter()
    # wall time so far, compilation included, continued across resumes (from the last generation saved)
    elapsed0 = gens[done.n_generations - 1].get("elapsed_s", 0.0) if done.n_generations else 0.0
    best_val = gens[done.n_generations - 1].get("best_val_loss") if done.n_generations else None

    def validate(x) -> float:
        """The validation loss of candidate ``x`` (the gradient run's validation batch and loss)."""
        theta = tune.replicate(jnp.asarray(np.reshape(x, shape), dtype), prob.val)
        return float(tune.eval_fn(theta, prob.val, spec)["loss"])

    # The starting point is scored too (cma scores only its samples): the best so far starts there, so a
    # short run whose samples are all worse than the start keeps the start. It is scored as a population of
    # copies, the program the generations run, not a new one to compile (a generation's time, once).
    if saved is None:
        xs0 = np.repeat(x0[None], es.popsize, axis=0)
        losses0, _ = population_losses(tune.replicate(jnp.asarray(np.reshape(xs0, (-1,) + shape), dtype), prob.train),
                                       prob.train, spec)
        loss0 = float(np.asarray(losses0)[0])
        record["initial_loss"], record["initial_val_loss"] = loss0, validate(x0)
        if math.isfinite(loss0):
            done = dataclasses.replace(done, best=loss0)
    else:
        record["initial_loss"] = saved["state"].get("initial_loss")
        record["initial_val_loss"] = saved["state"].get("initial_val_loss")
    if done.n_generations == 0:
        best_val = record["initial_val_loss"]

    try:
        with stop_on_signals():
            with progress(generations, "cma-es", "gen", initial=done.next_generation) as bar:
                for g in range(done.next_generation, generations):
                    xs = es.ask()
                    thetas = tune.replicate(jnp.asarray(np.reshape(xs, (-1,) + shape), dtype), prob.train)
                    losses, n_bad = population_losses(thetas, prob.train, spec)
                    losses = np.asarray(losses, np.float64)
                    # cma minimises; a non-finite loss (should not happen: diverged scenarios are penalised) is worst
                    fit = np.where(np.isfinite(losses), losses, np.inf)
                    es.tell(xs, [float(x) if np.isfinite(x) else 1e30 for x in fit])
                    i = int(np.argmin(fit))
                    best, best_x = done.best, done.best_x
                    if fit[i] < best:
                        best, best_x = float(fit[i]), np.asarray(xs[i])
                        # validated when it changes, so the curve can be read against the gradient run's
                        best_val = validate(best_x)
                    gens[done.n_generations:] = [{
                        "generation": g, "rollouts": ((g + 1) * len(xs) + 1) * cfg.n_train, "popsize": len(xs),
                        "best_loss": float(fit[i]),
                        "mean_loss": float(np.mean(fit[np.isfinite(fit)])) if np.isfinite(fit).any() else None,
                        "best_so_far": best, "best_val_loss": best_val, "n_diverged_best": int(np.asarray(n_bad)[i]),
                        "best_gains": prob.space.gains_json(best_x.reshape(shape)),
                        "elapsed_s": elapsed0 + time.perf_counter() - t_start}]
                    done = _Done(g + 1, pickle.dumps(es), best, best_x, len(gens))
                    bar.set_postfix(best=f"{best:.4g}")
                    bar.update(1)
                    if g + 1 < generations and ((g + 1) % checkpoint_every == 0
                                                or time.perf_counter() - last_save >= checkpoint_seconds):
                        save("in progress")
                        last_save = time.perf_counter()
                    if on_generation is not None:
                        on_generation(g)
            val_loss = validate(done.best_x)
    except KeyboardInterrupt:
        save("interrupted")
        log(f"cma-es: interrupted after {done.next_generation} of {generations} generations; wrote {out_dir}/"
            f"cmaes.json, gains.json, {CHECKPOINT}; continue with --resume")
        raise
    extra = {"final_val_loss": val_loss}
    if grad is not None:
        extra["comparison"] = compare_runs({"final_best_loss": done.best, "generations": gens, "config": record["config"]},
                                           grad)
    record = save("finished", extra)
    best = done.best
    if compare is not None:
        c = record["comparison"]
        log(f"cma-es: gradient tuning reaches CMA-ES's final loss {best:.4g} after {c['grad_rollouts_to_reach']} "
            f"rollouts against CMA-ES's {c['cmaes_rollouts']} (ratio {c['ratio']})")
    return record


def selected(generations: list, final_gains: dict) -> dict:
    """The candidate gains.json holds: of the best-so-far candidates (each validated when it became the best),
    the one with the lowest validation loss, as ``asmc tune`` keeps its iterate with the lowest validation
    loss: the best training loss of a small batch can be bought with the tail of scenarios it never saw.
    Returns {"gains", "generation", "train_loss", "val_loss", "rule"}; without any validation yet, the best
    candidate by training loss."""
    rows = [g for g in generations if g.get("best_val_loss") is not None and g.get("best_gains") is not None]
    if not rows:
        return {"gains": final_gains, "generation": None, "train_loss": None, "val_loss": None,
                "rule": "best training loss (no validation yet)"}
    g = min(rows, key=lambda r: (r["best_val_loss"], r["generation"]))
    return {"gains": g["best_gains"], "generation": g["generation"], "train_loss": g["best_so_far"],
            "val_loss": g["best_val_loss"], "rule": "lowest validation loss among the best-so-far candidates"}


def compare_runs(cma_record: dict, grad_history: dict) -> dict:
    """Rollouts the gradient run needed to reach CMA-ES's final best loss, and the ratio to CMA-ES's."""
    target = cma_record["final_best_loss"]
    cma_rollouts = cma_record["generations"][-1]["rollouts"]
    # rollouts spent before the loss at iteration i was known: (i + 1) value-and-gradient passes
    reach = next(((h["iteration"] + 1) * grad_history["n_train"] for h in grad_history["history"]
                  if h["loss"] is not None and h["loss"] <= target), None)
    # CMA-ES: the first generation whose best-so-far is already within 0.1% of its final best
    # (the log transform's losses can be negative: the tolerance is taken on |target|)
    cma_reach = next(g["rollouts"] for g in cma_record["generations"] if g["best_so_far"] <= target + 1e-3 * abs(target))
    # through JSON, so that the record's tuples and the loaded history's lists compare equal
    same = json.loads(json.dumps(grad_history["config"])) == json.loads(json.dumps(cma_record["config"]))
    return {"target_loss": target, "cmaes_rollouts": cma_rollouts, "cmaes_rollouts_to_within_0.1pct": cma_reach,
            "grad_rollouts_to_reach": reach, "ratio": None if reach is None else reach / cma_rollouts,
            "meets_one_fifth": None if reach is None else reach <= cma_rollouts / 5, "same_config": same}
