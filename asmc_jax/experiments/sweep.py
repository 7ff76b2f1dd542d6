"""``asmc sweep``: Monte Carlo robustness sweep over faults and plant perturbations, in MJX.

Scenarios are drawn from the seed (scenario i from ``fold_in(key(seed), i)``) or read from a scenario
file, and run in chunks by the MJX driver (``asmc_jax.drivers.mjx.MJXDriver.submit``: one compiled, vmapped rollout per chunk,
sharded over all visible devices). Output folder:

  sweep.json               the sweep's configuration and its fingerprint (``SweepSpec.fingerprint``)
  chunks/chunk_NNNNNN.parquet   per-scenario inputs and metrics, one file per finished chunk (atomic), with
                           the sweep's fingerprint in its schema metadata
  results.parquet          all chunks, in scenario order (written at the end); ``--format npz`` writes
                           .npz files instead (no pyarrow needed)
  summary.json             p50, p90, p99 and max of every metric, the divergence count, the worst scenarios
  resources.json           wall time of the run (compilation included), scenarios/s, seconds per chunk (the
                           first includes compilation), seconds spent compiling (trace, lower, XLA compile or
                           cache load: ``compile_cache.compile_clock``), peak host RSS and peak device memory
  figures/*.png            distribution of ep_max_after_1s, the fault-tolerance envelope, metrics vs fault_time

A killed sweep loses at most the chunk in flight; ``--resume`` runs only the missing chunks. Every chunk
has the same shape and its scenarios depend only on (seed, index), so an interrupted and resumed sweep
gives exactly the results of an uninterrupted one. Every file in the folder must carry this sweep's
fingerprint (``_check_folder``): one of another sweep is refused, naming it, whatever else is missing; a
damaged chunk is run again on ``--resume``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from asmc_jax.errors import InputError
from asmc_jax.io import WriteError, atomic_path, remove_stale_temps, write_json_atomic
from asmc_jax.scenario import scenarios as scn
from asmc_jax.sim import metrics as mt

INPUT_COLUMNS = ("lam", "mass_scale", "com_scale", "inertia_scale")
WORST_COUNT = 10
PERCENTILES = (50, 90, 99)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """What defines a sweep's results (its fingerprint): the same spec gives the same results."""

    n: int
    seed: int
    sampling: dict | None  # SamplingConfig fields, or None with a scenario file
    scenario_file_sha256: str | None
    gains: dict
    sim: dict
    chunk_size: int
    precision: str
    model_sha256: str
    format: str = "parquet"
    profile: str = "ideal"  # interface profile of the sampled scenarios (or, with a file, forced on them)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def fingerprint(self) -> str:
        """SHA-256 of the spec (config, seed, scenario source, model, gains, chunking) and of the results'
        code version (``metrics.RESULTS_VERSION``): the same fingerprint, the same results."""
        record = {"spec": self.to_json(), "results_version": mt.RESULTS_VERSION}
        return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()

    def manifest(self) -> dict:
        """``sweep.json``: the spec, the results' code version and the fingerprint, as it reads back."""
        out = {**self.to_json(), "results_version": mt.RESULTS_VERSION, "fingerprint": self.fingerprint()}
        return json.loads(json.dumps(out))  # tuples become lists


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def scenario_slice(spec: SweepSpec, scenarios_from_file, start: int, stop: int):
    """Scenarios start..stop-1: a slice of the file's list, or a ``ScenarioBatch`` drawn as columns."""
    if scenarios_from_file is not None:
        return scenarios_from_file[start:stop]
    import jax

    return scn.sample_batch(jax.random.key(spec.seed), stop - start, scn.SamplingConfig(**spec.sampling), start=start,
                            profile=spec.profile)


def prepare_chunk(spec: SweepSpec, scenarios_from_file, mj_model, sim, basis, start: int, stop: int):
    """(scenarios, plant arrays, torque demand) of scenarios start..stop-1, on the host: drawn, converted
    and measured as columns (``ScenarioBatch``), so memory grows with the chunk by arrays, not objects."""
    from asmc_jax.scenario import plants
    from asmc_jax.sim import demand

    chunk = scenario_slice(spec, scenarios_from_file, start, stop)
    return (chunk, plants.plant_batch(mj_model, chunk, np.dtype(spec.precision)),
            demand.demand(mj_model, chunk, sim, basis=basis))


def chunk_table(scenarios, start: int, result: dict, demand: dict | None = None) -> dict[str, np.ndarray]:
    """Columns of one chunk (a ``ScenarioBatch`` or a list of scenarios): index, name, inputs (one column per
    joint/link), metrics, the flags diverged, recovered and lost, and (``demand``: ``sim.demand.demand``
    of the chunk) demand_ratio and feasible."""
    inputs = scn.columns(scenarios)
    names = (scenarios.names() if isinstance(scenarios, scn.ScenarioBatch)
             else np.array([s.name for s in scenarios], dtype=object))
    cols = {"index": np.arange(start, start + len(names), dtype=np.int64), "name": names}
    for key in INPUT_COLUMNS:
        label = "lambda" if key == "lam" else key
        for j in range(3):
            cols[f"{label}{j + 1}"] = inputs[key][:, j]
    cols["friction_scale"] = inputs["friction_scale"]
    cols["fault_time"] = inputs["fault_time"]
    cols["seed"] = inputs["seed"]
    for key in mt.ALL_METRICS:
        if key in result:
            cols[key] = np.asarray(result[key], np.float64)
    for key in mt.FLAGS:
        if key in result:
            cols[key] = np.asarray(result[key], bool)
    if demand is not None:
        cols["demand_ratio"] = np.asarray(demand["demand_ratio"], np.float64)
        cols["feasible"] = np.asarray(demand["feasible"], bool)
    return cols


FORMATS = ("parquet", "npz")


#: Key of a results table's record of its sweep (``table_meta``): Parquet schema metadata, or an .npz entry.
META_KEY = "asmc_sweep"


def write_table(path: Path, cols: dict[str, np.ndarray], meta: dict | None = None) -> None:
    """Write columns atomically as Parquet (pyarrow) or .npz, by the file's suffix; ``meta`` (the sweep's
    fingerprint, the chunk's rows) goes into the Parquet schema metadata, or an .npz entry ``META_KEY``."""
    if path.suffix == ".npz":
        from asmc_jax.io import write_npz_atomic

        arrays = {k: (v.astype(str) if v.dtype == object else v) for k, v in cols.items()}
        if meta is not None:
            arrays[META_KEY] = np.array(json.dumps(meta))
        write_npz_atomic(path, **arrays)
        return
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({k: pa.array(list(v) if v.dtype == object else v) for k, v in cols.items()})
    if meta is not None:
        table = table.replace_schema_metadata({META_KEY: json.dumps(meta)})
    with atomic_path(path, suffix=".parquet") as tmp:
        pq.write_table(table, tmp)


def read_table(path: Path, with_meta: bool = False, columns=None):
    """The columns of a results table (only ``columns`` where given); with ``with_meta``, (columns, its
    ``META_KEY`` record or None)."""
    meta = None
    if path.suffix == ".npz":
        with np.load(path) as z:
            cols = {k: z[k] for k in z.files if k != META_KEY and (columns is None or k in columns)}
            if META_KEY in z.files:
                meta = json.loads(str(z[META_KEY][()]))
    else:
        import pyarrow.parquet as pq

        table = pq.read_table(path, columns=None if columns is None else list(columns))
        cols = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
        raw = (table.schema.metadata or {}).get(META_KEY.encode())
        meta = json.loads(raw) if raw is not None else None
    return (cols, meta) if with_meta else cols


def table_meta(path: Path):
    """The ``META_KEY`` record of a results table, read without its columns where the format allows."""
    if path.suffix == ".npz":
        return read_table(path, with_meta=True)[1]
    import pyarrow.parquet as pq

    raw = (pq.read_schema(path).metadata or {}).get(META_KEY.encode())
    return json.loads(raw) if raw is not None else None


def tail_counts(cols: dict[str, np.ndarray]) -> dict:
    """Counts of the runs a median hides: lost, not recovered (diverged runs included), infeasible (demand
    ratio above 1), diverged; a count whose column the table lacks (older results) is left out."""
    out = {"diverged": int(np.sum(cols["diverged"]))}
    if "lost" in cols:
        out["lost"] = int(np.sum(cols["lost"]))
    if "recovered" in cols:
        out["not_recovered"] = int(np.sum(~np.asarray(cols["recovered"], bool)))
    if "feasible" in cols:
        out["infeasible"] = int(np.sum(~np.asarray(cols["feasible"], bool)))
    return out


SUMMARY_COLUMNS = mt.ALL_METRICS + ("demand_ratio",)


def summarize(cols: dict[str, np.ndarray]) -> dict:
    """Percentiles over the scenarios that did not diverge, the tail counts (``tail_counts``: also as
    top-level keys), the worst scenarios."""
    ok = ~cols["diverged"]
    counts = tail_counts(cols)
    summary = {"n": int(len(ok)), **counts, "counts": counts, "metrics": {}}
    for key in SUMMARY_COLUMNS:
        if key not in cols:
            continue
        vals = cols[key][ok & np.isfinite(cols[key])]
        entry = {"unit": mt.METRIC_UNITS.get(key, "1")}
        if vals.size:
            entry.update({f"p{p}": float(np.percentile(vals, p)) for p in PERCENTILES})
            entry["max"] = float(vals.max())
        summary["metrics"][key] = entry
    score = np.where(ok, cols["ep_max_after_1s"], np.inf)
    worst = np.argsort(-score, kind="stable")[:WORST_COUNT]
    inputs = [k for k in cols if k not in mt.ALL_METRICS and k not in ("index", "diverged")]
    summary["worst_by_ep_max_after_1s"] = [
        {**{k: (cols[k][i].item() if hasattr(cols[k][i], "item") else cols[k][i]) for k in inputs},
         "index": int(cols["index"][i]), "ep_max_after_1s": float(cols["ep_max_after_1s"][i]),
         "diverged": bool(cols["diverged"][i])} for i in worst]
    return summary


def read_manifest(out_dir: Path) -> dict | None:
    """``sweep.json`` of ``out_dir`` (None where there is none); unreadable or not JSON: a one-line error."""
    manifest = Path(out_dir) / "sweep.json"
    if not manifest.exists():
        return None
    try:
        obj = json.loads(manifest.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"sweep: {manifest} cannot be read ({str(exc).splitlines()[0]}): it is damaged; "
                         "remove it (the chunks record their own sweep's fingerprint) or choose a new --out") from None
    if not isinstance(obj, dict):
        raise InputError(f"sweep: {manifest} is not a sweep record (a JSON object); remove it or choose a new --out")
    return obj


def _short(fp) -> str:
    return fp[:12] if isinstance(fp, str) else "none"


def _chunk_name(c: int, fmt: str) -> str:
    return f"chunk_{c:06d}.{fmt}"


def _verify_chunk(path: Path, fp: str, start: int, stop: int) -> tuple[str, str]:
    """("ok" | "broken" | "foreign", why) of an existing chunk file: readable, of this sweep (its fingerprint),
    with the rows start..stop-1."""
    try:
        cols, meta = read_table(path, with_meta=True)
    except Exception as exc:  # truncated or damaged: pyarrow, zipfile and numpy each raise their own
        return "broken", f"unreadable: {(str(exc).splitlines() or [type(exc).__name__])[0][:120]}"
    if not isinstance(meta, dict) or "fingerprint" not in meta:
        return "foreign", "it records no sweep fingerprint (written by an older asmc, or another program)"
    if meta["fingerprint"] != fp:
        return "foreign", f"its fingerprint is {_short(meta['fingerprint'])}, this sweep's {_short(fp)}"
    index = cols.get("index")
    if index is None or len(index) != stop - start or not np.array_equal(index, np.arange(start, stop)):
        return "broken", f"it holds {0 if index is None else len(index)} rows, not scenarios {start}..{stop - 1}"
    return "ok", ""


def _check_folder(out_dir: Path, spec: SweepSpec, resume: bool, log=print) -> list[int]:
    """The chunks still to run in ``out_dir``, after checking that everything there belongs to this sweep.

    Refused, with one line naming the file: a ``sweep.json``, ``summary.json``, results table or chunk of
    another sweep (another fingerprint), whatever else is missing, with or without ``--resume``; a folder
    that already holds results of this sweep without ``--resume``. With ``--resume``, a chunk that cannot be
    read or has the wrong rows (a damaged file) is run again, with a log line naming it. A folder whose only
    record is this sweep's ``sweep.json`` (a start that stopped before its first chunk) starts afresh.
    """
    fp, fmt = spec.fingerprint(), spec.format
    n_chunks = -(-spec.n // spec.chunk_size)
    chunk_dir = out_dir / "chunks"
    if chunk_dir.exists() and not chunk_dir.is_dir():
        raise InputError(f"sweep: {chunk_dir} is a file, not a folder; remove it or choose a new --out")
    old = read_manifest(out_dir)
    new = spec.manifest()
    if old is not None and old != new:
        diff = sorted(k for k in set(new) | set(old) if old.get(k) != new.get(k) and k != "fingerprint")
        if resume:
            raise InputError(f"sweep --resume: {out_dir} was made with another configuration (differs in {diff}); "
                             "refusing to mix results")
        raise InputError(f"sweep: {out_dir} holds another sweep (its sweep.json differs in {diff}); choose a new "
                         "--out")
    found = []  # results of this sweep already there
    summary = out_dir / "summary.json"
    if summary.exists():
        try:
            got = json.loads(summary.read_text()).get("fingerprint")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
            got = "unreadable"
        if got != fp:
            raise InputError(f"sweep: {summary} belongs to another sweep (fingerprint {_short(got)}, this sweep's "
                             f"{_short(fp)}); refusing to mix results: choose a new --out")
        found.append(summary.name)
    for results in sorted(out_dir.glob("results.*")):
        if results.suffix not in (".parquet", ".npz"):
            continue
        try:
            got = (table_meta(results) or {}).get("fingerprint")
        except Exception:  # damaged: rewritten at the end of a resumed sweep
            got = fp if resume else "unreadable"
        if got != fp:
            raise InputError(f"sweep: {results} belongs to another sweep (fingerprint {_short(got)}, this sweep's "
                             f"{_short(fp)}); refusing to mix results: choose a new --out")
        found.append(results.name)
    expected = {_chunk_name(c, fmt): c for c in range(n_chunks)}
    todo, broken = [], []
    present = sorted(chunk_dir.glob("chunk_*")) if chunk_dir.is_dir() else []
    for path in present:
        if path.name not in expected:
            raise InputError(f"sweep: {path} is not a chunk of this sweep ({n_chunks} chunks of {spec.chunk_size} "
                             f"{fmt}); refusing to mix results: choose a new --out")
    for c in range(n_chunks):
        path = chunk_dir / _chunk_name(c, fmt)
        if not path.exists():
            todo.append(c)
            continue
        state, why = _verify_chunk(path, fp, c * spec.chunk_size, min(spec.n, (c + 1) * spec.chunk_size))
        if state == "foreign":
            raise InputError(f"sweep: {path} belongs to another sweep ({why}); refusing to mix results: choose a "
                             "new --out")
        if state == "broken":
            broken.append((c, path, why))
            todo.append(c)
        found.append(path.name)
    if found and not resume:
        raise InputError(f"sweep: {out_dir} already holds this sweep ({n_chunks - len(todo)} of {n_chunks} chunks "
                         "done); pass --resume to continue it, or choose a new --out")
    if resume and old is None and not found and out_dir.exists() and any(out_dir.iterdir()):
        raise InputError(f"sweep --resume: {out_dir} holds no sweep.json and no chunks; nothing to resume")
    if old is not None and not found and not resume:
        log(f"sweep: {out_dir} holds this sweep's sweep.json and no results (a start that stopped before its "
            "first chunk); starting it")
    for c, path, why in sorted(broken):
        log(f"sweep: {path} is damaged ({why}); running chunk {c} again")
    return sorted(todo)


def run_sweep(out_dir: Path, spec: SweepSpec, mj_model, gains, sim, scenarios_from_file=None, resume: bool = False,
              figures: bool = True, log=print, stop_after_chunks: int | None = None) -> dict | None:
    """Run (or resume) a sweep; returns the summary, or None when stopped early by ``stop_after_chunks``."""
    import jax
    import jax.numpy as jnp

    from asmc_jax.drivers.mjx import MJXDriver
    from asmc_jax.progress import progress

    out_dir = Path(out_dir)
    todo = _check_folder(out_dir, spec, resume, log)
    chunk_dir = out_dir / "chunks"
    try:
        chunk_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise WriteError(f"cannot create {str(chunk_dir)!r}: {exc.strerror or exc}") from None
    stale = remove_stale_temps(out_dir) + remove_stale_temps(chunk_dir)
    if stale:
        log(f"sweep: removed {len(stale)} temporary file(s) of killed writes ({', '.join(p.name for p in stale[:3])}"
            + (", ..." if len(stale) > 3 else "") + ")")
    write_json_atomic(out_dir / "sweep.json", spec.manifest())
    fp = spec.fingerprint()
    k = spec.chunk_size
    n_chunks = -(-spec.n // k)
    path = lambda c: chunk_dir / _chunk_name(c, spec.format)
    done_count = sum(min(k, spec.n - c * k) for c in range(n_chunks) if c not in todo)
    devices = jax.devices()
    log(f"sweep: {spec.n} scenarios x {sim.horizon:g} s in {n_chunks} chunks of {k} on {len(devices)} "
        f"{devices[0].platform} device(s); {len(todo)} chunk(s) to run")
    if todo:
        from asmc_jax.compile_cache import compile_clock

        dtype = {"float32": jnp.float32, "float64": jnp.float64}[spec.precision]
        with jax.enable_x64(spec.precision == "float64"), compile_clock() as compiling:
            if scenarios_from_file is not None:
                delay = max(s.interface_values()["delay_steps"] for s in scenarios_from_file)
            else:
                from asmc_jax.scenario.interface import PROFILES

                delay = PROFILES[spec.profile]["delay_steps"]
            driver = MJXDriver(mj_model, sim, dtype=dtype, delay_buffer=delay)
            from asmc_jax.sim import demand

            basis = demand.InverseBasis.build(mj_model, sim.times())  # once; each chunk's demand is then cheap

            def prepare(c):
                start = c * k
                return (c, start) + prepare_chunk(spec, scenarios_from_file, mj_model, sim, basis, start,
                                                  min(spec.n, start + k))

            # Pipelined: chunk c+1 is drawn and converted on the host while chunk c runs on the devices.
            t0 = time.perf_counter()
            with progress(spec.n, "sweep", "scenario", initial=done_count, smoothing=0.1) as bar:
                nxt = prepare(todo[0])
                chunk_seconds, t_chunk = [], time.perf_counter()
                for count in range(len(todo)):
                    c, start, chunk, plant, need = nxt
                    pending = driver.submit(plant, gains, k)
                    nxt = prepare(todo[count + 1]) if count + 1 < len(todo) else None
                    write_table(path(c), chunk_table(chunk, start, pending.result(), need),
                                {"fingerprint": fp, "chunk": c, "rows": len(chunk), "chunk_size": k})
                    chunk_seconds.append(time.perf_counter() - t_chunk)
                    t_chunk = time.perf_counter()
                    bar.update(len(chunk))
                    if stop_after_chunks is not None and count + 1 >= stop_after_chunks:
                        return None
            run_s = time.perf_counter() - t0
            resources = {"run_seconds": run_s, "scenarios_run": spec.n - done_count,
                         "scenarios_per_s": (spec.n - done_count) / run_s,
                         "chunk_seconds": chunk_seconds, "compile_seconds": dict(compiling),
                         **peak_memory(devices)}
            write_json_atomic(out_dir / "resources.json", resources)
            log(f"sweep: ran {spec.n - done_count} scenarios in {run_s:.1f} s ({resources['scenarios_per_s']:,.0f}/s, "
                f"compilation included: {compiling['total']:.1f} s); peak host RSS "
                f"{resources['peak_host_rss_bytes'] / 2**20:,.0f} MiB")
    return finish(out_dir, n_chunks, figures, log, spec.format, fingerprint=fp)


def _chunk_size_on_disk(out_dir: Path) -> int | None:
    """The chunk size a resumed sweep without sweep.json used, as its chunk 0 records it."""
    for path in sorted((out_dir / "chunks").glob("chunk_000000.*")) if (out_dir / "chunks").is_dir() else []:
        try:
            meta = table_meta(path)
        except Exception:
            continue
        if isinstance(meta, dict) and isinstance(meta.get("chunk_size"), int):
            return meta["chunk_size"]
    return None


def peak_memory(devices) -> dict:
    """Peak resident memory of this process (bytes) and the devices' peak in-use bytes where reported."""
    import resource

    out = {"peak_host_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
    peaks = []
    for d in devices:
        try:
            stats = d.memory_stats() or {}
        except Exception:  # not every backend reports memory
            stats = {}
        if "peak_bytes_in_use" in stats:
            peaks.append(int(stats["peak_bytes_in_use"]))
    if peaks:
        out["peak_device_bytes"] = max(peaks)
    return out


def finish(out_dir: Path, n_chunks: int, figures: bool, log=print, fmt: str = "parquet",
           fingerprint: str | None = None) -> dict:
    """results.<fmt>, summary.json (both with the sweep's ``fingerprint``) and the figures, from the chunks.

    Parquet results are written chunk by chunk (one row group each) and only their numeric columns are read
    back for the summary, so host memory stays flat in the number of scenarios; .npz ones are concatenated
    in memory (the format without pyarrow, for small sweeps)."""
    paths = [out_dir / "chunks" / _chunk_name(c, fmt) for c in range(n_chunks)]
    results = out_dir / f"results.{fmt}"
    meta = None if fingerprint is None else {"fingerprint": fingerprint}
    if fmt == "parquet":
        keys = _concat_parquet(paths, results, meta)
        cols = read_table(results, columns=[k for k in keys if k != "name"])
    else:
        parts = [read_table(p) for p in paths]
        # Columns every chunk has (chunks written before a column existed lack it; a resumed sweep keeps going).
        cols = {key: np.concatenate([p[key] for p in parts]) for key in parts[0] if all(key in p for p in parts)}
        del parts
        write_table(results, cols, meta)
    summary = summarize(cols)
    if "name" not in cols:  # the worst scenarios' names, read for those rows only
        import pyarrow.parquet as pq

        names = pq.read_table(results, columns=["name"]).column("name")
        for entry in summary["worst_by_ep_max_after_1s"]:
            entry["name"] = names[entry["index"]].as_py()
    if fingerprint is not None:
        summary["fingerprint"] = fingerprint
    write_json_atomic(out_dir / "summary.json", summary)
    if figures:
        # deferred: matplotlib (heavy), and the figures sit above the experiments layer
        from asmc_jax.plots import sweep as sweep_plots

        sweep_plots.sweep_figures(cols, out_dir / "figures")
    ep = summary["metrics"]["ep_max_after_1s"]
    tail = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in summary["counts"].items() if k != "diverged")
    log(f"sweep: {summary['n']} scenarios, {summary['diverged']} diverged" + (f", {tail}" if tail else "")
        + "; ep_max_after_1s p50 "
        f"{ep.get('p50', float('nan')):.3g} m, p99 {ep.get('p99', float('nan')):.3g} m; wrote {out_dir}/results.{fmt}, "
        "summary.json" + (", figures/" if figures else ""))
    return summary


def _concat_parquet(paths: list[Path], out: Path, meta: dict | None) -> list[str]:
    """Write the chunks' rows, in order, to one Parquet file (atomically, one chunk in memory at a time);
    the columns every chunk has (a chunk written before a column existed lacks it), in chunk 0's order."""
    import pyarrow.parquet as pq

    schemas = [pq.read_schema(p) for p in paths]
    keys = [k for k in schemas[0].names if all(k in s.names for s in schemas)]
    with atomic_path(out, suffix=".parquet") as tmp:
        writer = None
        try:
            for path in paths:
                table = pq.read_table(path, columns=keys).replace_schema_metadata(
                    None if meta is None else {META_KEY: json.dumps(meta)})
                if writer is None:
                    writer = pq.ParquetWriter(tmp, table.schema)
                writer.write_table(table.cast(writer.schema))
        finally:
            if writer is not None:
                writer.close()
    return keys


# ---------------------------------------------------------------------------------------------------
# The command line: ``asmc sweep`` (asmc_jax.cli)

COMMAND = "sweep"
HELP = "Monte Carlo sweep over faults and plant perturbations (MJX, chunked, resumable)"
DESCRIPTION = """\
Runs N scenarios sampled from the seed (or the scenarios of a file) in chunks
of one compiled, vmapped MJX rollout, sharded over all visible devices. Writes
sweep.json (the configuration a --resume must match), chunks/, results.parquet
(or .npz), summary.json, resources.json and figures/. A killed sweep loses at
most the chunk in flight; --resume runs only the missing chunks (and reruns a
damaged one), with the same results as an uninterrupted sweep. Each file
records the sweep's fingerprint: a folder holding another sweep's is refused."""
EXAMPLE = "asmc sweep --n 10000 --seed 1 --profile realistic"


def add_arguments(parser) -> None:
    from asmc_jax.commands import arguments as a

    a.add_out(parser, COMMAND, "sweep.json, chunks/, results.<format>, summary.json, resources.json, figures/")
    parser.add_argument("--n", type=int, default=1000, help="number of sampled scenarios (not with --scenarios)")
    a.add_seed(parser, 0)
    parser.add_argument("--scenarios", default=None, metavar="paper|FILE",
                        help="scenario JSON file (or 'paper') to run instead of sampling")
    a.add_gains(parser)
    a.add_profile(parser, "sampled or file scenario")
    a.add_controller(parser)
    parser.add_argument("--chunk-size", type=int, default=None, metavar="K",
                        help="scenarios per compiled chunk; without it fitted to the devices (or, with --resume, "
                             "the interrupted sweep's)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    a.add_precision(parser, "float32")
    parser.add_argument("--format", choices=FORMATS, default="parquet", help="results file format (npz: no pyarrow)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    a.add_sampling(parser)
    a.add_sim(parser)


def main(args) -> int:
    from asmc_jax.commands import arguments as a
    from asmc_jax.model import robot
    from asmc_jax.scenario import scenarios

    sim = a.sim_from_args(args)
    model_path = Path(args.model) if args.model else robot.DEFAULT_MJCF
    model = robot.load_model(model_path)
    gains = a.gains_from_args(args)
    from_file = None
    if args.scenarios is not None:
        if a.given(args, "--n"):
            raise InputError("sweep: give either --n (sampled scenarios) or --scenarios FILE, not both")
        a.refuse_with(args, COMMAND, ("--seed",) + a.SAMPLING_FLAGS, "--scenarios",
                      "these flags shape sampled scenarios only")
        from_file = a.with_profile(scenarios.load_scenarios(args.scenarios), args.profile)
        sim = a.resolve_sim(args, sim, from_file)
        n, sampling = len(from_file), None
        file_hash = file_sha256(args.scenarios) if args.scenarios != "paper" else "paper"
    else:
        n = args.n
        if n < 1:
            raise InputError(f"sweep.n: must be an integer >= 1, got {n}")
        sampling, file_hash = dataclasses.asdict(a.sampling_from_args(args)), None
    chunk = args.chunk_size
    if chunk is None and args.resume:  # the interrupted sweep's: its sweep.json, else its first chunk's record
        chunk = (read_manifest(Path(args.out)) or {}).get("chunk_size") or _chunk_size_on_disk(Path(args.out))
    if chunk is None:
        import jax.numpy as jnp

        from asmc_jax.drivers.mjx import auto_chunk_size

        chunk = auto_chunk_size(n, model, sim, dtype=jnp.float32 if args.precision == "float32" else jnp.float64)
    import jax

    n_dev = len(jax.devices())
    if chunk < 1 or chunk % n_dev:
        raise InputError(f"sweep.chunk_size: must be a positive multiple of the device count ({n_dev}), got {chunk}")
    spec = SweepSpec(n=n, seed=args.seed, sampling=sampling, scenario_file_sha256=file_hash, gains=gains.to_json(),
                     sim=sim.to_json(), chunk_size=int(chunk), precision=args.precision,
                     model_sha256=file_sha256(model_path), format=args.format, profile=args.profile or "ideal")
    run_sweep(Path(args.out), spec, model, gains, sim, from_file, resume=args.resume, figures=not args.no_figures,
              log=a.log)
    return 0
