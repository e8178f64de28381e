import os
import shutil
import tempfile

# One persistent XLA compilation cache per test run, shared by the xdist workers and by
# the processes the tests start (CLI, notebook kernels, sharded and multi-process sweeps),
# which inherit it through the environment: a program compiled twice is compiled once
# (measured: the suite's time 21 min 22 s -> 18 min 34 s on this 2-core machine). A
# cache hit is the same executable, and still a compile event (`compiled_programs`).
# A cache the user set is used and kept; the run's own is removed at the end.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="nmp_jax_tests_xla_")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")

import jax  # noqa: E402  (after the cache's environment, which jax reads on import)

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)

# float64 throughout the tests (the library itself never flips global config)
jax.config.update("jax_enable_x64", True)

#: the files that take longest (compiles, fresh processes, notebooks), first, in the
#: order measured (141-211 s each of about 1,030 s): with `--dist loadfile` the workers
#: take whole files in collection order, so a long file collected last (test_tune.py,
#: by name) would leave one worker running it alone
LONGEST_FIRST = (
    "test_reliability.py",
    "test_tune.py",
    "test_simulate.py",
    "test_sweep.py",
    "test_notebooks.py",
    "test_properties.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file


def pytest_unconfigure(config):
    # the process that made the cache removes it (the xdist controller, or the only
    # process: workers inherit the controller's through the environment)
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
