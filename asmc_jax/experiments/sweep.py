"""``asmc sweep``: Monte Carlo robustness sweep over faults and plant perturbations, in MJX.

Scenarios are drawn from the seed (scenario i from ``fold_in(key(seed), i)``) or read from a scenario
file, and run in chunks by the MJX driver (``asmc_jax.drivers.mjx.MJXDriver.submit``: one compiled, vmapped rollout per chunk,
sharded over all visible devices). Output folder:

  sweep.json               the sweep's configuration (the fingerprint a --resume must match)
  chunks/chunk_NNNNNN.parquet   per-scenario inputs and metrics, one file per finished chunk (atomic)
  results.parquet          all chunks, in scenario order (written at the end); ``--format npz`` writes
                           .npz files instead (no pyarrow needed)
  summary.json             p50, p90, p99 and max of every metric, the divergence count, the worst scenarios
  resources.json           wall time of the run (compilation included), scenarios/s, seconds per chunk (the
                           first includes compilation), peak host RSS and peak device memory (where reported)
  figures/*.png            distribution of ep_max_after_1s, the fault-tolerance envelope, metrics vs fault_time

A killed sweep loses at most the chunk in flight; ``--resume`` runs only the missing chunks. Every chunk
has the same shape and its scenarios depend only on (seed, index), so an interrupted and resumed sweep
gives exactly the results of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from asmc_jax.errors import InputError
from asmc_jax.io import atomic_path, write_json_atomic
from asmc_jax.scenario.scenarios import SamplingConfig, Scenario, sample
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


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def scenario_slice(spec: SweepSpec, scenarios_from_file, start: int, stop: int) -> list[Scenario]:
    if scenarios_from_file is not None:
        return scenarios_from_file[start:stop]
    import jax

    return sample(jax.random.key(spec.seed), stop - start, SamplingConfig(**spec.sampling), start=start,
                  profile=spec.profile)


def chunk_table(scenarios: list[Scenario], start: int, result: dict, demand: dict | None = None) -> dict[str, np.ndarray]:
    """Columns of one chunk: index, name, inputs (one column per joint/link), metrics, the flags diverged,
    recovered and lost, and (``demand``: ``scenario.demand.demand`` of the chunk) demand_ratio and feasible."""
    cols = {"index": np.arange(start, start + len(scenarios), dtype=np.int64),
            "name": np.array([s.name for s in scenarios], dtype=object)}
    for key in INPUT_COLUMNS:
        vals = np.array([getattr(s, key) for s in scenarios], np.float64)
        label = "lambda" if key == "lam" else key
        for j in range(3):
            cols[f"{label}{j + 1}"] = vals[:, j]
    cols["friction_scale"] = np.array([s.friction_scale for s in scenarios], np.float64)
    cols["fault_time"] = np.array([s.fault_time for s in scenarios], np.float64)
    cols["seed"] = np.array([s.noise_seed for s in scenarios], np.int64)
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


def write_table(path: Path, cols: dict[str, np.ndarray]) -> None:
    """Write columns atomically as Parquet (pyarrow) or .npz, by the file's suffix."""
    if path.suffix == ".npz":
        from asmc_jax.io import write_npz_atomic

        write_npz_atomic(path, **{k: (v.astype(str) if v.dtype == object else v) for k, v in cols.items()})
        return
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({k: pa.array(list(v) if v.dtype == object else v) for k, v in cols.items()})
    with atomic_path(path, suffix=".parquet") as tmp:
        pq.write_table(table, tmp)


def read_table(path: Path) -> dict[str, np.ndarray]:
    if path.suffix == ".npz":
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}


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


def _check_resume(out_dir: Path, spec: SweepSpec, resume: bool) -> None:
    manifest = out_dir / "sweep.json"
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if not resume:
            raise InputError(f"sweep: {out_dir} already holds a sweep; pass --resume to continue it, or choose a new --out")
        new = json.loads(json.dumps(spec.to_json()))  # as it reads back (tuples become lists)
        if old != new:
            diff = sorted(k for k in new if old.get(k) != new[k])
            raise InputError(f"sweep --resume: {out_dir} was made with another configuration (differs in {diff}); "
                             "refusing to mix results")
    elif resume and out_dir.exists() and any(out_dir.iterdir()):
        raise InputError(f"sweep --resume: {out_dir} holds no sweep.json; nothing to resume")


def run_sweep(out_dir: Path, spec: SweepSpec, mj_model, gains, sim, scenarios_from_file=None, resume: bool = False,
              figures: bool = True, log=print, stop_after_chunks: int | None = None) -> dict | None:
    """Run (or resume) a sweep; returns the summary, or None when stopped early by ``stop_after_chunks``."""
    import jax
    import jax.numpy as jnp

    from asmc_jax.drivers.mjx import MJXDriver
    from asmc_jax.progress import progress

    out_dir = Path(out_dir)
    _check_resume(out_dir, spec, resume)
    chunk_dir = out_dir / "chunks"
    chunk_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out_dir / "sweep.json", spec.to_json())
    k = spec.chunk_size
    n_chunks = -(-spec.n // k)
    path = lambda c: chunk_dir / f"chunk_{c:06d}.{spec.format}"
    todo = [c for c in range(n_chunks) if not path(c).exists()]
    done_count = sum(min(k, spec.n - c * k) for c in range(n_chunks) if c not in todo)
    devices = jax.devices()
    log(f"sweep: {spec.n} scenarios x {sim.horizon:g} s in {n_chunks} chunks of {k} on {len(devices)} "
        f"{devices[0].platform} device(s); {len(todo)} chunk(s) to run")
    if todo:
        dtype = {"float32": jnp.float32, "float64": jnp.float64}[spec.precision]
        with jax.enable_x64(spec.precision == "float64"):
            if scenarios_from_file is not None:
                delay = max(s.interface_values()["delay_steps"] for s in scenarios_from_file)
            else:
                from asmc_jax.scenario.interface import PROFILES

                delay = PROFILES[spec.profile]["delay_steps"]
            driver = MJXDriver(mj_model, sim, dtype=dtype, delay_buffer=delay)
            from asmc_jax.scenario import demand, plants

            basis = demand.InverseBasis.build(mj_model, sim.times())  # once; each chunk's demand is then cheap

            def prepare(c):
                start, stop = c * k, min(spec.n, (c + 1) * k)
                chunk = scenario_slice(spec, scenarios_from_file, start, stop)
                return (c, start, chunk, plants.plant_batch(mj_model, chunk, np.dtype(spec.precision)),
                        demand.demand(mj_model, chunk, sim, basis=basis))

            # Pipelined: chunk c+1 is drawn and converted on the host while chunk c runs on the devices.
            t0 = time.perf_counter()
            with progress(spec.n, "sweep", "scenario", initial=done_count, smoothing=0.1) as bar:
                nxt = prepare(todo[0])
                chunk_seconds, t_chunk = [], time.perf_counter()
                for count in range(len(todo)):
                    c, start, chunk, plant, need = nxt
                    pending = driver.submit(plant, gains, k)
                    nxt = prepare(todo[count + 1]) if count + 1 < len(todo) else None
                    write_table(path(c), chunk_table(chunk, start, pending.result(), need))
                    chunk_seconds.append(time.perf_counter() - t_chunk)
                    t_chunk = time.perf_counter()
                    bar.update(len(chunk))
                    if stop_after_chunks is not None and count + 1 >= stop_after_chunks:
                        return None
            run_s = time.perf_counter() - t0
            resources = {"run_seconds": run_s, "scenarios_run": spec.n - done_count,
                         "scenarios_per_s": (spec.n - done_count) / run_s,
                         "chunk_seconds": chunk_seconds, **peak_memory(devices)}
            write_json_atomic(out_dir / "resources.json", resources)
            log(f"sweep: ran {spec.n - done_count} scenarios in {run_s:.1f} s ({resources['scenarios_per_s']:,.0f}/s, "
                "compilation included); peak host RSS "
                f"{resources['peak_host_rss_bytes'] / 2**20:,.0f} MiB")
    return finish(out_dir, n_chunks, figures, log, spec.format)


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


def finish(out_dir: Path, n_chunks: int, figures: bool, log=print, fmt: str = "parquet") -> dict:
    parts = [read_table(out_dir / "chunks" / f"chunk_{c:06d}.{fmt}") for c in range(n_chunks)]
    # Columns every chunk has (chunks written before a column existed lack it; a resumed sweep keeps going).
    cols = {key: np.concatenate([p[key] for p in parts]) for key in parts[0] if all(key in p for p in parts)}
    write_table(out_dir / f"results.{fmt}", cols)
    summary = summarize(cols)
    write_json_atomic(out_dir / "summary.json", summary)
    if figures:
        from asmc_jax import plots

        plots.sweep_figures(cols, out_dir / "figures")
    ep = summary["metrics"]["ep_max_after_1s"]
    tail = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in summary["counts"].items() if k != "diverged")
    log(f"sweep: {summary['n']} scenarios, {summary['diverged']} diverged" + (f", {tail}" if tail else "")
        + "; ep_max_after_1s p50 "
        f"{ep.get('p50', float('nan')):.3g} m, p99 {ep.get('p99', float('nan')):.3g} m; wrote {out_dir}/results.{fmt}, "
        "summary.json" + (", figures/" if figures else ""))
    return summary


# ---------------------------------------------------------------------------------------------------
# The command line: ``asmc sweep`` (asmc_jax.cli)

COMMAND = "sweep"
HELP = "Monte Carlo sweep over faults and plant perturbations (MJX, chunked, resumable)"
DESCRIPTION = """\
Runs N scenarios sampled from the seed (or the scenarios of a file) in chunks
of one compiled, vmapped MJX rollout, sharded over all visible devices. Writes
sweep.json (the configuration a --resume must match), chunks/, results.parquet
(or .npz), summary.json, resources.json and figures/. A killed sweep loses at
most the chunk in flight; --resume runs only the missing chunks, with the same
results as an uninterrupted sweep."""
EXAMPLE = "asmc sweep --n 10000 --seed 1 --profile realistic"


def add_arguments(parser) -> None:
    from asmc_jax import arguments as a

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
    from asmc_jax import arguments as a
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
    manifest = Path(args.out) / "sweep.json"
    if chunk is None and args.resume and manifest.exists():
        chunk = json.loads(manifest.read_text()).get("chunk_size")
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
