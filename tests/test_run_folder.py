"""The run folder (``asmc_jax.run_folder``): refuse or resume, a folder of another command or another run,
checkpoints, stale temporaries, Ctrl-C and SIGTERM; and the same mismatch answered the same way by every command
that writes one (sweep, tune, tune-cmaes, accuracy, envelope). Nothing here is compiled."""

import dataclasses
import gc
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from asmc_jax import data
from asmc_jax import run_folder as rf
from asmc_jax import tuning as tn
from asmc_jax.control import gains as gm
from asmc_jax.errors import InputError
from asmc_jax.experiments import accuracy as acc
from asmc_jax.experiments import envelope as env
from asmc_jax.experiments import sweep as mc
from asmc_jax.model import robot
from asmc_jax.scenario.scenarios import SamplingConfig
from asmc_jax.sim.step import SimConfig
from asmc_jax.tuning import cmaes
from asmc_jax.tuning import gradient as tune


def _run(folder, seed=1, command="tune"):
    return rf.Run(folder, command, {"seed": seed, "horizon": 0.1, "comment": "any"}, ignore=("comment",))


def test_fresh_held_and_resumed(tmp_path):
    run = _run(tmp_path / "out")
    assert run.check([], resume=False) is False and run.check([], resume=True) is False  # missing folder
    (tmp_path / "out").mkdir()
    assert run.check([], resume=True) is False  # --resume on an empty folder starts afresh
    record = rf.Record(tmp_path / "out" / "x.json", fields={"seed": 1, "horizon": 0.1, "comment": "other"})
    with pytest.raises(InputError, match=r"^tune: .*out already holds a run \(x.json\); pass --resume to continue "
                                         r"it, or choose a new --out$"):
        run.check([record], resume=False)
    assert run.check([record], resume=True) is True  # the comment does not count
    logs = []
    run.finished("outcome finished", logs.append)
    assert logs == [f"tune: {tmp_path / 'out'} holds a complete run (outcome finished); nothing to resume, "
                    "returned as it is"]


def test_records_of_another_run_are_refused_naming_what_differs(tmp_path):
    run = _run(tmp_path)
    path = tmp_path / "r"
    cases = [
        (rf.Record(path, fields={"seed": 2, "horizon": 0.2}),
         "made with another configuration: differs in horizon, seed"),
        (rf.Record(path, digest="a" * 64), f"fingerprint aaaaaaaaaaaa, this run's {run.fingerprint[:12]}"),
        (rf.Record(path), "it records no fingerprint (written by an older asmc, or another program)"),
    ]
    for record, why in cases:
        for resume in (False, True):
            with pytest.raises(InputError) as err:
                run.check([record], resume)
            assert str(err.value) == f"tune: {path} belongs to another run ({why}); refusing to mix results: choose a new --out"
    assert run.check([rf.Record(path, digest=run.fingerprint)], True)
    with pytest.raises(InputError, match=r"r cannot be read \(truncated\): it is damaged; remove it"):
        run.check([rf.Record(path, damaged="truncated")], True)
    logs = []  # a record the run makes again: named, and made again on --resume
    assert run.check([rf.Record(path, damaged="truncated", remade=True)], True, log=logs.append)
    assert logs == [f"tune: {path} is damaged (truncated); it is made again"]
    with pytest.raises(InputError, match="already holds a run"):
        run.check([rf.Record(path, damaged="truncated", remade=True)], False)


@pytest.mark.parametrize("marker", sorted(rf.MARKERS))
def test_a_folder_of_another_command_is_refused(tmp_path, marker):
    (tmp_path / marker).mkdir()
    owner = rf.MARKERS[marker]
    for command in ("sweep", "tune", "tune-cmaes", "accuracy", "envelope"):
        run = _run(tmp_path, command=command)
        if command == owner:
            assert run.check([], True) is False
            continue
        with pytest.raises(InputError) as err:
            run.check([], True)
        assert str(err.value) == (f"{command}: {tmp_path / marker} belongs to a run of asmc {owner}, not {command}; "
                                  "refusing to mix results: choose a new --out")


def test_run_record_and_checkpoint_name_their_command(tmp_path):
    _run(tmp_path / "e", command="envelope").write_record()
    with pytest.raises(InputError, match=r"run.json belongs to a run of asmc envelope, not tune;"):
        _run(tmp_path / "e").check([], True)
    _run(tmp_path / "c").write_checkpoint({"outcome": "interrupted"}, x=np.arange(3.0))
    with pytest.raises(InputError, match=r"checkpoint.npz belongs to a run of asmc tune, not tune-cmaes;"):
        _run(tmp_path / "c", command="tune-cmaes").checkpointed("cmaes.json", True)


def test_checkpoint_round_trip_and_what_a_resume_needs(tmp_path):
    run = _run(tmp_path)
    assert run.checkpointed("history.json", True) is None  # nothing there: afresh
    run.write_checkpoint({"outcome": "interrupted", "next_iteration": 3}, theta=np.arange(4.0))
    with pytest.raises(InputError, match=r"already holds a run \(checkpoint.npz\); pass --resume"):
        run.checkpointed("history.json", False)
    saved = run.checkpointed("history.json", True)
    assert saved["state"]["next_iteration"] == 3 and saved["state"]["command"] == "tune"
    np.testing.assert_array_equal(saved["arrays"]["theta"], np.arange(4.0))
    with pytest.raises(InputError, match=r"made with another configuration: differs in seed\)"):
        _run(tmp_path, seed=2).checkpointed("history.json", True)
    (tmp_path / rf.CHECKPOINT).write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(InputError, match=r"checkpoint.npz cannot be read \(.*\): it is damaged"):
        run.checkpointed("history.json", True)
    (tmp_path / rf.CHECKPOINT).unlink()
    (tmp_path / "history.json").write_text("{}")
    with pytest.raises(InputError, match=r"holds history.json but no checkpoint.npz; nothing to resume"):
        run.checkpointed("history.json", True)


def test_stale_temporaries_are_removed_and_named(tmp_path):
    (tmp_path / "chunks").mkdir()
    (tmp_path / ".summary.json.ab12.tmp").write_text("{")
    (tmp_path / "chunks" / ".chunk_000001.parquet.cd34.parquet.tmp").write_bytes(b"half")
    (tmp_path / "keep.json").write_text("{}")
    logs = []
    stale = _run(tmp_path, command="sweep").clean("chunks", log=logs.append)
    assert sorted(p.name for p in stale) == [".chunk_000001.parquet.cd34.parquet.tmp", ".summary.json.ab12.tmp"]
    assert not list(tmp_path.rglob("*.tmp")) and (tmp_path / "keep.json").exists()
    assert logs[0].startswith("sweep: removed 2 temporary file(s) of killed writes (")
    assert _run(tmp_path).clean() == []


def test_sigterm_is_an_interrupt_inside_and_nothing_outside():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt, match="signal") as caught:
        with rf.stop_on_signals():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises as soon as the signal is taken
    assert signal.getsignal(signal.SIGTERM) is before
    assert rf.exit_code(caught.value) == 143  # 128 + SIGTERM, as a shell reports a process it ended
    seen = []

    def other_thread():  # signal handlers belong to the main thread: left alone
        with rf.stop_on_signals():
            seen.append(signal.getsignal(signal.SIGTERM))
    t = threading.Thread(target=other_thread)
    t.start()
    t.join()
    assert seen == [before]



def test_an_interrupt_that_python_swallows_is_raised_again():
    """Ctrl-C taken inside a gc callback (JAX registers one) is swallowed there by Python ("Exception
    ignored in ..."); inside stop_on_signals it is raised again at the next line of the run, so the run stops."""
    ran = []

    def callback(phase, info):
        if phase == "start" and not ran:
            ran.append(phase)
            signal.raise_signal(signal.SIGINT)  # the handler runs here, inside the callback

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # as Python starts, whoever started us
    try:
        with pytest.raises(KeyboardInterrupt) as caught:
            with rf.stop_on_signals():
                gc.callbacks.append(callback)
                try:
                    gc.collect()
                    for _ in range(10_000):  # lines where it can be raised again
                        pass
                finally:
                    gc.callbacks.remove(callback)
        assert ran and rf.exit_code(caught.value) == 130
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)


def test_an_ignored_interrupt_stays_ignored():
    """A process started with SIGINT ignored (nohup, a script's background job) keeps ignoring it inside
    stop_on_signals, and the block runs to its end."""
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with rf.stop_on_signals():
            signal.raise_signal(signal.SIGINT)
            for _ in range(10_000):  # lines where an interrupt would be raised
                pass
            ended = True
        assert ended and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


@pytest.mark.parametrize("second", [False, True])
def test_a_process_that_keeps_running_after_a_signal_is_ended(tmp_path, second):
    """With exit_after (the command line's use), a process still running that long after SIGTERM (here one
    that swallows every interrupt, as a long XLA call keeps Python's handler from running) ends with 143 and
    its last words; a second signal ends it at once."""
    script = tmp_path / "stubborn.py"
    script.write_text(
        "import signal, time\n"
        "from asmc_jax.run_folder import stop_on_signals\n"
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"  # as from a terminal, whoever started us
        "with stop_on_signals(%s, lambda s: print('last words', s, flush=True)):\n"
        "    ready = False\n"
        "    while True:\n"
        "        try:\n"
        "            if not ready:\n"
        "                ready = True\n"
        "                print('ready', flush=True)\n"
        "            time.sleep(10)\n"
        "        except KeyboardInterrupt:\n"
        "            pass\n" % (30.0 if second else 1.0))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "ready\n"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        if second:
            time.sleep(0.5)
            proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 143
        assert time.monotonic() - t0 < (5 if second else 10)
        assert proc.stdout.read() == "last words 15\n"
    finally:
        if proc.poll() is None:
            proc.kill()


# ------------------------------------------------------------------ every client, the same answer


def _sweep(folder, seed):
    spec = mc.SweepSpec(n=16, seed=seed, sampling={}, scenario_file_sha256=None, gains={}, sim={}, chunk_size=8,
                        precision="float32", model_sha256="m")

    def write():
        mc.write_json_atomic(folder / "sweep.json", spec.manifest())

    return write, lambda resume: mc._check_folder(folder, spec, resume, lambda m: None), folder / "sweep.json"


def _tune(folder, seed):
    cfg = dataclasses.replace(tn.load_config(data.config_path("smoke")), seed=seed)
    run = tune.folder(folder, cfg, robot.load_model())
    return (lambda: run.write_checkpoint({"outcome": "interrupted"}),
            lambda resume: run.checkpointed("history.json", resume), folder / rf.CHECKPOINT)


def _cmaes(folder, seed):
    cfg = dataclasses.replace(tn.load_config(data.config_path("smoke")), seed=seed)
    run = cmaes.folder(folder, cfg, robot.load_model(), 60, None, 0.3)
    return (lambda: run.write_checkpoint({"outcome": "interrupted"}),
            lambda resume: run.checkpointed("cmaes.json", resume), folder / rf.CHECKPOINT)


def _accuracy(folder, seed):
    base, sampling, gains = SimConfig(horizon=0.1), SamplingConfig(), gm.paper_gains()
    part = folder / "parts" / "ideal_rk4_8_split_float64.npz"

    def write():
        spec = {"n": 3, "seed": seed, "sampling": dataclasses.asdict(sampling), "sim": dataclasses.asdict(base),
                "gains": gains.to_json(), "model_sha256": robot.model_digest(robot.load_model()), "profile": "ideal", "setting": "rk4:8:split", "precision": "float64"}
        acc.write_npz_atomic(part, spec=np.array(json.dumps(spec)), compile_s=0.0, run_s=0.0)

    def check(resume):  # refused before anything runs
        acc.accuracy(folder, robot.load_model(), base, gains, n=3, seed=seed, sampling=sampling, profiles=("ideal",),
                     resume=resume, log=lambda m: None)

    return write, check, part


def _envelope(folder, seed):
    model = robot.load_model()
    args = (3, seed, SamplingConfig(), SimConfig(horizon=0.1), ["asmc"], ["ideal"])
    return (lambda: env.folder(folder, model, *args).write_record(),
            lambda resume: env.envelope(folder, model, *args, resume=resume), folder / rf.RECORD)


@pytest.mark.parametrize("client", [_sweep, _tune, _cmaes, _accuracy, _envelope])
def test_another_seed_is_refused_with_the_same_line_by_every_command(tmp_path, client):
    folder = tmp_path / "out"
    write, _, path = client(folder, seed=1)
    write()
    _, check, _ = client(folder, seed=2)
    command = {_sweep: "sweep", _tune: "tune", _cmaes: "tune-cmaes", _accuracy: "accuracy", _envelope: "envelope"}[client]
    for resume in (False, True):
        with pytest.raises(InputError) as err:
            check(resume)
        assert str(err.value) == (f"{command}: {path} belongs to another run (made with another configuration: "
                                  "differs in seed); refusing to mix results: choose a new --out")
