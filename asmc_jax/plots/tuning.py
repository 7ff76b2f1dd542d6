"""Figures of tuning runs: the loss of a gradient run (``loss_figure``), tuners side by side on one config
(``curve_figure``) and the held-out report's box plots (``heldout_figure``), each drawn from the run's
record (history.json, cmaes.json, report.json) without simulating."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from asmc_jax import style
from asmc_jax.plots.common import save_figure
from asmc_jax.tuning import gradient, report


def loss_figure(record: dict, path) -> Path:
    """``loss.png`` of an ``asmc tune`` run (its history.json record): the training loss per iteration and the
    validation loss where evaluated, titled with what the loss J is (``gradient.tail_terms``)."""
    h = record["history"]
    it = [e["iteration"] for e in h if e["loss"] is not None]
    loss = [e["loss"] for e in h if e["loss"] is not None]
    val = [(e["iteration"], e["val_loss"]) for e in h if e.get("val_loss") is not None]
    cfg = record["config"]
    fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
    ax.plot(it, loss, color=style.BLUE, linestyle="-", label=f"training ({record['n_train']} scenarios)")
    if val:
        ax.plot(*zip(*val), "o--", color=style.VERMILLION, ms=3, label=f"validation ({record['n_val']} scenarios)")
    ax.set_xlabel("iteration")
    extra = gradient.tail_terms(cfg)
    if cfg.get("transform", "linear") == "log":
        what = f"{cfg['reduce']} of weighted log-ratios" + (f" (0 at the paper's gains) + {' + '.join(extra)}" if extra
                                                             else "; 0 at the paper's gains")
    else:
        ax.set_yscale("log")
        what = f"{cfg['reduce']}; 1 per term at the paper's gains" + (f", + {' + '.join(extra)}" if extra else "")
    ax.set_ylabel("loss J")
    ax.set_title(f"gain tuning, {cfg['profile']} profile, {cfg['horizon']:g} s horizon, seed {cfg['seed']}\n"
                 f"loss J: {what}", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return save_figure(fig, Path(path))


def run_curve(record: dict) -> tuple[str, list, str]:
    """(kind, rows, note) of a tuning record: CMA-ES's cmaes.json or tune's history.json; each row (rollouts,
    wall time s, training loss, validation loss or None), in order. CMA-ES's training loss is its best so far
    and its validation that of the best-so-far candidate; the trust region's rollouts are its own count
    (Jacobian passes as one rollout per tangent, every scored candidate), Adam's one value-and-gradient
    rollout per training scenario."""
    if "generations" in record:
        rows = [(x["rollouts"], x.get("elapsed_s"), x["best_so_far"], x.get("best_val_loss")) for x in record["generations"]]
        return f"CMA-ES (population {record['popsize']})", rows, "best so far"
    h = [x for x in record["history"] if x["loss"] is not None]
    if record.get("method") == "trust-region":
        rows = [(x["rollouts"], x.get("elapsed_s"), x["loss"], x.get("val_loss")) for x in h]
        return "trust region", rows, "forward-rollout equivalents"
    # rollouts spent before the loss at iteration i was known: (i + 1) value-and-gradient passes
    rows = [((x["iteration"] + 1) * record["n_train"], x.get("elapsed_s"), x["loss"], x.get("val_loss")) for x in h]
    return "Adam", rows, "1 rollout = 1 value-and-gradient"


def curve_figure(records: list, path, labels: list | None = None) -> Path:
    """Tuning runs on one config side by side (``run_curve``: CMA-ES and gradient records), training and
    validation loss, (a) against rollouts spent on training, (b) against wall time (compilation included).
    ``labels``: one per record (default: the tuner's name); records without validation or wall time say so."""
    colors = style.PALETTE
    runs = []
    for i, rec in enumerate(records):
        kind, rows, note = run_curve(rec)
        runs.append((labels[i] if labels else kind, colors[i % len(colors)], rows, note))
    cfg = records[0]["config"]
    with style.context():
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), layout="constrained", sharey=True)
        for ax, col, xlabel in ((axes[0], 0, "rollouts spent on training (scenario simulations)"),
                                (axes[1], 1, "wall time, compilation included (s)")):
            missing = []
            for name, color, rows, note in runs:
                rows = [r for r in rows if r[col] is not None]
                if not rows:
                    missing.append(name)
                    continue
                ax.plot([r[col] for r in rows], [r[2] for r in rows], color=color, linestyle="-",
                        label=f"{name} training ({note})" if col == 0 else f"{name} training")
                val = [r for r in rows if r[3] is not None]
                if val:
                    best = min(r[3] for r in val)
                    ax.plot([r[col] for r in val], [r[3] for r in val], "o--", color=color, ms=3, mfc="white",
                            label=f"{name} validation (lowest {best:.3g})")
            if missing:
                ax.text(0.02, 0.02, f"not recorded for: {', '.join(missing)}", transform=ax.transAxes, fontsize=8,
                        color=style.GREY)
            if col == 0:
                ax.set_xscale("log")  # rollouts span decades; wall time reads best on a linear axis
            ax.set_xlabel(xlabel)
            ax.grid(True, which="both", alpha=0.3)
            if ax.get_lines():
                ax.legend(fontsize=7)
        if cfg.get("transform", "linear") == "linear":
            axes[0].set_yscale("log")  # the log transform's J is a log-ratio, negative once better than the paper's
        plain_log = cfg.get("transform") == "log" and not gradient.tail_terms(cfg)
        axes[0].set_ylabel("loss J (lower is better; 0 = the paper's gains)" if plain_log
                           else "loss J (lower is better)")
        axes[0].set_title("(a) against rollouts", fontsize=10)
        axes[1].set_title("(b) against wall time", fontsize=10)
        fig.suptitle(f"tuners on one config: {cfg.get('controller', 'asmc')} law, {cfg['profile']} profile, "
                     f"{cfg['n_train']} training / {cfg.get('n_val', '?')} validation scenarios x {cfg['horizon']:g} s",
                     fontsize=11)
        return save_figure(fig, Path(path))


def _target_label(metric: str) -> str:
    """The legend entry of a metric's target lines (``report.TARGETS``: one ratio per law)."""
    paper_law, bounded = report.TARGETS["asmc"][metric], report.TARGETS["basmc"][metric]
    if paper_law == bounded:
        return f"target: {paper_law:g} x the paper's median"
    return f"target: {paper_law:g} x the paper's median ({bounded:g} x for the bounded law)"


def heldout_figure(content: dict, path) -> Path:
    """``heldout.png`` of an ``asmc tune-report`` (its report.json content): box plots of ``report.METRICS``
    per gains x saturation over the non-diverged runs, each box with its count of diverged runs under it
    (they cannot be drawn: no finite metric), the paper's gains' median under the same saturation (dotted)
    and, for the tuned sets, the target of their law (``report.TARGETS`` x that median, dashed)."""
    keys = [(r["gains"], r["saturation"]) for r in content["table"]]
    n_div = {(r["gains"], r["saturation"]): r["n_diverged"] for r in content["table"]}
    paper = {r["saturation"]: r["median"] for r in content["table"] if r["gains"] == "paper"}
    laws = {r["gains"]: report.law_of(r) for r in content["table"]}
    labelled = set()
    with style.context():
        # one metric a row, the gains sets along a shared x axis: room for a dozen labelled boxes
        fig, axes = plt.subplots(3, 1, figsize=(max(9.0, 1.25 * len(keys) + 2.5), 10.5), layout="constrained",
                                 sharex=True)
        for ax, k in zip(axes, report.METRICS):
            data = [[x[k] for x in content["runs"] if (x["gains"], x["saturation"]) == key and not x["diverged"]]
                    for key in keys]
            ax.boxplot([d if d else [np.nan] for d in data], showfliers=True,
                       medianprops=dict(color=style.VERMILLION, linewidth=1.6),
                       flierprops=dict(marker=".", markersize=3, markerfacecolor=style.GREY, markeredgecolor=style.GREY))
            for x, (g, sat) in enumerate(keys, start=1):
                ref = paper.get(sat, {}).get(k)
                if ref:
                    ax.plot([x - 0.42, x + 0.42], [ref, ref], **style.LIMIT,
                            label="paper's gains, median (same saturation)" if x == 1 else None)
                    if laws[g] is None:
                        continue  # the baselines have no targets
                    ax.plot([x - 0.42, x + 0.42], [report.TARGETS[laws[g]][k] * ref] * 2, color=style.BLUE, linestyle="--",
                            linewidth=1.3, label=None if k in labelled else _target_label(k))
                    labelled.add(k)
            ax.set_yscale("log")
            ax.set_ylabel(f"{k} ({report.UNITS[k]})")
            ax.grid(True, which="both", axis="y", alpha=0.3)
            ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
        labels = [f"{g}\n{s}\n{n_div[(g, s)]} div." for g, s in keys]
        axes[-1].set_xticks(range(1, len(keys) + 1), labels, fontsize=8.5)
        for tick, key in zip(axes[-1].get_xticklabels(), keys):
            if n_div[key]:
                tick.set_color(style.VERMILLION)
                tick.set_fontweight("bold")
        n_total = sum(n_div.values())
        fig.suptitle(f"{content['n']} held-out scenarios in C MuJoCo, {content['profile']} profile: boxes over the "
                     "runs that did not diverge; under each, its count of diverged runs ('div.', not drawn)"
                     + (f", {n_total} in all" if n_total else ""), fontsize=11)
    return save_figure(fig, Path(path))
