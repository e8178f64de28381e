"""Timing, memory and FLOP-count helpers, and the subprocess runner.

Timing protocol (every number in the results): each timed callable blocks until its
result is ready; it is called ``warmup`` times untimed (the first call compiles), then
``repeats`` times timed, and the **median** wall time is reported (with the minimum, the
median process CPU time, and all samples in the JSON). When two paths are compared, their
timed calls are *interleaved* (A, B, A, B, ...), so that the load of a shared machine
falls on both alike and their ratio is measured in the same run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


@dataclasses.dataclass
class Timing:
    """Wall-clock samples of one callable (seconds)."""

    samples: list[float]
    cpu_samples: list[float]
    first_call_s: float | None = None

    @property
    def median(self) -> float:
        return statistics.median(self.samples)

    @property
    def minimum(self) -> float:
        return min(self.samples)

    def to_json(self) -> dict[str, Any]:
        return {
            "median_s": self.median,
            "min_s": self.minimum,
            "cpu_median_s": statistics.median(self.cpu_samples),
            "repeats": len(self.samples),
            "samples_s": self.samples,
            "first_call_s": self.first_call_s,
        }


def _timed(fn: Callable[[], Any]) -> tuple[float, float]:
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def time_interleaved(
    fns: dict[str, Callable[[], Any]], *, repeats: int, warmup: int = 1
) -> dict[str, Timing]:
    """Time several blocking callables, their timed calls interleaved.

    The first warm-up call of each is recorded as ``first_call_s`` (trace + compile +
    one run for a jitted function).
    """
    first: dict[str, float | None] = {}
    for name, fn in fns.items():
        first[name] = None
        for i in range(warmup):
            wall, _ = _timed(fn)
            if i == 0:
                first[name] = wall
    out = {name: Timing([], [], first[name]) for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            wall, cpu = _timed(fn)
            out[name].samples.append(wall)
            out[name].cpu_samples.append(cpu)
    return out


def time_one(fn: Callable[[], Any], *, repeats: int, warmup: int = 1) -> Timing:
    """:func:`time_interleaved` for a single callable."""
    return time_interleaved({"f": fn}, repeats=repeats, warmup=warmup)["f"]


def peak_rss_mib() -> float:
    """This process's peak resident set size in MiB: ``VmHWM`` of ``/proc/self/status``
    (the high-water mark of this address space, so a fresh ``exec`` starts from zero),
    else ``ru_maxrss`` (which Linux carries over from the parent across fork and exec)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def block(tree: Any) -> Any:
    """``jax.block_until_ready`` (imported lazily so that this module needs no JAX)."""
    import jax

    return jax.block_until_ready(tree)


# -- subprocesses -----------------------------------------------------------------------


class WorkerError(RuntimeError):
    """A benchmark subprocess failed; the message carries its stderr's tail."""


def run_worker(
    task: str,
    params: dict[str, Any],
    *,
    x64: bool,
    env: dict[str, str | None] | None = None,
    timeout: float = 3600,
) -> dict[str, Any]:
    """Run ``python -m benchmarks.worker TASK`` in a fresh process and return its JSON.

    ``x64`` decides ``jax_enable_x64`` in the child (set before anything is traced);
    ``env`` adds environment variables (e.g. ``XLA_FLAGS``); a value ``None`` removes one.
    """
    import tempfile

    root = Path(__file__).resolve().parent.parent
    child_env = dict(os.environ)
    child_env["PYTHONPATH"] = os.pathsep.join([str(root), child_env.get("PYTHONPATH", "")]).rstrip(
        os.pathsep
    )
    for k, v in (env or {}).items():
        if v is None:
            child_env.pop(k, None)
        else:
            child_env[k] = v
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.json"
        cmd = [
            sys.executable, "-m", "benchmarks.worker", task, "--out", str(out),
            "--params", json.dumps(params), "--x64" if x64 else "--no-x64",
        ]  # fmt: skip
        t0 = time.perf_counter()
        proc = subprocess.run(
            cmd, capture_output=True, text=True, env=child_env, timeout=timeout, cwd=root
        )
        wall = time.perf_counter() - t0
        if proc.returncode != 0 or not out.exists():
            raise WorkerError(
                f"worker {task} failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}"
            )
        result = json.loads(out.read_text())
    result["process_wall_s"] = wall
    return result


# -- floating-point operations ------------------------------------------------------------


def hand_flops(d: Any) -> dict[str, Any]:
    """Floating-point operations of one simulated step, counted by hand from the sizes of
    a :class:`benchmarks.baselines.LoopData` (a multiply-add is 2 flops; ``exp`` is
    counted apart as a transcendental; selects, compares and indexing are not counted).

    One step = the sample update's signal evaluation, one RK4 step (4 right-hand sides
    and the stage combinations), the end-of-interval control ``u(t_k+1^-)`` and the
    divergence check.
    """
    ne, nz = d.ne, 1 + d.nc
    nzo = nz + d.nd
    n_eta, n2, nd, nc, nl, n = d.n_eta, d.hidden, d.nd, d.nc, d.nl, d.n_state
    matvec = lambda m, k: m * (2 * k - 1)  # m outputs of k-term dot products
    signals = {
        "y_ref": matvec(1, nl),
        "e": 1,
        "u_ec": matvec(1, nc) + 2,
        "z": nz,
        "N^T eta": matvec(n2, n_eta),
        "sigmoid (less exp)": 3 * n2,
        "u_NN": matvec(1, n2 + 1),
        "u_dc": matvec(1, nd) + matvec(1, nz) + 1 if nd else 0,
        "u": 2,
    }
    rhs = {
        "signals": sum(signals.values()),
        "plant (27)": 19,
        "controller": matvec(nc, nc) + 2 * nc,
        "reference model": matvec(nl, nl) + 2 * nl,
        "observer": matvec(ne, ne) + matvec(nzo, ne) + nzo + matvec(ne, nzo) + ne + 2 * ne,
        "compensator": matvec(nd, nd) + matvec(nd, nz) + nd if nd else 0,
        "E_hat^T P bbar": matvec(1, ne),
        "sigma' terms": 3 * n2 + n2,
        "M' (22)": 5 * (n2 + 1),
        "N' (22)": n2 + 5 * n_eta * n2,
    }
    per_rhs = sum(rhs.values())
    rk4 = 4 * per_rhs + n * (3 + 3 + 2) + n * 9
    step = {
        "4 right-hand sides": 4 * per_rhs,
        "RK4 stage combinations": n * (3 + 3 + 2) + n * 9,
        "sample-instant signals + metrics": rhs["signals"] + 15,
        "u(t_k+1^-)": rhs["signals"],
        "divergence check": n,
    }
    return {
        "per_rhs": per_rhs,
        "rhs_breakdown": rhs,
        "signals_breakdown": signals,
        "rk4": rk4,
        "per_step": sum(step.values()),
        "step_breakdown": step,
        "exp_per_step": 6 * n2,
        "state_size": n,
    }


def xla_cost(compiled: Any) -> dict[str, float | None]:
    """``flops``, ``transcendentals`` and ``bytes accessed`` of a compiled XLA program
    (``jax.jit(f).lower(...).compile()``); ``None`` where XLA gives none."""
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    ca = ca or {}
    return {
        k: (float(ca[k]) if k in ca else None)
        for k in ("flops", "transcendentals", "bytes accessed")
    }


def xla_memory(compiled: Any) -> dict[str, float | None]:
    """XLA's buffer sizes of a compiled program, in MiB (``memory_analysis``)."""
    try:
        ma = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend has it
        return {}
    if ma is None:
        return {}
    keys = (
        "temp_size_in_bytes",
        "argument_size_in_bytes",
        "output_size_in_bytes",
        "generated_code_size_in_bytes",
    )
    return {k.replace("_in_bytes", "_mib"): getattr(ma, k, 0) / 2**20 for k in keys}


def max_abs_diff(a: Any, b: Any) -> float:
    """``max |a - b|`` over finite and non-finite entries alike (NaN on one side only
    counts as infinite)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    both_nan = np.isnan(a) & np.isnan(b)
    d = np.where(both_nan, 0.0, np.abs(a - b))
    d = np.where(np.isnan(d), np.inf, d)
    return float(np.max(d)) if d.size else 0.0
