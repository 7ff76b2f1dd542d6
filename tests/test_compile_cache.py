"""The persistent compilation cache (asmc_jax.compile_cache, enabled by the asmc command): a second
process loads what the first compiled, 'off' writes nothing, an unwritable folder warns and runs."""

import os
import subprocess
import sys

from asmc_jax import cli, compile_cache

# A tiny jitted program; threshold 0 so it is written although it compiles in milliseconds.
PROGRAM = """
import sys
from asmc_jax import compile_cache
print(compile_cache.enable(min_compile_seconds=0))
import jax, jax.numpy as jnp
print(float(jax.jit(lambda x: jnp.cos(x).sum() * 3.0)(jnp.arange(5.0))))
"""


def _run(env_extra, code=PROGRAM):
    env = {**os.environ, **env_extra}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)


def _files(folder):
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()) if folder.exists() else []


def test_second_process_reuses_entries(tmp_path):
    cache = tmp_path / "cc"
    first = _run({"ASMC_COMPILE_CACHE": str(cache)})
    assert first.returncode == 0, first.stderr
    assert first.stdout.splitlines()[0] == str(cache)
    written = _files(cache)
    assert any(name.endswith("-cache") for name in written), written
    second = _run({"ASMC_COMPILE_CACHE": str(cache)})
    assert second.returncode == 0, second.stderr
    assert second.stdout.splitlines()[1] == first.stdout.splitlines()[1]
    assert _files(cache) == written  # every program came from the cache: nothing new was compiled


def test_off_writes_nothing(tmp_path):
    xdg = tmp_path / "xdg"
    for value in ("off", ""):
        proc = _run({"ASMC_COMPILE_CACHE": value, "XDG_CACHE_HOME": str(xdg)})
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.splitlines()[0] == "None"
    assert _files(tmp_path) == []


def test_default_folder_under_xdg_cache_home(tmp_path, monkeypatch):
    monkeypatch.delenv("ASMC_COMPILE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.resolve() == tmp_path / "asmc-jax" / "xla"
    assert compile_cache.resolve("OFF") is None


def test_unwritable_folder_warns_once_and_the_command_runs(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")  # a folder below a file cannot be made, even by root
    env = {"ASMC_COMPILE_CACHE": str(blocker / "xla")}
    proc = _run(env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0] == "None"
    out = tmp_path / "s.json"
    cmd = [sys.executable, "-m", "asmc_jax.cli", "scenarios", "--n", "2", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, **env})
    assert proc.returncode == 0, proc.stderr
    assert out.is_file()
    warnings = [line for line in proc.stderr.splitlines() if "compilation cache" in line]
    assert len(warnings) == 1 and warnings[0].startswith("asmc: warning: compilation cache off, cannot write "
                                                          f"{blocker / 'xla'}: "), proc.stderr


def test_cli_enables_before_the_command_and_the_flag_skips_it(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(compile_cache, "enable", lambda *a, **k: calls.append(a))
    assert cli.main(["--no-compile-cache", "scenarios", "--help"]) == 0
    assert calls == []  # --help exits in parsing, before the cache
    out = tmp_path / "s.json"
    assert cli.main(["--no-compile-cache", "scenarios", "--out", str(out), "--n", "2"]) == 0
    assert calls == []
    assert cli.main(["scenarios", "--out", str(out), "--n", "2"]) == 0
    assert calls == [()]


def test_compile_clock_counts_compilation_and_nothing_else():
    """A new program inside the block is traced, lowered and compiled (time counted); calling it again,
    already compiled, counts nothing; outside the block nothing is counted."""
    import jax
    import jax.numpy as jnp

    f = jax.jit(lambda x: jnp.sin(x) * 2.5 + jnp.arange(7.0))
    with compile_cache.compile_clock() as first:
        f(1.0).block_until_ready()
    assert first["compile"] > 0 and first["trace"] > 0
    assert abs(first["total"] - (first["trace"] + first["lower"] + first["compile"])) < 1e-12
    with compile_cache.compile_clock() as again:
        f(2.0).block_until_ready()
    assert again == {"trace": 0.0, "lower": 0.0, "compile": 0.0, "total": 0.0}
    frozen = dict(first)
    jax.jit(lambda x: x * 3.25 - 1.0)(4.0).block_until_ready()  # compiled after the block closed
    assert first == frozen
