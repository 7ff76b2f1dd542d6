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
back by ``Run.read_checkpoint``; inside ``sigterm_as_interrupt`` a SIGTERM stops the run as Ctrl-C does,
so that it saves first. ``Run.clean`` removes the temporary files that killed writes left.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import signal
import threading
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
           "accuracy.json": "accuracy", "parts": "accuracy"}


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
        return InputError(f"{self.command}: {path} belongs to a run of asmc {other}, not {self.command}; "
                          "refusing to mix results: choose a new --out")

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
        """A folder holding another command's files (``MARKERS``, or a ``RECORD`` naming another command)."""
        if not self.folder.is_dir():
            return
        for name, other in MARKERS.items():
            if other != self.command and (self.folder / name).exists():
                raise self.foreign(self.folder / name, other)
        record = self.read_record()
        if record is not None and record.command not in (None, self.command):
            raise self.foreign(record.path, record.command)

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


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Inside, SIGTERM raises KeyboardInterrupt as Ctrl-C does (main thread only), so that a run stopped
    either way saves its state before it ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
