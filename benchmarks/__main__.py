"""``python -m benchmarks [--quick] [--out DIR] [--only SECTIONS]``: run the benchmarks.

Writes ``DIR/*.json`` (one file per section, the machine's description in
``machine.json``), ``DIR/README_table.md`` and ``DIR/throughput.png``; default ``DIR`` is
``benchmarks/results`` (``benchmarks/results/quick`` with ``--quick``). ``--quick`` runs a small subset (fewer batch sizes, short
horizons where a per-step cost is measured, no memory-vs-horizon, no thread-pool comparison) in under two minutes
on an idle 2-core machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

SECTIONS = (
    "agreement", "latency", "flops", "throughput", "gradient", "memory", "sweep", "pool", "profile",
)  # fmt: skip


def _log(msg: str) -> None:
    print(f"[benchmarks {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _save(out: Path, name: str, data: Any) -> None:
    (out / f"{name}.json").write_text(json.dumps(data, indent=1, default=str))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--quick", action="store_true", help="a small subset, under two minutes")
    parser.add_argument(
        "--out",
        default=None,
        help="default benchmarks/results (benchmarks/results/quick with --quick)",
    )
    parser.add_argument(
        "--only",
        default=",".join(SECTIONS),
        help=f"comma-separated subset of {SECTIONS}, or 'none'",
    )
    parser.add_argument(
        "--merge",
        action="store_true",
        help="take the sections not run now from the JSON files already in --out (e.g. "
        "'--only memory --merge' reruns one section; '--only none --merge' only redraws)",
    )
    args = parser.parse_args(argv)
    only = [s for s in args.only.split(",") if s and s != "none"]
    bad = set(only) - set(SECTIONS)
    if bad:
        parser.error(f"unknown sections {sorted(bad)}; choose from {SECTIONS}")
    results = Path(__file__).resolve().parent / "results"
    out = Path(args.out) if args.out else (results / "quick" if args.quick else results)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    import jax

    jax.config.update("jax_enable_x64", True)

    from . import report, suite
    from .machine import machine_info
    from .measure import run_worker

    repo = Path(__file__).resolve().parent.parent
    s = suite.Settings.make(args.quick)
    res: dict[str, Any] = {
        "quick": args.quick,
        "settings": dataclasses.asdict(s),
        "machine": machine_info(repo),
    }
    saved_machine = out / "machine.json"
    if args.merge and saved_machine.exists():
        # the machine as it was when the merged sections were measured
        saved = json.loads(saved_machine.read_text())
        res.update(machine=saved["machine"], settings=saved["settings"], quick=saved["quick"])
    else:
        machine = {"machine": res["machine"], "settings": res["settings"], "quick": args.quick}
        _save(out, "machine", machine)

    # our single run is the reference: timed first (its first call compiles); then the
    # agreement checks, which gate the baselines' timings
    if "agreement" in only or "latency" in only:
        _log("single-run latency of nmp_jax")
        sh = suite.shared()
        lat = suite.latency_ours(s, sh)
        _log(f"  nmp_jax 90 s warm median {lat['nmp_jax']['median_s'] * 1e3:.1f} ms")
        _log("agreement checks")
        res["agreement"] = suite.agreement(s, sh)
        _save(out, "agreement", res["agreement"])
        for name, a in res["agreement"].items():
            verdict = "ok" if a["agrees"] else "DISAGREES"
            _log(
                f"  {name}: max abs diff {a['worst']:.3g} (tolerance {a['tolerance']:g}) -> {verdict}"
            )
        _log("single-run latency of the baselines")
        res["latency"] = suite.latency_baselines(s, sh, res["agreement"], lat)
        _save(out, "latency", res["latency"])

    if "flops" in only:
        _log("FLOP counts")
        res["flops"] = suite.flops(s)

    if "throughput" in only:
        common = {
            "steps": s.throughput_steps,
            "repeats": s.throughput_repeats,
            "batch_last": s.batch_last,
        }
        for dtype, x64, batches in (
            ("float64", True, s.batches),
            ("float32", False, s.batches_f32),
        ):
            _log(f"batch throughput {dtype} (subprocess), batches {list(batches)}")
            res[f"throughput_{dtype}"] = run_worker(
                "throughput", {**common, "batches": list(batches)}, x64=x64
            )
            _save(out, f"throughput_{dtype}", res[f"throughput_{dtype}"])
        if s.sharded_batches:
            _log(
                f"batch throughput float64 sharded over 2 host devices, batches {s.sharded_batches}"
            )
            env = {"XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()}  # fmt: skip
            p = {"steps": s.throughput_steps, "repeats": s.throughput_repeats,
                 "batches": list(s.sharded_batches)}  # fmt: skip
            res["throughput_sharded"] = run_worker("throughput_sharded", p, x64=True, env=env)
            _save(out, "throughput_sharded", res["throughput_sharded"])

    # the two sections write separate files, so that rerunning one keeps the other
    if "gradient" in only:
        _log(f"gradient cost, cases {s.grad_cases}")
        res["gradient"] = {"cost": suite.gradient_cost(s)}
        _save(out, "gradient", res["gradient"])
    if "memory" in only and s.mem_horizons:
        mem = []
        for ck, scheme, *rest in s.mem_checkpoints:
            mode = rest[0] if rest else "reverse"
            for t1 in s.mem_horizons:
                _log(
                    f"gradient memory t1 = {t1:g} s, checkpoints = {ck} {scheme}, {mode} mode "
                    "(fresh subprocess)"
                )
                params = {"t1": t1, "checkpoints": ck, "checkpointing": scheme, "mode": mode}
                mem.append(run_worker("gradient_memory", params, x64=True))
        res["memory"] = {"rows": mem}
        _save(out, "memory", res["memory"])

    if "sweep" in only:
        res["sweep"] = []
        for devices in (1, 2):
            _log(f"sweep throughput on {devices} host device(s) (subprocess)")
            env = {
                "XLA_FLAGS": (
                    os.environ.get("XLA_FLAGS", "")
                    + f" --xla_force_host_platform_device_count={devices}"
                ).strip()
            }
            p = {"t1": s.sweep_t1, "chunk": s.sweep_chunk, "chunks": s.sweep_chunks}
            res["sweep"].append(run_worker("sweep", p, x64=True, env=env))
        _save(out, "sweep", res["sweep"])
        # runs/s and peak memory against n, one fresh process per n (1 device)
        res["sweep_n"] = []
        for chunks in s.sweep_n_chunks:
            _log(f"sweep of {chunks * s.sweep_chunk} paired runs (subprocess)")
            p = {"t1": s.sweep_t1, "chunk": s.sweep_chunk, "chunks": chunks}
            res["sweep_n"].append(run_worker("sweep", p, x64=True))
        _save(out, "sweep_n", res["sweep_n"])

    if "pool" in only and s.pool_repeats:
        # XLA:CPU's intra-op pool is sized when JAX starts: one fresh process per setting,
        # alternating, so that both see the same machine load
        params = {
            "quick": args.quick,
            "batches": list(s.pool_batches),
            "grad_cases": [list(c) for c in s.pool_grad_cases],
        }
        settings = {
            "default": {"PJRT_NPROC": None, "NPROC": None},
            "one_thread": {"PJRT_NPROC": "1", "NPROC": None},
        }
        runs: dict[str, list] = {k: [] for k in settings}
        for rep in range(s.pool_repeats):
            for name, env in settings.items():
                _log(f"thread pool comparison: {name} (subprocess {rep + 1}/{s.pool_repeats})")
                runs[name].append(run_worker("pool", params, x64=True, env=env))
        res["pool"] = {"runs": runs, "cpu_count": os.cpu_count()}
        _save(out, "pool", res["pool"])

    if "profile" in only and s.profile_batches:
        from .profile import profile_paths

        _log(f"kernel profiles, batches {s.profile_batches}")
        res["profile"] = profile_paths(s.profile_batches, steps=100)
        _save(out, "profile", res["profile"])

    if args.merge:
        _merge_saved(res, out)
    if "flops" in res and "latency" in res:
        res["flops"]["achieved"] = _achieved(res)
        _save(out, "flops", res["flops"])

    res["load_average_end"] = list(os.getloadavg())
    res["sections_run"] = _partial_sections(res)
    res["targets"] = report.targets(res)
    res["total_wall_s"] = time.perf_counter() - t_start
    _save(out, "summary", {"targets": res["targets"], "quick": args.quick, "total_wall_s": res["total_wall_s"],
                           "load_average_start": res["machine"]["load_average"], "load_average_end": res["load_average_end"]})  # fmt: skip
    table = report.markdown(res)
    if args.merge:
        table += (
            f"\nSections not run by this invocation ({res['total_wall_s']:.0f} s) were merged from "
            f"the JSON files in {out}; the machine line is that of the merged measurement.\n"
        )
    else:
        table += f"\nTotal wall time of this run: {res['total_wall_s']:.0f} s.\n"
    (out / "README_table.md").write_text(table)
    if "throughput_float64" in res or "throughput_float32" in res:
        report.plot_throughput(res, out / "throughput.png")
    print(table)
    _log(f"done in {res['total_wall_s']:.0f} s; results in {out}")
    return 0


_SAVED = (
    "agreement", "latency", "flops", "throughput_float64", "throughput_float32", "gradient",
    "memory", "sweep", "sweep_n", "pool", "profile", "throughput_sharded",
)  # fmt: skip


def _partial_sections(res: dict[str, Any]) -> list[str] | None:
    """The sections ``res`` holds (measured or merged), for the table's title, when not
    all of them; None for every section, and for --quick (which skips some by design)."""
    present = [x for x in SECTIONS if ("throughput_float64" if x == "throughput" else x) in res]
    return present if len(present) < len(SECTIONS) and not res["quick"] else None


def _merge_saved(res: dict[str, Any], out: Path) -> None:
    """Fill the sections not run now from ``out``'s JSON files."""
    for name in _SAVED:
        f = out / f"{name}.json"
        if name not in res and f.exists():
            res[name] = json.loads(f.read_text())
    # an older gradient.json held both sections; its memory rows fill a missing memory
    legacy = res.get("gradient", {}).pop("memory", None)
    if legacy is not None and "memory" not in res:
        res["memory"] = {"rows": legacy}


def _achieved(res: dict[str, Any]) -> list[tuple[str, float, float]]:
    """``(label, steps/s, peak GFLOP/s it is compared with)`` rows for the roofline."""
    peak = res["machine"]["cpu"]["peak_gflops"]
    lat = res["latency"]
    rows: list[tuple[str, float, float]] = []
    rows.append(
        (
            "nmp_jax single run f64 (vs one core)",
            lat["nmp_jax"]["steps_per_s"],
            peak["float64_one_core"],
        )
    )
    if "lax_scan" in lat:
        rows.append(
            (
                "lax.scan single run f64 (vs one core)",
                lat["lax_scan"]["steps_per_s"],
                peak["float64_one_core"],
            )
        )
    if "numpy_rk4" in lat and "steps_per_s" in lat["numpy_rk4"]:
        rows.append(
            (
                "NumPy RK4 single run f64 (vs one core)",
                lat["numpy_rk4"]["steps_per_s"],
                peak["float64_one_core"],
            )
        )
    for dt in ("float64", "float32"):
        tp = res.get(f"throughput_{dt}")
        if not tp:
            continue
        best = max(tp["rows"], key=lambda r: r["nmp_jax"]["steps_per_s"])
        rows.append(
            (
                f"nmp_jax batch {best['batch']} {dt} (vs all cores)",
                best["nmp_jax"]["steps_per_s"],
                peak[dt],
            )
        )
        scan_best = max(
            (
                (r["batch"], n, r[n]["steps_per_s"])
                for r in tp["rows"]
                for n in ("lax_scan_vmap", "lax_scan_batch_last")
                if n in r
            ),
            key=lambda x: x[2],
        )
        rows.append(
            (f"{scan_best[1]} batch {scan_best[0]} {dt} (vs all cores)", scan_best[2], peak[dt])
        )
    return rows


if __name__ == "__main__":
    sys.exit(main())
