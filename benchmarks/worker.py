"""A benchmark section in a fresh process: ``python -m benchmarks.worker TASK``.

Used for what must not share a process with the rest: float32 (no
``jax_enable_x64``), a second host device (``XLA_FLAGS`` set by the parent), another
XLA:CPU thread pool (``PJRT_NPROC``, read when JAX starts), and peak memory
(``ru_maxrss`` of a fresh process). Writes the section's JSON to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.worker")
    parser.add_argument(
        "task", choices=("throughput", "throughput_sharded", "gradient_memory", "sweep", "pool")
    )
    parser.add_argument("--out", required=True)
    parser.add_argument("--params", default="{}")
    parser.add_argument("--x64", action=argparse.BooleanOptionalAction, default=True)
    args = parser.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", args.x64)

    from . import suite
    from .machine import machine_info

    params = json.loads(args.params)
    fn = {
        "throughput": suite.throughput,
        "throughput_sharded": suite.throughput_sharded,
        "gradient_memory": suite.gradient_memory,
        "sweep": suite.sweep_rate,
        "pool": suite.pool,
    }[args.task]
    result = fn(params)
    result["params"] = params
    result["machine_load_average"] = machine_info()["load_average"]
    Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
