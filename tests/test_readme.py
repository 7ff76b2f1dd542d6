"""The README's Python example runs as a user runs it: from a folder outside the checkout, in a fresh
process, and prints what the README says it prints."""

import math
import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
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


def test_readme_python_example_runs_outside_the_checkout(tmp_path):
    code, shown = _example()
    script = tmp_path / "example.py"
    script.write_text(code, encoding="utf-8")
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "ASMC_COMPILE_CACHE": "off", "PYTHONPATH": ""}
    run = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=1800)  # wall clock: minutes of compiling on a loaded 2-core machine
    assert run.returncode == 0, run.stderr[-3000:]
    got, want = run.stdout.strip().splitlines(), shown.strip().splitlines()
    assert len(got) == len(want), run.stdout
    for g, w in zip(got, want):
        assert NUMBER.sub("#", g) == NUMBER.sub("#", w), (g, w)  # the same words
        pairs = list(zip(NUMBER.findall(g), NUMBER.findall(w)))
        assert all(_close(a, b) for a, b in pairs), (g, w)
