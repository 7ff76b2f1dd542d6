"""Atomic result files: write to a temporary file in the same folder, flush it to disk, then rename it over
the target (and flush the folder), so a killed run or a power loss leaves either the previous complete file
or none, never a half-written one.

A failed write (disk full, no permission, a folder in the way) raises ``WriteError``: one line naming the
file and what the system said, never a traceback. A killed write can leave its temporary file
(``.NAME.*.tmp``); ``remove_stale_temps`` clears them from a folder before a run writes into it.

Input files (scenario, gains and config JSON) are read by ``read_json_input``: anything that is not the
UTF-8 JSON these files hold (other bytes, nesting too deep to parse, a key given twice, an integer too large
for the numbers the simulator takes, a list or object where a name is expected) is a one-line ``InputError``.
Names that become file names are checked by ``file_name_error``.

Result records name the code that made them with ``git_commit``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from asmc_jax.errors import InputError


class WriteError(InputError):
    """A result file could not be written (disk full, no permission, a file where a folder must be)."""


def _fsync(path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    try:
        os.fsync(fd)
    except OSError:  # some file systems cannot sync a folder; the file itself has been synced
        if not directory:
            raise
    finally:
        os.close(fd)


def _write_error(path: Path, exc: OSError) -> WriteError:
    reason = exc.strerror or str(exc) or type(exc).__name__
    above = path.parent
    while not above.exists() and above != above.parent:
        above = above.parent
    if not above.is_dir():  # mkdir's "File exists" would not say which
        reason = f"{str(above)!r} is a file, not a folder"
    return WriteError(f"cannot write {str(path)!r}: {reason}")


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = ""):
    """Yield a temporary path beside ``path``; on success it is synced to disk and replaces ``path``
    atomically. An OSError while writing (the caller's code included) becomes ``WriteError``."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix + ".tmp", dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise _write_error(path, exc) from None
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; results are ordinary files
        _fsync(tmp)  # the data on disk before the rename makes it visible
        os.replace(tmp, path)
        _fsync(path.parent, directory=True)  # and the rename itself
    except OSError as exc:
        raise _write_error(path, exc) from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Remove the temporary files (``.NAME.*.tmp``) that killed writes left in ``folder``; returns them."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = [p for p in folder.glob(".*.tmp") if p.is_file()]
    for p in stale:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    return stale


def _clean(obj):
    """JSON-safe copy: NumPy scalars and arrays to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def write_json_atomic(path: str | Path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(_clean(obj), indent=2) + "\n")


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_npz_atomic(path: str | Path, **arrays) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:  # a file object: savez would append ".npz" to a name
        np.savez_compressed(f, **arrays)


#: The longest name (in UTF-8 bytes) that becomes part of a file name: with the longest suffix a command adds
#: ("_realistic_mujoco_acceleration.png") it stays within the 255 bytes most file systems allow.
NAME_BYTES = 200


def file_name_error(name: str) -> str | None:
    """Why ``name`` (a label, such as a scenario's) cannot be the start of a file name inside an output folder,
    or None where it can: a path separator, a NUL or another control character, a name that is only dots or
    starts with one (".." climbs out of the folder, "." hides the file), or more than ``NAME_BYTES`` bytes."""
    if not isinstance(name, str) or not name:
        return "must be a non-empty string"
    bad = sorted({c for c in name if c in "/\\" or ord(c) < 32 or ord(c) == 127})
    if bad:
        return f"must not hold {', '.join(repr(c) for c in bad)}: it names files, and a path separator leaves the folder"
    if name.startswith("."):
        return "must not start with '.': it names files ('..' leaves the folder, '.' hides the file)"
    if len(name.encode("utf-8", "surrogatepass")) > NAME_BYTES:
        return f"must be at most {NAME_BYTES} bytes long: it names files"
    return None


#: Integers in input files must lie in (-INT_LIMIT, INT_LIMIT): they become float64 or int64 numbers.
INT_LIMIT = 2**63
#: Fields that hold a name (a string) wherever they appear in an input file: a list or an object there is an
#: error here (their own checks then name the allowed values of a wrong string).
NAME_FIELDS = frozenset({"name", "profile", "controller", "saturation", "dtype", "integrator", "friction",
                         "transform", "reduce", "gradient"})


class _HugeInt(str):
    """An integer literal of an input file beyond ``INT_LIMIT``, kept as its digits until it is reported."""


def _parse_int(text: str):
    if len(text) < 19:  # |x| < 1e18 < 2^63: the common case, no big-integer arithmetic
        return int(text)
    digits = len(text.lstrip("-"))
    if digits > 25:  # well beyond 2^63, and perhaps beyond Python's int-string limit: keep the digits
        return _HugeInt(text)
    value = int(text)
    return value if -INT_LIMIT < value < INT_LIMIT else _HugeInt(text)


def shown_integer(digits: str) -> str:
    """An integer's digits as a one-line error shows them: whole up to 24 characters, else the first 12 and
    the number of digits ("123456789012... (30 digits)")."""
    if len(digits) <= 24:
        return digits
    return f"{digits[:12]}... ({len(digits.lstrip('-'))} digits)"


def _find_huge(obj, where: str = ""):
    """(field path, digits) of the first ``_HugeInt`` in ``obj``, or None (iterative: no recursion limit)."""
    stack = [(obj, where)]
    while stack:
        x, at = stack.pop()
        if isinstance(x, _HugeInt):
            return at or "(top level)", x
        if isinstance(x, dict):
            stack.extend((v, f"{at}.{k}" if at else str(k)) for k, v in reversed(list(x.items())))
        elif isinstance(x, list):
            stack.extend((v, f"{at}[{i}]") for i, v in reversed(list(enumerate(x))))
    return None


def _check_names(obj, path, what, error) -> None:
    """A list or object under a ``NAME_FIELDS`` key of the top-level object or of the top-level list's objects."""
    items = obj if isinstance(obj, list) else [obj]
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            continue
        for key in NAME_FIELDS.intersection(item):
            value = item[key]
            if isinstance(value, (list, dict)):
                field = f"[{i}].{key}" if isinstance(obj, list) else key
                kind = "a list" if isinstance(value, list) else "an object"
                raise error(f"{what}: {path}: field {field!r} must be a name (a string), got {kind}: "
                            f"{json.dumps(value)[:60]}")


def read_json_input(path: str | Path, what: str, error=None):
    """Parse a JSON input file; a missing or unreadable file, bytes that are not UTF-8, bad or too deeply
    nested JSON, a key given twice in one object, an integer beyond +-2^63 (``INT_LIMIT``) or a list or object
    where a name is expected (``NAME_FIELDS``) raises ``error`` (an InputError) naming ``what`` and the field."""
    error = error or InputError
    path = Path(path)
    if not path.is_file():
        raise error(f"{what}: file {str(path)!r} not found (or use 'paper')")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise error(f"{what}: cannot read {path}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise error(f"{what}: {path} is not UTF-8 text (byte {exc.start}: {exc.reason}); "
                    "input files are UTF-8 JSON") from None
    huge, repeated = [], []

    def parse_int(digits):
        value = _parse_int(digits)
        if isinstance(value, _HugeInt):
            huge.append(value)
        return value

    def unique_keys(pairs):  # a key given twice: JSON keeps the last silently
        obj = dict(pairs)
        if len(obj) < len(pairs) and not repeated:
            seen = set()
            repeated.append(next(k for k, _ in pairs if k in seen or seen.add(k)))
        return obj

    try:
        obj = json.loads(text, parse_int=parse_int, object_pairs_hook=unique_keys)
    except json.JSONDecodeError as exc:
        raise error(f"{what}: {path} is not valid JSON: {exc}") from None
    except RecursionError:
        raise error(f"{what}: {path} is nested too deeply to parse (lists or objects inside one another "
                    "hundreds of levels deep); input files are a few levels deep") from None
    except ValueError as exc:  # e.g. a number beyond Python's int-string limit
        raise error(f"{what}: {path} is not valid JSON: {exc}") from None
    if repeated:
        raise error(f"{what}: {path}: key {repeated[0][:60]!r} appears twice in one object (only the last would "
                    "count); give each key once")
    if huge:  # rare: found by a walk of the whole file
        field, digits = _find_huge(obj)
        raise error(f"{what}: {path}: field {field!r} must be a number within +-2^63, got {shown_integer(digits)}")
    _check_names(obj, path, what, error)
    return obj


def git_commit() -> str | None:
    """The commit of the package's checkout: its full hash, with "-dirty" appended when tracked files differ
    from it; None outside a git checkout (an installed package) or without git."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, cwd=here)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10, cwd=here)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
