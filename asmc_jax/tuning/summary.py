"""What a tuning run found, for the terminal and ``report.md`` beside its record: the gains it keeps in
``gains.json``, why those (the rule that picked them), and the training and validation loss of those gains
against the initial ones and the last iterate's.

``tune_summary`` reads an ``asmc tune`` record (``history.json``), ``cmaes_summary`` an ``asmc tune-cmaes``
record (``cmaes.json``); both return (terminal lines, markdown).
"""

from __future__ import annotations

import math


def _loss(x) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.4g}"


def _arrow(a, b) -> str:
    return f"{_loss(a)} -> {_loss(b)}"


def _gains_table(gains: dict) -> list[str]:
    """The gains as a markdown table, a row per field, a column per joint."""
    rows = [(k, v) for k, v in gains.items() if isinstance(v, list)]
    scalars = ", ".join(f"{k} `{v}`" for k, v in gains.items() if not isinstance(v, list))
    lines = [f"Gains ({scalars}):", "", "| field | joint 1 | joint 2 | joint 3 |", "|---|---|---|---|"]
    lines += [f"| {k} | " + " | ".join("none" if x is None else f"{x:.4g}" for x in v) + " |" for k, v in rows]
    return lines


def _markdown(title: str, record: dict, facts: list[str], table: list[list[str]], gains: dict) -> str:
    cfg = record.get("config", {})
    lines = [f"# {title}", "", f"Command: `{record.get('command') or '(library call)'}`, commit "
             f"{record.get('commit') or 'unknown'}, on {record.get('device', 'unknown')}. "
             f"{cfg.get('controller', 'asmc')} on {cfg.get('n_train')} training and {cfg.get('n_val')} validation "
             f"scenarios x {cfg.get('horizon')} s ({cfg.get('profile')} profile).", ""]
    lines += [f"- {f}" for f in facts]
    lines += ["", "| gains | iterate | training loss | validation loss |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(row) + " |" for row in table]
    lines += ["", "`gains.json`:", ""] + _gains_table(gains)
    return "\n".join(lines) + "\n"


def tune_summary(record: dict) -> tuple[list[str], str]:
    """An ``asmc tune`` run: the kept iterate (``best``: the lowest validation loss) against the initial gains
    (iteration 0) and the last iterate (``last_gains.json``)."""
    history = [h for h in record["history"] if h.get("loss") is not None]
    first, last, best = (history[0] if history else {}), (history[-1] if history else {}), record.get("best")
    rule = {"val_loss": "the lowest validation loss", "loss": "the lowest training loss (no validation loss)"}
    facts = [f"outcome: {record['outcome']} after {len(record['history'])} evaluations ({record['method']})"]
    if record["method"] == "trust-region":
        tries = [t for h in record["history"] for t in h.get("tries", [])]
        ok = sum(t["accepted"] for t in tries)
        facts.append(f"{sum('tries' in h for h in record['history'])} Jacobian passes, {ok} steps accepted, "
                     f"{len(tries) - ok} candidates refused")
    searches = [h for h in record["history"] if h.get("worst_case", {}).get("ep_max_after_1s")]
    if searches:
        worst = [max(h["worst_case"]["ep_max_after_1s"]) * 1e3 for h in searches]
        facts.append(f"min-max: {len(searches)} worst-case searches "
                     f"({sum(h['worst_case']['rollouts'] for h in searches):,} rollouts), the worst plant found at "
                     "iterations " + ", ".join(f"{h['iteration']}: {w:.3g} mm" for h, w in zip(searches, worst))
                     + " (ep_max after 1 s); the training batch changes at each, so its losses compare within a "
                     "search's span only")
    every = (record.get("config") or {}).get("resample_every")
    if every:
        draws = len({h["batch_draw"] for h in record["history"] if "batch_draw" in h})
        facts.append(f"scenario resampling: a fresh training batch every {every} iteration(s), {draws} drawn; "
                     "training losses compare within a draw only, the validation batch is the same throughout")
    if best:
        kept = (f"gains.json holds iteration {best['iteration']}'s gains ({rule.get(best['by'], best['by'])}): "
                f"training {_arrow(first.get('loss'), best.get('loss'))}, validation "
                f"{_arrow(first.get('val_loss'), best.get('val_loss'))} (initial -> kept)")
    else:
        kept = "gains.json holds the initial gains (no finite loss)"
    facts.append(kept)
    if record.get("any_pinned"):
        facts.append("some gains end at an edge of their search range (history.json: pinned)")
    check = record.get("val_check") or {}
    if check.get("rises"):
        facts.append(f"the validation loss rose over the last fifth of the iterations ({_loss(check['val_loss_from'])} "
                     f"at iteration {check['from_iteration']} -> {_loss(check['val_loss_to'])} at "
                     f"{check['to_iteration']}): past there the steps fit the training batch only")
    if best and last and last.get("iteration") != best.get("iteration"):
        facts.append(f"the last iterate ({last['iteration']}, in last_gains.json): training {_loss(last.get('loss'))}, "
                     f"validation {_loss(last.get('val_loss'))}")
    table = [["initial", "0", _loss(first.get("loss")), _loss(first.get("val_loss"))]]
    if best:
        table.append(["**kept** (gains.json)", str(best["iteration"]), _loss(best.get("loss")), _loss(best.get("val_loss"))])
    if last:
        table.append(["last (last_gains.json)", str(last.get("iteration")), _loss(last.get("loss")),
                      _loss(last.get("val_loss"))])
    lines = [f"tune: {f}" for f in facts]
    return lines, _markdown("asmc tune", record, facts, table, record["final_gains"])


def cmaes_summary(record: dict) -> tuple[list[str], str]:
    """An ``asmc tune-cmaes`` run: the selected best-so-far candidate (the lowest validation loss) against the
    initial mean's validation loss and the run's best training candidate."""
    gens, sel = record["generations"], record["selected"]
    rollouts = gens[-1]["rollouts"] if gens else 0
    facts = [f"outcome: {record['outcome']} after {len(gens)} generations of {record.get('popsize')} "
             f"({rollouts} rollouts)"]
    initial_val = record.get("initial_val_loss")
    facts.append(f"gains.json holds generation {sel['generation']}'s best ({sel['rule']}): training "
                 f"{_loss(sel['train_loss'])}, validation {_arrow(initial_val, sel['val_loss'])} (initial -> kept)")
    if record.get("final_best_loss") is not None and record["final_best_loss"] != sel["train_loss"]:
        facts.append(f"the lowest training loss, {_loss(record['final_best_loss'])}, validates at "
                     f"{_loss(record.get('final_val_loss'))}: not kept")
    table = [["initial (the starting point)", "–", "– (not scored)", _loss(initial_val)],
             ["**kept** (gains.json)", f"generation {sel['generation']}", _loss(sel["train_loss"]), _loss(sel["val_loss"])],
             ["lowest training loss", "–", _loss(record.get("final_best_loss")), _loss(record.get("final_val_loss"))]]
    lines = [f"cma-es: {f}" for f in facts]
    return lines, _markdown("asmc tune-cmaes", record, facts, table, sel["gains"])
