import os
import subprocess
import sys

#: XLA:CPU's older (elemental) kernel emitters instead of its fusion emitters: they
#: compile this library's programs faster (the suite, almost all compiles: 15 min 7 s
#: against 20-21.5 min on this 2-core machine), run them a little slower (the tests
#: hardly run), and give the same numbers to an ulp or so. The process that
#: test_sweep.py's sharded test starts compiles with XLA's defaults, which checks this
#: flag's numbers against them at 1e-12. NMP_JAX_TEST_XLA_DEFAULTS=1 keeps XLA's
#: defaults everywhere. The benchmarks never set it.
FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _compile_faster() -> None:
    """Add `FAST_COMPILE_FLAG` to XLA_FLAGS (read when JAX starts its backend; the
    workers and the processes tests start inherit it) if this jaxlib knows the flag:
    XLA aborts on an unknown one, so a short process tries it first."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("NMP_JAX_TEST_XLA_DEFAULTS") == "1" or FAST_COMPILE_FLAG in flags:
        return
    flags = f"{flags} {FAST_COMPILE_FLAG}".strip()
    probe = subprocess.run(
        [sys.executable, "-c", "import jax; jax.devices()"],
        env=dict(os.environ, XLA_FLAGS=flags),
        capture_output=True,
        timeout=300,
    )
    if probe.returncode == 0:
        os.environ["XLA_FLAGS"] = flags


_compile_faster()

import jax  # noqa: E402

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
