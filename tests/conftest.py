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


#: The slowest test files, slowest first (about 100 s down to 14 s each on 2 cores). xdist hands whole files to
#: its two workers in collection order (--no-loadscope-reorder), so the long ones start first, the short ones
#: fill in at the end and the workers finish together (in xdist's default order, by count of tests, one
#: finished 70 s after the other). It changes the order only: a file left out runs after these.
SLOWEST_FIRST = ("test_tuning.py", "test_minmax_tuning.py", "test_cli.py", "test_rollout.py", "test_worst_case.py",
                 "test_compile_cache.py", "test_identify.py", "test_sweep.py", "test_tune_resume.py", "test_plots.py",
                 "test_tuning_gradients.py", "test_mujoco_c.py", "test_install.py", "test_trust_region.py",
                 "test_interface.py", "test_controller.py", "test_plants.py", "test_accuracy.py", "test_series.py",
                 "test_scenarios.py", "test_examples.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests stay together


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
