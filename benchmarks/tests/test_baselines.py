"""The baselines simulate the same loop as nmp_jax (no timing here).

Run with ``pytest benchmarks/tests`` (the project's default ``testpaths`` is ``tests``).
Short horizons keep each check to a few seconds of compile plus run.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import nmp_jax as nj  # noqa: E402
from benchmarks import baselines as B  # noqa: E402
from benchmarks import report  # noqa: E402
from benchmarks.measure import hand_flops, max_abs_diff  # noqa: E402
from nmp_jax._sweep import nominal_scenario  # noqa: E402

T1 = 10.5  # s: the ring buffer (41 samples) wraps many times, and the square wave
# switches at 10 s, on a step's end (its left limit there, README "Semantics")


def _scenario(t1: float = T1, **sim) -> nj.Scenario:
    sc = nj.Scenario()
    return dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, t1=t1, **sim))


@pytest.fixture(scope="module")
def example():
    sc = _scenario()
    loop = nj.build(sc)
    return sc, loop, B.LoopData.from_loop(loop), nj.simulate(loop, sc.simulation)


def test_numpy_rk4_matches_nmp_jax_rk4(example):
    sc, loop, d, ref = example
    run = B.numpy_rk4(d, T1)
    for name in ("y", "y_ref", "u", "u_nn"):
        assert max_abs_diff(getattr(ref, name), getattr(run, name)) < 1e-10, name
    assert max_abs_diff(ref.M_final, run.M_final) < 1e-10
    assert max_abs_diff(ref.N_final, run.N_final) < 1e-10


def test_scan_matches_nmp_jax_rk4_single_and_batched(example):
    sc, loop, d, ref = example
    p = B.scan_params(d, jnp.float64)
    out = jax.jit(B.ScanLoop(d, T1, record=True))(p)
    for name in ("y", "y_ref", "u", "u_nn", "M_final", "N_final"):
        assert max_abs_diff(getattr(ref, name), out[name]) < 1e-10, name
    # a batch in both layouts gives the same per-run ISE; run 1 is the example itself
    sl = B.ScanLoop(d, T1, record=False)
    amps = jnp.array([0.5, 1.0, 2.0])
    z11 = jnp.array([0.8, 0.9, 1.0])
    last = jax.jit(lambda p, a, z: sl.batched(p, a, z)["sum_e2"])(p, amps, z11)
    one = lambda a, z: sl(p._replace(amplitude=a, plant=p.plant.at[4].set(z)))["sum_e2"]
    first = jax.jit(jax.vmap(one))(amps, z11)
    np.testing.assert_allclose(np.asarray(last), np.asarray(first), rtol=1e-12)
    assert float(first[1]) == pytest.approx(float(ref.metrics.sum_e2), rel=1e-12)


def test_solve_ivp_matches_accurate_nmp_jax(example):
    sc, loop, d, _ = example
    t1 = 0.3
    acc = _scenario(t1, solver="dopri5", adaptive=True, rtol=1e-10, atol=1e-12)
    ref = nj.simulate(loop, acc.simulation)
    run = B.solve_ivp_loop(d, t1, rtol=1e-10, atol=1e-12)
    for name in ("y", "u", "u_nn"):
        assert max_abs_diff(getattr(ref, name), getattr(run, name)) < 1e-7, name


def test_python_control_matches_nominal_loop():
    pytest.importorskip("control")
    nom = nominal_scenario(_scenario(T1, solver="dopri5", adaptive=True, rtol=1e-10, atol=1e-12))
    ref = nj.run(nom)
    pc = B.python_control_nominal(nom, T1, rtol=1e-10, atol=1e-12)
    for name in ("y", "y_ref", "u"):
        assert max_abs_diff(getattr(ref, name), pc[name]) < 1e-7, name
    assert "ring buffer" in B.PYTHON_CONTROL_CANNOT_EXPRESS


def test_loop_data_refuses_what_the_baselines_do_not_implement():
    sc = _scenario()
    sc = dataclasses.replace(sc, disturbance=dataclasses.replace(sc.disturbance, saturation=1.0))
    with pytest.raises(NotImplementedError):
        B.LoopData.from_loop(nj.build(sc))


def test_hand_flop_count_adds_up(example):
    _, _, d, _ = example
    h = hand_flops(d)
    assert h["state_size"] == 87
    assert h["per_step"] == sum(h["step_breakdown"].values())
    assert h["per_rhs"] == sum(h["rhs_breakdown"].values())
    assert 4000 < h["per_step"] < 8000


def test_targets_report_missing_sections_as_not_measured():
    res = {"latency": {"nmp_jax": {"median_s": 0.05}}}
    rows = {t["target"]: t for t in report.targets(res)}
    assert rows["warm single run of the 90 s example <= 20 ms"]["met"] is False
    assert all(t["met"] is None for k, t in rows.items() if "single run" not in k)


def test_gradient_and_memory_sections_keep_separate_files(tmp_path):
    """``--only gradient --merge`` must not drop the memory rows (nor the reverse): the
    sections have their own files, and an older gradient.json holding both is split."""
    import json

    from benchmarks.__main__ import _merge_saved

    cost = {"rows": [{"batch": 0, "checkpoints": None, "ratio": 3.0}]}
    mem = [{"t1": 90.0, "checkpoints": 64}]
    (tmp_path / "gradient.json").write_text(json.dumps({"cost": cost, "memory": mem}))
    res: dict = {}
    _merge_saved(res, tmp_path)
    assert res["gradient"] == {"cost": cost} and res["memory"] == {"rows": mem}
    # a fresh gradient section with a saved memory.json: both kept
    (tmp_path / "memory.json").write_text(json.dumps({"rows": mem}))
    res = {"gradient": {"cost": {"rows": []}}}
    _merge_saved(res, tmp_path)
    assert res["gradient"] == {"cost": {"rows": []}} and res["memory"] == {"rows": mem}


def test_a_partial_run_names_its_sections_and_claims_nothing_it_did_not_measure():
    # `--only gradient`: the title names the section, the throughput paragraph says it
    # was not measured (not that batches disagreed), and so does the memory target
    from pathlib import Path

    from benchmarks import suite
    from benchmarks.__main__ import _partial_sections
    from benchmarks.machine import machine_info

    res = {
        "quick": False,
        "settings": dataclasses.asdict(suite.Settings.make(False)),
        "machine": machine_info(Path(__file__).resolve().parents[2]),
        "gradient": {"cost": {"rows": []}},
        "load_average_end": [0.0, 0.0, 0.0],
    }
    res["sections_run"] = _partial_sections(res)
    res["targets"] = report.targets(res)
    table = report.markdown(res)
    assert table.splitlines()[0] == "# nmp_jax benchmarks (full settings, sections gradient only)"
    assert "disagreed" not in table and "Not measured in this run" in table
    assert "not measured (not in this run's sections)" in table
    # every section, or --quick: no list (the title says full or --quick run)
    keys = "agreement latency flops throughput_float64 gradient memory sweep pool profile"
    every = dict.fromkeys(keys.split(), {})
    assert _partial_sections({"quick": False, **every}) is None
    assert _partial_sections({**res, "quick": True}) is None
