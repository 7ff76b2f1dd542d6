"""The XLA options the command starts with: added where the user named none, the user's own kept, and in effect
in the command's process (XLA refuses a flag it does not know, so a jaxlib that drops one fails here)."""

import os
import subprocess
import sys

import pytest

from asmc_jax import cli, xla_flags


@pytest.mark.parametrize("given, expected", [
    ("", "--xla_cpu_use_fusion_emitters=false"),
    ("--xla_force_host_platform_device_count=4",
     "--xla_force_host_platform_device_count=4 --xla_cpu_use_fusion_emitters=false"),
    ("--xla_cpu_use_fusion_emitters=true", "--xla_cpu_use_fusion_emitters=true"),
    ("  --xla_cpu_use_fusion_emitters=true   --a=1 ", "--xla_cpu_use_fusion_emitters=true   --a=1"),
])
def test_defaults_are_added_only_where_the_user_named_none(given, expected):
    assert xla_flags.with_cpu_defaults(given) == expected


def test_the_command_line_sets_them_and_a_python_caller_keeps_its_own(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert cli.main(["--version"]) == 0  # called from Python: the caller's process is its own
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
    monkeypatch.setattr(sys, "argv", ["asmc", "--version"])
    assert cli.main() == 0  # the command line
    assert os.environ["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2",
                                               "--xla_cpu_use_fusion_emitters=false"]


def test_xla_accepts_them():
    env = dict(os.environ, XLA_FLAGS=" ".join(xla_flags.CPU_DEFAULTS), JAX_PLATFORMS="cpu")
    code = "import jax.numpy as jnp; print(float(jnp.tanh(jnp.arange(3.0)).sum()))"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert float(proc.stdout) == pytest.approx(0.7615941559557649 + 0.9640275800758169, rel=1e-6)
