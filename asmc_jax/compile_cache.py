"""JAX's persistent compilation cache: compile each XLA program once per machine, not once per run.

``enable()`` points JAX at a cache folder so a compiled program is written there and a later process
that builds the same program loads it instead of compiling it again. The ``asmc`` command calls it
before running any command (``asmc --no-compile-cache COMMAND`` skips it); library users call it
themselves, before their first compilation.

The folder: ``enable(path)`` if a path is given, else the ``ASMC_COMPILE_CACHE`` environment variable
if set, else ``$XDG_CACHE_HOME/asmc-jax/xla`` (``~/.cache/asmc-jax/xla``). The value ``off`` (or an
empty value) turns the cache off. JAX keys each entry on the program, the jax/jaxlib (XLA) version and
the backend and its devices, so a code change simply compiles a new entry and stale ones are harmless
(delete the folder to reclaim the space).

A cache hit still traces the Python function before JAX can look the program up, and tracing MJX's RK4
step takes seconds. ``cached_program`` therefore also keeps the traced program (``jax.export``) in the
cache folder's ``programs/``, keyed on the package's source, the library versions, the caller's settings
and the arguments' shapes; a repeated run deserialises it instead of tracing (the MJX driver does this for
every rollout it compiles).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import hashlib
import json
import os
import pickle
import re
import sys
import tempfile
from pathlib import Path

import jax
import jaxlib
import mujoco

from asmc_jax.io import WriteError, atomic_path

ENV_VAR = "ASMC_COMPILE_CACHE"
OFF = ("", "off")

#: Only programs that took at least this long to compile are written: the sweep's and the tuners' programs
#: and the helpers that take a noticeable share of a warm start (the reference table, the PRNG draws), not
#: the many trivial ones jax compiles along the way.
MIN_COMPILE_SECONDS = 0.1


#: XLA options for the CPU that every ``asmc`` command (and the test suite) sets (``set_cpu_flags``): fusions
#: compiled by XLA's elemental emitters instead of its MLIR fusion emitters. On this model's rollouts on 2
#: CPU cores, compiling takes about 40% less time and the compiled loop runs 1.6-2x faster; results move by
#: round-off. A library user sets them in ``XLA_FLAGS`` before the first compilation, or calls
#: ``set_cpu_flags()`` first.
CPU_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def set_cpu_flags(environ=None) -> None:
    """Append ``CPU_XLA_FLAGS`` to ``XLA_FLAGS`` in ``environ`` (default ``os.environ``), each unless that
    option is set there already (the user's value wins). XLA reads the variable when it first compiles, so
    this acts only before the process's first compilation."""
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    for flag in CPU_XLA_FLAGS:
        if flag.split("=")[0] not in flags:
            flags = f"{flags} {flag}".strip()
    environ["XLA_FLAGS"] = flags


def default_dir() -> Path:
    """``$XDG_CACHE_HOME/asmc-jax/xla``, ``~/.cache/asmc-jax/xla`` when XDG_CACHE_HOME is unset."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "asmc-jax" / "xla"


def resolve(path: str | os.PathLike | None = None) -> Path | None:
    """The cache folder ``enable`` would use, or None when the cache is turned off."""
    if path is None:
        path = os.environ.get(ENV_VAR)
        if path is None:
            return default_dir()
    text = os.fspath(path)
    if text.strip().lower() in OFF:
        return None
    return Path(text).expanduser()


def _writable(folder: Path) -> str | None:
    """None when ``folder`` exists (created if need be) and takes a file, else why not."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-"):
            pass
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def enable(path: str | os.PathLike | None = None, *,
           min_compile_seconds: float = MIN_COMPILE_SECONDS) -> Path | None:
    """Turn on JAX's persistent compilation cache; return its folder, or None when it is off.

    ``path``: the folder (``"off"`` turns the cache off); None reads ``ASMC_COMPILE_CACHE`` and falls
    back to ``default_dir()``. ``min_compile_seconds``: programs compiled faster are not written (0
    writes every program). A folder that cannot be created or written prints one warning line to
    stderr and leaves the cache off; it never raises. Call it before the first compilation: JAX
    reads these settings when it first compiles.
    """
    folder = resolve(path)
    if folder is None:
        return None
    reason = _writable(folder)
    if reason is not None:
        print(f"asmc: warning: compilation cache off, cannot write {folder}: {reason}", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # no size floor, no override
    return folder


#: JAX's monitoring events of one compilation, by stage: tracing to a jaxpr, lowering to MLIR, and the
#: backend's compile (which, on a persistent-cache hit, is the time to load the program from the cache).
COMPILE_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
                  "/jax/core/compile/backend_compile_duration": "compile"}


@contextlib.contextmanager
def compile_clock():
    """Seconds this process spends compiling inside the block, as a dict filled while it runs:
    {"trace": s, "lower": s, "compile": s, "total": s} (every program jax builds, from JAX's own monitoring
    events). A repeated run whose programs all come from the cache spends only trace, lower and load time."""
    totals = {"trace": 0.0, "lower": 0.0, "compile": 0.0, "total": 0.0}

    def listener(event, duration, **_):
        stage = COMPILE_EVENTS.get(event)
        if stage is not None:
            totals[stage] += duration
            totals["total"] += duration

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield totals
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def distinct_calls(calls) -> list:
    """``calls`` (a list of (jit-compiled function, its positional arguments)) less those of a function already
    called with the same signature (shapes, dtypes, placement and static values): one per program."""
    seen, todo = set(), []
    for fn, args in calls:
        leaves, treedef = jax.tree_util.tree_flatten(args)
        key = (id(fn), treedef, tuple((x.shape, x.dtype, getattr(x, "sharding", None)) if hasattr(x, "shape")
                                      else x for x in leaves))
        try:
            fresh = key not in seen
            seen.add(key)
        except TypeError:  # an unhashable static value: compiled as its own
            fresh = True
        if fresh:
            todo.append((fn, args))
    return todo


def host_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS reports one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def compile_together(calls) -> None:
    """Compile the programs of ``calls`` (a list of (jit-compiled function, its positional arguments)) at once.

    Each is traced and lowered here, one after another (tracing holds the interpreter), and handed to a thread
    that compiles it: XLA compiles a program on one core, so on a machine of several the compilations overlap
    each other and the traces that follow them (as many at once as the process has cores: each compilation
    holds its own working memory). A later call of the function with arguments of the same
    shapes, dtypes, placement and static values runs the program compiled here (jit keeps it). Calls of one
    function with the same signature are compiled once (``distinct_calls``)."""
    todo = distinct_calls(calls)
    if len(todo) < 2:
        for fn, args in todo:
            fn.trace(*args).lower().compile()
        return
    workers = min(len(todo), host_cores())
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="asmc-compile") as pool:
        futures = [pool.submit(fn.trace(*args).lower().compile) for fn, args in todo]
        for f in futures:
            f.result()


# ------------------------------------------------------------------------------- traced programs

#: The folder of traced programs, inside the compilation cache folder: a cache hit of the compiled program
#: still traces the Python function first (MJX's RK4 step takes seconds), so the traced program itself is
#: kept too (``jax.export``), and a later process only loads and deserialises it.
PROGRAMS = "programs"


def programs_dir() -> Path | None:
    """Where ``cached_program`` keeps traced programs: ``PROGRAMS`` inside the folder JAX's persistent
    compilation cache is using, None when that cache is off (then nothing is kept)."""
    folder = jax.config.jax_compilation_cache_dir
    return Path(folder) / PROGRAMS if folder else None


@functools.cache
def _source_digest() -> str:
    """SHA-256 of every Python file of the package: a kept program is only reused by the code that traced it."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def _versions() -> dict:
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "mujoco": mujoco.__version__}


def program_key(identity: dict, leaves, treedef) -> str:
    """The file name of a traced program: SHA-256 of what it was traced from (``identity``: the caller's
    static settings, JSON-serialisable), the package's source, the jax, jaxlib and mujoco versions, and the
    arguments' tree, shapes, dtypes and shardings."""
    signature = [(tuple(x.shape), str(x.dtype), str(getattr(x, "sharding", None))) for x in leaves]
    # the tree's text names static NumPy arrays by their address (MJX wraps them): the model's digest in
    # ``identity`` stands for their content
    tree = re.sub(r" at 0x[0-9a-fA-F]+", "", str(treedef))
    text = json.dumps({"format": PROGRAM_FORMAT, "identity": identity, "source": _source_digest(), "versions": _versions(),
                       "x64": bool(jax.config.jax_enable_x64), "tree": tree, "leaves": signature},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


#: The layout of a kept program's file; part of every key, so a file of another layout is never read.
PROGRAM_FORMAT = 3


def _fits(exported, out_tree, key: str | None, kept_key, specs) -> bool:
    """Whether a kept program is the one this call asks for: the file names the key it was kept under (a file
    copied or renamed to another key, or a key shared by another program, is not it), it takes arguments of
    the call's shapes and dtypes, and its outputs are as many as the tree it is unflattened to."""
    if key is not None and kept_key != key:
        return False
    if specs is not None and [(tuple(a.shape), a.dtype) for a in exported.in_avals] != [
            (tuple(x.shape), x.dtype) for x in specs]:
        return False
    return len(exported.out_avals) == out_tree.num_leaves


def _read_kept(path: Path, key: str | None = None, specs=None):
    """(exported, out_tree) from a kept program's file; None when there is none, it cannot be read, or it does
    not fit the call (``_fits``: ``key``, the arguments ``specs``)."""
    if not path.is_file():
        return None
    try:
        kept = pickle.loads(path.read_bytes())
        exported, out_tree = jax.export.deserialize(bytearray(kept["program"])), kept["out_tree"]
        return (exported, out_tree) if _fits(exported, out_tree, key, kept.get("key"), specs) else None
    except Exception:  # damaged, or written by another jax: trace it again
        return None


def cached_program(fn, args, identity: dict, folder: Path | None, log=None):
    """``fn`` (a jitted function) as a callable on arguments shaped like ``args``, whose traced program is
    kept in ``folder`` (``jax.export``) and loaded from there by later processes, so they skip tracing; the
    compiled program then comes from the persistent compilation cache. Results equal ``fn``'s bit for bit.

    The program is exported on flat leaves in and out: ``jax.export`` cannot serialise the tree of a pytree
    type it does not know (MJX's ``Data`` and ``Contact`` in a rollout's carry), so the output's tree is
    pickled beside the program (its classes are imported back by name, from the versions in the key).

    ``folder`` None, or a program that cannot be exported (``log`` gets one line why), returns ``fn``
    itself. A kept file that cannot be read back, or that does not fit the call (it names another key, or
    takes other shapes or dtypes), is traced again and replaced; files are written atomically.
    """
    if folder is None:
        return fn
    leaves, treedef = jax.tree_util.tree_flatten(args)
    key = program_key(identity, leaves, treedef)
    path = Path(folder) / f"{key}.jaxexport"
    specs = [jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding) for x in leaves]
    kept = _read_kept(path, key, specs)
    if kept is None:
        out_trees = []

        def flat(*xs):
            out, out_tree = jax.tree_util.tree_flatten(fn(*jax.tree_util.tree_unflatten(treedef, xs)))
            out_trees.append(out_tree)  # known once traced
            return out

        try:
            exported = jax.export.export(jax.jit(flat))(*specs)
            blob_program = exported.serialize()
            blob = pickle.dumps({"program": blob_program, "out_tree": out_trees[-1], "key": key})
        except Exception as exc:  # e.g. a custom call jax.export does not allow: run it the usual way
            if log is not None:
                log(f"compile cache: program not kept ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})")
            return fn
        # run the program as read back, as a later process does: calling the in-memory ``Exported`` leaves
        # JAX's caches in a state where a later trace at the other precision (``jax.enable_x64``) of
        # MJX's RK4 step fails to lower
        kept = jax.export.deserialize(bytearray(blob_program)), out_trees[-1]
        try:
            with atomic_path(path) as tmp:
                tmp.write_bytes(blob)
        except WriteError as exc:
            if log is not None:
                log(f"compile cache: program not kept ({exc})")
    exported, out_tree = kept
    call = jax.jit(exported.call)

    def run(*a):
        return jax.tree_util.tree_unflatten(out_tree, call(*jax.tree_util.tree_leaves(a)))

    return run
