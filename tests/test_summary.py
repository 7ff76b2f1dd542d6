"""What a tuning run says it found (``tuning.summary``), on hand-built records: the kept iterate and why, its
losses against the initial and the last iterate's, so that a run whose last iterate is worse than its start
does not read as a failure when gains.json holds a better one."""

from asmc_jax.tuning import summary

GAINS = {"controller": "basmc", "b": [15.0, 16.0, 17.0], "h": [0.1] * 3, "psi": [60.0] * 3, "sigma": [1.0] * 3,
         "z_max": [None] * 3, "saturation": "tanh"}  # z_max None: no cap


def _tune_record(**over):
    history = [{"iteration": 0, "loss": 3.0, "val_loss": 4.77}, {"iteration": 1, "loss": 2.0, "val_loss": 2.46},
               {"iteration": 2, "loss": 8.133, "val_loss": 6.1}]
    rec = {"history": history, "outcome": "finished", "method": "adam", "best": {**history[1], "by": "val_loss"},
           "final_gains": GAINS, "any_pinned": False, "val_check": {"rises": False},
           "config": {"controller": "asmc", "n_train": 4, "n_val": 4, "horizon": 3.0, "profile": "realistic"},
           "command": "asmc tune --config smoke", "commit": "abc", "device": "cpu: cpu"}
    rec.update(over)
    return rec


def test_the_kept_iterate_is_named_with_its_losses_against_the_initial_and_the_last():
    lines, md = summary.tune_summary(_tune_record())
    assert ("tune: gains.json holds iteration 1's gains (the lowest validation loss): training 3 -> 2, "
            "validation 4.77 -> 2.46 (initial -> kept)") in lines
    assert "tune: the last iterate (2, in last_gains.json): training 8.133, validation 6.1" in lines
    assert "| **kept** (gains.json) | 1 | 2 | 2.46 |" in md and "| last (last_gains.json) | 2 | 8.133 | 6.1 |" in md
    assert "| b | 15 | 16 | 17 |" in md and "| z_max | none | none | none |" in md and "`asmc tune --config smoke`" in md


def test_warnings_appear_only_when_they_hold():
    quiet, _ = summary.tune_summary(_tune_record())
    rise = {"rises": True, "from_iteration": 1, "to_iteration": 2, "val_loss_from": 2.46, "val_loss_to": 6.1}
    loud, _ = summary.tune_summary(_tune_record(any_pinned=True, val_check=rise))
    assert not any("pinned" in x or "rose" in x for x in quiet)
    assert any("pinned" in x for x in loud)
    assert "tune: the validation loss rose over the last fifth of the iterations (2.46 at iteration 1 -> 6.1 at 2): " \
           "past there the steps fit the training batch only" in loud


def test_a_run_without_a_finite_loss_keeps_the_initial_gains():
    lines, _ = summary.tune_summary(_tune_record(history=[{"iteration": 0, "loss": None}], best=None))
    assert "tune: gains.json holds the initial gains (no finite loss)" in lines


def test_cmaes_names_the_selected_candidate_and_a_better_trained_one_it_did_not_keep():
    rec = {"generations": [{"rollouts": 64}, {"rollouts": 128}], "popsize": 8, "outcome": "finished",
           "initial_val_loss": 1.5, "final_best_loss": -1.2, "final_val_loss": 0.3,
           "selected": {"generation": 0, "train_loss": -0.4, "val_loss": -0.2, "gains": GAINS,
                        "rule": "lowest validation loss among the best-so-far candidates"}}
    lines, md = summary.cmaes_summary(rec)
    assert lines[0] == "cma-es: outcome: finished after 2 generations of 8 (128 rollouts)"
    assert "training -0.4, validation 1.5 -> -0.2 (initial -> kept)" in lines[1]
    assert lines[2] == "cma-es: the lowest training loss, -1.2, validates at 0.3: not kept"
    assert "| **kept** (gains.json) | generation 0 | -0.4 | -0.2 |" in md
