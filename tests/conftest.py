import os

import pytest

# Tests run on the CPU; keep XLA from grabbing every core's worth of threads per process.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# No persistent compilation cache in tests, in-process (cli.main) or in subprocesses (python -m
# asmc_jax.cli, which inherit this environment): nothing is written to the user's ~/.cache, and each
# test compiles what it runs. test_compile_cache turns it on, in a tmp folder, in its own subprocesses.
os.environ["ASMC_COMPILE_CACHE"] = "off"


@pytest.fixture(scope="session")
def mj_model():
    from asmc_jax.model import robot

    return robot.load_model()
