"""XLA options the ``asmc`` command starts with on a CPU, set in ``XLA_FLAGS`` before JAX starts its backend.

``--xla_cpu_use_fusion_emitters=false``: XLA's CPU backend then emits each fusion with its elemental
emitters into the program, where its newer fusion emitters compile every fusion as a kernel module of its
own. MJX's step is many small operations (about a thousand fusions per rollout program), so the newer
path spends its time and memory compiling kernels: on 2 CPU cores the option cut a process's peak memory by
a third and compile times by up to a fifth, and ran batches of 32-128 scenarios 17-70% faster (a batch of 4
ran 30% slower; docs/sweeps.md, "Compiling on a CPU"). GPU programs are not affected (the flag is of the
CPU backend).

A flag already named in ``XLA_FLAGS`` is left as the user set it, so
``XLA_FLAGS=--xla_cpu_use_fusion_emitters=true asmc ...`` runs XLA's own default. Library users set
``XLA_FLAGS`` themselves (``with_cpu_defaults`` gives the value) before their first JAX computation.
"""

from __future__ import annotations

import os

#: The options, each ``--name=value``.
CPU_DEFAULTS = ("--xla_cpu_use_fusion_emitters=false",)


def with_cpu_defaults(flags: str) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with each of ``CPU_DEFAULTS`` whose name it does not give appended."""
    named = {tok.split("=", 1)[0] for tok in flags.split()}
    extra = [flag for flag in CPU_DEFAULTS if flag.split("=", 1)[0] not in named]
    return " ".join([flags.strip(), *extra]).strip()


def set_cpu_defaults(environ=os.environ) -> None:
    """Put ``with_cpu_defaults`` into ``environ["XLA_FLAGS"]``. XLA reads it once, when JAX starts its first
    backend: later calls change nothing in a process that has computed already."""
    environ["XLA_FLAGS"] = with_cpu_defaults(environ.get("XLA_FLAGS", ""))
