"""The run folder: what a command's ``--out`` must hold for a run to start, resume or be refused, and how a
run saves its state there.

A run is named by its command and its fingerprint (``Run``): the fields its results depend on (a config, a
sweep's spec), compared field by field with the fields a file records, and their SHA-256 ``digest`` for
files that record only that (a sweep's chunks). Every command that writes a run folder (sweep, tune,
tune-cmaes, accuracy, envelope) reads what its files record into ``Record``s and passes them to
``Run.check`` before anything is compiled, which answers the same way for every command:

- a folder holding another command's run (``MARKERS``, or the command a record names) is refused, naming
  the file and that command;
- a record of another run (another fingerprint) is refused, naming the file and the fields that differ (or
  the two digests), with or without ``--resume``;
- a record that cannot be read is refused, naming it, unless the run makes it again (a sweep's chunk, an
  accuracy part: named in the log and run again on ``--resume``);
- a folder holding this run is refused without ``--resume``; with it the run continues (a finished run is
  returned as it is: ``Run.finished``); ``--resume`` on a folder holding no run starts afresh.

The state of a long run is saved with ``Run.write_checkpoint`` (atomic, through ``asmc_jax.io``) and read
back by ``Run.read_checkpoint``; inside ``stop_on_signals`` Ctrl-C and SIGTERM stop the run at its next line
(``Interrupted``), so that it saves first, and the command line ends a process that does not stop within a few
seconds. ``Run.clean`` removes the temporary files that killed writes left.
"""

from __future__ import annotations

import _thread
import contextlib
import dataclasses
import hashlib
import json
import os
import signal
import socket
import sys
import threading
import time
import zipfile
from pathlib import Path

import numpy as np

from asmc_jax.errors import InputError
from asmc_jax.io import _clean, remove_stale_temps, write_json_atomic, write_npz_atomic

#: The saved state of a checkpointed run (tune, tune-cmaes): arrays, and its JSON record under "state".
CHECKPOINT = "checkpoint.npz"
CHECKPOINT_FORMAT = 1
#: The record of a run whose command keeps no manifest of its own (envelope): its command and fingerprint.
RECORD = "run.json"
#: Files (or folders) only one command writes into its folder: a folder holding one belongs to that command.
MARKERS = {"sweep.json": "sweep", "chunks": "sweep", "history.json": "tune", "cmaes.json": "tune-cmaes",
           "accuracy.json": "accuracy", "parts": "accuracy", "bench.json": "bench",
           "convergence.json": "convergence", "worst_case.json": "worst-case", "report.json": "tune-report",
           "manifest.json": "figures", "identify.json": "identify"}
#: Files that more than one command writes (validate's and reproduce's metrics.json), and ``RECORD``: the
#: command that wrote one is its field "command".
NAMED = (RECORD, "metrics.json")


def foreign(command: str, path, other: str) -> InputError:
    """``command`` asked to write into a folder where ``path`` shows a run of asmc ``other``."""
    return InputError(f"{command}: {path} belongs to a run of asmc {other}, not {command}; refusing to mix results: "
                      "choose a new --out")


def owners(folder) -> list[tuple[Path, str]]:
    """(file, command) for each file in ``folder`` that shows which command's results it holds (``MARKERS``,
    and the field "command" of ``NAMED`` files); [] for a folder that holds none (or no folder)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    out = [(folder / name, command) for name, command in MARKERS.items() if (folder / name).exists()]
    for name in NAMED:
        try:
            obj = json.loads((folder / name).read_text())
        except (OSError, UnicodeDecodeError, ValueError):  # none, or unreadable: it names no command
            continue
        if isinstance(obj, dict) and isinstance(obj.get("command"), str):
            out.append((folder / name, obj["command"]))
    return out


def refuse_foreign(folder, command: str) -> None:
    """Before ``command`` writes into ``folder``: refuse a folder holding another command's results (``owners``),
    which its files would overwrite or mix with. Every command with an output folder checks it here."""
    for path, other in owners(folder):
        if other != command:
            raise foreign(command, path, other)


def comparable(obj):
    """``obj`` as it reads back from JSON (tuples become lists, NumPy scalars numbers, non-finite floats None)."""
    return json.loads(json.dumps(_clean(obj)))


def digest(obj) -> str:
    """SHA-256 of ``obj`` as JSON with sorted keys."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def differing(old: dict, new: dict, ignore=()) -> list[str]:
    """The top-level fields in which two fingerprints differ, sorted (``ignore``: fields left out)."""
    return sorted(k for k in set(old) | set(new) if k not in ignore and old.get(k) != new.get(k))


def short(fp) -> str:
    """A digest as it is named in a message (its first 12 characters)."""
    return fp[:12] if isinstance(fp, str) else "none"


@dataclasses.dataclass(frozen=True)
class Record:
    """What one file of a run folder says about the run it belongs to.

    ``command``: the command that wrote it, where the file says; ``fields`` / ``digest``: its fingerprint,
    where it records one; ``damaged``: why it cannot be read (None: it can); ``remade``: the run makes the
    file again, so a damaged one is run again on ``--resume`` instead of refused; ``marker``: the file only
    shows that a run is there (another record, a checkpoint, says which), so it is not checked itself."""

    path: Path
    command: str | None = None
    fields: dict | None = None
    digest: str | None = None
    damaged: str | None = None
    remade: bool = False
    marker: bool = False


@dataclasses.dataclass(frozen=True)
class Run:
    """One run of ``command`` into ``folder``, named by its fingerprint ``fields`` (what its results depend on,
    as it reads back from JSON; ``ignore``: fields that do not change them, such as a config's comment) and
    their ``digest`` (by default ``digest`` of the fields that count)."""

    folder: Path
    command: str
    fields: dict
    ignore: tuple = ()
    fingerprint: str | None = None  # the digest; computed from the fields where not given

    def __post_init__(self):
        object.__setattr__(self, "folder", Path(self.folder))
        object.__setattr__(self, "fields", comparable(self.fields))
        if self.fingerprint is None:
            object.__setattr__(self, "fingerprint",
                               digest({k: v for k, v in self.fields.items() if k not in self.ignore}))

    # ------------------------------------------------------------------ the one-line answers

    def foreign(self, path, other: str) -> InputError:
        """A file of another command's run."""
        return foreign(self.command, path, other)

    def other_run(self, path, why: str) -> InputError:
        """A file of another run of this command (``why``: what differs)."""
        return InputError(f"{self.command}: {path} belongs to another run ({why}); refusing to mix results: "
                          "choose a new --out")

    def mismatch(self, path, fields: list[str]) -> InputError:
        return self.other_run(path, f"made with another configuration: differs in {', '.join(fields)}")

    def damaged(self, path, why: str) -> InputError:
        return InputError(f"{self.command}: {path} cannot be read ({why}): it is damaged; remove it or choose a "
                          "new --out")

    def held(self, what: str) -> InputError:
        """This run's folder, without ``--resume``."""
        return InputError(f"{self.command}: {self.folder} already holds a run ({what}); pass --resume to "
                          "continue it, or choose a new --out")

    def nothing_to_resume(self, what: str, missing: str) -> InputError:
        return InputError(f"{self.command} --resume: {self.folder} holds {what} but no {missing}; nothing to "
                          "resume: choose a new --out")

    # ------------------------------------------------------------------ refuse or resume

    def verify(self, record: Record) -> None:
        """Refuse a record of another command or another run, or one that cannot be read and is not remade."""
        if record.marker:
            return
        if record.damaged is not None:
            if not record.remade:
                raise self.damaged(record.path, record.damaged)
            return
        if record.command is not None and record.command != self.command:
            raise self.foreign(record.path, record.command)
        if record.fields is not None:
            diff = differing(record.fields, self.fields, self.ignore)
            if diff:
                raise self.mismatch(record.path, diff)
        elif record.digest is not None:
            if record.digest != self.fingerprint:
                raise self.other_run(record.path, f"fingerprint {short(record.digest)}, this run's "
                                                  f"{short(self.fingerprint)}")
        else:
            raise self.other_run(record.path, "it records no fingerprint (written by an older asmc, or another "
                                              "program)")

    def refuse_other_commands(self) -> None:
        """A folder holding another command's files (``refuse_foreign``)."""
        refuse_foreign(self.folder, self.command)

    def check(self, records, resume: bool, what: str | None = None, log=lambda message: None, unheld=()) -> bool:
        """Before anything is compiled: whether ``folder`` holds this run (then ``resume`` continues it), after
        refusing another command's folder, any record of another run and, without ``resume``, this run.

        ``records``: what the run's files record (``Record``); ``unheld``: records checked the same way that
        do not count as a run held (a manifest written before the run's first result); ``what``: the run
        held, as the refusal without ``resume`` names it (by default the first record's name). A damaged
        record the run makes again is named in ``log`` on ``resume``."""
        self.refuse_other_commands()
        records = list(records)
        for record in list(unheld) + records:
            self.verify(record)
        if not records:
            return False
        if not resume:
            raise self.held(what or records[0].path.name)
        for record in records:
            if record.damaged is not None:
                log(f"{self.command}: {record.path} is damaged ({record.damaged}); it is made again")
        return True

    def finished(self, what: str, log=lambda message: None) -> None:
        """The log line of a ``--resume`` that finds the run complete (returned as it is)."""
        log(f"{self.command}: {self.folder} holds a complete run ({what}); nothing to resume, returned as it is")

    def clean(self, *subfolders: str, log=lambda message: None) -> list[Path]:
        """Remove the temporary files that killed writes left in the folder (and ``subfolders``); logged."""
        stale = remove_stale_temps(self.folder)
        for sub in subfolders:
            stale += remove_stale_temps(self.folder / sub)
        if stale:
            log(f"{self.command}: removed {len(stale)} temporary file(s) of killed writes "
                f"({', '.join(p.name for p in stale[:3])}" + (", ..." if len(stale) > 3 else "") + ")")
        return stale

    # ------------------------------------------------------------------ records and checkpoints

    def write_record(self) -> None:
        """``RECORD``: the command and the fingerprint, for a command that keeps no manifest of its own."""
        write_json_atomic(self.folder / RECORD, {"command": self.command, "fingerprint": self.fields})

    def read_record(self) -> Record | None:
        """What ``RECORD`` says (None where there is none)."""
        path = self.folder / RECORD
        if not path.exists():
            return None
        try:
            obj = json.loads(path.read_text())
            if not isinstance(obj, dict) or not isinstance(obj.get("fingerprint"), dict):
                raise ValueError("not a run record")
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            return Record(path, damaged=(str(exc).splitlines() or [type(exc).__name__])[0])
        return Record(path, command=obj.get("command"), fields=obj["fingerprint"])

    def write_checkpoint(self, state: dict, **arrays) -> None:
        """``CHECKPOINT``, atomically: the arrays and, as one JSON string, the command, fingerprint and ``state``."""
        blob = json.dumps(_clean({"format": CHECKPOINT_FORMAT, "command": self.command, "fingerprint": self.fields,
                                  **state}))
        write_npz_atomic(self.folder / CHECKPOINT, state=np.asarray(blob), **arrays)

    def read_checkpoint(self) -> tuple[Record, dict | None]:
        """(its ``Record``, {"state", "arrays"} or None where it cannot be read); (None, None) where there is none."""
        path = self.folder / CHECKPOINT
        if not path.exists():
            return None, None
        try:
            with np.load(path) as z:
                arrays = {k: z[k] for k in z.files}
            state = json.loads(str(arrays.pop("state")[()]))
            if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
                raise ValueError(f"not a checkpoint of format {CHECKPOINT_FORMAT}")
            if not isinstance(state.get("fingerprint"), dict):
                raise ValueError("it records no fingerprint")
        except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as exc:
            return Record(path, damaged=(str(exc).splitlines() or [type(exc).__name__])[0]), None
        return Record(path, command=state.get("command"), fields=state["fingerprint"]), {"state": state,
                                                                                          "arrays": arrays}

    def checkpointed(self, record_name: str, resume: bool) -> dict | None:
        """A checkpointed run (tune, tune-cmaes), before anything is compiled: the saved state to continue from
        ({"state", "arrays"}), or None to start afresh. ``record_name``: the run's own result file, which
        shows a run is there (the checkpoint says which)."""
        record, saved = self.read_checkpoint()
        result = self.folder / record_name
        records = ([Record(result, marker=True)] if result.exists() else []) + ([record] if record else [])
        if not self.check(records, resume):
            return None
        if saved is None:
            raise self.nothing_to_resume(record_name, CHECKPOINT)
        return saved


class Interrupted(KeyboardInterrupt):
    """A run stopped by the signal ``signum`` (SIGINT: Ctrl-C; SIGTERM: a kill or a batch system's limit)
    inside ``stop_on_signals``; a process it ends exits with ``exit_code``, 128 + signum (130, 143)."""

    def __init__(self, signum: int):
        super().__init__(f"signal {signum}")
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


#: The signals that stop a run.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_code(exc: KeyboardInterrupt) -> int:
    """The exit status of a process that an interrupt ends: 128 + its signal, 130 (Ctrl-C) where it names none."""
    return exc.exit_code if isinstance(exc, Interrupted) else 128 + signal.SIGINT


_active = []  # the stop_on_signals in charge (one at a time: the outermost)


def _take_pending_signals() -> None:
    """Nothing: calling a Python function lets the interpreter run the handlers of signals already taken."""


@contextlib.contextmanager
def stop_on_signals(exit_after: float | None = None, last_words=lambda signum: None):
    """Inside, SIGINT and SIGTERM raise ``Interrupted`` in the main thread at its next Python line, so that a
    run stopped either way saves its state (a checkpoint) before it ends.

    Python swallows an exception raised where it cannot propagate (a gc callback such as JAX's, a
    finaliser: "Exception ignored in ..."); an interrupt lost there is raised again at a later line, or
    when the block ends.

    ``exit_after`` (seconds; the command line's use, never a library's: it ends the process): a process
    still running that long after the signal (in an XLA compilation or computation, which Python cannot
    interrupt, or past a handler that kept it running) calls ``last_words(signum)`` and ends with
    ``os._exit(128 + signum)``; so does a second signal, at once. Result files are written atomically (and
    temporary files of killed writes removed by ``Run.clean``), so the folder is left as a kill leaves it:
    its last complete files, resumable.

    A signal ignored on entry (SIG_IGN: under nohup, or in a script's background job) stays ignored. Nested,
    the outermost is in charge; outside the main thread nothing is installed."""
    if threading.current_thread() is not threading.main_thread() or _active:
        yield
        return
    lock = threading.Lock()  # orders a raise-again against the end of the block
    done = threading.Event()  # the block is left: nothing is raised again, the watchdog stops
    swallowed = []  # signals whose interrupt Python swallowed, not raised again yet

    def handler(signum, frame):
        if done.is_set():  # taken while the block ends: raised after it (below)
            swallowed.append(signum)
            return
        swallowed.clear()
        raise Interrupted(signum)

    def again(signum):
        time.sleep(0.01)  # let the main thread leave the callback that swallowed it
        with lock:
            if not done.is_set():
                _thread.interrupt_main(signum)

    previous_hook = sys.unraisablehook

    def unraisable(info):
        if isinstance(info.exc_value, Interrupted):
            swallowed.append(info.exc_value.signum)
            # from another thread: raised from this hook, it would be swallowed once more
            threading.Thread(target=again, args=(info.exc_value.signum,), daemon=True).start()
            return
        previous_hook(info)

    # a signal the process was started ignoring (nohup, a background job of a script) stays ignored
    old = {s: signal.signal(s, handler) for s in STOP_SIGNALS if signal.getsignal(s) is not signal.SIG_IGN}
    sys.unraisablehook = unraisable
    wake_w = old_fd = None
    if exit_after is not None:
        # the C-level handler writes each signal's number here at once, even while the main thread is inside
        # XLA and Python's handler cannot run; the watchdog thread reads it
        wake_r, wake_w = socket.socketpair()
        wake_w.setblocking(False)
        old_fd = signal.set_wakeup_fd(wake_w.fileno(), warn_on_full_buffer=False)

        def watchdog():
            signum = deadline = None
            with wake_r:
                while not done.is_set():
                    wait = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
                    wake_r.settimeout(max(0.01, wait))
                    try:
                        got = wake_r.recv(16)
                    except TimeoutError:
                        got = b""
                    except OSError:
                        return
                    stops = [b for b in got if b in STOP_SIGNALS]
                    if stops:  # the first starts the clock, a second stops it at once
                        signum, deadline = (stops[0], time.monotonic() + exit_after) if signum is None else \
                            (signum, time.monotonic())
                    if deadline is not None and time.monotonic() >= deadline and not done.is_set():
                        last_words(signum)
                        with contextlib.suppress(Exception):
                            sys.stdout.flush()
                            sys.stderr.flush()
                        os._exit(128 + signum)

        threading.Thread(target=watchdog, name="asmc-stop-watchdog", daemon=True).start()
    _active.append(True)

    def end():
        with lock:
            done.set()
        _take_pending_signals()  # one tripped before ``done`` runs ``handler`` now, not Python's default later
        _active.clear()
        if old_fd is not None:
            signal.set_wakeup_fd(old_fd)
            wake_w.close()
        for s, h in old.items():
            signal.signal(s, h)
        sys.unraisablehook = previous_hook

    try:
        yield
    except BaseException:
        end()
        raise
    end()
    if swallowed:
        raise Interrupted(swallowed[0])
