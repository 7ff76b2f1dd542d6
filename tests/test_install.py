"""The package as a user installs it: a real wheel, unpacked outside the checkout, finds its robot and configs,
and the README's Python example runs on it.

The wheel is built from this checkout and installed without dependencies into a temporary folder (the
dependencies are this environment's); the check runs in a fresh process whose working directory is
outside the checkout, with the checkout off ``sys.path``, so nothing can resolve through the source tree.
"""

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
NUMBER = re.compile(r"[-+]?\d+\.\d+(?:e[-+]?\d+)?")


def _example() -> tuple[str, str]:
    """(code, printed output): the first ```python block of "## From Python" and the ```text block after it."""
    text = README.read_text(encoding="utf-8")
    section = text.split("\n## From Python\n", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.S)
    shown = re.search(r"```text\n(.*?)```", section[code.end():], re.S)
    assert code and shown, "the From Python section holds a python block and the text block it prints"
    return code.group(1), shown.group(1)


def _close(got: str, want: str) -> bool:
    """Equal to within 2% or half a unit of the README's last printed digit (float32, another XLA build)."""
    digits = want.split("e")[0].split(".")[1]
    unit = 10.0 ** -len(digits) * (10.0 ** int(want.split("e")[1]) if "e" in want else 1.0)
    return math.isclose(float(got), float(want), rel_tol=0.02, abs_tol=unit / 2)

CHECK = r"""
import json, sys
import asmc_jax
from asmc_jax import data
from asmc_jax.model import robot
model = robot.load_model()
print(json.dumps({
    "package": asmc_jax.__file__,
    "mjcf": str(data.default_mjcf()),
    "nq": model.nq,
    "configs": data.config_names(),
    "gains": data.gains_names(),
    "smoke": json.loads(data.config_path("smoke").read_text())["n_train"],
    "path": sys.path,
}))
"""


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(site folder, a working folder outside the checkout): the wheel built from this checkout and installed
    there without dependencies (the dependencies are this environment's)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src, wheels, target, cwd = tmp / "src", tmp / "wheels", tmp / "site", tmp / "elsewhere"
    cwd.mkdir()
    # a copy without build outputs: setuptools would otherwise reuse a stale build/lib
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "runs", "*.egg-info",
                                                             "__pycache__", ".pytest_cache", ".device-wheels"))
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(src)],
                           capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("asmc_jax-*.whl")
    inst = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                          capture_output=True, text=True, timeout=300)
    assert inst.returncode == 0, inst.stderr
    return target, cwd


def test_installed_wheel_finds_its_model_and_configs(installed):
    target, cwd = installed
    env = {**os.environ, "PYTHONPATH": str(target)}
    # -I would drop PYTHONPATH; -s and -E are not wanted either (the dependencies live in site-packages), so the
    # editable install's finder is still on sys.meta_path: PYTHONPATH comes first and must win.
    proc = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=300, cwd=cwd, env=env)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert Path(out["package"]).is_relative_to(target), out["package"]
    assert Path(out["mjcf"]).is_relative_to(target) and Path(out["mjcf"]).name == "serpent1.xml"
    # the packaged model is the checkout's model, byte for byte, and loads as the same robot
    assert Path(out["mjcf"]).read_bytes() == (ROOT / "mjcf" / "serpent1.xml").read_bytes()
    assert out["nq"] == mujoco.MjModel.from_xml_path(str(ROOT / "mjcf" / "serpent1.xml")).nq == 3
    assert out["configs"] == sorted(p.stem for p in (ROOT / "tuning" / "configs").glob("*.json"))
    assert out["gains"] == sorted(p.stem for p in (ROOT / "tuning" / "gains").glob("*.json"))
    assert out["smoke"] == json.loads((ROOT / "tuning" / "configs" / "smoke.json").read_text())["n_train"]


def test_readme_python_example_runs_from_the_installed_wheel(installed):
    """The README's From Python example, as a user runs it: the wheel installed (not editable), a fresh process
    in a folder outside the checkout; it imports the installed package and prints what the README shows."""
    target, cwd = installed
    code, shown = _example()
    script = cwd / "example.py"
    script.write_text(code, encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": str(target), "JAX_PLATFORMS": "cpu", "ASMC_COMPILE_CACHE": "off"}
    where = "import asmc_jax, runpy, sys; sys.stderr.write(asmc_jax.__file__ + '\\n'); runpy.run_path(sys.argv[1])"
    run = subprocess.run([sys.executable, "-c", where, str(script)], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=1800)  # wall clock: minutes of compiling on a loaded 2-core machine
    assert run.returncode == 0, run.stderr[-3000:]
    assert Path(run.stderr.splitlines()[0]).is_relative_to(target), run.stderr[:500]
    got, want = run.stdout.strip().splitlines(), shown.strip().splitlines()
    assert len(got) == len(want), run.stdout
    for g, w in zip(got, want):
        assert NUMBER.sub("#", g) == NUMBER.sub("#", w), (g, w)  # the same words
        pairs = list(zip(NUMBER.findall(g), NUMBER.findall(w)))
        assert all(_close(a, b) for a, b in pairs), (g, w)


def test_an_uninstalled_checkout_finds_its_data():
    """Imported from sys.path without being installed (site-packages off: no editable install visible), the
    package finds the model, configs and gains in the checkout's own folders, as pyproject.toml maps them."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from asmc_jax import data; "
            "print(data.default_mjcf()); print(data.config_path('smoke')); print(len(data.gains_names()))")
    out = subprocess.run([sys.executable, "-S", "-c", code, str(root)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    mjcf, config, n_gains = out.stdout.split()
    assert Path(mjcf) == root / "mjcf" / "serpent1.xml" and Path(mjcf).is_file()
    assert Path(config) == root / "tuning" / "configs" / "smoke.json" and Path(config).is_file()
    assert int(n_gains) == len(list((root / "tuning" / "gains").glob("*.json"))) > 0
