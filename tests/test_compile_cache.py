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


def _traced_twice_function(counter):
    import jax
    import jax.numpy as jnp

    def f(tree, scale):
        counter.append(1)  # runs only while jax traces f
        return {"sum": jnp.sum(tree["a"] * scale) + tree["b"][1], "vec": jnp.cos(tree["a"]) * tree["b"][0]}

    return jax.jit(f)


def _tree_args():
    import jax.numpy as jnp

    return ({"a": jnp.arange(6.0).reshape(2, 3), "b": (jnp.float32(2.0), jnp.float32(-1.5))}, jnp.float32(0.25))


def test_kept_program_is_loaded_without_tracing_and_gives_the_same_results(tmp_path):
    import numpy as np

    args = _tree_args()
    counter = []
    want = _traced_twice_function(counter)(*args)
    first = compile_cache.cached_program(_traced_twice_function(counter), args, {"x": 1}, tmp_path)
    got1 = first(*args)
    assert len(counter) == 2 and len(list(tmp_path.glob("*.jaxexport"))) == 1  # traced once more, to export
    again = compile_cache.cached_program(_traced_twice_function(counter), args, {"x": 1}, tmp_path)
    got2 = again(*args)
    assert len(counter) == 2  # loaded: the Python function never ran
    for got in (got1, got2):
        assert set(got) == {"sum", "vec"}
        np.testing.assert_array_equal(np.asarray(got["sum"]), np.asarray(want["sum"]))
        np.testing.assert_array_equal(np.asarray(got["vec"]), np.asarray(want["vec"]))
    # another identity or other shapes: another program
    compile_cache.cached_program(_traced_twice_function(counter), args, {"x": 2}, tmp_path)
    import jax.numpy as jnp

    compile_cache.cached_program(_traced_twice_function(counter), ({**args[0], "a": jnp.ones(4)}, args[1]), {"x": 1},
                                 tmp_path)
    assert len(list(tmp_path.glob("*.jaxexport"))) == 3


def test_damaged_program_is_traced_again_and_export_failure_falls_back(tmp_path, monkeypatch):
    import jax
    import numpy as np

    args = _tree_args()
    counter = []
    compile_cache.cached_program(_traced_twice_function(counter), args, {}, tmp_path)
    (path,) = tmp_path.glob("*.jaxexport")
    path.write_bytes(b"not a program")
    again = compile_cache.cached_program(_traced_twice_function(counter), args, {}, tmp_path)
    exported, out_tree = compile_cache._read_kept(path)  # replaced by a readable program
    assert len(counter) == 2 and len(exported.in_avals) == 4 and out_tree.num_leaves == 2
    np.testing.assert_allclose(np.asarray(again(*args)["vec"]), np.cos(np.arange(6.0).reshape(2, 3)) * 2.0, rtol=1e-6)

    def refuse(*a, **k):
        raise ValueError("custom call not allowed\nsecond line")

    monkeypatch.setattr(jax.export, "export", refuse)
    lines = []
    fn = _traced_twice_function(counter)
    assert compile_cache.cached_program(fn, args, {"other": True}, tmp_path, log=lines.append) is fn
    assert lines == ["compile cache: program not kept (ValueError: custom call not allowed)"]
    assert compile_cache.cached_program(fn, args, {}, None) is fn  # no folder: nothing kept


def test_a_kept_program_that_does_not_fit_the_call_is_traced_again(tmp_path):
    """A file under this call's key that holds another program (copied or renamed there: one traced for other
    shapes, as a --chunk-size 4 program under a --chunk-size 2 sweep's key, or for other static settings) is
    traced again and replaced, never called: it failed with a shape mismatch on every run until the cache was
    deleted, or silently ran the other program."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    def key_of(identity, args):
        leaves, treedef = jax.tree_util.tree_flatten(args)
        return tmp_path / f"{compile_cache.program_key(identity, leaves, treedef)}.jaxexport"

    counter = []
    small = _tree_args()
    big = ({**small[0], "a": jnp.arange(12.0).reshape(4, 3)}, small[1])
    compile_cache.cached_program(_traced_twice_function(counter), big, {"chunk": 4}, tmp_path)
    key_of({"chunk": 2}, small).write_bytes(key_of({"chunk": 4}, big).read_bytes())
    got = compile_cache.cached_program(_traced_twice_function(counter), small, {"chunk": 2}, tmp_path)(*small)
    np.testing.assert_allclose(np.asarray(got["vec"]), np.cos(np.arange(6.0).reshape(2, 3)) * 2.0, rtol=1e-6)
    assert compile_cache._read_kept(key_of({"chunk": 2}, small))[0].in_avals[0].shape == (2, 3)  # replaced

    def scaled(by):
        return jax.jit(lambda tree, scale: {"sum": jnp.sum(tree["a"]) * by})

    compile_cache.cached_program(scaled(2.0), small, {"by": 2}, tmp_path)  # same shapes, another setting
    key_of({"by": 3}, small).write_bytes(key_of({"by": 2}, small).read_bytes())
    got = compile_cache.cached_program(scaled(3.0), small, {"by": 3}, tmp_path)(*small)
    assert float(got["sum"]) == 45.0


KEY_PROGRAM = """
import jax, numpy as np
from asmc_jax.control import gains as gm
from asmc_jax.drivers.mjx import MJXDriver
from asmc_jax.model import robot
from asmc_jax.scenario import plants, scenarios
from asmc_jax.sim.step import SimConfig
from asmc_jax import compile_cache
m = robot.load_model()
drv = MJXDriver(m, SimConfig(horizon=0.01), delay_buffer=1, programs=None)
pb = plants.plant_batch(m, scenarios.sample_batch(jax.random.key(0), 4, profile="realistic"), np.float32)
leaves, treedef = jax.tree_util.tree_flatten(drv.inputs(pb, gm.paper_gains()))
print(compile_cache.program_key(drv.identity, leaves, treedef))
"""


def test_a_rollouts_program_key_is_the_same_in_every_process():
    """The key of the driver's rollout depends on what it was traced from, not on object addresses (MJX's
    model tree names static arrays by address)."""
    keys = [_run({}, KEY_PROGRAM) for _ in range(2)]
    assert all(k.returncode == 0 for k in keys), keys[0].stderr
    assert keys[0].stdout.strip() == keys[1].stdout.strip() and len(keys[0].stdout.strip()) == 64


def test_driver_loads_its_kept_rollout(tmp_path, mj_model, monkeypatch):
    """A second driver (a later process, as far as JAX knows) runs the kept rollout without tracing it, with
    the first one's results bit for bit (a kept program equals the plain jit's: the test above)."""
    import jax
    import numpy as np

    from asmc_jax.control import gains as gm
    from asmc_jax.drivers import mjx as drivers_mjx
    from asmc_jax.scenario import plants, scenarios
    from asmc_jax.sim.step import SimConfig

    sim = SimConfig(horizon=0.003, integrator="euler")
    pb = plants.plant_batch(mj_model, scenarios.sample_batch(jax.random.key(3), 2, profile="realistic"), np.float32)
    gains = gm.paper_gains()
    kept = drivers_mjx.MJXDriver(mj_model, sim, delay_buffer=1, programs=tmp_path).submit(pb, gains, 2).result()
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1

    def no_tracing(*a, **k):
        raise AssertionError("the rollout was traced again")

    monkeypatch.setattr(drivers_mjx, "rollout", no_tracing)
    loaded = drivers_mjx.MJXDriver(mj_model, sim, delay_buffer=1, programs=tmp_path).submit(pb, gains, 2).result()
    assert set(loaded) == set(kept) and np.isfinite(kept["iae_p"]).all()
    for k in kept:
        np.testing.assert_array_equal(loaded[k], kept[k], err_msg=k)


def test_driver_keeps_its_recording_rollout(tmp_path, mj_model, monkeypatch):
    """``run``'s chunk program returns the carry (MJX's Data and Contact, pytree types jax.export cannot
    name): it is kept too, and a second driver loads it without tracing; series and metrics are bit for bit
    the plain jit's."""
    import jax
    import numpy as np

    from asmc_jax.control import gains as gm
    from asmc_jax.drivers import mjx as drivers_mjx
    from asmc_jax.scenario import plants, scenarios
    from asmc_jax.sim.step import SimConfig

    sim = SimConfig(horizon=0.004, integrator="euler")
    pb = plants.plant_batch(mj_model, scenarios.sample_batch(jax.random.key(4), 2, profile="ideal"), np.float32)
    plain = drivers_mjx.MJXDriver(mj_model, sim, programs=None).run(pb, gm.paper_gains(), record=True,
                                                                  chunk_seconds=0.002)
    lines = []
    monkeypatch.setattr(drivers_mjx.sys, "stderr", type("Err", (), {"write": lambda self, m: lines.append(m),
                                                                     "flush": lambda self: None})())
    first = drivers_mjx.MJXDriver(mj_model, sim, programs=tmp_path).run(pb, gm.paper_gains(), record=True,
                                                                       chunk_seconds=0.002)
    kept = sorted(tmp_path.glob("*.jaxexport"))
    # one program for every chunk (the carry comes back sharded as it went in), no "program not kept" line
    assert len(kept) == 1 and not "".join(lines), lines

    def no_tracing(*a, **k):
        raise AssertionError("the rollout was traced again")

    monkeypatch.setattr(drivers_mjx, "rollout", no_tracing)
    again = drivers_mjx.MJXDriver(mj_model, sim, programs=tmp_path).run(pb, gm.paper_gains(), record=True,
                                                                       chunk_seconds=0.002)
    assert sorted(tmp_path.glob("*.jaxexport")) == kept
    for got, want in [*zip(first, plain), *zip(again, plain)]:
        assert set(got) == set(want)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)


MIXED_PRECISION = """
import sys, jax, jax.numpy as jnp, numpy as np
from asmc_jax.control import gains as gm
from asmc_jax.drivers.mjx import MJXDriver
from asmc_jax.model import robot
from asmc_jax.scenario import plants, scenarios
from asmc_jax.sim.step import SimConfig
m = robot.load_model()
pb = plants.plant_batch(m, scenarios.paper_cases()[:1])
sim = SimConfig(horizon=0.002)  # the RK4 step
a = MJXDriver(m, sim, programs=sys.argv[1]).submit(pb, gm.paper_gains()).result()
with jax.enable_x64(True):  # lowering is where it broke: no need to compile it
    text = MJXDriver(m, sim, dtype=jnp.float64, programs=None).lower(pb, gm.paper_gains()).as_text()
print(np.isfinite(a["iae_p"]).all(), "xf64>" in text)
"""


def test_a_kept_program_leaves_the_other_precision_traceable(tmp_path):
    """A float32 rollout run through a kept program, then a float64 one traced and lowered in the same
    process (a script, or a test worker, that switches jax.enable_x64)."""
    proc = subprocess.run([sys.executable, "-c", MIXED_PRECISION, str(tmp_path)], capture_output=True, text=True,
                          timeout=600, env={**os.environ, "ASMC_COMPILE_CACHE": "off"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["True", "True"] and len(list(tmp_path.glob("*.jaxexport"))) == 1


def test_cpu_flags_are_appended_unless_the_user_set_them():
    env = {}
    compile_cache.set_cpu_flags(env)
    assert env["XLA_FLAGS"] == " ".join(compile_cache.CPU_XLA_FLAGS)
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    compile_cache.set_cpu_flags(env)
    assert env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=4 --xla_cpu_use_fusion_emitters=false"
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    compile_cache.set_cpu_flags(env)
    assert env["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"
