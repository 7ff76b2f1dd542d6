"""asmc sweep: resume equals uninterrupted (even after a kill), sharding over CPU devices, batched == single."""

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from asmc_jax import cli
from asmc_jax.control import gains as gm
from asmc_jax.drivers import mjx
from asmc_jax.experiments import sweep as mc
from asmc_jax.scenario import plants, scenarios
from asmc_jax.sim import step as rollout

ARGS = ["--horizon", "0.3", "--n", "24", "--seed", "5", "--chunk-size", "8", "--fault-time-range", "0", "0.2",
        "--no-figures"]


def _results(out):
    return mc.read_table(Path(out) / "results.parquet")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "full"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert cli.main(["sweep", "--out", str(out)] + ARGS) == 0
    (out.parent / "stderr.txt").write_text(err.getvalue())
    return out


def test_a_short_sweep_says_what_it_could_not_measure(uninterrupted):
    """At 0.3 s the ep_max_after_1s window is never reached: the last line says so (no 'nan' headline), names
    no figures folder it did not write, and gives the rate in digits that read (not '0/s')."""
    err = (uninterrupted.parent / "stderr.txt").read_text()
    last = [line for line in err.splitlines() if line.startswith("sweep: 24 scenarios")][-1]
    assert "ep_max_after_1s undefined (it needs a horizon above 1 s, got 0.3 s)" in last and "nan" not in last
    assert "figures" not in last and not (uninterrupted / "figures").exists()
    rate = re.search(r"ran 24 scenarios in [0-9.]+ s \(([0-9.,]+)/s", err).group(1)
    assert float(rate.replace(",", "")) > 0


def test_outputs(uninterrupted):
    cols = _results(uninterrupted)
    assert list(cols["index"]) == list(range(24))
    assert {"lambda1", "mass_scale3", "friction_scale", "fault_time", "ep_max_after_1s", "tau_tv", "diverged"} <= set(cols)
    summary = json.loads((uninterrupted / "summary.json").read_text())
    assert summary["n"] == 24 and summary["diverged"] == 0
    m = summary["metrics"]["iae_p"]
    assert m["p50"] <= m["p90"] <= m["p99"] <= m["max"] == pytest.approx(cols["iae_p"].max())
    assert len(summary["worst_by_ep_max_after_1s"]) == 10
    # the same for a reader: counts, percentiles with units (the 1 s window is beyond 0.3 s: dashes), worst runs
    report = (uninterrupted / "report.md").read_text()
    c = summary["counts"]
    assert "not_recovered" not in c  # 0.3 s ends before the hold at A does: no recovery verdict, no count
    assert f"24 scenarios: 0 diverged, {c['lost']} lost" in report and "not recovered" not in report.split("\n")[2]
    assert "| ep_max_after_1s | m | – | – | – | – |" in report and "nan" not in report
    assert f"| iae_p | m s | {m['p50']:.3g} | {m['p90']:.3g} | {m['p99']:.3g} | {m['max']:.3g} |" in report
    # The inputs are the seeded draw.
    import jax

    drawn = scenarios.sample(jax.random.key(5), 24, scenarios.SamplingConfig(fault_time_range=(0.0, 0.2)))
    np.testing.assert_allclose(cols["lambda2"], [s.lam[1] for s in drawn])


def test_batched_scenario_matches_its_single_run(uninterrupted, mj_model):
    import jax

    cols = _results(uninterrupted)
    # drawn as the sweep draws its second chunk (8 from scenario 8 on: its sampling programs)
    s = scenarios.sample(jax.random.key(5), 8, scenarios.SamplingConfig(fault_time_range=(0.0, 0.2)), start=8)[5]
    assert s.name == "s13"
    # in chunks of 0.1 s: the program of tests/test_rollout.py's single runs (one ideal plant, 100 steps)
    single, _ = mjx.simulate(mj_model, plants.plant_batch(mj_model, [s]), gm.paper_gains(),
                             rollout.SimConfig(horizon=0.3), chunk_seconds=0.1)
    for k in ("ep_max", "iae_p", "tau_tv", "en_max"):
        assert cols[k][13] == pytest.approx(float(single[k][0]), rel=1e-5), k


def test_killed_sweep_resumes_to_identical_results(uninterrupted, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "asmc_jax.cli", "sweep", "--out", str(out)] + ARGS
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    chunk_dir = out / "chunks"
    deadline = time.time() + 300
    while time.time() < deadline and not (chunk_dir.exists() and any(chunk_dir.glob("chunk_*.parquet"))):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in chunk_dir.glob("chunk_*.parquet"))
    assert 1 <= len(done) < 3, done  # killed mid-sweep
    assert not (out / "results.parquet").exists()
    assert cli.main(["sweep", "--out", str(out), "--resume"] + ARGS) == 0
    a, b = _results(uninterrupted), _results(out)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_resume_refuses_another_config(uninterrupted, capsys):
    other_seed = [("6" if prev == "--seed" else a) for prev, a in zip([None] + ARGS[:-1], ARGS)]
    code = cli.main(["sweep", "--out", str(uninterrupted), "--resume"] + other_seed)
    err = capsys.readouterr().err
    assert code == 2 and "made with another configuration" in err and "seed" in err
    code = cli.main(["sweep", "--out", str(uninterrupted)] + ARGS)
    assert code == 2 and "pass --resume" in capsys.readouterr().err
    # a complete sweep resumes to itself: its summary as it is, nothing written
    before = {p: p.stat().st_mtime_ns for p in uninterrupted.rglob("*")}
    assert cli.main(["sweep", "--out", str(uninterrupted), "--resume"] + ARGS) == 0
    assert "holds a complete run" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in uninterrupted.rglob("*")} == before


def test_sharding_over_four_cpu_devices_gives_the_same_results(tmp_path):
    """The same sweep on 1 and on 4 (forced) CPU devices agrees to round-off (float64).

    Mild faults only: with strong faults (lambda ~ 0.3) the sampled sliding mode chatters and round-off
    differences between batch layouts (different vectorisation) grow to ~1e-4 relative within 0.3 s;
    that is the closed loop's sensitivity, not the sharding. (Resume keeps the layout: bitwise equal.)"""
    outs = {}
    for n_dev in (1, 4):
        out = tmp_path / f"dev{n_dev}"
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_dev}")
        proc = subprocess.run([sys.executable, "-m", "asmc_jax.cli", "sweep", "--out", str(out), "--precision", "float64",
                               "--lam-lo", "0.9", "--friction-range", "0", "0.5"] + ARGS, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        assert f"on {n_dev} cpu device(s)" in proc.stderr
        outs[n_dev] = _results(out)
    for key in ("ep_max", "ep_max_after_1s", "iae_p", "tau_tv", "en_max", "tau_rms"):
        np.testing.assert_allclose(outs[1][key], outs[4][key], rtol=1e-9, err_msg=key)


def test_bad_sweep_input(tmp_path, capsys):
    assert cli.main(["sweep", "--out", str(tmp_path / "a"), "--n", "0"]) == 2
    assert "sweep.n" in capsys.readouterr().err
    assert cli.main(["sweep", "--out", str(tmp_path / "a"), "--n", "5", "--lam-lo", "1.5"]) == 2
    assert "sampling.lam_lo" in capsys.readouterr().err
    assert cli.main(["sweep", "--out", str(tmp_path / "a"), "--n", "5", "--scenarios", "paper"]) == 2
    assert "not both" in capsys.readouterr().err


def test_tail_columns_and_counts(uninterrupted, mj_model):
    """The results table has the tail metrics and the demand columns; summary.json counts them."""
    import jax

    from asmc_jax.sim import demand

    cols = _results(uninterrupted)
    assert {"sat_frac", "z_max", "ep_end_hold", "ep_end", "recovered", "lost", "demand_ratio", "feasible"} <= set(cols)
    assert np.isnan(cols["ep_end_hold"]).all()  # 0.3 s does not reach the end of the hold
    drawn = scenarios.sample(jax.random.key(5), 24, scenarios.SamplingConfig(fault_time_range=(0.0, 0.2)))
    need = demand.demand(mj_model, drawn, rollout.SimConfig(horizon=0.3))
    np.testing.assert_array_equal(cols["demand_ratio"], need["demand_ratio"])
    summary = json.loads((uninterrupted / "summary.json").read_text())
    # 0.3 s ends before the hold at A: the table keeps each run's flag, the summary gives no recovery count
    assert summary["counts"] == {"diverged": 0, "lost": int(cols["lost"].sum()),
                                 "infeasible": int((~cols["feasible"]).sum())}
    assert summary["lost"] == summary["counts"]["lost"]


def test_summarize_hand_built_table():
    """Counts and percentiles of a tiny table, by hand; diverged runs count as not recovered, not as lost."""
    cols = {"index": np.arange(4), "name": np.array(list("abcd"), dtype=object),
            "ep_max_after_1s": np.array([1e-4, 2e-2, 5e-3, np.nan]), "diverged": np.array([False, False, False, True]),
            "lost": np.array([False, True, False, False]), "recovered": np.array([True, False, False, False]),
            "demand_ratio": np.array([0.5, 1.5, 0.9, 0.2]), "feasible": np.array([True, False, True, True])}
    s = mc.summarize(cols)
    assert s["counts"] == {"diverged": 1, "lost": 1, "not_recovered": 3, "infeasible": 1}
    assert s["n"] == 4 and s["diverged"] == 1
    ep = s["metrics"]["ep_max_after_1s"]
    assert ep["p50"] == pytest.approx(5e-3) and ep["p90"] == pytest.approx(np.percentile([1e-4, 2e-2, 5e-3], 90))
    assert s["metrics"]["demand_ratio"]["max"] == 1.5  # the diverged run is left out of the percentiles
    # Older tables without the new columns still summarise.
    old = {k: cols[k] for k in ("index", "name", "ep_max_after_1s", "diverged")}
    assert mc.summarize(old)["counts"] == {"diverged": 1}
    # runs that end before the hold at A: no recovery verdict, so no count of them
    assert mc.summarize(cols, recovery_verdict=False)["counts"] == {"diverged": 1, "lost": 1, "infeasible": 1}


def _copy(src, dst, drop=()):
    import shutil

    shutil.copytree(src, dst)
    for name in drop:
        (dst / name).unlink()
    return dst


def test_damaged_chunk_is_rerun_and_stale_temporaries_removed(uninterrupted, tmp_path, capsys):
    """A truncated chunk (what a power loss before the rename could leave) is named and run again on
    --resume; the other chunks are kept; the results equal the uninterrupted sweep's; temporary files of
    killed writes are removed."""
    out = _copy(uninterrupted, tmp_path / "damaged", drop=("results.parquet", "summary.json"))
    chunk = out / "chunks" / "chunk_000001.parquet"
    chunk.write_bytes(chunk.read_bytes()[:200])
    kept = (out / "chunks" / "chunk_000002.parquet").stat().st_mtime_ns
    (out / "chunks" / ".chunk_000002.parquet.x1y2.parquet.tmp").write_bytes(b"half")
    (out / ".summary.json.z3.tmp").write_text("{")
    assert cli.main(["sweep", "--out", str(out), "--resume"] + ARGS) == 0
    err = capsys.readouterr().err
    assert "chunk_000001.parquet is damaged (unreadable" in err and "it is made again" in err
    assert "1 chunk(s) to run" in err and "removed 2 temporary file(s)" in err
    assert (out / "chunks" / "chunk_000002.parquet").stat().st_mtime_ns == kept
    assert not list(out.rglob("*.tmp"))
    a, b = _results(uninterrupted), _results(out)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def _seed6():
    return [("6" if prev == "--seed" else a) for prev, a in zip([None] + ARGS[:-1], ARGS)]


def test_folder_of_another_sweep_is_refused_whatever_is_missing(uninterrupted, tmp_path, capsys):
    """Chunks prove what they are: with sweep.json gone, a --seed 6 sweep into a --seed 5 folder is refused,
    naming the first file of the other sweep, with or without --resume; nothing is compiled or written."""
    for drop, names in ((("sweep.json",), "summary.json"),
                        (("sweep.json", "summary.json"), "results.parquet"),
                        (("sweep.json", "summary.json", "results.parquet"), "chunk_000000.parquet")):
        out = _copy(uninterrupted, tmp_path / f"drop{len(drop)}", drop=drop)
        before = sorted(p.name for p in out.rglob("*"))
        for resume in ([], ["--resume"]):
            assert cli.main(["sweep", "--out", str(out)] + resume + _seed6()) == 2
            err = capsys.readouterr().err
            assert f"{names} belongs to another run" in err and "refusing to mix results" in err, err
            assert err.count("\n") == 1
        assert sorted(p.name for p in out.rglob("*")) == before
    # The same sweep with sweep.json gone: its chunks prove it; --resume finishes it (no chunk to run).
    out = _copy(uninterrupted, tmp_path / "same", drop=("sweep.json", "summary.json", "results.parquet"))
    assert cli.main(["sweep", "--out", str(out)] + ARGS) == 2
    assert "already holds a run (3 of 3 chunks done); pass --resume" in capsys.readouterr().err
    assert cli.main(["sweep", "--out", str(out), "--resume"] + ARGS) == 0
    assert "0 chunk(s) to run" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["fingerprint"] == json.loads(
        (out / "sweep.json").read_text())["fingerprint"]


def test_damaged_folder_records_are_one_line(uninterrupted, tmp_path, capsys, monkeypatch):
    """A truncated sweep.json, chunks/ that is a file, a chunk without a fingerprint (an older asmc's), a chunk
    beyond the sweep's, a full disk: one line each, exit 2."""
    import errno

    from asmc_jax import io

    cases = []
    out = _copy(uninterrupted, tmp_path / "trunc")
    (out / "sweep.json").write_text((out / "sweep.json").read_text()[:40])
    cases.append((out, ["--resume"], "sweep.json cannot be read (", "it is damaged"))
    out = tmp_path / "chunkfile"
    out.mkdir()
    (out / "chunks").write_text("")
    cases.append((out, [], "chunks is a file, not a folder", ""))
    out = _copy(uninterrupted, tmp_path / "old", drop=("sweep.json", "summary.json", "results.parquet"))
    c0 = out / "chunks" / "chunk_000000.parquet"
    mc.write_table(c0, mc.read_table(c0))  # as written before chunks recorded their sweep
    cases.append((out, ["--resume"], "chunk_000000.parquet belongs to another run (it records no fingerprint",
                  ""))
    out = _copy(uninterrupted, tmp_path / "extra", drop=("sweep.json",))
    (out / "chunks" / "chunk_000003.parquet").write_bytes(b"")
    cases.append((out, ["--resume"], "chunk_000003.parquet belongs to another run (not one of this sweep's 3 chunks of 8", ""))
    for out, extra, first, second in cases:
        assert cli.main(["sweep", "--out", str(out)] + extra + ARGS) == 2
        err = capsys.readouterr().err
        assert err.startswith("asmc: error: sweep") and first in err and second in err and err.count("\n") == 1, err
    # A disk that fills up while the results are written: one line naming the file, no temporary left.
    out = _copy(uninterrupted, tmp_path / "full", drop=("summary.json",))

    def no_space(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(io.os, "replace", no_space)
    assert cli.main(["sweep", "--out", str(out), "--resume"] + ARGS) == 2
    err = capsys.readouterr().err
    assert "asmc: error: cannot write '" in err and "No space left on device" in err and err.count("\n") == 1, err
    assert not list(out.rglob("*.tmp"))


def test_a_start_that_stopped_before_its_first_chunk_does_not_block(tmp_path):
    """A folder holding only this sweep's sweep.json (the start crashed after writing it) starts afresh,
    with or without --resume; another sweep's sweep.json is refused."""
    spec = mc.SweepSpec(n=16, seed=1, sampling={}, scenario_file_sha256=None, gains={}, sim={}, chunk_size=8,
                        precision="float32", model_sha256="m")
    from asmc_jax.io import write_json_atomic

    write_json_atomic(tmp_path / "sweep.json", spec.manifest())
    logs = []
    assert mc._check_folder(tmp_path, spec, False, logs.append) == ([0, 1], False)
    assert "no results (a start that stopped before its first chunk); starting it" in logs[0]
    assert mc._check_folder(tmp_path, spec, True, logs.append) == ([0, 1], False)
    other = mc.SweepSpec(**{**spec.to_json(), "seed": 2})
    with pytest.raises(mc.InputError, match=r"sweep.json belongs to another run \(made with another configuration: differs in seed\)"):
        mc._check_folder(tmp_path, other, False)
    assert spec.fingerprint() != other.fingerprint()


def test_results_are_the_chunks_in_order_and_the_worst_named(uninterrupted):
    """results.parquet is streamed chunk by chunk: it equals the chunks read back and concatenated, one row
    group per chunk; the summary's worst scenarios carry the names of their rows."""
    import pyarrow.parquet as pq

    chunks = [mc.read_table(p) for p in sorted((uninterrupted / "chunks").glob("chunk_*.parquet"))]
    whole = _results(uninterrupted)
    assert pq.ParquetFile(uninterrupted / "results.parquet").num_row_groups == len(chunks) == 3
    assert list(whole) == list(chunks[0])
    for key in whole:
        np.testing.assert_array_equal(whole[key], np.concatenate([c[key] for c in chunks]), err_msg=key)
    summary = json.loads((uninterrupted / "summary.json").read_text())
    assert summary["fingerprint"] == mc.table_meta(uninterrupted / "results.parquet")["fingerprint"]
    for entry in summary["worst_by_ep_max_after_1s"]:
        assert entry["name"] == whole["name"][entry["index"]] == f"s{entry['index']}"
        assert entry["lambda1"] == whole["lambda1"][entry["index"]]


def test_a_sampled_chunk_is_prepared_without_one_object_per_scenario(mj_model, monkeypatch):
    """A sampled chunk is drawn, converted and measured as columns: no Scenario is built (host memory
    grows by arrays, not objects), and every array equals the one-object-per-scenario path's."""
    from asmc_jax.sim import demand

    sim = rollout.SimConfig(horizon=1.5)
    spec = mc.SweepSpec(n=40, seed=3, sampling={"lam_lo": 0.3, "scale_range": (0.8, 1.2), "friction_range": (0.0, 2.0),
                                                "fault_time_range": (0.0, 1.0)},
                        scenario_file_sha256=None, gains={}, sim={}, chunk_size=16, precision="float32",
                        model_sha256="", profile="realistic")
    basis = demand.InverseBasis.build(mj_model, sim.times())
    built = []
    original = scenarios.Scenario.__post_init__
    monkeypatch.setattr(scenarios.Scenario, "__post_init__", lambda self: (built.append(self.name), original(self)))
    chunk, plant, need = mc.prepare_chunk(spec, None, mj_model, sim, basis, 16, 40)
    cols = mc.chunk_table(chunk, 16, {}, need)
    assert built == [] and isinstance(chunk, scenarios.ScenarioBatch) and len(chunk) == 24
    objects = chunk.scenarios()  # the reference: one Scenario each, through the list path
    assert len(built) == 24 and objects[0].name == "s16" and objects[0].profile == "realistic"
    ref_plant = plants.plant_batch(mj_model, objects, np.float32)
    import jax

    for path, a, b in zip(jax.tree_util.tree_leaves_with_path(plant), jax.tree_util.tree_leaves(plant),
                          jax.tree_util.tree_leaves(ref_plant)):
        np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path[0]))
    ref_need = demand.demand(mj_model, objects, sim, basis=basis)
    for key in need:
        np.testing.assert_array_equal(need[key], ref_need[key], err_msg=key)
    ref_cols = mc.chunk_table(objects, 16, {}, ref_need)
    assert list(cols) == list(ref_cols)
    for key in cols:
        np.testing.assert_array_equal(cols[key], ref_cols[key], err_msg=key)
    # The batch is the slice of the sweep's draw that sample() gives.
    assert objects == scenarios.sample(jax.random.key(3), 40, scenarios.SamplingConfig(**spec.sampling),
                                       profile="realistic")[16:]
