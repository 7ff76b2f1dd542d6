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
  report.md                the same for a reader: the tail counts, the headline metrics' percentiles, the worst runs
  resources.json           wall time of the run (compilation included), scenarios/s, seconds per chunk (the
                           first includes compilation), seconds spent compiling (trace, lower, XLA compile or
                           cache load: ``compile_cache.compile_clock``), peak host RSS and peak device memory
  figures/*.png            drawn by ``asmc sweep`` (``asmc_jax.plots.sweep.sweep_figures`` of ``figure_columns``):
                           distribution of ep_max_after_1s, the fault-tolerance envelope, metrics vs fault_time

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
import resource
import time
from pathlib import Path

import jax
import numpy as np

from asmc_jax.compile_cache import compile_clock
from asmc_jax.drivers.mjx import DTYPES, MJXDriver
from asmc_jax.errors import InputError
from asmc_jax.io import WriteError, atomic_path, write_json_atomic, write_npz_atomic, write_text_atomic
from asmc_jax.progress import progress
from asmc_jax.run_folder import Record, Run, digest
from asmc_jax.scenario import plants
from asmc_jax.scenario import scenarios as scn
from asmc_jax.scenario.interface import PROFILES
from asmc_jax.sim import demand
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
        return digest({"spec": self.to_json(), "results_version": mt.RESULTS_VERSION})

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
    return scn.sample_batch(jax.random.key(spec.seed), stop - start, scn.SamplingConfig(**spec.sampling), start=start,
                            profile=spec.profile)


def prepare_chunk(spec: SweepSpec, scenarios_from_file, mj_model, sim, basis, start: int, stop: int):
    """(scenarios, plant arrays, torque demand) of scenarios start..stop-1, on the host: drawn, converted
    and measured as columns (``ScenarioBatch``), so memory grows with the chunk by arrays, not objects."""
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
        arrays = {k: (v.astype(str) if v.dtype == object else v) for k, v in cols.items()}
        if meta is not None:
            arrays[META_KEY] = np.array(json.dumps(meta))
        write_npz_atomic(path, **arrays)
        return
    import pyarrow as pa  # deferred: optional, the npz format needs none
    import pyarrow.parquet as pq  # deferred: optional, the npz format needs none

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
        import pyarrow.parquet as pq  # deferred: optional, the npz format needs none

        table = pq.read_table(path, columns=None if columns is None else list(columns))
        cols = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
        raw = (table.schema.metadata or {}).get(META_KEY.encode())
        meta = json.loads(raw) if raw is not None else None
    return (cols, meta) if with_meta else cols


def table_meta(path: Path):
    """The ``META_KEY`` record of a results table, read without its columns where the format allows."""
    if path.suffix == ".npz":
        return read_table(path, with_meta=True)[1]
    import pyarrow.parquet as pq  # deferred: optional, the npz format needs none

    raw = (pq.read_schema(path).metadata or {}).get(META_KEY.encode())
    return json.loads(raw) if raw is not None else None


def tail_counts(cols: dict[str, np.ndarray], recovery_verdict: bool = True) -> dict:
    """Counts of the runs a median hides: lost, not recovered (diverged runs included), infeasible (demand
    ratio above 1), diverged; a count whose column the table lacks (older results) is left out."""
    out = {"diverged": int(np.sum(cols["diverged"]))}
    if "lost" in cols:
        out["lost"] = int(np.sum(cols["lost"]))
    if "recovered" in cols and recovery_verdict:  # no verdict for runs that end before the hold at A
        out["not_recovered"] = int(np.sum(~np.asarray(cols["recovered"], bool)))
    if "feasible" in cols:
        out["infeasible"] = int(np.sum(~np.asarray(cols["feasible"], bool)))
    return out


SUMMARY_COLUMNS = mt.ALL_METRICS + ("demand_ratio",)


def summarize(cols: dict[str, np.ndarray], recovery_verdict: bool = True) -> dict:
    """Percentiles over the scenarios that did not diverge, the tail counts (``tail_counts``: also as
    top-level keys), the worst scenarios."""
    ok = ~cols["diverged"]
    counts = tail_counts(cols, recovery_verdict)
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
    record = _manifest_record(Path(out_dir))
    if record is None:
        return None
    if record.damaged is not None:
        raise Run(out_dir, "sweep", {}).damaged(record.path, record.damaged)
    return record.fields


def _manifest_record(out_dir: Path) -> Record | None:
    """What ``sweep.json`` records (its fields), or why it cannot be read; None where there is none."""
    manifest = out_dir / "sweep.json"
    if not manifest.exists():
        return None
    try:
        obj = json.loads(manifest.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return Record(manifest, damaged=str(exc).splitlines()[0])
    if not isinstance(obj, dict):
        return Record(manifest, damaged="not a sweep record (a JSON object)")
    return Record(manifest, fields=obj)


def sweep_run(out_dir: Path, spec: SweepSpec) -> Run:
    """The sweep as a run folder names it: its manifest's fields, compared field by field with a sweep.json,
    and its fingerprint, which its chunks, results table and summary record."""
    return Run(out_dir, "sweep", spec.manifest(), ignore=("fingerprint",), fingerprint=spec.fingerprint())


def _chunk_name(c: int, fmt: str) -> str:
    return f"chunk_{c:06d}.{fmt}"


def _chunk_record(path: Path, fp: str, start: int, stop: int) -> Record:
    """What an existing chunk file records: its sweep's fingerprint; damaged (run again on ``--resume``)
    where it cannot be read or, of this sweep, does not hold the rows start..stop-1."""
    try:
        cols, meta = read_table(path, with_meta=True)
    except Exception as exc:  # truncated or damaged: pyarrow, zipfile and numpy each raise their own
        return Record(path, damaged=f"unreadable: {(str(exc).splitlines() or [type(exc).__name__])[0][:120]}",
                      remade=True)
    if not isinstance(meta, dict) or "fingerprint" not in meta:
        return Record(path)  # records no fingerprint: refused
    if meta["fingerprint"] != fp:
        return Record(path, digest=meta["fingerprint"])
    index = cols.get("index")
    if index is None or len(index) != stop - start or not np.array_equal(index, np.arange(start, stop)):
        return Record(path, damaged=f"it holds {0 if index is None else len(index)} rows, not scenarios "
                                    f"{start}..{stop - 1}", remade=True)
    return Record(path, digest=fp)


def _table_record(path: Path, read) -> Record:
    """What a summary or results table records (its fingerprint); damaged where it cannot be read (it is
    written again at the end of a resumed sweep)."""
    try:
        got = read(path)
        if not isinstance(got, dict):
            raise ValueError("not a sweep record")
    except Exception as exc:  # pyarrow, zipfile, numpy and json each raise their own
        return Record(path, damaged=(str(exc).splitlines() or [type(exc).__name__])[0][:120], remade=True)
    return Record(path, digest=got.get("fingerprint"))


def _check_folder(out_dir: Path, spec: SweepSpec, resume: bool, log=lambda msg: None) -> tuple[list[int], bool]:
    """The chunks still to run in ``out_dir`` and whether the sweep there is complete (``Run.check``: every
    file there must record this sweep's fingerprint).

    Refused, with one line naming the file: another command's folder; a ``sweep.json``, ``summary.json``,
    results table or chunk of another sweep (another fingerprint, or none), whatever else is missing, with or
    without ``--resume``; a folder that already holds results of this sweep without ``--resume``. With
    ``--resume``, a chunk that cannot be read or has the wrong rows (a damaged file) is run again, with a log
    line naming it. A folder whose only record is this sweep's ``sweep.json`` (a start that stopped before
    its first chunk) starts afresh. Complete: the summary and results of this sweep read back and no chunk
    is left to run.
    """
    run = sweep_run(out_dir, spec)
    fp, fmt = spec.fingerprint(), spec.format
    n_chunks = -(-spec.n // spec.chunk_size)
    chunk_dir = out_dir / "chunks"
    if chunk_dir.exists() and not chunk_dir.is_dir():
        raise InputError(f"sweep: {chunk_dir} is a file, not a folder; remove it or choose a new --out")
    manifest = _manifest_record(out_dir)
    records = []  # results of this sweep already there
    summary = out_dir / "summary.json"
    if summary.exists():
        records.append(_table_record(summary, lambda p: json.loads(p.read_text())))
    results = [p for p in sorted(out_dir.glob("results.*")) if p.suffix in (".parquet", ".npz")]
    records += [_table_record(p, table_meta) for p in results]
    expected = {_chunk_name(c, fmt): c for c in range(n_chunks)}
    present = sorted(chunk_dir.glob("chunk_*")) if chunk_dir.is_dir() else []
    for path in present:
        if path.name not in expected:
            raise run.other_run(path, f"not one of this sweep's {n_chunks} chunks of {spec.chunk_size} {fmt}")
    todo = []
    for c in range(n_chunks):
        path = chunk_dir / _chunk_name(c, fmt)
        if not path.exists():
            todo.append(c)
            continue
        records.append(_chunk_record(path, fp, c * spec.chunk_size, min(spec.n, (c + 1) * spec.chunk_size)))
        if records[-1].damaged is not None:
            todo.append(c)
    held = run.check(records, resume, what=f"{n_chunks - len(todo)} of {n_chunks} chunks done", log=log,
                     unheld=[manifest] if manifest is not None else [])
    if manifest is not None and not held:
        log(f"sweep: {out_dir} holds this sweep's sweep.json and no results (a start that stopped before its "
            "first chunk); starting it")
    done = {r.path.name for r in records if r.damaged is None}
    complete = held and not todo and summary.name in done and f"results.{fmt}" in done
    return sorted(todo), complete


def run_sweep(out_dir: Path, spec: SweepSpec, mj_model, gains, sim, scenarios_from_file=None, resume: bool = False,
              log=lambda msg: None, stop_after_chunks: int | None = None) -> dict | None:
    """Run (or resume) a sweep; returns the summary, or None when stopped early by ``stop_after_chunks``."""
    out_dir = Path(out_dir)
    todo, complete = _check_folder(out_dir, spec, resume, log)
    if complete:
        sweep_run(out_dir, spec).finished(f"results.{spec.format}, summary.json", log)
        return json.loads((out_dir / "summary.json").read_text())
    chunk_dir = out_dir / "chunks"
    try:
        chunk_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise WriteError(f"cannot create {str(chunk_dir)!r}: {exc.strerror or exc}") from None
    sweep_run(out_dir, spec).clean("chunks", log=log)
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
        dtype = DTYPES[spec.precision]
        with jax.enable_x64(spec.precision == "float64"), compile_clock() as compiling:
            if scenarios_from_file is not None:
                delay = max(s.interface_values()["delay_steps"] for s in scenarios_from_file)
            else:
                delay = PROFILES[spec.profile]["delay_steps"]
            driver = MJXDriver(mj_model, sim, dtype=dtype, delay_buffer=delay)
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
            log(f"sweep: ran {spec.n - done_count} scenarios in {run_s:.1f} s ({_rate(resources['scenarios_per_s'])}/s, "
                f"compilation included: {compiling['total']:.1f} s); peak host RSS "
                f"{resources['peak_host_rss_bytes'] / 2**20:,.0f} MiB")
    return finish(out_dir, n_chunks, spec.format, fingerprint=fp, recovery_verdict=mt.reaches_hold_end(sim))


def resumed_chunk_size(out_dir: Path) -> int | None:
    """The chunk size of the sweep in ``out_dir`` (a resume without a chunk size keeps it): its sweep.json's,
    else its first chunk's record; None where neither holds one."""
    return (read_manifest(out_dir) or {}).get("chunk_size") or _chunk_size_on_disk(out_dir)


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


def _rate(per_s: float) -> str:
    """A rate to read: whole numbers from 10 up, two significant digits below (0.34, not 0)."""
    return f"{per_s:,.0f}" if per_s >= 10 else f"{per_s:.2g}"


def finish(out_dir: Path, n_chunks: int, fmt: str = "parquet", fingerprint: str | None = None,
           recovery_verdict: bool = True) -> dict:
    """results.<fmt> and summary.json (both with the sweep's ``fingerprint``) from the chunks; returns the summary.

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
    summary = summarize(cols, recovery_verdict)
    if "name" not in cols:  # the worst scenarios' names, read for those rows only
        import pyarrow.parquet as pq  # deferred: optional, the npz format needs none

        names = pq.read_table(results, columns=["name"]).column("name")
        for entry in summary["worst_by_ep_max_after_1s"]:
            entry["name"] = names[entry["index"]].as_py()
    if fingerprint is not None:
        summary["fingerprint"] = fingerprint
    write_text_atomic(out_dir / "report.md", markdown(summary))  # before summary.json, which marks the sweep done
    write_json_atomic(out_dir / "summary.json", summary)
    return summary


#: The report's headline rows: what a user reads first, tails beside medians.
REPORT_METRICS = ("ep_max_after_1s", "iae_p", "tau_rms", "tau_tv", "ep_max", "sat_frac", "z_max", "demand_ratio")


def markdown(summary: dict) -> str:
    """report.md of a sweep: the tail counts, p50 / p90 / p99 / max of the headline metrics over the runs that
    did not diverge, and the worst runs by ep_max_after_1s."""
    c = summary["counts"]
    lines = ["# asmc sweep", "", f"{summary['n']} scenarios: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in c.items()) + ".",
             "Lost: ep_max after 1 s above 10 mm without diverging; not recovered: e_p above 1 mm at the end of the hold "
             "at A or of the run (diverged runs included); infeasible: the plant's demand ratio above 1. Percentiles "
             "over the runs that did not diverge; –: no run reaches the metric's window.", "",
             "| metric | unit | p50 | p90 | p99 | max |", "|---|---|---|---|---|---|"]
    for key in REPORT_METRICS:
        m = summary["metrics"].get(key)
        if m is None:
            continue
        vals = " | ".join(f"{m[k]:.3g}" if k in m else "–" for k in ("p50", "p90", "p99", "max"))
        lines.append(f"| {key} | {m['unit']} | {vals} |")
    worst = [w for w in summary.get("worst_by_ep_max_after_1s", []) if w["diverged"] or w["ep_max_after_1s"] == w["ep_max_after_1s"]]
    if worst:
        lines += ["", "## The worst runs by ep_max after 1 s", "",
                  "| index | name | ep_max after 1 s (mm) | lambda | friction scale | fault time (s) |", "|---|---|---|---|---|---|"]
        for w in worst:
            lam = ", ".join(f"{w[k]:.2f}" for k in ("lambda1", "lambda2", "lambda3") if k in w)
            ep = "diverged" if w["diverged"] else f"{w['ep_max_after_1s'] * 1e3:.3g}"
            lines.append(f"| {w['index']} | {w.get('name', '')} | {ep} | {lam} | {w.get('friction_scale', float('nan')):.2f} | "
                         f"{w.get('fault_time', float('nan')):.2f} |")
    return "\n".join(lines) + "\n"


def figure_columns(out_dir: Path, fmt: str = "parquet") -> dict:
    """The columns of a finished sweep's results.<fmt> that its figures read (``plots.sweep.sweep_figures``):
    every numeric one (a Parquet table's names stay on disk, so host memory stays flat)."""
    results = Path(out_dir) / f"results.{fmt}"
    if fmt != "parquet":
        return read_table(results)
    import pyarrow.parquet as pq  # deferred: optional, the npz format needs none

    return read_table(results, columns=[k for k in pq.read_schema(results).names if k != "name"])


def _concat_parquet(paths: list[Path], out: Path, meta: dict | None) -> list[str]:
    """Write the chunks' rows, in order, to one Parquet file (atomically, one chunk in memory at a time);
    the columns every chunk has (a chunk written before a column existed lacks it), in chunk 0's order."""
    import pyarrow.parquet as pq  # deferred: optional, the npz format needs none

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
