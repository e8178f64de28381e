"""Monte Carlo sweeps: invariance to chunking and sharding, resume after a kill,
divergence accounting, and the plant-equals-model check."""

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import assert_same_runs, assert_same_summary

import nmp_jax as nj
from nmp_jax._sweep import Perturbation, _draw, draw_varies, summarize, sweep, wilson_interval

SHORT_TOML = """
[simulation]
t1 = 2.0
[network]
hidden = 4
"""


def short_scenario(t1=2.0):
    sc = nj.loads_scenario(SHORT_TOML)
    return dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, t1=t1))


PERTS = [
    Perturbation("plant.*", "uniform", relative=0.2),
    Perturbation("command.amplitude", "uniform", low=0.5, high=2.0),
]


@pytest.fixture(scope="module")
def reference_sweep():
    return sweep(short_scenario(), PERTS, n=12, key=3, chunk_size=12, progress=False)


def test_chunked_equals_one_chunk(reference_sweep):
    chunked = sweep(short_scenario(), PERTS, n=12, key=3, chunk_size=5, progress=False)
    assert_same_runs(chunked.runs, reference_sweep.runs, rtol=1e-12)


def test_draws_follow_the_perturbations(reference_sweep):
    runs = reference_sweep.runs
    names = reference_sweep.plan.param_names
    nominal = nj.CDC2002Plant()
    for j, name in enumerate(names):
        v = runs["params"][:, j]
        if name == "command.amplitude":
            assert np.all((v >= 0.5) & (v <= 2.0))
        else:
            c = float(getattr(nominal, name.split(".")[1]))
            lo, hi = sorted([0.8 * c, 1.2 * c])
            assert np.all((v >= lo - 1e-12) & (v <= hi + 1e-12)), name
    # a re-simulation of one drawn run, built by hand, gives the same metrics
    i = 7
    sc = short_scenario()
    plant = nj.CDC2002Plant(
        **{
            n.split(".")[1]: float(runs["params"][i, j])
            for j, n in enumerate(names)
            if n.startswith("plant.")
        }
    )
    sc = dataclasses.replace(
        sc,
        plant=plant,
        command=nj.Command(amplitude=float(runs["params"][i, names.index("command.amplitude")])),
    )
    r = nj.run(sc)
    np.testing.assert_allclose(float(nj.tracking_rms(r)), runs["nn_rms_error"][i], rtol=1e-10)


def test_the_design_is_made_once_unless_a_perturbation_feeds_it(monkeypatch, reference_sweep):
    # plant and command draws leave the design as it is: the chunks take it as an
    # input, made once; the same runs as with every run designing its own loop
    assert nj._sweep._designs(short_scenario(), reference_sweep.plan) is not None
    monkeypatch.setattr(nj._sweep, "_designs", lambda *a: None)
    inside = sweep(short_scenario(), PERTS, n=12, key=3, chunk_size=12, progress=False)
    assert_same_runs(inside.runs, reference_sweep.runs, rtol=1e-12)


def test_a_perturbed_design_setting_is_designed_in_every_run():
    # the observer speed feeds the observer gain and P: each run designs its own loop,
    # as a single run of its drawn scenario does
    sc = short_scenario(1.0)
    perts = [Perturbation("observer.speed", "uniform", relative=0.3)]
    res = sweep(sc, perts, n=3, key=0, chunk_size=3, progress=False)
    assert res.plan.param_names == ("observer.speed",)
    speeds, rms = res.runs["params"][:, 0], res.runs["nn_rms_error"]
    assert np.ptp(speeds) > 0.3
    assert np.ptp(rms) > 1e-6 * np.max(rms)  # the speed matters within 1 s
    for i in (0, 2):
        drawn = dataclasses.replace(sc, observer=nj.ObserverConfig(speed=float(speeds[i])))
        np.testing.assert_allclose(float(nj.tracking_rms(nj.run(drawn))), rms[i], rtol=1e-10)


def _explicit_batch(sc):
    """A user's batch over a design parameter (the observer speed, so `assemble`'s
    Lyapunov solve is batched too) and the command amplitude."""
    import equinox as eqx
    import jax.numpy as jnp

    speeds = float(sc.observer.speed) * jnp.linspace(0.8, 1.2, 4)
    amps = jnp.linspace(0.5, 2.0, 4)
    at = lambda q: (q.observer.speed, q.command.amplitude)
    one = lambda s, a: nj.run(eqx.tree_at(at, sc, (s, a))).metrics.sum_e2
    return one, speeds, amps


def test_sharded_equals_unsharded(tmp_path, reference_sweep):
    # one fresh process with 2 host devices for both: the sweep's own sharding, and a
    # user's batch sharded on a mesh with explicit axes (`jax.make_mesh`'s default in
    # recent jax), which needs `_sharding`: chunked_vmap, whose chunks are each a vmap
    # of the sharded runs, so one compile covers both
    script = tmp_path / "sharded.py"
    script.write_text(
        "import jax, numpy as np, sys\n"
        "jax.config.update('jax_enable_x64', True)\n"
        "assert len(jax.devices()) == 2, jax.devices()\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        + "from test_sweep import short_scenario, PERTS, _explicit_batch\n"
        "import nmp_jax as nj\n"
        "from nmp_jax._sweep import sweep\n"
        "r = sweep(short_scenario(), PERTS, n=12, key=3, chunk_size=6, progress=False)\n"
        "np.savez(sys.argv[1], **r.runs)\n"
        "from jax.sharding import AxisType, NamedSharding, PartitionSpec as P\n"
        "mesh = jax.make_mesh((2,), ('b',), axis_types=(AxisType.Explicit,))\n"
        "one, speeds, amps = _explicit_batch(short_scenario(1.0))\n"
        "with jax.set_mesh(mesh):\n"
        "    args = jax.device_put((speeds, amps), NamedSharding(mesh, P('b')))\n"
        "    c = jax.jit(nj.chunked_vmap(one, chunk_size=2))(*args)\n"
        "    assert c.sharding.spec == P('b'), c.sharding\n"
        "np.save(sys.argv[2], np.asarray(c))\n"
    )
    # XLA's defaults, without the suite's compile flag (conftest): so this also checks
    # the flag's numbers against XLA's defaults, at 1e-12
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out, explicit = tmp_path / "sharded.npz", tmp_path / "explicit.npy"
    subprocess.run(
        [sys.executable, str(script), str(out), str(explicit)], check=True, env=env, timeout=600
    )
    with np.load(out) as f:
        assert_same_runs(dict(f), reference_sweep.runs, rtol=1e-12)
    one, speeds, amps = _explicit_batch(short_scenario(1.0))
    np.testing.assert_allclose(np.load(explicit), jax.vmap(one)(speeds, amps), rtol=1e-12)


DESIGN_DRAWS = [Perturbation("observer.speed", "uniform", low=2.0, high=4.0)]

SHARDED_DESIGNS = """
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)
assert len(jax.devices()) == 2, jax.devices()
sys.path.insert(0, sys.argv[2])
from test_sweep import short_scenario, DESIGN_DRAWS
from nmp_jax._sweep import sweep
runs = [sweep(short_scenario(0.5), DESIGN_DRAWS, n=16, key=k, progress=False).runs for k in range(3)]
np.savez(sys.argv[1], **{f"{k}_{i}": v for i, r in enumerate(runs) for k, v in r.items()})
"""


def test_a_sweep_whose_draws_feed_the_design_runs_on_two_devices(tmp_path):
    # each run's design inside the chunks' program deadlocked XLA:CPU when two CPU
    # devices ran it at once: 3 of 3 such processes hung with one pool thread, as the
    # command line sets it (found in session 22; the designs are now a program of
    # their own, on one device). The same runs as in one process with one device
    out = tmp_path / "designs.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", PJRT_NPROC="1")
    subprocess.run(
        [sys.executable, "-c", SHARDED_DESIGNS, str(out), str(Path(__file__).parent)],
        check=True, env=env, timeout=300,
    )  # fmt: skip
    with np.load(out) as f:
        for k in range(3):
            one = sweep(short_scenario(0.5), DESIGN_DRAWS, n=16, key=k, progress=False).runs
            sharded = {name: f[f"{name}_{k}"] for name in one}
            assert_same_runs(sharded, one, rtol=1e-12)


MULTI_PROCESS = """
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")
port, pid, out, toml = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
jax.distributed.initialize(f"localhost:{port}", num_processes=2, process_id=pid)
assert jax.device_count() == 2 and jax.local_device_count() == 1
import nmp_jax as nj
from nmp_jax._sweep import Perturbation, sweep
perts = [Perturbation("plant.*", "uniform", relative=0.2),
         Perturbation("command.amplitude", "uniform", low=0.5, high=2.0)]
r = sweep(nj.loads_scenario(toml), perts, n=12, key=3, chunk_size=12, out=out, progress=False)
np.savez(f"{out}/process_{pid}.npz", **r.runs)  # every process holds the whole result
"""


@pytest.mark.slow
def test_multi_process_sweep_equals_single_process(tmp_path, reference_sweep):
    # two JAX processes on this machine (jax.distributed, gloo collectives), one device
    # each: the chunk is sharded across processes and gathered in both. Slow (two fresh
    # processes compile the sweep); sharding across two devices of one process is
    # test_sharded_equals_unsharded
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = str(sock.getsockname()[1])
    # one device per process: this process's XLA_FLAGS (the suite's compile flag,
    # conftest) without a host device count
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env = dict(os.environ, XLA_FLAGS=" ".join(flags))
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", MULTI_PROCESS, port, str(pid), str(tmp_path), SHORT_TOML],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )
        for pid in (0, 1)
    ]  # fmt: skip
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err.decode()[-2000:]
    for name in ("runs.npz", "process_0.npz", "process_1.npz"):
        with np.load(tmp_path / name) as f:
            assert_same_runs(dict(f), reference_sweep.runs, rtol=1e-12)
    assert len(list((tmp_path / "chunks").glob("chunk_*.npz"))) == 1  # process 0 wrote it


def test_plant_equal_to_model_gives_zero_error():
    # Plant (27) with these coefficients is the design model (28) plus a decoupled z2.
    as_model = {
        "xi_z1": -1.0,
        "xi_z2": 0.0,
        "z1_z1": 1.0,
        "z1_z1z2sq": 0.0,
        "z1_xi": 2.0,
        "z2_z1": 0.0,
        "z2_xi": 0.0,
    }
    perts = [Perturbation(f"plant.{k}", "grid", values=[v]) for k, v in as_model.items()]
    perts.append(Perturbation("command.amplitude", "uniform", low=0.5, high=2.0))
    r = sweep(short_scenario(t1=4.0), perts, n=4, key=0, chunk_size=4, progress=False)
    assert np.all(r.runs["nn_status"] == 0) and np.all(r.runs["nominal_status"] == 0)
    assert np.max(r.runs["nn_rms_error"]) < 1e-12
    assert np.max(r.runs["nominal_rms_error"]) < 1e-12
    assert np.max(r.runs["nn_max_u_nn"]) < 1e-12


def test_divergence_is_counted_and_statistics_stay_finite():
    amps = [0.5, 1.0, 4.0, 8.0, 16.0, 32.0]
    perts = [Perturbation("command.amplitude", "grid", values=amps)]
    sc = short_scenario(t1=6.0)
    r = sweep(sc, perts, n=1, key=0, chunk_size=6, progress=False)
    # independent count: one plain run per amplitude
    expected = [
        nj.run(dataclasses.replace(sc, command=nj.Command(amplitude=a))).status_name for a in amps
    ]
    got = [nj.Status(int(s)).label for s in r.runs["nn_status"]]
    assert got == expected
    n_div = expected.count("diverged")
    assert 0 < n_div < len(amps), "the grid should hold both bounded and diverged runs"
    s = r.summary
    assert s["nn"]["diverged"] == n_div and s["nn"]["bounded"] == len(amps) - n_div
    assert [d["run"] for d in s["nn_diverged_runs"]] == [
        i for i, e in enumerate(expected) if e == "diverged"
    ]
    for d in s["nn_diverged_runs"]:
        assert 0 < d["t_diverged"] <= 6.0
    text = json.dumps(s, allow_nan=False)  # raises on any NaN or inf
    assert "NaN" not in text


def test_summary_of_all_diverged_has_no_nan():
    runs = {
        "index": np.arange(3), "variant": np.zeros(3, int), "params": np.zeros((3, 0)),
        **{f"{lp}_{k}": np.full(3, v) for lp in ("nn", "nominal") for k, v in
           (("status", 1), ("t_diverged", 1.0), ("rms_error", 5.0), ("max_u", 3.0))},
    }  # fmt: skip
    from nmp_jax._sweep import SweepPlan

    s = summarize(runs, SweepPlan((), (), ({},), 3))
    json.dumps(s, allow_nan=False)
    assert s["nn"]["bounded"] == 0 and s["nn"]["rms_error"]["q50"] is None


@pytest.mark.parametrize(
    "path,other",
    [("network.hidden", 4), ("network.window", 4), ("network.delay", 0.3),
     ("compensator.enabled", False), ("observer.variant", "printed")],
)  # fmt: skip
def test_the_nominal_loop_is_the_same_in_every_structural_variant(path, other):
    # why the summary counts the nominal runs of one variant only: the nominal loop
    # (the controller alone) reads none of the structural settings
    from nmp_jax._sweep import _replace_static

    sc = short_scenario(t1=1.0)
    a = nj.run(nj.nominal_scenario(sc))
    b = nj.run(nj.nominal_scenario(_replace_static(sc, path, other)))
    np.testing.assert_array_equal(np.asarray(a.y), np.asarray(b.y))
    assert np.max(np.abs(np.asarray(a.y))) > 0.1


def test_summary_of_structural_variants_per_variant_and_nominal_once():
    # the variants rerun the same draws: pooled, the nominal runs were counted once per
    # variant and given a Wilson interval over n V runs as if independent (a review)
    import scipy.stats

    perts = [Perturbation("network.hidden", "structural", values=[2, 6]),
             Perturbation("command.amplitude", low=0.5, high=6.0)]  # fmt: skip
    r = sweep(short_scenario(t1=4.0), perts, n=8, key=2, chunk_size=8, progress=False)
    runs, s = r.runs, r.summary
    v = runs["variant"]
    # the nominal twins are the same runs in both variants (to roundoff: two programs)
    np.testing.assert_array_equal(runs["nominal_status"][v == 0], runs["nominal_status"][v == 1])
    np.testing.assert_allclose(
        runs["nominal_rms_error"][v == 0], runs["nominal_rms_error"][v == 1], rtol=1e-12
    )
    nominal_ok = runs["nominal_status"][v == 0] == 0
    assert s["nominal"]["runs"] == 8 and s["nominal"]["bounded"] == nominal_ok.sum()
    ci = scipy.stats.binomtest(int(nominal_ok.sum()), 8).proportion_ci(method="wilson")
    np.testing.assert_allclose(s["nominal"]["bounded_rate_ci95"], [ci.low, ci.high], rtol=1e-7)
    assert s["nn"]["runs"] == 16 and s["nn"]["bounded_rate_ci95"] is None  # pooled: no interval
    for j, block in enumerate(s["per_variant"]):
        assert block["variant"] == {"network.hidden": [2, 6][j]}
        ok = runs["nn_status"][v == j] == 0
        assert block["nn"]["runs"] == 8 and block["nn"]["bounded"] == ok.sum()
        if ok.any():
            med = np.median(runs["nn_rms_error"][v == j][ok])
            assert block["nn"]["rms_error"]["q50"] == pytest.approx(med, rel=1e-12)
        both = ok & nominal_ok
        assert block["paired"]["both_bounded"] == both.sum()
    assert sum(b["nn"]["bounded"] for b in s["per_variant"]) == s["nn"]["bounded"]
    assert all(d.get("variant", 0) == 0 for d in s["nominal_diverged_runs"])
    with pytest.raises(ValueError, match="`successes`"):
        wilson_interval(6, 3)


def test_a_grid_value_given_twice_is_refused_before_the_sweep_runs():
    # it ran the whole sweep, wrote it, and then failed in the map ("do not hold the grid")
    perts = [Perturbation("command.amplitude", "grid", values=[1.0, 1.0, 2.0])]
    with pytest.raises(nj.ScenarioError, match="gives 1.0 twice") as e:
        sweep(short_scenario(), perts, n=1, progress=False)
    assert e.value.key == "perturbation 'command.amplitude'.values"
    twice = [Perturbation("network.hidden", "structural", values=[4, 4])]
    with pytest.raises(nj.ScenarioError, match="gives 4 twice"):
        sweep(short_scenario(), twice, n=1, progress=False)


def test_summary_names_runs_by_their_draw_index():
    # a sweep from first_index = 100 (a second host's share of the draws): the runs
    # listed are draws 100-102, not rows 0-2 (found by a review in session 23)
    from nmp_jax._sweep import SweepPlan

    z = np.zeros(3)
    runs = dict(
        index=np.arange(100, 103), variant=np.zeros(3, int), params=np.zeros((3, 0)),
        nn_status=np.array([0, 1, 0]), nominal_status=np.zeros(3, int),
        nn_rms_error=np.array([0.1, 0.2, 0.3]), nominal_rms_error=z + 0.5, nn_max_u=z,
        nominal_max_u=z, nn_t_diverged=np.array([np.inf, 1.0, np.inf]),
        nominal_t_diverged=z + np.inf,
    )  # fmt: skip
    s = summarize(runs, SweepPlan((), (), ((),), 3))
    assert [w["run"] for w in s["worst_bounded_nn"]] == [102, 100]  # the largest RMS first
    assert [d["run"] for d in s["nn_diverged_runs"]] == [101]


def test_wilson_interval_matches_closed_form():
    lo, hi = wilson_interval(30, 100)
    # closed form (Wilson 1927), z = 1.959964
    z, p, n = 1.959964, 0.3, 100
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert abs(lo - (c - h)) < 1e-12 and abs(hi - (c + h)) < 1e-12
    assert wilson_interval(0, 0) is None


def test_a_sweep_cut_short_resumes_from_its_finished_chunks(tmp_path, monkeypatch):
    # what a kill leaves: the manifest and the first chunks, no runs.npz (the killed
    # process itself: the slow test below). The rerun runs only the missing chunks.
    # chunk_size=5, as in test_chunked_equals_one_chunk: the same compiled chunk
    kw = dict(n=12, key=3, chunk_size=5, progress=False, out=tmp_path)
    whole = sweep(short_scenario(), PERTS, **kw)
    chunks = sorted((tmp_path / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 3
    for f in (tmp_path / "runs.npz", *chunks[1:]):
        f.unlink()
    real, calls = nj._sweep._run_chunk, []
    monkeypatch.setattr(nj._sweep, "_run_chunk", lambda *a: calls.append(a[-1]) or real(*a))
    resumed = sweep(short_scenario(), PERTS, **kw)
    # chunks 2 and 3 (runs 5-9 and 10-11, the last padded to 5), not chunk 1
    assert [np.asarray(i).tolist() for i in calls] == [[5, 6, 7, 8, 9], [10, 11, 11, 11, 11]]
    assert_same_runs(resumed.runs, whole.runs)
    with np.load(tmp_path / "runs.npz") as f:
        assert_same_runs(dict(f), whole.runs)
    assert json.dumps(resumed.summary) == json.dumps(whole.summary)
    # the in-memory summary is what summary.json holds
    assert_same_summary(json.loads((tmp_path / "summary.json").read_text()), resumed.summary)


@pytest.mark.slow
def test_killed_sweep_resumes_to_identical_results(tmp_path):
    cfg = tmp_path / "scenario.toml"
    cfg.write_text(SHORT_TOML.replace("t1 = 2.0", "t1 = 20.0"))
    cmd = [sys.executable, "-m", "nmp_jax.cli", "sweep", "--config", str(cfg), "--n", "40",
           "--chunk-size", "4", "--no-progress"]  # fmt: skip
    broken = tmp_path / "broken"
    proc = subprocess.Popen(
        cmd + ["--out", str(broken)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    chunks = broken / "chunks"
    deadline = time.time() + 300
    while time.time() < deadline:
        if chunks.exists() and len(list(chunks.glob("chunk_*.npz"))) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(list(chunks.glob("chunk_*.npz")))
    assert 2 <= done_before < 10, f"the kill should land mid-sweep ({done_before} of 10 chunks)"
    assert not (broken / "runs.npz").exists()
    subprocess.run(cmd + ["--out", str(broken)], check=True, timeout=600, capture_output=True)
    # the unbroken sweep, by the same command (the same devices, so the same batches and
    # the same compiled program): bitwise the resumed one
    whole_dir = tmp_path / "whole"
    subprocess.run(cmd + ["--out", str(whole_dir)], check=True, timeout=600, capture_output=True)
    with np.load(broken / "runs.npz") as b, np.load(whole_dir / "runs.npz") as w:
        resumed, whole = dict(b), dict(w)
    assert_same_runs(whole, resumed)
    summary = json.loads((broken / "summary.json").read_text())
    assert_same_summary(summary, json.loads((whole_dir / "summary.json").read_text()))
    # and the library's sweep in this process, with the CLI's settings (default seed and
    # perturbations, traces as the CLI picks them); the command shards each chunk over one
    # device per core, which moves the last bits
    from nmp_jax.cli import _default_traces

    sc = nj.load_scenario(cfg)
    lib = sweep(
        sc, nj.default_perturbations(sc), 40, 0, chunk_size=4, progress=False,
        traces=_default_traces(sc.simulation.num_samples(sc.sample_period)),
    )  # fmt: skip
    assert_same_runs(lib.runs, resumed, rtol=1e-12)
    assert_same_summary(summary, json.loads(json.dumps(lib.summary)), rtol=1e-12)


def test_bad_sweep_inputs_name_the_key(tmp_path):
    with pytest.raises(nj.ScenarioError, match="plant.nope"):
        sweep(
            short_scenario(),
            [Perturbation("plant.nope", "uniform", low=0, high=1)],
            n=2,
            progress=False,
        )
    with pytest.raises(nj.ScenarioError, match="network.hidden"):
        Perturbation("network.hidden", "uniform", low=1, high=2)
    with pytest.raises(nj.ScenarioError, match="uniform needs"):
        Perturbation("network.F", "uniform")
    f = tmp_path / "s.toml"
    f.write_text(
        "[[perturbation]]\npath = 'network.F'\nkind = 'uniform'\nlow = 1\nhigh = 2\nbogus = 3\n"
    )
    from nmp_jax._sweep import load_sweep_file

    with pytest.raises(nj.ScenarioError, match=r"perturbation\[0\].bogus"):
        load_sweep_file(f)


def test_nominal_loop_ignores_the_adaptive_elements_matrices():
    # Q (and an explicit K) are sized for the compensated error (6 x 6); the nominal
    # loop has no compensator, so they must not reach it (a tuned scenario has them).
    sc = short_scenario()
    loop = nj.build(sc)
    Q = np.diag(np.arange(1.0, 7.0))
    sc = dataclasses.replace(
        sc, Q=Q, observer=dataclasses.replace(sc.observer, K=np.asarray(loop.observer.K))
    )
    nom = nj.nominal_scenario(sc)
    assert nom.Q is None and nom.observer.K is None and not nom.compensator.enabled
    r = sweep(sc, PERTS, n=2, key=3, chunk_size=12, progress=False)
    assert r.runs["nominal_status"].shape == (2,)


def test_structural_variants_compile_one_loop_each():
    # hidden units 4 vs 6: two compiled variants, the same draws in each (paired by index)
    perts = [Perturbation("network.hidden", "structural", values=[4, 6]), PERTS[1]]
    r = sweep(short_scenario(), perts, n=3, key=1, chunk_size=3, progress=False)
    assert r.summary["total_runs"] == 6 and r.summary["variants"] == [
        {"network.hidden": 4},
        {"network.hidden": 6},
    ]
    v = r.runs["variant"]
    np.testing.assert_array_equal(r.runs["params"][v == 0], r.runs["params"][v == 1])
    # each variant equals a plain run of that structure
    for vi, hidden in enumerate((4, 6)):
        amp = float(r.runs["params"][v == vi][0, 0])
        sc = short_scenario()
        sc = dataclasses.replace(
            sc,
            network=dataclasses.replace(sc.network, hidden=hidden),
            command=nj.Command(amplitude=amp),
        )
        np.testing.assert_allclose(
            float(nj.tracking_rms(nj.run(sc))), r.runs["nn_rms_error"][v == vi][0], rtol=1e-10
        )


@pytest.mark.parametrize(
    "p,nominal",
    [
        (Perturbation("a", "uniform", relative=0.2), 0.9),
        (Perturbation("a", "uniform", relative=0.2), 0.0),  # a relative draw of zero
        (Perturbation("a", "uniform", relative=0.0), 0.9),
        (Perturbation("a", "uniform", low=1.0, high=1.0), 0.9),
        (Perturbation("a", "uniform", low=0.5, high=2.0), 0.0),
        (Perturbation("a", "normal", std=0.0), 0.9),
        (Perturbation("a", "normal", mean=1.0, std=0.1), 0.0),
        (Perturbation("a", "normal", relative=0.1), 0.0),
        (Perturbation("a", "normal", relative=0.1), -2.0),
        (Perturbation("a", "normal", relative=0.0), -2.0),
        # integer settings (seeds) draw integers in [int(low), int(high)]
        (Perturbation("a", "uniform", low=0, high=0.5), np.int32(3)),
        (Perturbation("a", "uniform", low=0, high=5), np.int32(3)),
    ],
)
def test_draw_varies_says_whether_two_draws_differ(p, nominal):
    # against the draws themselves: the runs of ten keys
    x = jax.numpy.asarray(nominal)
    draws = {float(_draw(x, p, jax.random.PRNGKey(i))) for i in range(10)}
    assert draw_varies(p, x) == (len(draws) > 1)
    # traced, a relative draw's spread is unknown (unless relative = 0): it may vary
    traced = bool(jax.jit(lambda v: jax.numpy.asarray(draw_varies(p, v)))(x))
    assert traced == (len(draws) > 1 or bool(p.relative))
    if not jax.numpy.issubdtype(x.dtype, jax.numpy.integer):  # None: a float not known
        assert draw_varies(p, None) == traced


def test_the_noise_seed_is_the_sweeps_own():
    # `perturbed` sets it for every run (a fresh noise realisation), so a draw of it
    # would be overwritten: an error naming it, and a wildcard leaves it out
    sc = nj.Scenario()
    with pytest.raises(nj.ScenarioError) as e:
        nj._sweep.make_plan(sc, [Perturbation("disturbance.noise_seed", low=0, high=9)], 2)
    assert e.value.key == "disturbance.noise_seed"
    plan = nj._sweep.make_plan(sc, [Perturbation("disturbance.*", relative=0.1)], 2)
    assert plan.draws and "disturbance.noise_seed" not in plan.param_names
    # nor what it cannot vary: the infinite step time and saturation (a draw about inf
    # is not a number) and the step that never comes; named, each is an error
    assert plan.param_names == ("disturbance.input_constant",)
    for path in ("disturbance.saturation", "disturbance.input_step"):
        with pytest.raises(nj.ScenarioError) as e:
            nj._sweep.make_plan(sc, [Perturbation(path, relative=0.1)], 2)
        assert e.value.key == f"perturbation {path!r}"
    with pytest.raises(nj.ScenarioError, match="matches no setting it can vary") as e:
        nj._sweep.make_plan(sc, [Perturbation("fault.*", low=0.0, high=1.0)], 2)
    assert e.value.key == "perturbation 'fault.*'"


def test_perturbations_of_array_and_traced_numbers_are_still_taken():
    # the checks a perturbation makes of its numbers (review of session 18) must not
    # refuse what worked before them: an array mean for a vector setting, a JAX number
    # for a bound while the plan is made inside a trace, a traced std under `jit`
    from nmp_jax._sweep import make_plan, perturbed

    sc = nj.Scenario()
    vector = Perturbation("model.g0", "normal", mean=np.array([0.3]), std=0.1)
    plan = make_plan(sc, [vector], 2)
    g0, _ = perturbed(sc, plan, jax.numpy.asarray(0), jax.random.PRNGKey(0))
    assert g0.model.g0.shape == (1,) and 0.3 - 0.5 < float(g0.model.g0[0]) < 0.3 + 0.5
    bound = Perturbation("command.period", "uniform", low=jax.numpy.asarray(1.0), high=2.0)
    jax.make_jaxpr(lambda x: (make_plan(sc, [bound], 2), x)[1])(0.0)
    std = jax.jit(lambda s: Perturbation("network.F", "normal", std=s).std * 2)(0.1)
    np.testing.assert_allclose(std, 0.2)
    grid = Perturbation("network.F", "grid", values=jax.numpy.linspace(5.0, 20.0, 4))
    ((path, values),) = make_plan(sc, [grid], 1).grids
    assert path == "network.F"
    np.testing.assert_allclose(values, np.linspace(5.0, 20.0, 4), rtol=1e-15)
    # and the checks still refuse a bound below the setting's, given as a JAX number
    low = Perturbation("command.period", "uniform", low=jax.numpy.asarray(-1.0), high=2.0)
    with pytest.raises(nj.ScenarioError, match="reaches -1.0, but command.period: must be > 0"):
        make_plan(sc, [low], 2)


def test_a_vector_setting_is_drawn_and_summarised_entry_by_entry():
    # a draw of a vector setting ran every run and then failed in the summary (a column
    # of `params` per setting held a vector)
    sc = nj.Scenario(simulation=nj.SimulationConfig(t1=0.2), plant_x0=np.array([0.1, -0.2, 0.0]))
    res = sweep(sc, [Perturbation("plant_x0", relative=0.5)], 3, 0, progress=False)
    assert res.plan.param_names == ("plant_x0[0]", "plant_x0[1]", "plant_x0[2]")
    p = res.runs["params"]
    assert p.shape == (3, 3)
    np.testing.assert_array_less(np.abs(p[:, :2] / [0.1, -0.2] - 1), 0.5 + 1e-12)
    assert np.all(p[:, 2] == 0) and len(set(p[:, 0])) == 3  # zero stays zero
    # each row is the initial state its run started from: single runs from it agree
    for i in range(3):
        r = nj.run(dataclasses.replace(sc, plant_x0=p[i]))
        np.testing.assert_allclose(res.runs["nn_rms_error"][i], nj.tracking_rms(r), rtol=1e-10)
    worst = res.summary["worst_bounded_nn"][0]  # the worst run, with its draws by entry
    np.testing.assert_allclose(
        [worst[f"plant_x0[{j}]"] for j in range(3)], p[worst["run"]], rtol=1e-15
    )


def _vector_draws(p: Perturbation, nominal: np.ndarray, n: int) -> np.ndarray:
    # n runs' draws of the vector setting plant_x0, through the sweep's own `perturbed`
    sc = dataclasses.replace(nj.Scenario(), plant_x0=nominal)
    plan = nj._sweep.make_plan(sc, [p], n)
    key = jax.random.PRNGKey(3)
    one = lambda i: nj._sweep.perturbed(sc, plan, i, key)[0].plant_x0  # noqa: E731
    return np.asarray(jax.vmap(one)(np.arange(n)))


def test_a_vector_setting_draws_each_entry_independently():
    # until session 22 one random number served every entry, so the entries moved
    # together (correlation 1). Against the closed forms of U(-r, r) and N(m, s):
    # mean 0 and variance r^2 / 3; mean m and std s; correlation 0 between entries.
    n, r = 20_000, 0.3
    nominal = np.array([1.0, -2.0, 0.5])
    x = _vector_draws(Perturbation("plant_x0", relative=r), nominal, n)
    u = x / nominal - 1
    se = np.sqrt(r**4 / 5 / n)  # standard error of the sample variance of U(-r, r)
    np.testing.assert_allclose(u.var(axis=0), r**2 / 3, atol=5 * se)
    np.testing.assert_allclose(u.mean(axis=0), 0, atol=5 * r / np.sqrt(3 * n))
    corr = np.corrcoef(u.T)[np.triu_indices(3, 1)]
    np.testing.assert_array_less(np.abs(corr), 5 / np.sqrt(n))
    std = np.array([0.1, 0.2, 0.4])
    x = _vector_draws(Perturbation("plant_x0", "normal", std=std), nominal, n)
    np.testing.assert_allclose(x.std(axis=0), std, rtol=5 / np.sqrt(2 * n))
    np.testing.assert_allclose(x.mean(axis=0), nominal, atol=5 * std.max() / np.sqrt(n))
    np.testing.assert_array_less(np.abs(np.corrcoef(x.T)[np.triu_indices(3, 1)]), 5 / np.sqrt(n))
    # scalar bounds on a vector setting: every entry in [low, high], each its own draw
    x = _vector_draws(Perturbation("plant_x0", low=-1.0, high=1.0), nominal, n)
    assert x.shape == (n, 3) and np.all(np.abs(x) <= 1)
    np.testing.assert_allclose(x.var(axis=0), 1 / 3, atol=5 * np.sqrt(1 / 5 / n))


def test_a_shared_draw_moves_every_entry_together():
    nominal = np.array([1.0, -2.0, 0.5])
    x = _vector_draws(Perturbation("plant_x0", relative=0.3, shared=True), nominal, 50)
    u = x / nominal - 1
    np.testing.assert_allclose(u, np.repeat(u[:, :1], 3, axis=1), rtol=0, atol=1e-15)
    assert np.all(np.abs(u) <= 0.3) and np.ptp(u[:, 0]) > 0.3  # it still varies by run
    # a scalar setting's draw is the same with or without `shared`
    sc = nj.Scenario()

    def draws(shared):
        plan = nj._sweep.make_plan(sc, [Perturbation("network.F", relative=0.2, shared=shared)], 4)
        key = jax.random.PRNGKey(0)
        return [float(nj._sweep.perturbed(sc, plan, i, key)[0].network.F) for i in range(4)]

    f = draws(False)
    assert draws(True) == f and len(set(f)) == 4


def test_a_drawn_design_is_checked_run_by_run():
    # until session 22 a drawn design ran unchecked (the checks saw the base values):
    # a Q that is not positive definite ran as a run of the method. Entry by entry, a
    # drawn Q also lost its symmetry. Against numpy's eigenvalues of each run's Q.
    rng = np.random.default_rng(0)
    B = rng.normal(size=(6, 6))
    Q = B @ B.T / 6 + 0.05 * np.eye(6)
    sc = nj.Scenario(simulation=nj.SimulationConfig(t1=0.2), Q=Q)
    res = sweep(sc, [Perturbation("Q", "normal", std=0.05)], 40, 0, progress=False)
    q = res.runs["params"].reshape(-1, 6, 6)
    np.testing.assert_array_equal(q, q.transpose(0, 2, 1))
    assert len(np.unique(q[:, 0, 1])) == 40 and len(np.unique(q[:, 1, 0])) == 40
    definite = np.linalg.eigvalsh(q).min(axis=1) > 0
    assert 5 <= (~definite).sum() <= 35  # both kinds of draw are there
    failed = res.runs["nn_status"] == nj.Status.DESIGN_FAILED
    np.testing.assert_array_equal(failed, ~definite)
    assert np.all(res.runs["nominal_status"] == nj.Status.FINISHED)  # it has no Q
    s = res.summary["nn"]
    assert s["design_failed"] == (~definite).sum() and s["bounded"] == definite.sum()
    assert {r["status"] for r in res.summary["nn_diverged_runs"]} == {"design_failed"}


SEED_DRAWS = """
import sys, numpy as np, jax
import nmp_jax as nj
sc = nj.Scenario()
p = nj.Perturbation("network.init_seed", low=2**31 - 3, high=2**31 - 1)
plan = nj._sweep.make_plan(sc, [p], 64)
key = jax.random.PRNGKey(0)
one = lambda i: nj._sweep.perturbed(sc, plan, i, key)[0].network.init_seed
print(jax.config.jax_enable_x64, *np.asarray(jax.vmap(one)(np.arange(64))).tolist())
"""


def test_a_seed_draw_reaches_the_largest_seed_in_both_precisions():
    # a first version of session 22 drew in [low, high + 1) with an int64 high + 1,
    # which wrapped to -2**31 in int32 (float32 mode), and every run drew `low`
    draws = {}
    for x64 in (False, True):
        env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
        env |= {"JAX_ENABLE_X64": "1"} if x64 else {}
        out = subprocess.run(
            [sys.executable, "-c", SEED_DRAWS], env=env, capture_output=True, text=True,
            check=True, timeout=300,
        ).stdout.split()  # fmt: skip
        assert out[0] == str(x64)
        draws[x64] = [int(v) for v in out[1:]]
        assert set(draws[x64]) == {2**31 - 3, 2**31 - 2, 2**31 - 1}
    assert draws[False] == draws[True]
    # the draws of randint on [low, high + 1), which float64 mode can form (as before)
    key = jax.random.PRNGKey(0)
    direct = [
        int(jax.random.randint(jax.random.fold_in(jax.random.fold_in(key, i), 0), (),
                               2**31 - 3, 2**31, np.int32))
        for i in range(64)
    ]  # fmt: skip
    assert draws[True] == direct


def test_folders_of_scalar_draws_from_before_shared_still_resume():
    # a first version of session 22 put `shared=False` into the fingerprints, so no
    # folder written before resumed (found by a review). Against what 632224c wrote
    # for this sweep (its sweep.json's fingerprint) and its Perturbation repr, which a
    # tuning run's state.npz holds
    sc = nj.Scenario(simulation=nj.SimulationConfig(t1=0.2))
    amp = Perturbation("command.amplitude", low=0.5, high=2.0)
    perts = [Perturbation("plant.*", relative=0.2), amp]
    fp = nj._sweep._fingerprint(sc, perts, 4, (jax.random.PRNGKey(0), 0), 4, None)
    assert fp == "bbeae1d0370e98b1e97fa2376ad560f15551c790e5d92e653f2096f060cd562b"
    assert repr(amp) == (
        "Perturbation(path='command.amplitude', kind='uniform', low=0.5, high=2.0, "
        "relative=None, mean=None, std=None, values=None)"
    )
    assert "shared=True" in repr(dataclasses.replace(amp, shared=True))
    # draws that session 22 makes otherwise do not resume a folder from before
    assert not nj._sweep.draws_changed(sc, perts)
    x0 = dataclasses.replace(sc, plant_x0=np.zeros(3))
    assert nj._sweep.draws_changed(x0, [Perturbation("plant_x0", low=-1.0, high=1.0)])
    assert nj._sweep.draws_changed(sc, [Perturbation("observer.speed", low=2.0, high=4.0)])


def test_a_drawn_design_model_fails_both_loops_and_leaves_the_envelope():
    # the design model feeds both loops' design (the nominal loop's too: its `Abar` of
    # (4) must be Hurwitz). Against numpy's eigenvalues of each run's Abar. Such runs
    # are left out of the envelope (found by a review: they shaped its band)
    sc = nj.Scenario(simulation=nj.SimulationConfig(t1=0.5))
    res = sweep(sc, [Perturbation("model.a", "normal", std=3.0)], 16, 0, traces=5, progress=False)
    a = res.runs["params"].reshape(-1, *np.shape(sc.model.a))
    hurwitz = np.array([
        np.all(np.linalg.eigvals(np.asarray(
            nj.reference_model(dataclasses.replace(sc.model, a=ai), sc.controller).Abar
        )).real < 0)
        for ai in a
    ])  # fmt: skip
    assert 3 <= (~hurwitz).sum() <= 13
    for loop in ("nn", "nominal"):
        failed = res.runs[f"{loop}_status"] == nj.Status.DESIGN_FAILED
        np.testing.assert_array_equal(failed, ~hurwitz, err_msg=loop)
        assert res.summary[loop]["design_failed"] == (~hurwitz).sum()
    from nmp_jax import plots

    fig = plots.sweep_envelope(res)
    nominal_median = fig.axes[0].get_lines()[1].get_ydata()
    np.testing.assert_allclose(
        nominal_median, np.nanmedian(res.runs["trace_y_nominal"][hurwitz], axis=0), rtol=1e-12
    )
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_vector_bounds_are_compared_entry_by_entry():
    # before session 21 a vector setting's `low <= high` raised numpy's bare "truth value
    # of an array is ambiguous"
    sc = dataclasses.replace(nj.Scenario(), plant_x0=np.zeros(3))
    p = nj.Perturbation("plant_x0", "uniform", low=np.zeros(3), high=np.array([0.1, 0.2, 0.3]))
    plan = nj._sweep.make_plan(sc, [p], 2)
    x0 = np.asarray(nj._sweep.perturbed(sc, plan, 1, jax.random.PRNGKey(0))[0].plant_x0)
    assert np.all((x0 >= 0) & (x0 <= [0.1, 0.2, 0.3]))
    with pytest.raises(nj.ScenarioError, match="low <= high") as e:
        nj.Perturbation("plant_x0", "uniform", low=np.array([0.0, 2.0, 0.0]), high=np.ones(3))
    assert e.value.key == "perturbation 'plant_x0'"
    with pytest.raises(nj.ScenarioError, match="relative must be >= 0"):
        nj.Perturbation("plant_x0", "uniform", relative=np.array([0.1, -0.1, 0.1]))


def test_sweep_map_places_runs_by_their_grid_values_in_each_variant():
    # a 2-D grid with a structural variant: the map placed runs by their index //
    # (rows / points), which mixed the variants (found by a review in session 23).
    # Against single runs at each grid point
    from nmp_jax import plots

    amps, z11 = [0.5, 40.0], [0.5, 0.9]
    perts = [
        Perturbation("command.amplitude", "grid", values=amps),
        Perturbation("plant.z1_z1", "grid", values=z11),
        Perturbation("network.hidden", "structural", values=[3, 5]),
    ]
    sc = short_scenario()
    res = sweep(sc, perts, n=1, key=0, progress=False)

    def at(a, z, hidden):
        return dataclasses.replace(
            sc,
            command=dataclasses.replace(sc.command, amplitude=a),
            plant=dataclasses.replace(sc.plant, z1_z1=z),
            network=dataclasses.replace(sc.network, hidden=hidden),
        )

    statuses = set()
    for j, hidden in enumerate((3, 5)):
        fig = plots.sweep_map(res, variant=j)
        # the adaptive loop's map names the variant; the nominal loop is every variant's
        assert fig.axes[1].get_title().endswith("network.hidden = " + str(hidden))
        assert "network.hidden" not in fig.axes[0].get_title()
        for ax, nominal in zip(fig.axes[:2], (True, False), strict=True):
            got = np.asarray(ax.collections[0].get_array()).reshape(2, 2)
            want = np.empty((2, 2))
            for ia, a in enumerate(amps):
                for ib, z in enumerate(z11):
                    s = at(a, z, hidden)
                    s = nj.nominal_scenario(s) if nominal else s
                    want[ia, ib] = nj.run(s).status_name == "finished"
            np.testing.assert_array_equal(got, want, err_msg=f"variant {j}, nominal {nominal}")
            statuses |= set(want.ravel())
    assert statuses == {0.0, 1.0}, "the grid should hold both bounded and diverged points"
    with pytest.raises(ValueError, match="`variant`"):
        plots.sweep_map(res)  # two variants pooled
