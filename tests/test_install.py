"""The package as a user installs it: a real wheel, unpacked outside the checkout, finds its robot and configs.

The wheel is built from this checkout and installed without dependencies into a temporary folder (the
dependencies are this environment's); the check runs in a fresh process whose working directory is
outside the checkout, with the checkout off ``sys.path``, so nothing can resolve through the source tree.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco

ROOT = Path(__file__).resolve().parents[1]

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


def test_installed_wheel_finds_its_model_and_configs(tmp_path):
    src, wheels, target, cwd = tmp_path / "src", tmp_path / "wheels", tmp_path / "site", tmp_path / "elsewhere"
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
