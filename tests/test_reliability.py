"""Hardening (the README's "Reliability" section): bad input at the command line, a
fuzzed scenario parser, determinism, numerical traps (float32, a 1 h horizon, a stiff
plant), a 10,000-run sweep with divergences, and a killed tuning run resumed.

The figures the README quotes are the sizes of the tables and the example counts here;
``test_readme_reliability_figures`` keeps the two in step.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.resources
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import (
    BAD_CONTROLLERS,
    BAD_DICTS,
    BAD_PYTHON,
    INF,
    MALFORMED_TOML,
    UNSTABLE_COMP,
    assert_same_runs,
    loop_parts,
    to_toml,
    toml_value,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_properties import EXAMPLES as PROPERTY_EXAMPLES

import nmp_jax as nj
from nmp_jax import cli
from nmp_jax._scenario import SCHEMA
from nmp_jax._sweep import Perturbation, default_perturbations, sweep
from nmp_jax._tune import MODES, Objective, resolve_tunables, tune

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = (importlib.resources.files("nmp_jax") / "examples" / "cdc2002.toml").read_text()

# -- 1. bad input at the command line ------------------------------------------------------

#: every bad scenario of the API table, plus the destabilising controllers and the
#: unstable compensator (their badness is checked independently in test_scenario.py)
CLI_BAD = (
    [(name, data, key) for name, data, key, _ in BAD_DICTS]
    + [(name, data, "controller") for name, data, _ in BAD_CONTROLLERS]
    + [("compensator-L-unstable", {"compensator": UNSTABLE_COMP}, "compensator")]
    # the file loads (a sweep saves no trace); the run is refused. Keyed `save_every`
    # (simulate's argument) before session 24
    + [("saves-too-many-samples", {"simulation": {"t1": 2e5}}, "simulation.save_every")]
)


def _cli(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse's own errors: usage, then one line
        rc = e.code
    return rc, capsys.readouterr().err


def _one_clean_line(err: str) -> str:
    """The one error line; argparse's usage lines before it are allowed."""
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if lines and lines[0].startswith("usage:"):
        assert "error: " in lines[-1], err
        return lines[-1]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("name,data,key", CLI_BAD, ids=[c[0] for c in CLI_BAD])
def test_cli_rejects_bad_scenario_naming_the_key(name, data, key, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(to_toml(data))
    rc, err = _cli(["simulate", "--config", str(cfg), "--out", str(tmp_path / "r")], capsys)
    assert rc == 2
    assert _one_clean_line(err).startswith(f"nmp-jax: error: {key}:")
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize("name", MALFORMED_TOML)
def test_cli_rejects_malformed_toml_naming_the_file(name, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(MALFORMED_TOML[name])
    rc, err = _cli(["simulate", "--config", str(cfg), "--out", str(tmp_path / "r")], capsys)
    assert rc == 2
    line = _one_clean_line(err)
    assert line.startswith(f"nmp-jax: error: {cfg}:") and "malformed TOML" in line


SHORT = {"simulation": {"t1": 1.0}, "network": {"hidden": 4}}

#: (id, argv after the command's name, what the one-line message names)
CLI_BAD_ARGS = [
    ("missing-config", ["simulate", "--config", "{tmp}/nope.toml", "--out", "{tmp}/r"], "nope.toml"),
    ("unwritable-out", ["simulate", "--config", "{cfg}", "--out", "/proc/nmp/r"], "/proc/nmp"),
    ("sweep-n-zero", ["sweep", "--config", "{cfg}", "--n", "0", "--out", "{tmp}/s"], "n:"),
    ("sweep-chunk-zero", ["sweep", "--config", "{cfg}", "--n", "4", "--chunk-size", "0", "--out", "{tmp}/s"], "chunk_size"),
    ("sweep-file-bad-key", ["sweep", "--config", "{cfg}", "--sweep", "{sweep}", "--n", "2", "--out", "{tmp}/s"], "perturbation[0].bogus"),
    ("sweep-file-missing", ["sweep", "--config", "{cfg}", "--sweep", "{tmp}/none.toml", "--n", "2", "--out", "{tmp}/s"], "none.toml"),
    ("tune-unknown-param", ["tune", "--config", "{cfg}", "--params", "F,nope", "--out", "{tmp}/t"], "nope"),
    ("tune-steps-zero", ["tune", "--config", "{cfg}", "--params", "F", "--steps", "0", "--out", "{tmp}/t"], "steps"),
    ("tune-lr-negative", ["tune", "--config", "{cfg}", "--params", "F", "--lr", "-0.1", "--out", "{tmp}/t"], "lr:"),
    ("tune-batch-negative", ["tune", "--config", "{cfg}", "--params", "F", "--batch", "-2", "--out", "{tmp}/t"], "batch:"),
    ("tune-alpha-zero", ["tune", "--config", "{cfg}", "--params", "F", "--batch", "2", "--robust", "cvar", "--alpha", "0", "--out", "{tmp}/t"], "alpha:"),
    ("tune-cvar-no-batch", ["tune", "--config", "{cfg}", "--params", "F", "--robust", "cvar", "--out", "{tmp}/t"], "robust:"),
    ("tune-sweep-no-batch", ["tune", "--config", "{cfg}", "--params", "F", "--sweep", "{grid}", "--out", "{tmp}/t"], "sweep:"),
    ("tune-sweep-grid", ["tune", "--config", "{cfg}", "--params", "F", "--sweep", "{grid}", "--batch", "2", "--out", "{tmp}/t"], "not grid"),
    ("tune-sweep-n-differs", ["tune", "--config", "{cfg}", "--params", "F", "--sweep", "{seed7}", "--batch", "2", "--out", "{tmp}/t"], "sweep.n"),
    ("tune-seed-huge", ["tune", "--config", "{cfg}", "--params", "F", "--seed", "99999999999999999999", "--out", "{tmp}/t"], "seed:"),
    ("tune-amplitude-redrawn", ["tune", "--config", "{cfg}", "--params", "amplitude", "--batch", "2", "--out", "{tmp}/t"], "command.amplitude"),
    ("tune-patience-zero", ["tune", "--config", "{cfg}", "--params", "F", "--patience", "0", "--out", "{tmp}/t"], "patience:"),
    ("tune-checkpoints-zero", ["tune", "--config", "{cfg}", "--params", "F", "--checkpoints", "0", "--out", "{tmp}/t"], "checkpoints"),
    ("tune-mode-unknown", ["tune", "--config", "{cfg}", "--params", "F", "--mode", "sideways", "--out", "{tmp}/t"], "--mode"),
    ("not-a-number", ["sweep", "--config", "{cfg}", "--n", "many", "--out", "{tmp}/s"], "--n"),
    ("tune-weight-nan", ["tune", "--config", "{cfg}", "--params", "F", "--w-ise", "nan", "--out", "{tmp}/t"], "weights.ise"),
    ("sweep-file-bad-seed", ["sweep", "--config", "{cfg}", "--sweep", "{seed}", "--out", "{tmp}/s"], "sweep.seed"),
    ("cpu-threads-negative", ["--cpu-threads", "-1", "simulate", "--config", "{cfg}", "--out", "{tmp}/r"], "--cpu-threads"),
    ("cpu-threads-text", ["--cpu-threads", "all", "simulate", "--config", "{cfg}", "--out", "{tmp}/r"], "--cpu-threads"),
    ("host-devices-zero", ["--host-devices", "0", "sweep", "--config", "{cfg}", "--n", "2", "--out", "{tmp}/s"], "--host-devices"),
    ("host-devices-huge", ["--host-devices", "100000", "simulate", "--config", "{cfg}", "--out", "{tmp}/r"], "--host-devices"),
    ("cpu-threads-huge", ["--cpu-threads", "100000000000000000000", "simulate", "--config", "{cfg}", "--out", "{tmp}/r"], "--cpu-threads"),
    ("sweep-seed-huge", ["sweep", "--config", "{cfg}", "--n", "2", "--seed", "100000000000000000000000", "--out", "{tmp}/s"], "seed:"),
    ("sweep-seed-negative", ["sweep", "--config", "{cfg}", "--n", "2", "--seed", "-1", "--out", "{tmp}/s"], "seed:"),
    ("simulate-out-folder", ["simulate", "--config", "{cfg}", "--out", "{tmp}"], "--out: "),
    # found by a review in session 21 (an internal error, exit 1, before)
    ("tune-batch-huge", ["tune", "--config", "{cfg}", "--params", "F", "--batch", "100000000000000000000", "--out", "{tmp}/t"], "batch:"),
    ("sweep-n-huge", ["sweep", "--config", "{cfg}", "--n", "100000000000000000000", "--out", "{tmp}/s"], "n:"),
    ("tune-forward-adaptive", ["tune", "--config", "{adaptive}", "--params", "F", "--mode", "forward", "--out", "{tmp}/t"], "simulation.adaptive"),
]  # fmt: skip

#: (id, sweep file, what the one-line message names): wrong types and values in a sweep
#: file, and draws that reach values the scenario itself refuses
CLI_BAD_SWEEPS = [
    ("low-a-list", "[[perturbation]]\npath = 'plant.z1_z1'\nlow = [0.1]\nhigh = [1.0]\n", "perturbation 'plant.z1_z1'.low: must be a number"),
    ("perturbation-not-tables", "perturbation = 1\n", "perturbation: must be tables"),
    ("sweep-not-a-table", "sweep = 5\n", "sweep: must be a table"),
    ("path-not-a-string", "[[perturbation]]\npath = 1\nrelative = 0.1\n", "perturbation.path: must be a string"),
    ("grid-of-lists", "[[perturbation]]\npath = 'plant.z1_z1'\nkind = 'grid'\nvalues = [[1.0]]\n", ".values: must be a number"),
    ("grid-of-text", "[[perturbation]]\npath = 'plant.z1_z1'\nkind = 'grid'\nvalues = ['a']\n", ".values: must be a number"),
    ("grid-not-a-list", "[[perturbation]]\npath = 'plant.z1_z1'\nkind = 'grid'\nvalues = 1.0\n", ".values: must be a list"),
    ("grid-nan", "[[perturbation]]\npath = 'plant.z1_z1'\nkind = 'grid'\nvalues = [nan]\n", ".values: must be finite"),
    ("mean-text", "[[perturbation]]\npath = 'plant.z1_z1'\nkind = 'normal'\nstd = 0.1\nmean = 'x'\n", ".mean: must be a number"),
    ("std-nan", "[[perturbation]]\npath = 'plant.z1_z1'\nkind = 'normal'\nstd = nan\n", ".std: must be finite"),
    ("relative-inf", "[[perturbation]]\npath = 'plant.z1_z1'\nrelative = inf\n", ".relative: must be finite"),
    ("low-bool", "[[perturbation]]\npath = 'plant.z1_z1'\nlow = false\nhigh = true\n", ".low: must be a number"),
    ("hidden-text", "[[perturbation]]\npath = 'network.hidden'\nkind = 'structural'\nvalues = ['a']\n", ".values: must be an integer, got 'a'"),
    ("hidden-zero", "[[perturbation]]\npath = 'network.hidden'\nkind = 'structural'\nvalues = [0]\n", "reaches 0, but network.hidden: must be >= 1"),
    ("enabled-text", "[[perturbation]]\npath = 'compensator.enabled'\nkind = 'structural'\nvalues = ['no']\n", ".values: must be true or false"),
    ("window-below-order", "[[perturbation]]\npath = 'network.window'\nkind = 'structural'\nvalues = [1]\n", "variant network.window = 1: network.window: window n1=1"),
    ("F-negative", "[[perturbation]]\npath = 'network.F'\nlow = -10.0\nhigh = -1.0\n", "reaches -10.0, but network.F: adaptation gain must be > 0"),
    ("F-relative-past-zero", "[[perturbation]]\npath = 'network.F'\nrelative = 1.5\n", "reaches -5.0"),
    ("speed-negative", "[[perturbation]]\npath = 'observer.speed'\nlow = -1.0\nhigh = 0.5\n", "observer.speed: must be > 0"),
    ("k-grid-negative", "[[perturbation]]\npath = 'network.k'\nkind = 'grid'\nvalues = [0.0, -0.1]\n", "reaches -0.1"),
    ("seed-negative", "[[perturbation]]\npath = 'network.init_seed'\nlow = -5\nhigh = -1\n", "network.init_seed: must lie in [0, 2**31)"),
    # found by a review in session 21: every draw was inf, counted as a divergence
    ("spread-overflows", "[[perturbation]]\npath = 'plant.z1_z1'\nlow = -1.7e308\nhigh = 1.7e308\n", "finite high - low"),
    ("std-overflows", "[[perturbation]]\npath = 'plant.z1_z1'\nkind = 'normal'\nstd = 1e308\n", ".std: is too large"),
    # session 22: one draw for all of a vector setting's entries
    ("shared-text", "[[perturbation]]\npath = 'plant.z1_z1'\nrelative = 0.1\nshared = 'yes'\n", ".shared: must be true or false"),
    ("shared-grid", "[[perturbation]]\npath = 'plant.z1_z1'\nkind = 'grid'\nvalues = [1.0]\nshared = true\n", ".shared: applies to random draws"),
    # found by a review in session 23: fields the kind does not read were dropped (a
    # normal draw with low/high ran untruncated), and a grid of a seed at 0.5 ran seed 0
    ("bounds-and-relative", "[[perturbation]]\npath = 'network.F'\nlow = 1.0\nhigh = 2.0\nrelative = 0.1\n", "'network.F'.relative: give low and high, or relative, not both"),
    ("std-and-relative", "[[perturbation]]\npath = 'network.F'\nkind = 'normal'\nstd = 1.0\nrelative = 0.1\n", "'network.F'.relative: give std, or relative, not both"),
    ("normal-with-low", "[[perturbation]]\npath = 'network.F'\nkind = 'normal'\nstd = 1.0\nlow = 1.0\n", "'network.F'.low: does not apply to kind = 'normal'"),
    ("grid-with-relative", "[[perturbation]]\npath = 'network.F'\nkind = 'grid'\nvalues = [1.0]\nrelative = 0.1\n", "'network.F'.relative: does not apply to kind = 'grid'"),
    ("seed-grid-fraction", "[[perturbation]]\npath = 'network.init_seed'\nkind = 'grid'\nvalues = [0.5, 1]\n", "'network.init_seed'.values: network.init_seed is an integer setting: give whole numbers, got 0.5"),
    ("seed-relative", "[[perturbation]]\npath = 'network.init_seed'\nrelative = 0.1\n", "network.init_seed is an integer setting: it takes kind = 'uniform'"),
    # the file's [sweep] settings named as its keys (they were `traces`, `seed`)
    ("traces-not-a-divisor", "[sweep]\ntraces = 7\n", "sweep.traces: must divide the number of samples"),
    ("seed-huge", "[sweep]\nseed = 99999999999999999999999\n", "sweep.seed: must be an integer"),
    # found by a review in session 25: a relative draw of the infinite saturation drew
    # NaN for every run (counted as diverged); a fault with no coefficient ran
    # identical runs
    ("saturation-relative", "[[perturbation]]\npath = 'disturbance.saturation'\nkind = 'normal'\nrelative = 0.1\n", "'disturbance.saturation': disturbance.saturation is inf in the scenario"),
    ("fault-without-coefficient", "[[perturbation]]\npath = 'fault.time'\nlow = 0.1\nhigh = 0.2\n", "'fault.time': fault.time has no effect: the scenario has no fault"),
]  # fmt: skip


@pytest.mark.parametrize("name,argv,names", CLI_BAD_ARGS, ids=[c[0] for c in CLI_BAD_ARGS])
def test_cli_rejects_bad_arguments_in_one_line(name, argv, names, tmp_path, capsys):
    cfg = tmp_path / "short.toml"
    cfg.write_text(to_toml(SHORT))
    bad_sweep = tmp_path / "sweep.toml"
    bad_sweep.write_text("[[perturbation]]\npath = 'network.F'\nlow = 1\nhigh = 2\nbogus = 3\n")
    bad_seed = tmp_path / "seed.toml"
    bad_seed.write_text("[sweep]\nseed = 'a'\n")
    grid = tmp_path / "grid.toml"
    grid.write_text("[[perturbation]]\npath = 'network.F'\nkind = 'grid'\nvalues = [1, 2]\n")
    seed7 = tmp_path / "seed7.toml"
    seed7.write_text("[sweep]\nn = 7\n[[perturbation]]\npath = 'plant.*'\nrelative = 0.1\n")
    adaptive = tmp_path / "adaptive.toml"
    sim = {**SHORT["simulation"], "solver": "dopri5", "adaptive": True}
    adaptive.write_text(to_toml({**SHORT, "simulation": sim}))
    fmt = dict(tmp=tmp_path, cfg=cfg, sweep=bad_sweep, seed=bad_seed, grid=grid, seed7=seed7,
               adaptive=adaptive)  # fmt: skip
    argv = [a.format(**fmt) for a in argv]
    rc, err = _cli(argv, capsys)
    assert rc == 2
    line = _one_clean_line(err)
    assert line.startswith("nmp-jax") and "error: " in line and names in line, line
    # rejected before any work: nothing written
    assert not (tmp_path / "t").exists() or not any((tmp_path / "t").iterdir())


@pytest.mark.parametrize("name,text,names", CLI_BAD_SWEEPS, ids=[c[0] for c in CLI_BAD_SWEEPS])
def test_cli_rejects_bad_sweep_files_in_one_line(name, text, names, tmp_path, capsys):
    cfg, sweep_file = tmp_path / "short.toml", tmp_path / "sweep.toml"
    cfg.write_text(to_toml(SHORT))
    sweep_file.write_text(text)
    argv = ["sweep", "--config", str(cfg), "--sweep", str(sweep_file), "--n", "2",
            "--no-progress", "--out", str(tmp_path / "s")]  # fmt: skip
    rc, err = _cli(argv, capsys)
    assert rc == 2
    line = _one_clean_line(err)
    assert line.startswith("nmp-jax: error: ") and names in line, line
    assert not (tmp_path / "s" / "chunks").exists() or not any(
        (tmp_path / "s" / "chunks").iterdir()
    )


@pytest.mark.parametrize(
    "command,file,content",
    [
        ("sweep", "sweep.json", "garbage"),
        ("sweep", "sweep.json", "[1, 2]"),
        ("tune", "state.npz", "garbage"),
        ("tune", "state.npz", None),  # another command's npz (a trajectory)
    ],
)
def test_cli_names_an_unreadable_file_it_would_resume_from(
    command, file, content, tmp_path, capsys
):
    # found by a review in session 21: a bare JSON or numpy message, or an internal
    # error (KeyError), that did not name the file
    cfg, out = tmp_path / "short.toml", tmp_path / "out"
    cfg.write_text(to_toml(SHORT))
    out.mkdir()
    if content is None:
        np.savez(out / file, t=np.zeros(3), y=np.zeros(3))
    else:
        (out / file).write_text(content)
    tail = ["--n", "2"] if command == "sweep" else ["--params", "F", "--steps", "1"]
    argv = [command, "--config", str(cfg), *tail, "--no-progress", "--out", str(out)]
    rc, err = _cli(argv, capsys)
    assert rc == 2
    line = _one_clean_line(err)
    assert line.startswith("nmp-jax: error: ") and str(out / file) in line, line


def test_cli_names_a_damaged_sweep_chunk_and_reruns_it_once_deleted(tmp_path, capsys):
    # found by a review in session 23: a truncated chunk or another command's .npz was
    # an internal error (exit 1), garbage NumPy's message on pickles, and another
    # chunk's file was read as these runs
    cfg, out = tmp_path / "short.toml", tmp_path / "out"
    cfg.write_text(to_toml(SHORT))
    argv = ["sweep", "--config", str(cfg), "--n", "4", "--chunk-size", "2", "--no-progress",
            "--out", str(out)]  # fmt: skip
    assert _cli(argv, capsys)[0] == 0
    with np.load(out / "runs.npz") as f:
        whole = dict(f)
    chunk = out / "chunks" / "chunk_000001.npz"
    good = chunk.read_bytes()
    damage = {
        "truncated": lambda: chunk.write_bytes(good[:3000]),
        "garbage": lambda: chunk.write_text("garbage"),
        "another npz": lambda: np.savez(chunk, t=np.zeros(3), y=np.zeros(3)),
        "another chunk": lambda: chunk.write_bytes((out / "chunks" / "chunk_000000.npz").read_bytes()),
    }  # fmt: skip
    for name, spoil in damage.items():
        spoil()
        rc, err = _cli(argv, capsys)
        line = _one_clean_line(err)
        assert rc == 2 and line.startswith(f"nmp-jax: error: {chunk}"), (name, line)
    chunk.unlink()
    assert _cli(argv, capsys)[0] == 0
    with np.load(out / "runs.npz") as f:
        assert_same_runs(dict(f), whole)


def test_cli_unexpected_error_is_one_line_unless_asked(monkeypatch, tmp_path, capsys):
    def broken(args):
        raise RuntimeError("a bug\nwith a second line")

    monkeypatch.setattr(cli, "cmd_simulate", broken)
    argv = ["simulate", "--out", str(tmp_path / "r")]
    rc, err = _cli(argv, capsys)
    assert rc == 1
    line = _one_clean_line(err)
    assert line.startswith("nmp-jax: internal error: RuntimeError: a bug (set NMP_JAX_TRACEBACK=1")
    monkeypatch.setenv("NMP_JAX_TRACEBACK", "1")
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(argv)


def test_cli_subprocess_exit_status_and_no_traceback(tmp_path):
    # the real console entry point: exit status 2, one line on stderr
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[network]\nF = -1.0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "nmp_jax.cli", "simulate", "--config", str(cfg), "--out", "x"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2
    assert (
        _one_clean_line(proc.stderr)
        == "nmp-jax: error: network.F: adaptation gain must be > 0, got -1.0"
    )


def test_cli_reproduce_writes_the_figures_and_metrics(tmp_path, capsys):
    # the main job end to end, on a short horizon: each run's RMS in metrics.json against
    # the RMS of the recorded trajectory (every sample, the run simulated again here)
    cfg, out = tmp_path / "short.toml", tmp_path / "repro"
    cfg.write_text(to_toml({"simulation": {"t1": 2.0}, "network": {"hidden": 4}}))
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(out)]) == 0
    for fig in ("fig2.png", "fig3.png", "fig_observers.png"):
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig
    summary = json.loads((out / "metrics.json").read_text())
    sc = nj.load_scenario(cfg)
    # Fig. 2's "without NN": the linear controller alone (no NN, no compensator); the
    # same structures as the command's runs, so their compiled programs are reused
    alone = dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator, enabled=False))
    runs = {"nominal": nj.run(alone, network_enabled=False), "nn_known_input": nj.run(sc)}
    for name, r in runs.items():
        e = np.asarray(r.y_ref) - np.asarray(r.y)
        m = summary["runs"][name]
        assert m["status"] == "finished"
        np.testing.assert_allclose(m["rms_error"], np.sqrt(np.mean(e**2)), rtol=1e-10)
        np.testing.assert_allclose(m["max_error"], np.max(np.abs(e)), rtol=1e-12)
    assert set(summary["runs"]) == {
        "nominal", "compensator_only", "nn_known_input", "nn_known_input_no_compensator",
        "nn_printed", "nn_printed_no_compensator",
    }  # fmt: skip
    assert set(summary["adaptation_passivity"]) == {"known_input", "printed"}
    assert "RMS |y_ref - y|" in capsys.readouterr().out
    # Fig. 2's runs diverging (an unstable internal dynamics) is exit status 3, with the
    # figures and metrics still written; the printed observer's divergence above is not
    cfg.write_text(
        to_toml({"simulation": {"t1": 2.0}, "network": {"hidden": 4}, "plant": {"z1_z1": 8.0}})
    )
    bad = tmp_path / "diverged"
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(bad)]) == cli.EXIT_NOT_FINISHED
    summary = json.loads((bad / "metrics.json").read_text())
    assert summary["runs"]["nn_known_input"]["status"] == "diverged"
    assert "Fig. 2's runs did not finish: nominal (diverged)" in capsys.readouterr().err


def test_cli_tune_writes_history_tuned_toml_and_plots(tmp_path, capsys):
    # `nmp-jax tune` end to end (three tuned numbers: forward mode by default) against
    # the library's reverse-mode tuning of the same objective (the other
    # differentiation); the tuned TOML holds the tuned gains, `nmp-jax simulate` accepts
    # it, and the report's RMS is that run's
    cfg, out = tmp_path / "short.toml", tmp_path / "tune"
    cfg.write_text(to_toml({"simulation": {"t1": 2.0}, "network": {"hidden": 4}}))
    argv = ["tune", "--config", str(cfg), "--params", "F,G,k", "--steps", "3",
            "--no-progress", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    history = json.loads((out / "history.json").read_text())
    report = json.loads((out / "report.json").read_text())
    sc, tun = resolve_tunables(nj.load_scenario(cfg), ["F", "G", "k"])
    objective = Objective(sc, tuple(tun))
    ref = tune(objective, steps=3, optimizer=optax.adam(0.05), progress=False, mode="reverse")
    assert report["mode"] == "forward" and ref.mode == "reverse" and len(history["loss"]) == 3
    np.testing.assert_allclose(history["loss"], ref.history["loss"], rtol=1e-10)
    for k, v in ref.history["params"][-1].items():
        np.testing.assert_allclose(history["params"][-1][k], v, rtol=1e-10)
    tuned = nj.load_scenario(out / "tuned.toml")
    assert set(report["tuned_params"]) == {"network.F", "network.G", "network.k"}
    for path, v in report["tuned_params"].items():
        np.testing.assert_allclose(float(getattr(tuned.network, path.split(".")[1])), v, rtol=1e-12)
    assert report["tuned_params"] != report["initial_params"]
    sim = tmp_path / "tuned.npz"
    assert cli.main(["simulate", "--config", str(out / "tuned.toml"), "--out", str(sim)]) == 0
    with np.load(sim) as r:
        rms = np.sqrt(np.mean((r["y_ref"] - r["y"]) ** 2))
        status = str(r["status"])
    np.testing.assert_allclose(report["nominal_scenario_rms"]["tuned"], rms, rtol=1e-10)
    assert report["nominal_scenario_status"]["tuned"] == status == "finished"
    for fig in ("loss.png", "responses.png"):
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig
    # state.npz keeps the mode: resuming in another names `mode`, and "auto" resumes in
    # the saved one (here made "reverse"; the run is finished, so no step is taken)
    with pytest.raises(nj.ScenarioError) as info:
        tune(objective, steps=3, optimizer=optax.adam(0.05), out=out, mode="reverse")
    assert info.value.key == "mode" and "forward" in str(info.value)
    with np.load(out / "state.npz") as f:
        saved = dict(f)
    np.savez(out / "state.npz", **(saved | {"mode": np.asarray("reverse")}))
    again = tune(objective, steps=3, optimizer=optax.adam(0.05), out=out, progress=False)
    assert again.mode == "reverse" and again.history["loss"] == history["loss"]
    np.savez(out / "state.npz", **(saved | {"mode": np.asarray("sideways")}))
    with pytest.raises(nj.ScenarioError) as info:
        tune(objective, steps=3, optimizer=optax.adam(0.05), out=out, progress=False)
    assert info.value.key == "out" and "sideways" in str(info.value)
    capsys.readouterr()


def test_cli_tune_reports_a_nominal_run_that_did_not_finish(capsys):
    # a command of 30 drives plant (27) into finite escape (as in test_tune): report.json
    # gives each run's status beside an RMS over the samples before the divergence
    # (against the trace), as strict JSON, and stderr names the run that did not finish
    sc = nj.Scenario()
    sc = dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, t1=3.0))
    bad = eqx.tree_at(lambda s: s.command.amplitude, sc, jnp.asarray(30.0, float))
    runs = {"default": nj.run(sc), "tuned": nj.run(bad)}
    capsys.readouterr()
    summary = json.loads(json.dumps(cli._nominal_summary(runs), allow_nan=False))
    err = capsys.readouterr().err
    assert summary["nominal_scenario_status"] == {"default": "finished", "tuned": "diverged"}
    assert err.strip() == "nmp-jax: the tuned scenario's nominal run did not finish (diverged)"
    for name, r in runs.items():
        before = np.asarray(r.t) < float(r.t_diverged)  # inf: every sample
        e = (np.asarray(r.y_ref) - np.asarray(r.y))[before]
        assert 0 < before.sum() < len(before) if name == "tuned" else before.all()
        np.testing.assert_allclose(
            summary["nominal_scenario_rms"][name], np.sqrt(np.mean(e**2)), rtol=1e-12
        )


def test_cli_tune_exits_3_when_the_tuned_run_does_not_finish(tmp_path, capsys):
    # the same finite escape end to end: every output is still written, the report says
    # both runs diverged, and the exit status is 3, as for `simulate`
    cfg, out = tmp_path / "escape.toml", tmp_path / "tune"
    cfg.write_text(
        to_toml(
            {"simulation": {"t1": 2.0}, "network": {"hidden": 4}, "command": {"amplitude": 30.0}}
        )
    )
    argv = ["tune", "--config", str(cfg), "--params", "k", "--steps", "1",
            "--no-progress", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == cli.EXIT_NOT_FINISHED
    report = json.loads((out / "report.json").read_text())
    assert report["nominal_scenario_status"] == {"default": "diverged", "tuned": "diverged"}
    assert np.isfinite(report["final_loss"]) and report["steps"] == 1
    r = nj.run(nj.load_scenario(out / "tuned.toml"))
    assert r.status_name == "diverged" and 0 < float(r.t_diverged) < 2.0
    err = capsys.readouterr().err
    assert "the tuned scenario's nominal run did not finish (diverged)" in err


def test_cli_tune_modes_are_the_librarys():
    sub = next(a for a in cli.make_parser()._actions if isinstance(a, argparse._SubParsersAction))
    (mode,) = [a for a in sub.choices["tune"]._actions if a.dest == "mode"]
    assert set(mode.choices) == set(MODES) and mode.default == "auto"


def _fresh_process(code: str, args: list[str], drop: tuple[str, ...], **env: str):
    """Run ``code`` in a new interpreter (JAX not started), without the variables
    ``drop`` and with ``env``; its stdout split into words, and its stderr."""
    full = {k: v for k, v in os.environ.items() if k not in drop} | env
    proc = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120, env=full
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split(), proc.stderr


_POOL = """
import os, sys
import jax.numpy as jnp
from nmp_jax import cli
if sys.argv[2] == "started":
    jnp.zeros(1).block_until_ready()
cli._set_cpu_threads(None if sys.argv[1] == "default" else int(sys.argv[1]), defaults=sys.argv[3] == "own")
print(os.environ.get("PJRT_NPROC", "unset"))
"""


@pytest.mark.parametrize(
    "arg,preset,started,caller,expected",
    [
        ("default", None, "fresh", "own", "1"),  # the command line's default: one thread
        ("default", None, "fresh", "main([...])", "unset"),  # no default for a program's call
        ("default", "4", "fresh", "own", "4"),  # the user's own PJRT_NPROC wins
        ("3", "4", "fresh", "own", "3"),  # an explicit --cpu-threads wins over it
        ("0", "4", "fresh", "own", "unset"),  # 0: XLA's default pool
        ("2", None, "started", "own", "unset"),  # too late once JAX has computed: unchanged
    ],
)
def test_cli_cpu_threads_sets_the_pool_before_jax_starts(arg, preset, started, caller, expected):
    env = {} if preset is None else {"PJRT_NPROC": preset}
    out, err = _fresh_process(_POOL, [arg, started, caller], ("PJRT_NPROC", "NPROC"), **env)
    assert out == [expected]
    if started == "started":
        assert "no effect once JAX has started" in err


_DEVICES = """
import sys
import jax
from nmp_jax import cli
arg = None if sys.argv[1] == "default" else int(sys.argv[1])
cli._set_host_devices(arg, sys.argv[2], defaults=sys.argv[3] == "own")
print(jax.device_count("cpu"))
"""


@pytest.mark.parametrize(
    "arg,command,caller,xla_flags,expected",
    [
        ("default", "sweep", "own", None, "cores"),  # sweep: one CPU device per usable core
        ("default", "sweep", "main([...])", None, "1"),  # no default for a program's call
        ("default", "simulate", "own", None, "1"),  # other commands: JAX's default
        ("3", "simulate", "main([...])", None, "3"),  # an explicit option applies to both
        ("default", "sweep", "own", "--xla_force_host_platform_device_count=5", "5"),  # user's
    ],
)
def test_cli_host_devices(arg, command, caller, xla_flags, expected):
    env = {} if xla_flags is None else {"XLA_FLAGS": xla_flags}
    out, _ = _fresh_process(_DEVICES, [arg, command, caller], ("XLA_FLAGS",), **env)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert out == [str(cores) if expected == "cores" else expected]


# -- 2. the scenario parser, fuzzed ------------------------------------------------------

FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,  # the same cases on every CI run
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
FUZZ_EXAMPLES = {"random_text": 150, "random_tables": 300, "truncated": 150, "mutated": 300}

VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**12), 10**12),
    st.booleans(),
    st.text(max_size=8),
    st.lists(st.floats(-10, 10), max_size=4),
    st.lists(st.lists(st.floats(-10, 10), max_size=3), max_size=3),
    st.sampled_from([0, 1, -1, 2, 3, 0.0, 1.0, -1.0, 1e-300, 1e300, 2**31, 0.01, 0.2, 0.5]),
)


def parses_cleanly(text: str) -> nj.Scenario | None:
    """A valid scenario, or ``None`` after a clean :class:`ScenarioError` naming a key.
    Anything else (another exception) fails the test."""
    try:
        scenario = nj.loads_scenario(text, source="fuzz.toml")
    except nj.ScenarioError as e:
        assert e.key and str(e).startswith(e.key + ": "), str(e)
        assert "\n" not in str(e), "the command line prints one line"
        return None
    assert isinstance(scenario, nj.Scenario)
    return scenario


@settings(FUZZ, max_examples=FUZZ_EXAMPLES["random_text"])
@given(st.text(max_size=300))
def test_fuzz_random_text(text):
    parses_cleanly(text)


@st.composite
def random_tables(draw):
    """Sections and keys mostly from the schema (some unknown), random values."""
    data = {}
    for section in draw(st.lists(st.sampled_from([*SCHEMA, "bogus"]), max_size=4, unique=True)):
        keys = [*SCHEMA.get(section, {}), "bogus"]
        data[section] = {
            k: draw(VALUES) for k in draw(st.lists(st.sampled_from(keys), max_size=3, unique=True))
        }
    return to_toml(data)


@settings(FUZZ, max_examples=FUZZ_EXAMPLES["random_tables"])
@given(random_tables())
def test_fuzz_random_tables(text):
    parses_cleanly(text)


@settings(FUZZ, max_examples=FUZZ_EXAMPLES["truncated"])
@given(st.integers(0, len(EXAMPLE)))
def test_fuzz_truncated_example(n):
    parses_cleanly(EXAMPLE[:n])


@st.composite
def mutated_example(draw):
    lines = EXAMPLE.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["delete", "duplicate", "value", "key", "swap", "insert"]))
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "value" and "=" in lines[i]:
            lines[i] = lines[i].split("=")[0] + "= " + toml_value(draw(VALUES))
        elif op == "key" and lines[i]:
            j = draw(st.integers(0, len(lines[i]) - 1))
            lines[i] = lines[i][:j] + draw(st.characters()) + lines[i][j + 1 :]
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "insert":
            lines.insert(i, draw(st.text(max_size=20)))
        lines = lines or [""]
    return "\n".join(lines)


@settings(FUZZ, max_examples=FUZZ_EXAMPLES["mutated"])
@given(mutated_example())
def test_fuzz_mutated_example(text):
    parses_cleanly(text)


def test_fuzzer_reaches_both_outcomes():
    # the mutations must leave some files valid and make others invalid, or the fuzz
    # tests above would only ever see one branch
    rng = np.random.default_rng(0)
    lines = EXAMPLE.splitlines()
    values = [ln for ln in range(len(lines)) if "=" in lines[ln] and not lines[ln].startswith("#")]
    outcomes = set()
    for i in rng.choice(values, 12, replace=False):
        mutated = list(lines)
        mutated[i] = mutated[i].split("=")[0] + "= -1.0"
        outcomes.add(parses_cleanly("\n".join(mutated)) is None)
    assert outcomes == {True, False}


# -- 3. determinism ----------------------------------------------------------------------

NOISY = {"simulation": {"t1": 3.0}, "disturbance": {"noise_std": 0.02, "noise_seed": 5}}
FIELDS = nj.Result.ARRAYS + ("M_final", "N_final", "status", "t_diverged")


def _arrays(r: nj.Result, i: int | None = None) -> dict[str, np.ndarray]:
    return {k: np.asarray(getattr(r, k) if i is None else getattr(r, k)[i]) for k in FIELDS}


def _bit_identical(a, b) -> bool:
    return all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def _with_seed(scenario, seed):
    return eqx.tree_at(lambda s: s.disturbance.noise_seed, scenario, seed)


@pytest.fixture(scope="module")
def noisy():
    sc = nj.scenario_from_dict(NOISY)
    return sc, _arrays(nj.run(sc))


def test_rerun_is_bit_identical(noisy):
    sc, first = noisy
    assert _bit_identical(_arrays(nj.run(sc)), first)
    # the seed matters: another seed gives another run
    other = _arrays(nj.run(_with_seed(sc, 6)))
    assert np.max(np.abs(other["y"] - first["y"])) > 1e-3


def test_jit_is_bit_identical(noisy):
    # another compiled program (the seed traced inside an outer jit), called twice
    sc, first = noisy
    f = jax.jit(lambda seed: nj.run(_with_seed(sc, seed)))
    a, b = _arrays(f(jnp.asarray(5, jnp.int32))), _arrays(f(jnp.asarray(5, jnp.int32)))
    assert _bit_identical(a, b)
    # against the run compiled on its own: the same numbers up to XLA's reordering
    assert a["status"] == first["status"]
    for k in nj.Result.ARRAYS:
        np.testing.assert_allclose(a[k], first[k], rtol=0, atol=1e-12, err_msg=k)


def test_vmap_is_bit_identical_on_rerun_and_matches_single_runs(noisy):
    sc, first = noisy
    batched = jax.vmap(lambda seed: nj.run(_with_seed(sc, seed)))
    seeds = jnp.asarray([4, 5, 6], jnp.int32)
    a, b = batched(seeds), batched(seeds)
    assert _bit_identical(_arrays(a), _arrays(b))
    # against the single run of seed 5: XLA may vectorise a batch differently and move
    # the last bits (measured here: bit-identical), not more
    one = _arrays(a, 1)
    assert one["status"] == first["status"]
    for k in nj.Result.ARRAYS:
        np.testing.assert_allclose(one[k], first[k], rtol=0, atol=1e-12, err_msg=k)


# -- 4. numerical traps ------------------------------------------------------------------

F32_SCRIPT = """
import sys, numpy as np, jax
import nmp_jax as nj
assert not jax.config.jax_enable_x64
r = nj.run(nj.Scenario())
assert r.y.dtype == np.float32, r.y.dtype
np.savez(sys.argv[1], y=np.asarray(r.y), u=np.asarray(r.u), rms=float(nj.tracking_rms(r)),
         status=int(r.status))
"""
#: measured float32 - float64 differences over the 90 s example (README)
F32_MAX_DY, F32_REL_RMS = 5e-3, 5e-3


@pytest.fixture(scope="module")
def paper_run():
    return nj.run(nj.Scenario())


def test_float32_accuracy_against_float64(tmp_path, paper_run):
    out = tmp_path / "f32.npz"
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    subprocess.run([sys.executable, "-c", F32_SCRIPT, str(out)], check=True, env=env, timeout=600)
    with np.load(out) as f32:
        assert int(f32["status"]) == 0
        dy = np.max(np.abs(f32["y"] - np.asarray(paper_run.y)))
        rms64 = float(nj.tracking_rms(paper_run))
        rel = abs(float(f32["rms"]) - rms64) / rms64
    assert 1e-7 < dy < F32_MAX_DY  # float32 really ran, and stays close
    assert rel < F32_REL_RMS


F32_IMPLICIT = """
import sys, numpy as np, jax, equinox as eqx
import nmp_jax as nj
assert not jax.config.jax_enable_x64
cfg = nj.SimulationConfig(t1=3.0, solver=sys.argv[2])
r = nj.run(eqx.tree_at(lambda s: s.simulation, nj.Scenario(), cfg))
assert r.y.dtype == np.float32, r.y.dtype
np.save(sys.argv[1], np.asarray([int(r.status), float(nj.tracking_rms(r))]))
# a step count past int32, which diffrax counts in here: named (an OverflowError in jit)
cfg = nj.SimulationConfig(t1=0.1, solver="dopri5", adaptive=True, max_steps=2**31)
try:
    nj.run(eqx.tree_at(lambda s: s.simulation, nj.Scenario(), cfg))
    raise AssertionError("max_steps = 2**31 ran in float32 mode")
except nj.ScenarioError as e:
    assert e.key == "simulation.max_steps", e
    assert str(e).startswith("simulation.max_steps: `max_steps`=2147483648 is more than 2,147,483,647"), e
"""


# kvaerno3 is slow: a fresh process and two more compiles, for the same Newton solve
@pytest.mark.parametrize("solver", ["kvaerno5", pytest.param("kvaerno3", marks=pytest.mark.slow)])
def test_float32_runs_implicit_solvers_and_names_a_step_count_past_int32(tmp_path, solver):
    # found by a review in session 23: VeryChord judged its Newton iteration diverged at
    # float32 roundoff, and both runs (kvaerno3, kvaerno5) were solver_failure within
    # 0.01 s. Now it finishes, and its RMS error is float64's to float32's precision
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    out = tmp_path / "f32.npy"
    subprocess.run(
        [sys.executable, "-c", F32_IMPLICIT, str(out), solver], check=True, env=env, timeout=600
    )
    status, rms = np.load(out)
    cfg = nj.SimulationConfig(t1=3.0, solver=solver)
    r64 = nj.run(eqx.tree_at(lambda s: s.simulation, nj.Scenario(), cfg))
    assert status == nj.Status.FINISHED == int(r64.status)
    rms64 = float(nj.tracking_rms(r64))
    assert 1e-9 < abs(rms - rms64) / rms64 < 1e-3, (rms, rms64)  # float32 ran


def test_a_step_count_past_int32_runs_in_float64():
    # in float64 such a count runs (a first version of session 23 refused it), as the
    # default does
    runs = [
        nj.run(eqx.tree_at(lambda s: s.simulation, nj.Scenario(),
                           nj.SimulationConfig(t1=0.1, solver="dopri5", adaptive=True, max_steps=m)))
        for m in (4096, 2**40)
    ]  # fmt: skip
    assert runs[0].status_name == runs[1].status_name == "finished"
    np.testing.assert_array_equal(runs[0].y, runs[1].y)


def _compiled(scenario: nj.Scenario):
    loop = nj.build(scenario)
    dyn, static = eqx.partition(loop, eqx.is_array)
    fn = jax.jit(lambda d: nj.simulate(eqx.combine(d, static), scenario.simulation))
    return fn.lower(dyn).compile(), dyn


def test_one_hour_horizon_runs_in_memory_independent_of_the_horizon():
    # save only the first and last samples: the compiled program's buffers are then the
    # same for 90 s and for 1 h (the loop state is carried, never stored per step)
    short, hour = (
        _compiled(nj.scenario_from_dict({"simulation": {"t1": t1, "save_every": round(t1 / 0.01)}}))
        for t1 in (90.0, 3600.0)
    )
    temp = [c.memory_analysis().temp_size_in_bytes for c, _ in (short, hour)]
    assert temp[0] == temp[1]
    compiled, dyn = hour
    r = compiled(dyn)
    assert r.status_name == "finished" and r.y.shape == (2,)
    assert np.isfinite(float(r.metrics.sum_e2)) and int(r.metrics.count) == 360_001


STIFF = {"plant": {"z2_z2": -300.0}, "simulation": {"t1": 5.0}}


@pytest.fixture(scope="module")
def stiff_runs():
    def run(**sim):
        data = {**STIFF, "simulation": {**STIFF["simulation"], **sim}}
        return nj.run(nj.scenario_from_dict(data))

    return {
        "rk4": run(),
        "dopri5": run(solver="dopri5", adaptive=True, rtol=1e-8, atol=1e-10),
        "kvaerno5": run(solver="kvaerno5", adaptive=True, rtol=1e-8, atol=1e-10),
    }


def test_stiff_plant_fixed_step_default_reports_instability(stiff_runs):
    # RK4 is stable for |lambda h| < 2.785: lambda = -300, h = 0.01 gives 3
    r = stiff_runs["rk4"]
    assert r.status_name == "diverged" and 0 < float(r.t_diverged) < 5.0
    alive = np.asarray(r.t) < float(r.t_diverged)
    assert np.all(np.isfinite(np.asarray(r.y)[alive]))
    assert np.all(np.isnan(np.asarray(r.y)[~alive]))  # no garbage after the divergence
    assert all(np.isfinite(v) for v in jax.tree_util.tree_leaves(r.metrics))


def test_stiff_plant_adaptive_explicit_and_implicit_agree(stiff_runs):
    a, b = stiff_runs["dopri5"], stiff_runs["kvaerno5"]
    assert a.status_name == b.status_name == "finished"
    np.testing.assert_allclose(np.asarray(a.y), np.asarray(b.y), rtol=0, atol=1e-8)


def test_cli_reports_a_diverged_run_as_diverged(stiff_runs, tmp_path, capsys):
    cfg, out = tmp_path / "stiff.toml", tmp_path / "run.npz"
    cfg.write_text(to_toml(STIFF))
    # the arrays are written, and the exit status says the run did not finish
    assert cli.main(["simulate", "--config", str(cfg), "--out", str(out)]) == cli.EXIT_NOT_FINISHED
    expected = float(stiff_runs["rk4"].t_diverged)
    captured = capsys.readouterr()
    assert f"run: diverged at t = {expected:.3f} s" in captured.out
    assert "did not finish (diverged)" in _one_clean_line(captured.err)
    with np.load(out) as f:
        assert str(f["status"]) == "diverged" and float(f["t_diverged"]) == expected


def test_stiff_example_file_runs():
    path = importlib.resources.files("nmp_jax") / "examples" / "stiff.toml"
    sc = nj.load_scenario(path)
    assert float(sc.plant.z2_z2) == -300.0 and sc.simulation.adaptive


# -- 5. faults in a sweep, and resuming ----------------------------------------------------

FAULT_RUNS = 10_000
#: large commands and +/-20 % on every plant coefficient, 5 s: about a third diverge
FAULT_SCENARIO = {"simulation": {"t1": 5.0}}
FAULT_AMPLITUDE = (0.5, 6.0)


@pytest.fixture(scope="module")
def fault_sweep(tmp_path_factory):
    sc = nj.scenario_from_dict(FAULT_SCENARIO)
    perts = [p for p in default_perturbations(sc) if p.path != "command.amplitude"]
    perts.append(Perturbation("command.amplitude", "uniform", *FAULT_AMPLITUDE))
    out = tmp_path_factory.mktemp("fault_sweep")
    return sweep(sc, perts, FAULT_RUNS, 0, chunk_size=1000, out=out, progress=False), out


def test_fault_sweep_accounts_for_every_run(fault_sweep):
    res, out = fault_sweep
    runs = res.runs
    np.testing.assert_array_equal(np.sort(runs["index"]), np.arange(FAULT_RUNS))
    with np.load(out / "runs.npz") as f:  # and on disk
        np.testing.assert_array_equal(np.sort(f["index"]), np.arange(FAULT_RUNS))
    s = res.summary
    for loop in ("nn", "nominal"):
        status = runs[f"{loop}_status"]
        counts = {
            name: int(np.sum(status == v))
            for v, name in enumerate(("bounded", "diverged", "solver_failure"))
        }
        assert sum(counts.values()) == FAULT_RUNS
        assert {k: s[loop][k] for k in counts} == counts
        assert 0.2 < counts["diverged"] / FAULT_RUNS < 0.5, counts
        t_div = runs[f"{loop}_t_diverged"]
        assert np.all((t_div[status == 1] > 0) & (t_div[status == 1] <= 5.0))
        assert np.all(t_div[status == 0] == INF)
        for k, v in runs.items():
            if k.startswith(loop) and k != f"{loop}_t_diverged":
                assert np.all(np.isfinite(v)), k
    json.dumps(s, allow_nan=False)  # no NaN or inf anywhere in the summary
    # each reported divergence carries its draw: every perturbed path, and its time
    paths = [p for p in s["nn_diverged_runs"][0] if p.startswith(("plant.", "command."))]
    assert "command.amplitude" in paths and len(paths) == 11
    assert all(set(paths) <= set(d) and d["t_diverged"] > 0 for d in s["nn_diverged_runs"])


TUNE_SCRIPT = """
import os, signal, sys, jax, optax
jax.config.update("jax_enable_x64", True)
import nmp_jax as nj
from nmp_jax._tune import Objective, resolve_tunables, tune
sc = nj.scenario_from_dict({"simulation": {"t1": 2.0}, "network": {"hidden": 4}})
sc, tun = resolve_tunables(sc, ["F", "G", "k"])
objective = Objective(sc, tuple(tun), checkpoints=None)
kill_after = int(sys.argv[1])  # a real SIGKILL, from inside, right after that step's save


def callback(step, loss):
    if step + 1 == kill_after:
        os.kill(os.getpid(), signal.SIGKILL)


for out in sys.argv[2:]:  # resume (or start) each folder, one compile for all
    tune(objective, steps=5, optimizer=optax.adam(0.05), patience=None, out=out,
         progress=False, callback=callback if kill_after else None)
"""


@pytest.mark.slow
def test_killed_tuning_resumes_to_identical_results(tmp_path):
    # slow: two fresh processes compile the tuning step; in-process resumes are in
    # test_tune.py (test_interrupted_tuning_resumes_without_loss and the next)
    broken, whole = tmp_path / "broken", tmp_path / "whole"
    cmd = [sys.executable, "-c", TUNE_SCRIPT]
    killed = subprocess.run(cmd + ["2", str(broken)], capture_output=True, timeout=600)
    assert killed.returncode == -signal.SIGKILL
    with np.load(broken / "state.npz") as f:
        assert int(f["step"]) == 2  # killed mid-run, after its second step
    # resume the killed run, then an unbroken one, in one process
    subprocess.run(
        cmd + ["0", str(broken), str(whole)], check=True, timeout=600, capture_output=True
    )
    hb = json.loads((broken / "history.json").read_text())
    hw = json.loads((whole / "history.json").read_text())
    assert len(hw["loss"]) == 5
    assert hb["loss"] == hw["loss"] and hb["params"] == hw["params"]
    with np.load(broken / "state.npz") as b, np.load(whole / "state.npz") as w:
        for k in set(w.files) - {"history"}:  # theta and the optimiser state
            np.testing.assert_array_equal(b[k], w[k], err_msg=k)


# -- the README's figures ----------------------------------------------------------------


def test_readme_reliability_figures():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Reliability", 1)[1].split("\n## ", 1)[0]
    figures = {
        "bad scenarios": len(CLI_BAD) + len(MALFORMED_TOML),
        "bad arguments": len(CLI_BAD_ARGS),
        "bad sweep files": len(CLI_BAD_SWEEPS),
        "bad Python calls": len(BAD_PYTHON),
        "fuzzed files": sum(FUZZ_EXAMPLES.values()),
        "property-test cases": sum(PROPERTY_EXAMPLES.values()),
        "sweep runs": FAULT_RUNS,
    }
    for name, n in figures.items():
        m = re.search(rf"\*\*([\d,]+)\*\* {name}", section)
        assert m, f"README's Reliability section lacks '**N** {name}'"
        assert int(m.group(1).replace(",", "")) == n, name


@pytest.mark.filterwarnings("ignore:A JAX array is being set as static")  # as they are
@pytest.mark.parametrize(
    "name,call,exception,key", BAD_PYTHON, ids=[case[0] for case in BAD_PYTHON]
)
def test_python_api_names_the_bad_argument(name, call, exception, key):
    # before session 19 these gave a JAX error from deep inside, an AttributeError, a
    # bare assertion, or ran silently (the loader refuses each in a file)
    with pytest.raises(exception) as info:
        call()
    if isinstance(info.value, nj.ScenarioError):
        assert info.value.key == key, str(info.value)
    else:
        assert f"`{key}" in str(info.value), str(info.value)  # `theta` or `theta['F']`
    assert "\n" not in str(info.value).strip()


def test_a_traced_nan_input_is_not_counted_in_the_statistics():
    # under jit the NaN is not refused (it is traced): the run diverges at once and its
    # statistics cover the finite part only, which is empty (they were NaN, from the
    # non-finite first sample)
    sc = nj.Scenario(simulation=nj.SimulationConfig(t1=0.2))
    r = jax.jit(lambda x0: nj.run(dataclasses.replace(sc, plant_x0=x0)))(
        jnp.array([jnp.nan, 0.0, 0.0])
    )
    assert r.status_name == "diverged" and float(r.t_diverged) <= 0.2
    m = r.metrics
    assert int(m.count) == 0 and float(m.sum_e2) == 0.0 and float(m.max_abs_u) == 0.0
    assert float(nj.tracking_rms(r)) == 0.0


def test_plots_take_the_result_objects_and_name_a_wrong_argument():
    from nmp_jax import plots

    sc = nj.Scenario(simulation=nj.SimulationConfig(t1=0.2))
    r = nj.run(sc)
    fig = plots.output_response(r)  # one run, as well as a dict of them
    np.testing.assert_array_equal(fig.axes[0].lines[2].get_ydata(), np.asarray(r.y))
    assert plots.observer_comparison(r).axes and plots.modelling_error(r).axes
    for bad in ({}, [r], {"a": "run"}):
        with pytest.raises(TypeError, match="`runs"):
            plots.output_response(bad)
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), r)
    with pytest.raises(ValueError, match="batch"):
        plots.modelling_error(batch)
    res = nj.sweep(sc, [nj.Perturbation("plant.z1_z1", relative=0.1)], 2, progress=False)
    fig = plots.sweep_histogram(res)  # the SweepResult, as well as its runs
    assert sum(p.get_height() for p in fig.axes[0].patches) == 4  # 2 runs, 2 loops
    with pytest.raises(ValueError, match="`quantity`"):
        plots.sweep_map(res, quantity="foo")
    with pytest.raises(TypeError, match="`runs`"):
        plots.sweep_histogram([1, 2])
    result = nj.TuneResult(sc, {}, {"loss": [3.0, 2.0, 1.0]}, (), {}, sc, 2)
    np.testing.assert_array_equal(plots.tuning_loss(result).axes[0].lines[0].get_ydata(), [3, 2, 1])
    with pytest.raises(TypeError, match="`history`"):
        plots.tuning_loss({})


class _LimitedPlant(nj.AbstractPlant):
    """Plant (27)'s structure with fields a user may add: an infinite limit, a callable."""

    limit: jax.Array
    shape: object  # a function, a leaf the checks leave alone
    gain: float = 1.0  # a Python float, which a fault can set
    relative_degree: int = eqx.field(default=1, static=True, init=False)
    order: int = eqx.field(default=3, static=True, init=False)

    def internal(self, z0, xi):
        return nj.CDC2002Plant().internal(z0, xi)

    def h(self, z0, xi, u):
        return nj.CDC2002Plant().h(
            z0, xi, self.gain * jnp.clip(self.shape(u), -self.limit, self.limit)
        )


def test_legitimate_python_inputs_pass_the_checks():
    # what the input checks must not refuse (each ran before them; found by a review of
    # the checks in session 19): settings the loop never reads, lists for vectors, a
    # user plant's own leaves, a fault on a Python float, generators, zero tolerances
    sc = nj.Scenario(simulation=nj.SimulationConfig(t1=0.2))
    R = dataclasses.replace
    off = R(sc, network=R(sc.network, enabled=False, F=0.0, G=0.0))  # frozen weights
    K = np.asarray(nj.build(sc).observer.K)
    fine = {
        "network off, F = G = 0": off,
        "compensator off, lqr_R = 0": R(
            sc, compensator=R(sc.compensator, enabled=False, lqr_R=0.0)
        ),
        "explicit K, speed 1 unused": R(sc, observer=R(sc.observer, K=K, speed=1.0)),
        "plant_x0 a list": R(sc, plant_x0=[0.1, 0.0, 0.0]),
        "M0 a list": R(sc, network=R(sc.network, M0=[0.01] * 11)),
        "own plant": R(sc, plant=_LimitedPlant(limit=jnp.asarray(jnp.inf), shape=jnp.tanh)),
        "fault on a float": R(
            eqx.tree_at(lambda s: s.plant.xi_u, sc, 0.8),
            fault=nj.FaultConfig(coefficient="xi_u", value=0.5, time=0.1),
        ),
        "zero rtol": R(sc, simulation=nj.SimulationConfig(t1=0.2, solver="tsit5", rtol=0.0)),
    }
    for name, s in fine.items():
        nj.validate(s)  # the checks of a file, and the design conditions
        loop = nj.build(s)
        assert isinstance(loop, nj.ClosedLoop), name
    nj.build(sc, network_enabled=False)  # and run's override
    # the list runs as the array does
    a, b = nj.run(fine["plant_x0 a list"]), nj.run(R(sc, plant_x0=np.array([0.1, 0.0, 0.0])))
    np.testing.assert_array_equal(np.asarray(a.y), np.asarray(b.y))
    # generators are read once, as lists
    perts = [nj.Perturbation("network.F", relative=0.1)]
    plan = nj._sweep.make_plan(sc, (p for p in perts), 2)
    assert plan.param_names == ("network.F",)
    assert [t.path for t in nj.resolve_tunables(sc, (n for n in ["F"]))[1]] == ["network.F"]
    # a long horizon's file loads; only a run that would save every sample is refused
    long = nj.loads_scenario("[simulation]\nt1 = 2e5\n")
    with pytest.raises(nj.ScenarioError, match="`save_every`") as e:
        nj.run(long)
    assert e.value.key == "simulation.save_every"  # the file's key, not simulate's argument
    with pytest.raises(ValueError, match="^`save_every`=1 saves 20000000"):
        nj.simulate(nj.build(long), long.simulation)  # simulate names its own argument
    loop = nj.build(sc)
    kw = loop_parts(loop)
    assembled = nj.assemble(**kw, sample_period=0.01, delay_steps=20.0, window=3)
    assert assembled.delay_steps == 20
