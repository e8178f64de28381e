"""The benchmark sections. Each returns a JSON-ready dict.

Sections that need a fresh process (float32, a second host device, peak memory) run in
:mod:`benchmarks.worker`; the others run in the calling process, which must have
``jax_enable_x64`` on (:mod:`benchmarks.__main__` sets it).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import baselines as B
from .measure import (
    block,
    hand_flops,
    max_abs_diff,
    peak_rss_mib,
    time_interleaved,
    time_one,
    xla_cost,
    xla_memory,
)

#: the example's horizon and sample period (``nmp_jax.Scenario()``)
T1_EXAMPLE = 90.0


@dataclasses.dataclass(frozen=True)
class Settings:
    """Sizes of one benchmark run (``quick`` or full)."""

    quick: bool
    repeats: int  # timed calls per measurement (after one warm-up call)
    ivp_agree_t1: float  # solve_ivp agreement horizon (s)
    control_t1: float  # python-control agreement horizon
    control_time_t1: float  # python-control timing horizon (per-step cost, scaled to 90 s)
    numpy_t1: float  # NumPy timing horizon (per-step cost, extrapolated to 90 s)
    ivp_t1: float  # solve_ivp timing horizon
    batches: tuple[int, ...]
    batches_f32: tuple[int, ...]
    throughput_steps: int  # simulated steps per timed call (sets each batch's horizon)
    throughput_repeats: int
    batch_last: bool  # also time the hand-written scan in the batch-last layout
    grad_t1: float
    # (batch, checkpoints, scheme[, mode[, robust]]); mode "reverse", robust "mean" unless given
    grad_cases: tuple[tuple, ...]
    mem_horizons: tuple[float, ...]
    mem_checkpoints: tuple[tuple, ...]  # (checkpoints, scheme[, mode])
    sweep_t1: float
    sweep_chunk: int
    sweep_chunks: int
    sweep_n_chunks: tuple[int, ...]  # runs/s against n: n = sweep_chunk x each (1 device)
    run_with_build: bool  # also time nmp_jax.run (build included) and a full trace
    nmp_xla_flops: bool  # XLA's cost analysis of nmp_jax's step (two more compiles)
    profile_batches: tuple[int, ...]  # kernel profiles at these batch sizes
    pool_batches: tuple[int, ...]  # the thread-pool comparison: batch sizes
    pool_grad_cases: tuple[tuple, ...]  # and gradient cases
    sharded_batches: tuple[int, ...]  # batch throughput sharded over 2 host devices
    pool_repeats: int  # alternating pairs of worker processes (default pool, one thread); 0: skip

    @classmethod
    def make(cls, quick: bool) -> Settings:
        if quick:
            return cls(
                quick=True, repeats=5, ivp_agree_t1=1.0, control_t1=5.0, control_time_t1=5.0,
                numpy_t1=2.0,
                ivp_t1=0.5, batches=(1024,), batches_f32=(1024,), throughput_steps=100_000, throughput_repeats=3,
                batch_last=False, grad_t1=5.0, grad_cases=((0, "auto", "blocks"),), mem_horizons=(),
                mem_checkpoints=(), sweep_t1=1.0, sweep_chunk=256, sweep_chunks=3,
                sweep_n_chunks=(2, 6), run_with_build=False, nmp_xla_flops=False, profile_batches=(),
                pool_batches=(), pool_grad_cases=(), pool_repeats=0,  # skipped: 2 min budget
                sharded_batches=(1024,),
            )  # fmt: skip
        return cls(
            quick=False, repeats=7, ivp_agree_t1=12.0, control_t1=90.0, control_time_t1=20.0,
            numpy_t1=10.0,
            ivp_t1=5.0, batches=tuple(4**i for i in range(8)),
            batches_f32=tuple(4**i for i in range(8)), throughput_steps=1_000_000, throughput_repeats=3,
            batch_last=True, grad_t1=90.0,
            grad_cases=((0, "auto", "blocks"), (64, "auto", "blocks"), (0, None, "blocks"), (64, None, "blocks"), (0, 64, "treeverse"),
                        (0, None, "blocks", "forward"), (64, None, "blocks", "forward"),
                        (64, "auto", "blocks", "reverse", "cvar"), (64, None, "blocks", "forward", "cvar")),
            mem_horizons=(90.0, 270.0, 900.0),
            mem_checkpoints=(("auto", "blocks"), (None, "blocks"), (64, "treeverse"), (None, "blocks", "forward")),
            sweep_t1=90.0,
            sweep_chunk=256, sweep_chunks=4, sweep_n_chunks=(2, 8, 40), run_with_build=True, nmp_xla_flops=True,
            profile_batches=(1, 1024), pool_batches=(64, 1024),
            pool_grad_cases=((0, "auto", "blocks"), (0, None, "blocks"), (64, "auto", "blocks"),
                             (0, None, "blocks", "forward"), (64, None, "blocks", "forward"),
                             (64, "auto", "blocks", "reverse", "cvar"), (64, None, "blocks", "forward", "cvar")),
            pool_repeats=2, sharded_batches=(256, 1024, 4096, 16384),
        )  # fmt: skip


# -- helpers ----------------------------------------------------------------------------


def example(t1: float | None = None, **sim: Any) -> Any:
    """``nmp_jax.Scenario()`` (the 90 s example at Ts = 0.01) with ``simulation`` changes."""
    import nmp_jax as nj

    sc = nj.Scenario()
    changes = dict(sim)
    if t1 is not None:
        changes["t1"] = float(t1)
    return (
        dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, **changes))
        if changes
        else sc
    )


def built(sc: Any) -> Any:
    import equinox as eqx

    import nmp_jax as nj

    return block(eqx.filter_jit(nj.build)(sc))


def samples(sc: Any) -> int:
    return sc.simulation.num_samples(sc.sample_period)


def _compare(ref: Any, other: dict[str, Any], names: tuple[str, ...]) -> dict[str, float]:
    return {n: max_abs_diff(getattr(ref, n), other[n]) for n in names}


def _verdict(
    diffs: dict[str, float], tol: float, against: str, extra: dict | None = None
) -> dict[str, Any]:
    worst = max(diffs.values())
    return {
        "against": against,
        "max_abs_diff": diffs,
        "worst": worst,
        "tolerance": tol,
        "agrees": worst <= tol,
        **(extra or {}),
    }


# -- 1. our single run, then the agreement checks, then the baselines' timings ----------

#: solve_ivp / python-control / nmp_jax reference tolerances of the agreement check
IVP_RTOL, IVP_ATOL = 1e-10, 1e-12
#: the check's thresholds (absolute, on signals of order 1)
TOL_RK4 = 1e-10
TOL_IVP = 1e-7
_SIGNALS = ("y", "y_ref", "u", "u_nn")
_FINAL = ("M_final", "N_final")


@dataclasses.dataclass
class Shared:
    """What the single-run sections share: the example's loop, its numbers, our 90 s
    result, and the baselines' compiled functions with their first-call times."""

    sc: Any
    loop: Any
    data: B.LoopData
    cfg: Any  # the 90 s configuration, save_every = number of samples
    ours: Any = None  # our Result of the 90 s run
    first_call_s: dict[str, float] = dataclasses.field(default_factory=dict)
    compiled: dict[str, Any] = dataclasses.field(default_factory=dict)


def shared() -> Shared:
    """The 90 s example at Ts = 0.01, built once."""
    sc = example()
    loop = built(sc)
    cfg = dataclasses.replace(sc.simulation, save_every=samples(sc))
    return Shared(sc=sc, loop=loop, data=B.LoopData.from_loop(loop), cfg=cfg)


def latency_ours(s: Settings, sh: Shared) -> dict[str, Any]:
    """Compile time and warm latency of ``nj.simulate`` on the 90 s example (our path
    needs no agreement check before it is timed: it is the reference)."""
    import nmp_jax as nj

    K = samples(sh.sc)
    fns: dict[str, Any] = {"nmp_jax": lambda: block(nj.simulate(sh.loop, sh.cfg))}
    if s.run_with_build:
        sc_run = dataclasses.replace(sh.sc, simulation=sh.cfg)
        fns["nmp_jax_run_with_build"] = lambda: block(nj.run(sc_run))
        fns["nmp_jax_full_trace"] = lambda: block(nj.simulate(sh.loop, sh.sc.simulation))
    t = time_interleaved(fns, repeats=s.repeats)
    sh.ours = block(nj.simulate(sh.loop, sh.cfg))
    out: dict[str, Any] = {
        "t1": T1_EXAMPLE,
        "sample_intervals": K,
        "note": f"nmp_jax timed as nj.simulate(loop, cfg) on a built loop with save_every = {K} "
        "(the result keeps the first and last sample; the running metrics are still taken at "
        "every sample), so no per-sample trace is stored",
    }
    for name, timing in t.items():
        j = timing.to_json()
        j["compile_s"] = timing.first_call_s - timing.median
        j["steps_per_s"] = K / timing.median
        out[name] = j
    out["nmp_jax"]["what"] = "nj.simulate(nj.build(sc), cfg), loop built once"
    if s.run_with_build:
        out["nmp_jax_run_with_build"]["what"] = (
            "nj.run(sc): build (observer, Lyapunov, LQR, Kalman) + simulate"
        )
        out["nmp_jax_full_trace"]["what"] = "save_every = 1: every sample of every signal recorded"
    return out


def _final_signals(r: Any) -> dict[str, Any]:
    """The last sample's signals and the final weights (of a Result or a baseline dict)."""
    get = (lambda n: r[n]) if isinstance(r, dict) else (lambda n: getattr(r, n))
    out = {n: np.asarray(get(n), float)[..., -1] for n in _SIGNALS}
    out.update({n: np.asarray(get(n), float) for n in _FINAL})
    return out


def agreement(s: Settings, sh: Shared) -> dict[str, Any]:
    """Check every baseline against nmp_jax on one trajectory of the example.

    - NumPy RK4 and the lax.scan RK4 against ``nj.simulate`` with ``rk4`` at the same
      step (``Ts``), over the 90 s example: the final weights ``M``, ``N`` and the last
      sample's ``y, y_ref, u, u_nn``; in the full run also every sample of those signals.
    - solve_ivp (RK45, ``rtol = 1e-10``) against nmp_jax with adaptive ``dopri5`` at the
      same tolerances: both converge to the exact solution of the same sampled loop.
    - python-control against ``nj.run(nominal_scenario(sc))`` with adaptive ``dopri5``.

    In the full run, also for information: solve_ivp and python-control against
    nmp_jax's fixed-step ``rk4``, i.e. RK4's own error at ``Ts = 0.01``.
    """
    import jax
    import jax.numpy as jnp

    import nmp_jax as nj
    from nmp_jax._sweep import nominal_scenario

    out: dict[str, Any] = {}
    d, loop = sh.data, sh.loop
    against = "nmp_jax rk4, Ts = 0.01, 90 s"
    final_ours = _final_signals(sh.ours)

    # NumPy: one 90 s run, recorded; its per-sample check needs our full trace (full run)
    run = B.numpy_rk4(d, T1_EXAMPLE, record=True)
    diffs = {
        f"final {k}": max_abs_diff(v, _final_signals(run._asdict())[k])
        for k, v in final_ours.items()
    }
    if not s.quick:
        trace = block(nj.simulate(loop, sh.sc.simulation))
        diffs.update(_compare(trace, run._asdict(), _SIGNALS))
    out["numpy_rk4"] = _verdict(diffs, TOL_RK4, against)

    # the scan: the compiled 90 s function that latency_baselines then times
    scan = jax.jit(B.ScanLoop(d, T1_EXAMPLE, record=False))
    p = B.scan_params(d, jnp.float64)
    t0 = time.perf_counter()
    res = block(scan(p))
    sh.first_call_s["lax_scan"] = time.perf_counter() - t0
    sh.compiled["lax_scan"] = lambda: block(scan(p))
    res = {k: np.asarray(v) for k, v in res.items()}
    diffs = {n: max_abs_diff(final_ours[n], res[n]) for n in _FINAL}
    diffs["final sum_e2 (relative)"] = abs(
        float(sh.ours.metrics.sum_e2) - float(res["sum_e2"])
    ) / float(res["sum_e2"])
    if not s.quick:
        rec = block(jax.jit(B.ScanLoop(d, T1_EXAMPLE, record=True))(p))
        diffs.update(_compare(trace, {k: np.asarray(v) for k, v in rec.items()}, _SIGNALS))
    out["lax_scan_rk4"] = _verdict(diffs, TOL_RK4, against)

    acc = dict(solver="dopri5", adaptive=True, rtol=IVP_RTOL, atol=IVP_ATOL)
    ref_acc = block(nj.simulate(loop, example(s.ivp_agree_t1, **acc).simulation))
    run = B.solve_ivp_loop(d, s.ivp_agree_t1, rtol=IVP_RTOL, atol=IVP_ATOL)
    info: dict[str, Any] = {"rtol": IVP_RTOL, "atol": IVP_ATOL}
    if not s.quick:
        ref_rk4 = block(nj.simulate(loop, example(s.ivp_agree_t1).simulation))
        info["vs_nmp_jax_rk4_Ts"] = _compare(ref_rk4, run._asdict(), _SIGNALS)
    out["solve_ivp"] = _verdict(
        _compare(ref_acc, run._asdict(), _SIGNALS),
        TOL_IVP,
        f"nmp_jax dopri5 adaptive (rtol {IVP_RTOL:g}), {s.ivp_agree_t1:g} s",
        info,
    )

    nom = nominal_scenario(example(s.control_t1))
    ref_acc = block(nj.run(nominal_scenario(example(s.control_t1, **acc))))
    pc = B.python_control_nominal(nom, s.control_t1, rtol=IVP_RTOL, atol=IVP_ATOL)
    names = ("y", "y_ref", "u")
    info = {
        "rtol": IVP_RTOL,
        "atol": IVP_ATOL,
        "loop": "nominal: plant (27) + controller (30) + reference model; no NN, no compensator",
        "cannot_express": B.PYTHON_CONTROL_CANNOT_EXPRESS,
    }
    if not s.quick:
        info["vs_nmp_jax_rk4_Ts"] = _compare(block(nj.run(nom)), pc, names)
    out["python_control"] = _verdict(
        _compare(ref_acc, pc, names),
        TOL_IVP,
        f"nj.run(nominal_scenario(sc)), dopri5 adaptive (rtol {IVP_RTOL:g}), {s.control_t1:g} s",
        info,
    )
    return out


def latency_baselines(
    s: Settings, sh: Shared, agree: dict[str, Any], out: dict[str, Any]
) -> dict[str, Any]:
    """Warm latency of every baseline that passed its check, added to ``out`` (the
    result of :func:`latency_ours`); the scan is timed interleaved with our path."""
    import nmp_jax as nj
    from nmp_jax._sweep import nominal_scenario

    K = samples(sh.sc)
    d = sh.data
    if agree["lax_scan_rk4"]["agrees"]:
        t = time_interleaved(
            {
                "lax_scan": sh.compiled["lax_scan"],
                "nmp_jax": lambda: block(nj.simulate(sh.loop, sh.cfg)),
            },
            repeats=s.repeats,
            warmup=0,
        )
        j = t["lax_scan"].to_json()
        j["first_call_s"] = sh.first_call_s["lax_scan"]
        j["compile_s"] = j["first_call_s"] - t["lax_scan"].median
        j["steps_per_s"] = K / t["lax_scan"].median
        out["lax_scan"] = j
        out["nmp_jax_interleaved_with_lax_scan"] = t["nmp_jax"].to_json()
    else:
        out["lax_scan"] = {"skipped": "failed its agreement check"}

    def per_step(name: str, fn: Any, t1: float) -> None:
        if not agree[name if name != "lax_scan" else "lax_scan_rk4"]["agrees"]:
            out[name] = {"skipped": "failed its agreement check"}
            return
        timing = time_one(fn, repeats=max(3, s.repeats // 2), warmup=1)
        k = round(t1 / sh.sc.sample_period)
        j = timing.to_json()
        j.update(
            timed_t1=t1,
            steps_per_s=k / timing.median,
            median_s_90s_extrapolated=timing.median * K / k,
            min_s_90s_extrapolated=timing.minimum * K / k,
        )
        out[name] = j

    per_step("numpy_rk4", lambda: B.numpy_rk4(d, s.numpy_t1, record=False), s.numpy_t1)
    per_step(
        "solve_ivp",
        lambda: B.solve_ivp_loop(d, s.ivp_t1, rtol=IVP_RTOL, atol=IVP_ATOL, record=False),
        s.ivp_t1,
    )
    # python-control simulates the nominal loop only: compare it with our nominal loop
    if not agree["python_control"]["agrees"]:
        out["python_control"] = {"skipped": "failed its agreement check"}
        return out
    nom = nominal_scenario(example(s.control_time_t1))
    nom_loop = built(nom)
    nom_cfg = dataclasses.replace(nom.simulation, save_every=samples(nom))
    system = B.python_control_system(nom)
    t = time_interleaved(
        {
            "python_control": lambda: B.python_control_nominal(
                nom, s.control_time_t1, rtol=IVP_RTOL, atol=IVP_ATOL, system=system
            ),
            "nmp_jax_nominal": lambda: block(nj.simulate(nom_loop, nom_cfg)),
        },
        repeats=max(3, s.repeats // 2),
    )
    k = samples(nom)
    for name, timing in t.items():
        j = timing.to_json()
        j.update(
            timed_t1=s.control_time_t1,
            steps_per_s=k / timing.median,
            median_s_90s_extrapolated=timing.median * K / k,
            min_s_90s_extrapolated=timing.minimum * K / k,
        )
        out[name] = j
    out["python_control"]["loop"] = "nominal (no NN, no compensator); see cannot_express"
    out["python_control"]["cannot_express"] = B.PYTHON_CONTROL_CANNOT_EXPRESS
    out["nmp_jax_nominal"]["what"] = "nj.simulate of nominal_scenario(sc), rk4 at Ts"
    out["nmp_jax_nominal"]["compile_s"] = (
        t["nmp_jax_nominal"].first_call_s - t["nmp_jax_nominal"].median
    )
    return out


# -- 3. batch throughput (worker) ---------------------------------------------------------


def _intervals_for(batch: int, steps: int) -> int:
    """Sample intervals per run so that one timed call simulates about ``steps`` steps
    (at least 100, at most 9000 = the example's 90 s)."""
    return int(min(9000, max(100, math.ceil(steps / batch / 100) * 100)))


#: runs per device in a chunk of ``nj.chunked_vmap`` (the fastest measured here)
CHUNK = 256


def _batched_ours(cfg: Any, chunk_size: int | None = None) -> Any:
    """nmp_jax on a batch: ``vmap`` of ``nj.simulate`` over the command amplitude and the
    plant coefficient ``z1_z1`` of one built loop (``nj.chunked_vmap`` with
    ``chunk_size``); per run ``(ISE sum, status)``."""
    import equinox as eqx
    import jax

    import nmp_jax as nj

    batched = jax.vmap if chunk_size is None else nj.chunked_vmap
    kw = {} if chunk_size is None else {"chunk_size": chunk_size}

    @eqx.filter_jit
    def ours(loop, amps, z11):
        def one(a, z):
            lp = eqx.tree_at(lambda lp: (lp.command.amplitude, lp.plant.z1_z1), loop, (a, z))
            r = nj.simulate(lp, cfg)
            return r.metrics.sum_e2, r.status

        return batched(one, **kw)(amps, z11)

    return ours


def _throughput_row(
    sc: Any, loop: Any, batch: int, params: dict[str, Any], dtype: Any
) -> dict[str, Any]:
    """One batch size of :func:`throughput`."""
    import jax
    import jax.numpy as jnp

    d = B.LoopData.from_loop(loop)
    p = B.scan_params(d, dtype)
    K = _intervals_for(batch, params["steps"])
    t1 = K * sc.sample_period
    cfg = dataclasses.replace(sc.simulation, t1=t1, save_every=K)
    amps = jnp.linspace(0.5, 2.0, batch, dtype=dtype)
    z11 = jnp.linspace(0.8, 1.0, batch, dtype=dtype)

    ours = _batched_ours(cfg)
    sl = B.ScanLoop(d, t1, record=False)

    def scan_vmap(p, amps, z11):
        one = lambda a, z: sl(p._replace(amplitude=a, plant=p.plant.at[4].set(z)))["sum_e2"]
        return jax.vmap(one)(amps, z11)

    scan_v = jax.jit(scan_vmap)
    fns = {
        "nmp_jax": lambda: block(ours(loop, amps, z11)),
        "lax_scan_vmap": lambda: block(scan_v(p, amps, z11)),
    }
    if batch >= 2 * CHUNK:
        chunked = _batched_ours(cfg, CHUNK)
        fns["nmp_jax_chunked"] = lambda: block(chunked(loop, amps, z11))
    if params.get("batch_last"):
        scan_l = jax.jit(lambda p, a, z: sl.batched(p, a, z)["sum_e2"])
        fns["lax_scan_batch_last"] = lambda: block(scan_l(p, amps, z11))
    # first calls (compile), and the batch's agreement before timing: per-run ISE
    first, outs = {}, {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        outs[name] = fn()
        first[name] = time.perf_counter() - t0
    e_ours = np.asarray(outs["nmp_jax"][0], float)
    rel = 0.0
    for name in fns:
        if name != "nmp_jax":
            e = np.asarray(outs[name][0] if name == "nmp_jax_chunked" else outs[name], float)
            rel = max(rel, float(np.max(np.abs(e_ours - e) / np.maximum(np.abs(e), 1e-30))))
    # float32: two programs with another order of operations drift apart by roundoff
    # over thousands of steps (measured: up to ~0.7 % in the ISE)
    tol = 1e-9 if dtype == jnp.float64 else 2e-2
    t = time_interleaved(fns, repeats=params["repeats"], warmup=0)
    row: dict[str, Any] = {
        "batch": batch, "intervals": K, "t1": t1, "steps_per_call": batch * K,
        "agreement_rel_sum_e2": rel, "agreement_tolerance": tol, "agrees": rel <= tol,
    }  # fmt: skip
    for name, timing in t.items():
        j = timing.to_json()
        j["steps_per_s"] = batch * K / timing.median
        j["first_call_s"] = first[name]
        j["compile_s"] = first[name] - timing.median
        row[name] = j
    return row


def throughput(params: dict[str, Any]) -> dict[str, Any]:
    """Simulated steps per second of a batch of runs (``vmap`` over the command
    amplitude and the plant coefficient ``z1_z1``), nmp_jax against the lax.scan RK4.

    ``params``: ``batches``, ``steps`` (per timed call), ``repeats``, ``batch_last``.
    Runs in the current process's precision.
    """
    import jax
    import jax.numpy as jnp

    dtype = jnp.zeros(()).dtype
    sc = example()
    loop = built(sc)
    rows = [_throughput_row(sc, loop, batch, params, dtype) for batch in params["batches"]]
    return {"dtype": str(dtype), "rows": rows, "x64": bool(jax.config.jax_enable_x64)}


def throughput_sharded(params: dict[str, Any]) -> dict[str, Any]:
    """(worker) Simulated steps per second of the same batches as :func:`throughput`,
    the batch axis sharded over this process's devices (the parent sets the host device
    count): ``jax.jit`` partitions the ``vmap`` over a 1-D mesh, each device runs its
    share. Checked against the unsharded batch (same process) before it is timed."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sc = example()
    loop = built(sc)
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    rows = []
    for batch in params["batches"]:
        K = _intervals_for(batch, params["steps"])
        cfg = dataclasses.replace(sc.simulation, t1=K * sc.sample_period, save_every=K)
        amps = jnp.linspace(0.5, 2.0, batch)
        z11 = jnp.linspace(0.8, 1.0, batch)

        ours = _batched_ours(cfg)
        a_s, z_s = jax.device_put(amps, shard), jax.device_put(z11, shard)
        t0 = time.perf_counter()
        e_sharded = np.asarray(block(ours(loop, a_s, z_s))[0])
        first = time.perf_counter() - t0
        e_plain = np.asarray(block(ours(loop, amps, z11))[0])
        rel = float(np.max(np.abs(e_sharded - e_plain) / np.maximum(np.abs(e_plain), 1e-30)))
        fns = {"sharded": functools.partial(ours, loop, a_s, z_s)}
        # chunks of CHUNK runs per device, strided so that each stays sharded
        chunk = CHUNK * len(jax.devices())
        if batch >= 2 * chunk:
            chunked = _batched_ours(cfg, chunk)
            e_chunked = np.asarray(block(chunked(loop, a_s, z_s))[0])
            rel_c = float(np.max(np.abs(e_chunked - e_plain) / np.abs(e_plain)))
            fns["chunked"] = functools.partial(chunked, loop, a_s, z_s)
        t = time_interleaved(
            {k: (lambda f=f: block(f())) for k, f in fns.items()}, repeats=params["repeats"],
            warmup=0,
        )  # fmt: skip
        row = {
            "batch": batch, "intervals": K, "steps_per_call": batch * K,
            "agreement_rel_sum_e2": rel, "agreement_tolerance": 1e-12, "agrees": rel <= 1e-12,
            "first_call_s": first, "steps_per_s": batch * K / t["sharded"].median,
            **t["sharded"].to_json(),
        }  # fmt: skip
        if "chunked" in t:
            row["chunked"] = {
                "chunk_size": chunk, "steps_per_s": batch * K / t["chunked"].median,
                # not bit for bit (another vectorisation): the scan's tolerance
                "agreement_rel_sum_e2": rel_c, "agreement_tolerance": 1e-9,
                "agrees": rel_c <= 1e-9,
                **t["chunked"].to_json(),
            }  # fmt: skip
        rows.append(row)
    return {"devices": len(jax.devices()), "chunk_per_device": CHUNK, "rows": rows}


# -- 4. gradient cost ----------------------------------------------------------------------


def _gradient_case(
    s: Settings,
    batch: int,
    ck: int | str | None,
    scheme: str,
    mode: str = "reverse",
    robust: str = "mean",
) -> dict[str, Any]:
    """One (batch, checkpoints, checkpointing, mode, robust loss) case of
    :func:`gradient_cost` (forward mode ignores the checkpoints; the CVaR is at the
    default ``alpha``)."""
    import jax

    from nmp_jax import _tune as T
    from nmp_jax._sweep import default_perturbations

    sc, tun = T.resolve_tunables(example(s.grad_t1), ["F", "G", "k"])
    obj = T.Objective(
        sc, tuple(tun), perturbations=tuple(default_perturbations(sc)) if batch else (),
        batch=batch, robust=robust if batch else "mean", checkpoints=ck, checkpointing=scheme,
    )  # fmt: skip
    theta = T.initial_theta(sc, tun)
    fwd = jax.jit(lambda th: obj(th))
    grad = jax.jit(lambda th: T.gradient(obj, th, mode=mode))
    # the forward pass is short and the machine shared: as many repeats as elsewhere
    t = time_interleaved(
        {"forward": lambda: block(fwd(theta)), "gradient": lambda: block(grad(theta))},
        repeats=s.repeats,
    )
    loss, g = grad(theta)
    finite = bool(all(np.all(np.isfinite(np.asarray(v))) for v in g.values()))
    row = {
        "batch": batch, "checkpoints": ck, "checkpointing": scheme, "mode": mode,
        "robust": obj.robust, "alpha": obj.alpha if batch else None, "t1": s.grad_t1, "tunables": ["F", "G", "k"],
        "loss": float(loss), "gradient_finite": finite,
        "forward": t["forward"].to_json(), "gradient": t["gradient"].to_json(),
        "ratio": t["gradient"].median / t["forward"].median,
    }  # fmt: skip
    for k in ("forward", "gradient"):
        row[k]["compile_s"] = t[k].first_call_s - t[k].median
    return row


def gradient_cost(s: Settings) -> dict[str, Any]:
    """Time of ``value_and_grad`` of the tuning objective over the time of the objective
    alone, for a single run and a batch-64 robust loss (mean, CVaR), tuning ``F, G, k``."""
    return {"rows": [_gradient_case(s, *case) for case in s.grad_cases]}


def gradient_memory(params: dict[str, Any]) -> dict[str, Any]:
    """(worker) Peak memory of one single-run gradient at horizon ``t1``: the peak RSS of
    this fresh process (``VmHWM``) before and after compiling and after running, and XLA's
    buffer sizes of the compiled gradient."""
    import jax

    from nmp_jax import _tune as T

    t1, ck, scheme = params["t1"], params["checkpoints"], params["checkpointing"]
    mode = params.get("mode", "reverse")
    sc, tun = T.resolve_tunables(example(t1), ["F", "G", "k"])
    obj = T.Objective(sc, tuple(tun), checkpoints=ck, checkpointing=scheme)
    theta = T.initial_theta(sc, tun)
    rss_before = peak_rss_mib()
    compiled = jax.jit(lambda th: T.gradient(obj, th, mode=mode)).lower(theta).compile()
    rss_compiled = peak_rss_mib()
    timing = time_one(lambda: block(compiled(theta)), repeats=1, warmup=1)
    return {
        "t1": t1, "checkpoints": ck, "checkpointing": scheme, "mode": mode,
        "intervals": samples(sc),
        "rss_before_compile_mib": rss_before, "rss_after_compile_mib": rss_compiled,
        "rss_peak_mib": peak_rss_mib(), "xla": xla_memory(compiled),
        "gradient_s": timing.median,
    }  # fmt: skip


# -- 5. sweep throughput (worker) ----------------------------------------------------------


def sweep_rate(params: dict[str, Any]) -> dict[str, Any]:
    """(worker) Paired runs per second of ``nmp_jax._sweep.sweep`` on this process's
    devices. Steady state is read from the chunk files' write times: the first chunk
    carries the compile, the rest are timed (``(chunks - 1) x chunk`` paired runs)."""
    import jax

    from nmp_jax._sweep import sweep

    sc = example(params["t1"])
    chunk, chunks = params["chunk"], params["chunks"]
    n = chunk * chunks
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = sweep(sc, n=n, chunk_size=chunk, out=tmp, progress=False)
        wall = time.perf_counter() - t0
        files = sorted(Path(tmp, "chunks").glob("chunk_*.npz"))
        mtimes = [os.stat(f).st_mtime_ns / 1e9 for f in files]
    steady = (mtimes[-1] - mtimes[0]) if len(mtimes) > 1 else float("nan")
    runs_timed = chunk * (len(mtimes) - 1)
    K = samples(sc)
    return {
        "devices": len(jax.devices()), "t1": params["t1"], "chunk": chunk, "chunks": chunks,
        "paired_runs": n, "wall_s": wall, "steady_s": steady,
        "paired_runs_per_s": runs_timed / steady,
        "steps_per_s": runs_timed * 2 * K / steady,
        "paired_runs_per_s_at_90s": runs_timed / steady * params["t1"] / T1_EXAMPLE,
        "first_chunk_s_incl_compile": wall - steady,
        "paired_runs_per_s_incl_compile": n / wall,
        "peak_rss_mib": peak_rss_mib(),
        "bounded_nn": res.summary["nn"]["bounded"],
    }  # fmt: skip


def pool(params: dict[str, Any]) -> dict[str, Any]:
    """(worker) The headline numbers in this process's XLA:CPU intra-op thread pool (the
    parent sets or removes ``PJRT_NPROC``): the warm single run of the 90 s example, the
    batch throughput at ``params["batches"]`` and the gradient cost of
    ``params["grad_cases"]``, measured as in their own sections."""
    import jax.numpy as jnp

    import nmp_jax as nj

    s = Settings.make(params["quick"])
    sh = shared()
    # the single run is short and the pools' difference small: more repeats than elsewhere
    run = {"nmp_jax": lambda: block(nj.simulate(sh.loop, sh.cfg))}
    t = time_interleaved(run, repeats=max(s.repeats, 15))
    dtype = jnp.zeros(()).dtype
    tp = {"steps": s.throughput_steps, "repeats": s.throughput_repeats, "batch_last": False}
    return {
        "pjrt_nproc": os.environ.get("PJRT_NPROC"),
        "single_run": t["nmp_jax"].to_json(),
        "throughput": [_throughput_row(sh.sc, sh.loop, b, tp, dtype) for b in params["batches"]],
        "gradient": [_gradient_case(s, *case) for case in params["grad_cases"]],
    }


# -- 6. FLOP count and roofline -------------------------------------------------------------


def flops(s: Settings) -> dict[str, Any]:
    """FLOPs of one simulated step: by hand, and as XLA's cost analysis counts them in
    the compiled programs: the hand-written scan's one interval, and nmp_jax's one
    interval of the lowered loop (the RK4 step with its signals and ``u(t_k+1^-)``,
    compiled alone: XLA counts a while loop's body once whatever its trip count, so
    differences of whole ``simulate`` programs do not isolate a step)."""
    import jax
    import jax.numpy as jnp

    sc = example()
    loop = built(sc)
    d = B.LoopData.from_loop(loop)
    out: dict[str, Any] = {"hand": hand_flops(d)}
    p = B.scan_params(d, jnp.float64)
    sl = B.ScanLoop(d, 1.0, record=False)
    f = jax.jit(lambda p, c, k: sl.interval(p, c, k)[0])
    out["xla_lax_scan_interval"] = xla_cost(
        f.lower(p, sl.initial_carry(p), jnp.asarray(3)).compile()
    )
    rhs = jax.jit(lambda p, x, eta: sl.rhs(p, 0.3, x, eta))
    out["xla_lax_scan_rhs"] = xla_cost(rhs.lower(p, p.x0, jnp.ones(d.n_eta)).compile())
    if not s.nmp_xla_flops:
        return out
    from nmp_jax._simulate import _lowered_path
    from nmp_jax._solvers import tableau_of

    x0, to_state, advance = _lowered_path(loop, sc.simulation, tableau_of("rk4"))
    _, held = loop.sample(jnp.asarray(0), loop.initial_buffer(), to_state(x0), jnp.zeros(()))

    def interval(x, held):
        x_new, _, signals, u_end = advance(jnp.asarray(0.3), x, held)
        return x_new, signals, u_end(jnp.asarray(True))

    out["xla_nmp_jax_step"] = xla_cost(jax.jit(interval).lower(x0, held).compile())
    return out
