import os
import subprocess
import sys

#: XLA:CPU's older kernel emitters instead of its fusion emitters: the suite is almost
#: all compiles, and they compile this library's programs faster, to the same numbers
#: within an ulp (measured: docs/performance.md, "The two commands' time").
#: NMP_JAX_TEST_XLA_DEFAULTS=1 keeps XLA's defaults. test_sweep.py's sharded test starts
#: a process with XLA's defaults, which checks the flag's numbers against them.
FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _compile_faster() -> None:
    """Add `FAST_COMPILE_FLAG` to XLA_FLAGS (read when JAX starts its backend; the
    workers and the processes tests start inherit it) if this jaxlib knows the flag:
    XLA aborts on an unknown one, so a short process tries it first. A setting of the
    flag already in XLA_FLAGS is left alone."""
    flags = os.environ.get("XLA_FLAGS", "")
    name = FAST_COMPILE_FLAG.split("=")[0]
    if os.environ.get("NMP_JAX_TEST_XLA_DEFAULTS") == "1" or name in flags:
        return
    flags = f"{flags} {FAST_COMPILE_FLAG}".strip()
    try:
        probe = subprocess.run(
            [sys.executable, "-c", "import jax; jax.devices()"],
            env=dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu"),
            capture_output=True,
            timeout=60,
        )
    except (OSError, subprocess.TimeoutExpired):
        return  # XLA's defaults: slower compiles, the same tests
    if probe.returncode == 0:
        os.environ["XLA_FLAGS"] = flags


_compile_faster()

import jax  # noqa: E402
import pytest  # noqa: E402

# float64 throughout the tests (the library itself never flips global config)
jax.config.update("jax_enable_x64", True)

#: the files that take longest (compiles, fresh processes, notebooks), first (234-379 s
#: each of about 1,740 worker-seconds in session 16): with `--dist loadfile` the workers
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


def pytest_report_header(config):
    return f"XLA_FLAGS: {os.environ.get('XLA_FLAGS', '(unset)')}"


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file


@pytest.fixture(autouse=True)
def _close_figures():
    """Close the figures a test's plots left open: pyplot keeps every figure it made
    until closed, and a worker runs hundreds of tests (matplotlib warned at 20)."""
    yield
    plt = sys.modules.get("matplotlib.pyplot")  # only if a test imported it
    if plt is not None:
        plt.close("all")
