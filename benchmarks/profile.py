"""Where the time of one simulated step goes: XLA kernels per step and their times.

For a compiled program, :func:`kernel_profile` runs it under ``jax.profiler.trace``,
keeps the trace events whose names are instructions of the optimised HLO module (on
CPU each is one kernel, "thunk", of XLA's runtime), and reports per simulated step: the
number of kernels executed, their summed time, and the most expensive ones by kind
(``fusion`` kinds, ``dot``, ``copy``, ...). :func:`hlo_ops` counts the instructions of
the optimised module.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import re
import tempfile
import time
from collections.abc import Callable
from typing import Any

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=\s*\S+\s+([\w\-]+)\(", re.M)


def hlo_ops(text: str) -> dict[str, Any]:
    """Instruction counts of an optimised HLO module's text, by opcode: those the runtime
    executes (outside fused computations and reducers) and all of them."""
    comps: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            head = line.split()[1] if line.startswith("ENTRY") else line.split()[0]
            current = head.lstrip("%")
            comps[current] = []
        elif current is not None:
            m = _INSTR.match(line)
            if m:
                comps[current].append(m.group(2))
    inner = set(re.findall(r"(?:calls|to_apply)=%([\w.\-]+)", text))
    executed: collections.Counter = collections.Counter()
    total: collections.Counter = collections.Counter()
    for name, ops in comps.items():
        total.update(ops)
        if name not in inner:
            executed.update(ops)
    skip = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast"}
    kept = {k: v for k, v in executed.most_common() if k not in skip}
    return {
        "executed_ops": kept,
        "executed_total": sum(kept.values()),
        "all_ops_total": sum(total.values()),
        "dots_total": total.get("dot", 0),
    }


def _kind(name: str) -> str:
    base = name.split(".")[0]
    return base


def kernel_profile(compiled: Any, args: tuple, steps: int, *, top: int = 12) -> dict[str, Any]:
    """Per-step kernel statistics of ``compiled(*args)``, a program that simulates
    ``steps`` steps (one call, warmed up first)."""
    import jax

    names = {m.group(1) for m in _INSTR.finditer(compiled.as_text())}
    jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with jax.profiler.trace(tmp):
            jax.block_until_ready(compiled(*args))
        wall = time.perf_counter() - t0
        files = glob.glob(f"{tmp}/**/*.trace.json.gz", recursive=True)
        if not files:
            return {"error": "the profiler wrote no trace"}
        with gzip.open(files[0]) as f:
            trace = json.load(f)
    per_name: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])
    for e in trace.get("traceEvents", []):
        if e.get("ph") == "X" and e.get("name") in names:
            per_name[e["name"]][0] += 1
            per_name[e["name"]][1] += float(e.get("dur", 0.0))
    count = sum(v[0] for v in per_name.values())
    busy_us = sum(v[1] for v in per_name.values())
    kinds: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])
    for n, (c, t) in per_name.items():
        kinds[_kind(n)][0] += c
        kinds[_kind(n)][1] += t
    ranked = sorted(kinds.items(), key=lambda kv: -kv[1][1])[:top]
    return {
        "steps": steps,
        "wall_s_traced_call": wall,
        "kernels_per_step": count / steps,
        "kernel_time_us_per_step": busy_us / steps,
        "mean_kernel_us": busy_us / count if count else None,
        "top_kinds_us_per_step": {k: round(v[1] / steps, 3) for k, v in ranked},
        "top_kinds_count_per_step": {k: round(v[0] / steps, 2) for k, v in ranked},
    }


def profile_paths(batches: tuple[int, ...], steps: int = 200) -> dict[str, Any]:
    """Kernel profiles of nmp_jax's ``simulate`` and of the hand-written scan, one run
    (``batch = 1``: no ``vmap``) and batched (``vmap``), ``steps`` sample intervals."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import nmp_jax as nj

    from . import baselines as B
    from .suite import built, example

    sc = example()
    loop = built(sc)
    d = B.LoopData.from_loop(loop)
    dtype = jnp.zeros(()).dtype
    p = B.scan_params(d, dtype)
    t1 = steps * sc.sample_period
    cfg = dataclasses_replace(sc.simulation, t1=t1, save_every=steps)
    sl = B.ScanLoop(d, t1, record=False)
    out: dict[str, Any] = {}
    for batch in batches:
        if batch == 1:
            ours: Callable = jax.jit(lambda lp: nj.simulate(lp, cfg).metrics.sum_e2)
            scan: Callable = jax.jit(lambda p: sl(p)["sum_e2"])
            a_ours, a_scan = (loop,), (p,)
        else:
            amps = jnp.linspace(0.5, 2.0, batch, dtype=dtype)

            def ours_b(lp, a):
                one = lambda x: (
                    nj.simulate(
                        eqx.tree_at(lambda q: q.command.amplitude, lp, x), cfg
                    ).metrics.sum_e2
                )
                return jax.vmap(one)(a)

            def scan_b(p, a):
                return jax.vmap(lambda x: sl(p._replace(amplitude=x))["sum_e2"])(a)

            ours, scan = jax.jit(ours_b), jax.jit(scan_b)
            a_ours, a_scan = (loop, amps), (p, amps)
        for name, f, a in (("nmp_jax", ours, a_ours), ("lax_scan", scan, a_scan)):
            c = f.lower(*a).compile()
            prof = kernel_profile(c, a, steps)
            prof["hlo"] = hlo_ops(c.as_text())
            out[f"{name}_batch{batch}"] = prof
    return out


def dataclasses_replace(obj: Any, **changes: Any) -> Any:
    import dataclasses

    return dataclasses.replace(obj, **changes)
