"""The results table (``README_table.md``), the targets, and the throughput plot.

Every ratio in the table is computed from numbers measured in the same run.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .baselines import PYTHON_CONTROL_CANNOT_EXPRESS


def ck_label(row: dict[str, Any]) -> str:
    """How a gradient row was checkpointed: ``-`` (every step stored), ``auto (blocks)``,
    ``64 (treeverse)``, or ``forward mode``. Rows from before the ``checkpointing``
    option were treeverse."""
    if row.get("mode") == "forward":
        return "forward mode"
    ck = row.get("checkpoints")
    if ck is None:
        return "-"
    return f"{ck} ({row.get('checkpointing', 'treeverse')})"


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return f"{x:,}"
    if isinstance(x, float):
        if math.isnan(x) or math.isinf(x):
            return str(x)
        if x == 0:
            return "0"
        if abs(x) >= 1e5 or abs(x) < 1e-3:
            return f"{x:.{digits - 1}e}"
        return f"{x:.{digits}g}"
    return str(x)


def _ms(s: float | None) -> str:
    return "-" if s is None else f"{s * 1e3:.3g}"


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += [
        "| " + " | ".join(_fmt(c) if not isinstance(c, str) else c for c in row) + " |"
        for row in rows
    ]
    return lines


def _row(tp: dict[str, Any] | None, batch: int) -> dict[str, Any] | None:
    if not tp:
        return None
    return next((r for r in tp["rows"] if r["batch"] == batch), None)


def _ours_rate(row: dict[str, Any]) -> float:
    """Our faster batched path's steps/s: ``vmap``, or ``chunked_vmap`` where measured."""
    return max(row[n]["steps_per_s"] for n in ("nmp_jax", "nmp_jax_chunked") if n in row)


def _sharded_rate(row: dict[str, Any]) -> float:
    return max(row["steps_per_s"], row.get("chunked", {}).get("steps_per_s", 0.0))


def _best_scan(row: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    names = [n for n in ("lax_scan_vmap", "lax_scan_batch_last") if n in row]
    best = min(names, key=lambda n: row[n]["median_s"])
    return best, row[best]


def loss_label(row: dict[str, Any]) -> str:
    """The loss of a gradient row: ``single run`` or ``batch 64 robust mean`` / ``cvar``
    (rows from before the CVaR cases were the mean)."""
    return (
        f"batch {row['batch']} robust {row.get('robust', 'mean')}" if row["batch"] else "single run"
    )


def _case_label(g: dict[str, Any]) -> str:
    return f"{loss_label(g)}, {ck_label(g)}"


def pool_summary(pool: dict[str, Any] | None) -> dict[str, Any] | None:
    """The thread-pool comparison per setting (``default``, ``one_thread``): medians over
    its alternating worker runs of the single-run time, steps/s per batch and path, and
    the gradient's time and ratio to its forward pass per case."""
    if not pool:
        return None
    out: dict[str, Any] = {}
    for name, runs in pool["runs"].items():
        tp = {}
        for i, row in enumerate(runs[0]["throughput"]):
            tp[row["batch"]] = {
                path: float(np.median([r["throughput"][i][path]["steps_per_s"] for r in runs]))
                for path in ("nmp_jax", "lax_scan_vmap")
            }
        grad = {}
        for i, g in enumerate(runs[0]["gradient"]):
            grad[_case_label(g)] = {
                "batch": g["batch"], "loss": loss_label(g), "scheme": ck_label(g),
                "ratio": float(np.median([r["gradient"][i]["ratio"] for r in runs])),
                "gradient_s": float(np.median([r["gradient"][i]["gradient"]["median_s"] for r in runs])),
                "forward_s": float(np.median([r["gradient"][i]["forward"]["median_s"] for r in runs])),
            }  # fmt: skip
        out[name] = {
            "single_s": float(np.median([r["single_run"]["median_s"] for r in runs])),
            "throughput": tp,
            "gradient": grad,
            "processes": len(runs),
        }
    return out


def targets(res: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets, each with the measured number and met / not met."""
    out = []
    lat = res.get("latency", {})
    tp64 = res.get("throughput_float64")
    numpy_rate = lat.get("numpy_rk4", {}).get("steps_per_s")

    def add(name: str, measured: str, met: bool | None) -> None:
        out.append({"target": name, "measured": measured, "met": met})

    # with one pool thread (the command line's default): the comparison's own numbers
    one = (pool_summary(res.get("pool")) or {}).get("one_thread")
    ours = lat.get("nmp_jax", {}).get("median_s")
    one_s = one["single_s"] if one else None
    add(
        "warm single run of the 90 s example <= 20 ms",
        (f"{_ms(ours)} ms" if ours else "not measured")
        + (f"; one pool thread: {_ms(one_s)} ms" if one_s else ""),
        (ours <= 0.020 or bool(one_s and one_s <= 0.020)) if ours else None,
    )
    r = _row(tp64, 1024)
    rate = r["nmp_jax"]["steps_per_s"] if r else None
    one_rate = one["throughput"].get(1024, {}).get("nmp_jax") if one else None
    c_rate = r["nmp_jax_chunked"]["steps_per_s"] if r and "nmp_jax_chunked" in r else None
    shd = res.get("throughput_sharded")
    sr = _row(shd, 1024)
    s_rate = sr["steps_per_s"] if sr else None
    sc_rate = sr["chunked"]["steps_per_s"] if sr and "chunked" in sr else None
    add(
        "batch 1024 float64 >= 5 million simulated steps/s",
        (f"{_fmt(rate)} steps/s" if rate else "not measured")
        + (f"; one pool thread: {_fmt(one_rate)}" if one_rate else "")
        + (f"; chunked_vmap (256): {_fmt(c_rate)}" if c_rate else "")
        + (f"; sharded over {shd['devices']} host devices: {_fmt(s_rate)}" if s_rate else "")
        + (f", chunked: {_fmt(sc_rate)}" if sc_rate else ""),
        any(v is not None and v >= 5e6 for v in (rate, one_rate, c_rate, s_rate, sc_rate))
        if rate
        else None,
    )
    if tp64 and numpy_rate:
        big = [row for row in tp64["rows"] if row["batch"] >= 1024]
        if big:
            best = max(big, key=_ours_rate)
            x = _ours_rate(best) / numpy_rate
            at1024 = _row(tp64, 1024)
            x1024 = _ours_rate(at1024) / numpy_rate if at1024 else None
            sharded = [r for r in (shd or {}).get("rows", []) if r["batch"] >= 1024]
            xs = max((_sharded_rate(r) for r in sharded), default=0.0) / numpy_rate
            add(
                ">= 1000x the NumPy loop per simulated step at batch >= 1024",
                f"{_fmt(x1024)}x at batch 1024 (the faster of vmap and chunked_vmap); best "
                f"{_fmt(x)}x (batch {best['batch']})"
                + (
                    f"; sharded over {shd['devices']} host devices: best {_fmt(xs)}x"
                    if sharded
                    else ""
                ),
                max(x, xs) >= 1000,
            )
        else:
            add(">= 1000x the NumPy loop per simulated step at batch >= 1024", "not measured", None)
    else:
        add(">= 1000x the NumPy loop per simulated step at batch >= 1024", "not measured", None)
    ratios = []
    if "median_s" in lat.get("lax_scan", {}) and ours:
        mine = lat.get("nmp_jax_interleaved_with_lax_scan", {}).get("median_s", ours)
        ratios.append(("single run", mine / lat["lax_scan"]["median_s"]))
    for row in (tp64 or {}).get("rows", []):
        _, sc = _best_scan(row)
        ratios.append((f"batch {row['batch']}", row["nmp_jax"]["median_s"] / sc["median_s"]))
    if ratios:
        worst = max(ratios, key=lambda kv: kv[1])
        single = dict(ratios).get("single run")
        add(
            "our path within 1.5x of the hand-written scan (time ratio, float64)",
            f"single run {_fmt(single)}x; worst {_fmt(worst[1])}x ({worst[0]})",
            worst[1] <= 1.5,
        )
    grad = res.get("gradient", {}).get("cost", {}).get("rows", [])
    if grad:
        cases = [(loss_label(g), ck_label(g), "default pool", g["ratio"]) for g in grad]
        if one:
            cases += [(g.get("loss", loss_label(g)), g["scheme"], "one pool thread", g["ratio"])
                      for g in one["gradient"].values()]  # fmt: skip
        # a user picks the scheme and the pool: the best of each loss (one run, batch 64
        # mean, batch 64 CVaR)
        best: dict[str, tuple] = {}
        for c in cases:
            if c[0] not in best or c[3] < best[c[0]][3]:
                best[c[0]] = c
        parts = [
            f"{loss}: best {_fmt(r)}x ({scheme}, {pool})"
            for loss, scheme, pool, r in (
                best[k] for k in sorted(best, key=lambda k: (k != "single run", k))
            )
        ]
        parts += [f"{_fmt(r)}x ({loss}, {scheme}, {pool})"
                  for loss, scheme, pool, r in cases]  # fmt: skip
        add("gradient <= 4x forward", "; ".join(parts), all(c[3] <= 4 for c in best.values()))
    mem = res.get("memory", {}).get("rows", [])
    schemes: dict[str, list] = {}
    for m in mem:
        # every step stored grows linearly by construction: the bounded schemes only
        if m.get("checkpoints") is not None or m.get("mode") == "forward":
            schemes.setdefault(ck_label(m), []).append(m)
    for label, rows in schemes.items():
        rows = sorted(rows, key=lambda m: m["t1"])
        if len(rows) < 2:
            continue
        a, b = rows[0], rows[-1]
        growth = {}
        for key, get in (
            ("XLA temp", lambda m: m["xla"].get("temp_size_mib")),
            ("RSS run increment", lambda m: m["rss_peak_mib"] - m["rss_after_compile_mib"]),
        ):
            ma, mb = get(a), get(b)
            if ma and mb and ma > 1e-3 and mb > 1e-3:
                growth[key] = math.log(mb / ma) / math.log(b["t1"] / a["t1"])
        text = ", ".join(f"{k} grows as T^{v:.2f}" for k, v in growth.items())
        add(
            f"gradient memory sublinear in horizon ({label}, {a['t1']:g} -> {b['t1']:g} s)",
            text or "not measured",
            all(v < 1 for v in growth.values()) if growth else None,
        )
        # issue #4: peak memory of the 900 s gradient at most 2x the 90 s one
        ta, tb = a["xla"].get("temp_size_mib"), b["xla"].get("temp_size_mib")
        temp = tb / ta if ta and tb else None
        rss = b["rss_peak_mib"] / a["rss_peak_mib"]
        add(
            f"peak gradient memory at {b['t1']:g} s <= 2x that at {a['t1']:g} s ({label})",
            f"peak RSS {_fmt(rss)}x; XLA temp buffers {_fmt(temp)}x",
            rss <= 2 and (temp is None or temp <= 2),
        )
    if not schemes:
        why = "--quick: skipped" if res.get("quick") else "not in this run's sections"
        add("gradient memory sublinear in horizon", f"not measured ({why})", None)
    # issue #3: 10,000 paired runs of the 90 s example in under 2 minutes, memory flat in n
    big = [r for r in res.get("sweep_n", []) if r["paired_runs"] >= 10_000 and r["t1"] == 90]
    if big:
        r = big[-1]
        add(
            "10,000 paired sweep runs of the 90 s example in < 2 min (1 device)",
            f"{r['paired_runs']:,} paired runs in {r['wall_s']:.0f} s, compile included",
            r["wall_s"] / r["paired_runs"] * 10_000 < 120,
        )
    rss = [r["peak_rss_mib"] for r in res.get("sweep_n", [])]
    if len(rss) >= 2:
        ns = [r["paired_runs"] for r in res["sweep_n"]]
        add(
            "sweep peak memory independent of n",
            f"peak RSS {min(rss):.0f}-{max(rss):.0f} MiB for n = {min(ns):,}-{max(ns):,}",
            max(rss) <= 1.25 * min(rss),
        )
    return out


def markdown(res: dict[str, Any]) -> str:
    """The whole table, as markdown."""
    m = res["machine"]
    cpu = m["cpu"]
    peak = cpu["peak_gflops"]
    v = m["versions"]
    L: list[str] = []
    run = "--quick run" if res["quick"] else "full run"
    if res.get("sections_run"):
        run = f"full settings, sections {', '.join(res['sections_run'])} only"
    L.append(f"# nmp_jax benchmarks ({run})")
    L.append("")
    L.append(
        f"CPU: {cpu['model']}, {cpu['cores']} cores ({cpu['logical_cpus']} logical), "
        f"{_fmt(cpu['clock_mhz'])} MHz nominal, {cpu['vector_bits']}-bit vectors, FMA: {_fmt(cpu['fma'])}, "
        f"{cpu.get('hypervisor') or 'bare metal'} guest. Peak = cores x GHz x (vector bits / 64) x 2 (FMA) x "
        f"{cpu['fma_units_assumed']} FMA units (assumed) = {_fmt(peak['float64'])} GFLOP/s float64, "
        f"{_fmt(peak['float32'])} GFLOP/s float32 ({_fmt(peak['float64_one_core'])} / {_fmt(peak['float32_one_core'])} per core)."
    )
    L.append(
        "Versions: "
        + ", ".join(f"{k} {val}" for k, val in v.items() if val)
        + f". nmp_jax commit {m.get('git', {}).get('commit', '?')}"
        + (" (nmp_jax/ modified)" if m.get("git", {}).get("nmp_jax_modified") else "")
        + "."
    )
    L.append(
        f"Load average at start: {', '.join(f'{x:.2f}' for x in m['load_average'] or [])}; at end: "
        f"{', '.join(f'{x:.2f}' for x in res.get('load_average_end') or [])}. The machine is shared: "
        "compare ratios (measured in the same run, interleaved), not absolute numbers across runs."
    )
    L.append(
        f"Timing: median of {res['settings']['repeats']} timed calls after one warm-up call (which compiles); "
        "two paths that are compared are timed interleaved. Compile time = first call - warm median."
    )
    L.append("")

    # agreement (absent when only other sections were run, without --merge)
    L.append("## Agreement with nmp_jax (checked before timing)")
    L.append("")
    rows = []
    for name, a in res.get("agreement", {}).items():
        rows.append(
            [
                name,
                a["against"],
                _fmt(a["worst"]),
                _fmt(a["tolerance"]),
                "yes" if a["agrees"] else "**NO**",
            ]
        )
    L += _table(["baseline", "against", "max abs diff", "tolerance", "agrees"], rows)
    ivp = res.get("agreement", {}).get("solve_ivp", {}).get("vs_nmp_jax_rk4_Ts")
    if ivp:
        L.append("")
        L.append(
            f"For information, the exact solutions (solve_ivp, python-control) differ from nmp_jax's fixed-step "
            f"rk4 at Ts = 0.01 by up to {_fmt(max(ivp.values()))} (solve_ivp) and "
            f"{_fmt(max(res['agreement']['python_control']['vs_nmp_jax_rk4_Ts'].values()))} (python-control): "
            "RK4's own error, which at the square wave's jumps is first order (the jump falls on a sample "
            "instant, where RK4's last stage already sees the new level)."
        )
    L.append("")
    L.append(f"python-control cannot express: {PYTHON_CONTROL_CANNOT_EXPRESS}")
    L.append("")

    # latency
    lat = res.get("latency")
    if lat:
        L.append(
            f"## Single run: the 90 s example, Ts = 0.01 ({lat['sample_intervals']:,} sample intervals, float64)"
        )
        L.append("")
        L.append(lat["note"] + ".")
        L.append("")
        ours = lat["nmp_jax"]["median_s"]
        rows = []
        order = [
            "nmp_jax",
            "nmp_jax_run_with_build",
            "nmp_jax_full_trace",
            "lax_scan",
            "numpy_rk4",
            "solve_ivp",
            "nmp_jax_nominal",
            "python_control",
        ]
        for name in order:
            if name not in lat:
                continue
            e = lat[name]
            if "skipped" in e:
                rows.append([name, "-", "skipped: " + e["skipped"], "-", "-", "-"])
                continue
            t90 = e.get("median_s_90s_extrapolated", e["median_s"])
            if name == "python_control":
                base = lat["nmp_jax_nominal"]["median_s_90s_extrapolated"]
            elif name == "lax_scan" and "nmp_jax_interleaved_with_lax_scan" in lat:
                base = lat["nmp_jax_interleaved_with_lax_scan"]["median_s"]
            else:
                base = ours
            note = (
                f" (timed over {e['timed_t1']:g} s, scaled to 90 s)"
                if "timed_t1" in e and e["timed_t1"] != 90
                else ""
            )
            rows.append(
                [
                    name + note,
                    _fmt(e.get("compile_s")),
                    _ms(t90),
                    _fmt(e["steps_per_s"]),
                    _fmt(t90 / base),
                    _ms(e.get("min_s_90s_extrapolated", e.get("min_s"))),
                ]
            )
        L += _table(
            ["path", "compile (s)", "warm median (ms)", "steps/s", "time / nmp_jax's", "min (ms)"],
            rows,
        )
        L.append("")
        L.append(
            "`python_control` is compared with `nmp_jax_nominal` (the same nominal loop), the others with `nmp_jax`."
        )
        L.append("")

    # throughput
    t64, t32 = res.get("throughput_float64"), res.get("throughput_float32")
    numpy_rate = (lat or {}).get("numpy_rk4", {}).get("steps_per_s")
    L.append("## Batch throughput (simulated steps/s = sample intervals x runs)")
    L.append("")
    L.append(
        "A batch = `jax.vmap` over the command amplitude and the plant coefficient `z1_z1` of one built loop "
        "(`nj.simulate`, save_every = number of samples). Each timed call simulates about "
        f"{res['settings']['throughput_steps']:,} steps (100 to 9000 intervals per run). `scan` = the hand-written "
        "lax.scan (vmap: the same batching as ours; batch-last: a structure-of-arrays layout, no vmap); "
        "`ours/scan` = time ratio against the faster scan; `x NumPy` = our rate over the NumPy loop's (one run)."
    )
    L.append("")
    batches = sorted({r["batch"] for tp in (t64, t32) if tp for r in tp["rows"]})
    rows = []
    for b in batches:
        row: list[Any] = [b]
        for tp in (t64, t32):
            r = _row(tp, b)
            if r is None:
                row += ["-", "-", "-"] + (["-", "-"] if tp is t64 else [])
                continue
            name, sc = _best_scan(r)
            ratio = r["nmp_jax"]["median_s"] / sc["median_s"]
            row.append(_fmt(r["nmp_jax"]["steps_per_s"]))
            if tp is t64:
                ch = r.get("nmp_jax_chunked")
                row.append(_fmt(ch["steps_per_s"]) if ch else "-")
            row += [f"{_fmt(sc['steps_per_s'])} ({name.replace('lax_scan_', '')})", _fmt(ratio)]
            if tp is t64:
                row.append(_fmt(_ours_rate(r) / numpy_rate) if numpy_rate else "-")
        rows.append(row)
    L += _table(
        [
            "batch",
            "f64 ours",
            "f64 ours, chunked",
            "f64 scan",
            "f64 ours/scan",
            "f64 x NumPy",
            "f32 ours",
            "f32 scan",
            "f32 ours/scan",
        ],
        rows,
    )
    L.append("")
    L.append(
        "`chunked` = `nj.chunked_vmap(one, chunk_size=256)`: the same batch a `lax.map` over "
        "strided chunks of 256 runs, each a `vmap`, so each chunk's arrays stay in cache "
        "(batches >= 512); `x NumPy` uses the faster of the two."
    )
    L.append("")
    comp = []
    for label, tp in (("f64", t64), ("f32", t32)):
        for r in (tp or {}).get("rows", []):
            comp.append(f"{label} batch {r['batch']}: {_fmt(r['nmp_jax']['compile_s'])} s")
    if comp:
        L.append("Compile time of our batched path: " + "; ".join(comp) + ".")
        L.append("")
    if (t64 or t32) and all(r["agrees"] for tp in (t64, t32) if tp for r in tp["rows"]):
        L.append(
            "Every batch agreed with the scan before timing (per-run ISE, rel. 1e-9 in f64; 2e-2 in f32, where two programs drift apart by roundoff over thousands of steps)."
        )
    elif t64 or t32:
        L.append("**Some batches disagreed with the scan** (see throughput_*.json).")
    else:
        L.append("Not measured in this run (`--only` without `throughput`).")
    L.append("")
    shd = res.get("throughput_sharded")
    if shd and shd.get("rows"):
        L.append(
            f"### The batch sharded over {shd['devices']} host devices (float64, a fresh process)"
        )
        L.append("")
        rows = []
        for r in shd["rows"]:
            one = _row(t64, r["batch"])
            rate1 = one["nmp_jax"]["steps_per_s"] if one else None
            ch = r.get("chunked")
            rows.append([
                f"{r['batch']:,}", _fmt(r["steps_per_s"]),
                _fmt(ch["steps_per_s"]) if ch else "-",
                _fmt(r["steps_per_s"] / rate1) if rate1 else "-",
                _fmt(_sharded_rate(r) / numpy_rate) if numpy_rate else "-",
                "; ".join(
                    _fmt(x["agreement_rel_sum_e2"]) + (" ok" if x["agrees"] else " **DISAGREES**")
                    for x in (r, ch) if x
                ),
            ])  # fmt: skip
        per = shd.get("chunk_per_device", 256)
        L += _table(
            [
                "batch", "steps/s (vmap)", f"steps/s (chunked, {per}/device)",
                "vmap vs one device", "x NumPy", "vs unsharded (rel. ISE: vmap; chunked)",
            ],
            rows,
        )  # fmt: skip
        L.append("")
        L.append(
            "`XLA_FLAGS=--xla_force_host_platform_device_count=2`; the batch axis of the same "
            "`jit(vmap(simulate))` sharded over a 1-D mesh, so each device runs its share on "
            "its own thread (medians; `vs one device` against the table above). `chunked`: "
            f"`chunked_vmap` with {per} runs per device in a chunk (batches >= {2 * per * shd['devices']}), "
            "whose strided chunks keep the sharding; `x NumPy` uses the faster. Agreement with the "
            "unsharded `vmap`: sharded `vmap` bit for bit (tolerance 1e-12); chunked to 1e-9, as "
            "against the scan (another vectorisation, whose roundoff grows over the run)."
        )
        L.append("")

    # gradient
    g = res.get("gradient", {})
    if g.get("cost"):
        L.append("## Gradient cost (tuning F, G, k through `nmp_jax._tune.Objective`)")
        L.append("")
        rows = []
        for r in g["cost"]["rows"]:
            rows.append([
                loss_label(r), ck_label(r), f"{r['t1']:g}",
                _ms(r["forward"]["median_s"]), _ms(r["gradient"]["median_s"]), _fmt(r["ratio"]),
                _fmt(r["forward"]["compile_s"]), _fmt(r["gradient"]["compile_s"]), _fmt(r["gradient_finite"]),
            ])  # fmt: skip
        L += _table(
            [
                "loss",
                "checkpoints",
                "t1 (s)",
                "forward (ms)",
                "value+grad (ms)",
                "ratio",
                "fwd compile (s)",
                "grad compile (s)",
                "finite",
            ],
            rows,
        )
        L.append("")
    mem_rows = res.get("memory", {}).get("rows", [])
    if mem_rows:
        L.append("## Gradient memory against horizon (single run, a fresh process each)")
        L.append("")
        rows = []
        for r in sorted(mem_rows, key=lambda r: (ck_label(r), r["t1"])):
            rows.append([
                f"{r['t1']:g}", ck_label(r), _fmt(r["xla"].get("temp_size_mib")),
                _fmt(r["rss_peak_mib"]), _fmt(r["rss_after_compile_mib"] - r["rss_before_compile_mib"]),
                _fmt(r["rss_peak_mib"] - r["rss_after_compile_mib"]), _fmt(r["gradient_s"]),
            ])  # fmt: skip
        L += _table(
            [
                "t1 (s)",
                "checkpoints",
                "XLA temp buffers (MiB)",
                "peak RSS (MiB)",
                "compile's RSS growth (MiB)",
                "run's RSS growth past compile (MiB)",
                "gradient (s)",
            ],
            rows,
        )
        L.append("")
        L.append(
            "XLA temp buffers: what the compiled gradient allocates to run (grows with the horizon "
            "unless checkpointed). RSS: peak RSS (VmHWM) of the fresh process; the compile's own memory is "
            "a horizon-independent offset, so the run's growth past it is shown apart."
        )
        L.append("")

    # sweep
    sw = res.get("sweep")
    if sw:
        L.append(
            "## Sweep throughput (`nmp_jax._sweep.sweep`, NN + nominal paired runs, default perturbations)"
        )
        L.append("")
        base = sw[0]["paired_runs_per_s"]
        rows = [
            [r["devices"], f"{r['t1']:g}", r["chunk"], _fmt(r["paired_runs_per_s"]), _fmt(r["paired_runs_per_s_at_90s"]),
             _fmt(r["steps_per_s"]), _fmt(r["paired_runs_per_s"] / base), _fmt(r["first_chunk_s_incl_compile"])]
            for r in sw
        ]  # fmt: skip
        L += _table(
            [
                "host devices",
                "t1 (s)",
                "chunk",
                "paired runs/s",
                "paired runs/s scaled to 90 s",
                "steps/s",
                "vs 1 device",
                "first chunk incl. compile (s)",
            ],
            rows,
        )
        L.append("")
        L.append(
            "Steady state from the chunk files' write times (the first chunk carries the compile). Each worker process compiles once, in its first chunk."
        )
        L.append("")
    swn = res.get("sweep_n")
    if swn:
        L.append(
            "### Sweep throughput and peak memory against n (1 host device, a fresh process each)"
        )
        L.append("")
        rows = [
            [r["paired_runs"], f"{r['t1']:g}", r["chunk"], _fmt(r["paired_runs_per_s"]),
             _fmt(r["paired_runs_per_s_incl_compile"]), _fmt(r["wall_s"]), _fmt(r["peak_rss_mib"])]
            for r in swn
        ]  # fmt: skip
        L += _table(
            ["paired runs n", "t1 (s)", "chunk", "paired runs/s (steady)",
             "paired runs/s incl. compile", "wall (s)", "peak RSS (MiB)"],
            rows,
        )  # fmt: skip
        L.append("")
        L.append(
            "Steady rate: from the chunk files' write times, excluding the first chunk (which carries the compile). Peak RSS: the process's VmHWM, traces and per-run metrics of all n included."
        )
        L.append("")

    # thread pool
    ps = pool_summary(res.get("pool"))
    if ps and "default" in ps and "one_thread" in ps:
        d, o = ps["default"], ps["one_thread"]
        L.append(
            "## XLA:CPU's intra-op thread pool: the default (one thread per core) against one "
            "thread (`PJRT_NPROC=1`, the command line's default)"
        )
        L.append("")
        rows = [["warm single run, 90 s (ms)", _ms(d["single_s"]), _ms(o["single_s"]),
                 _fmt(d["single_s"] / o["single_s"])]]  # fmt: skip
        for b, paths in d["throughput"].items():
            for path, rate in paths.items():
                r1 = o["throughput"][b][path]
                rows.append(
                    [f"batch {b:,}, {path} (steps/s)", _fmt(rate), _fmt(r1), _fmt(r1 / rate)]
                )
        for k, g in d["gradient"].items():
            g1 = o["gradient"][k]
            rows.append([f"gradient ({k}): value+grad (ms)", _ms(g["gradient_s"]),
                         _ms(g1["gradient_s"]), _fmt(g["gradient_s"] / g1["gradient_s"])])  # fmt: skip
            rows.append([f"gradient ({k}): / forward", f"{_fmt(g['ratio'])}x",
                         f"{_fmt(g1['ratio'])}x", "-"])  # fmt: skip
        L += _table(["measurement", "default pool", "one thread", "speed-up with one thread"], rows)
        L.append("")
        L.append(
            f"Medians over {o['processes']} fresh process(es) per setting, run alternately "
            f"({res['pool']['cpu_count']} cores). The pool is sized when JAX starts, so each "
            "setting needs its own process; gradients at the gradient section's horizon."
        )
        L.append("")

    # roofline
    fl = res.get("flops")
    if fl:
        L.append("## FLOPs and roofline")
        L.append("")
        h = fl["hand"]
        xs, xn = fl["xla_lax_scan_interval"], fl.get("xla_nmp_jax_step", {})
        L.append(
            f"One simulated step (state of {h['state_size']} numbers): {h['per_step']:,} flops counted by hand "
            f"({h['per_rhs']:,} per right-hand side x 4, RK4 combinations, sample-instant signals, divergence check; "
            f"{h['exp_per_step']} exp); XLA's cost analysis of the compiled step: {_fmt(xs['flops'])} (scan), "
            f"{_fmt(xn.get('flops'))} (nmp_jax's lowered interval; full run only) flops, {_fmt(xs.get('transcendentals'))} transcendentals (XLA counts every "
            "elementwise op, selects and compares included, and work duplicated into several fusions)."
        )
        L.append("")
        rows = []
        for label, rate, pk in fl.get("achieved", []):
            rows.append(
                [
                    label,
                    _fmt(rate),
                    _fmt(rate * h["per_step"] / 1e9),
                    _fmt(pk),
                    f"{100 * rate * h['per_step'] / 1e9 / pk:.2g} %",
                ]
            )
        L += _table(["path", "steps/s", "GFLOP/s (hand count)", "peak GFLOP/s", "of peak"], rows)
        L.append("")

    # profile
    pr = res.get("profile")
    if pr:
        L.append(
            "## Where a step's time goes (XLA kernels, from `jax.profiler` traces and the optimised HLO)"
        )
        L.append("")
        rows = []
        for name, p in pr.items():
            if "error" in p:
                continue
            top = ", ".join(f"{k} {v:.3g}" for k, v in list(p["top_kinds_us_per_step"].items())[:4])
            rows.append(
                [
                    name,
                    _fmt(p["kernels_per_step"]),
                    _fmt(p["hlo"]["executed_ops"].get("dot", 0)),
                    _fmt(p["kernel_time_us_per_step"]),
                    top,
                ]
            )
        L += _table(
            [
                "program",
                "kernels / step",
                "dot kernels in module",
                "traced kernel time / step (us)",
                "top kernel kinds (us / step, traced)",
            ],
            rows,
        )
        L.append("")
        L.append(
            "Traced kernel times include the profiler's own per-kernel overhead; counts are exact."
        )
        L.append("")

    # targets
    L.append("## Targets (reported, not asserted)")
    L.append("")
    rows = [
        [
            t["target"],
            t["measured"],
            "-" if t["met"] is None else ("met" if t["met"] else "**not met**"),
        ]
        for t in res["targets"]
    ]
    L += _table(["target", "measured", "status"], rows)
    L.append("")
    return "\n".join(L)


def plot_throughput(res: dict[str, Any], path: Path) -> None:
    """Steps/s against batch size, both precisions, ours and the scan; NumPy and the
    5 M steps/s target as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    styles = {"float64": "-", "float32": "--"}
    for key in ("throughput_float64", "throughput_float32"):
        tp = res.get(key)
        if not tp:
            continue
        dt = key.split("_")[1]
        bs = [r["batch"] for r in tp["rows"]]
        ax.plot(
            bs,
            [r["nmp_jax"]["steps_per_s"] for r in tp["rows"]],
            styles[dt],
            marker="o",
            color="C0",
            label=f"nmp_jax {dt}",
        )
        ch = [r for r in tp["rows"] if "nmp_jax_chunked" in r]
        if ch:
            ax.plot([r["batch"] for r in ch], [r["nmp_jax_chunked"]["steps_per_s"] for r in ch],
                    styles[dt], marker="^", color="C3", label=f"nmp_jax chunked_vmap {dt}")  # fmt: skip
        for name, color in (("lax_scan_vmap", "C1"), ("lax_scan_batch_last", "C2")):
            if all(name in r for r in tp["rows"]):
                ax.plot(bs, [r[name]["steps_per_s"] for r in tp["rows"]], styles[dt], marker="s", color=color,
                        label=f"{name.replace('_', ' ')} {dt}", alpha=0.8)  # fmt: skip
    numpy_rate = res.get("latency", {}).get("numpy_rk4", {}).get("steps_per_s")
    if numpy_rate:
        ax.axhline(numpy_rate, color="k", ls=":", label="NumPy RK4 loop (one run)")
    ax.axhline(5e6, color="r", ls=":", label="target at batch 1024: 5 M steps/s")
    ax.set_xscale("log", base=4)
    ax.set_yscale("log")
    ax.set_xlabel("batch size (runs)")
    ax.set_ylabel("simulated steps / s")
    ax.set_title("Batch throughput, the 90 s example's loop (RK4, Ts = 0.01)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
