import os

import pytest

# Tests run on the CPU; keep XLA from grabbing every core's worth of threads per process.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Nothing is written to the user's ~/.cache: until the session's own cache folder is set (below), the
# persistent compilation cache is off.
os.environ["ASMC_COMPILE_CACHE"] = "off"
# The XLA options the commands set, for the tests and their subprocesses (before anything compiles).
from asmc_jax import compile_cache  # noqa: E402

compile_cache.set_cpu_flags()


@pytest.fixture(scope="session", autouse=True)
def compile_cache_of_the_session(tmp_path_factory):
    """One compilation cache for the whole test session, in its tmp folder, shared by the xdist workers,
    in-process and in subprocesses (``python -m asmc_jax.cli`` inherits the environment): many tests build
    the same programs (the paper's cases, the tiny tuning problems), and each is compiled once. JAX keys an
    entry on the program itself, so a hit runs what a fresh compile would. test_compile_cache points its
    own subprocesses at folders of its own."""
    from asmc_jax import compile_cache

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's folder, above each worker's own
    folder = root / "xla-cache"
    os.environ["ASMC_COMPILE_CACHE"] = str(folder)
    compile_cache.enable(folder)
    yield folder


@pytest.fixture(scope="session")
def mj_model():
    from asmc_jax.model import robot

    return robot.load_model()
