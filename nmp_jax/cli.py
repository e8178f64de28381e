"""Command line: ``nmp-jax simulate | reproduce | sweep | tune``.

Errors in the input (and unreadable or unwritable paths) are printed as one line naming
the key or path, with exit status 2; an unexpected error is one line with exit status 1
(``NMP_JAX_TRACEBACK=1`` shows its traceback). Never a traceback by default. A
``simulate`` run that diverges writes its arrays and exits with status 3, and so does
``reproduce`` when a run of Fig. 2 (the nominal loop, the NN loop) does not finish, and
``tune`` when the tuned scenario's nominal run does not.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

#: exit status when the run the command is for diverged or its solver failed
EXIT_NOT_FINISHED = 3
#: ``tune``'s held-out draws start this many indices past the training batch
HELDOUT_OFFSET = 10_000


def _can_still_set(option: str, explicit: bool) -> bool:
    """Whether JAX has yet to start (so that a setting read at start-up still applies);
    if not, say so when the user asked for ``option``."""
    try:  # a private helper of JAX's; without it, assume JAX has not started
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:
        return True
    if not backends_are_initialized():
        return True
    # called in a process that already computed (a notebook, a test): too late
    if explicit:
        print(f"nmp-jax: note: {option} has no effect once JAX has started", file=sys.stderr)
    return False


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _set_host_devices(devices: int | None, command: str, *, defaults: bool) -> None:
    """The number of CPU devices (``jax_num_cpu_devices``) before JAX starts. ``None``:
    with ``defaults``, one per usable core for ``sweep``, which shards its chunks over
    them (1.85x on 2 cores, README "Monte Carlo robustness sweeps"), else JAX's default.
    Only the CPU backend's device count; a GPU, if present, stays the default device."""
    explicit = devices is not None
    if not explicit:
        if not defaults:
            return
        flags = os.environ.get("XLA_FLAGS", "")
        if command != "sweep" or "xla_force_host_platform_device_count" in flags:
            return
        devices = _usable_cores()
    if _can_still_set("--host-devices", explicit):
        import jax

        jax.config.update("jax_num_cpu_devices", devices)


def _set_cpu_threads(threads: int | None, *, defaults: bool) -> None:
    """Size XLA:CPU's intra-op thread pool (``PJRT_NPROC``) before JAX creates its CPU
    client. ``None``: with ``defaults``, keep ``PJRT_NPROC`` / ``NPROC`` if set, else 1.
    0: XLA's default (one thread per core). The loop's kernels are small: the thunk
    executor's hand-offs between pool threads cost more than they gain (README,
    "XLA:CPU's thread pool")."""
    explicit = threads is not None
    if not explicit:
        if not defaults or "PJRT_NPROC" in os.environ or "NPROC" in os.environ:
            return
        threads = 1
    if not _can_still_set("--cpu-threads", explicit):
        return
    if threads == 0:
        os.environ.pop("PJRT_NPROC", None)
        os.environ.pop("NPROC", None)
    else:
        os.environ["PJRT_NPROC"] = str(threads)


def _enable_x64() -> None:
    # The command line computes in float64 (the library never flips this on import).
    import jax

    jax.config.update("jax_enable_x64", True)


def _load(config: str | None):
    import nmp_jax as nj
    from nmp_jax.examples import cdc2002

    return cdc2002.scenario() if config is None else nj.load_scenario(config)


def _describe(label: str, result) -> str:
    from nmp_jax._metrics import tracking_rms

    status = result.status_name
    line = f"{label}: {status}"
    if status != "finished":
        line += f" at t = {float(result.t_diverged):.3f} s"
    return line + f", RMS |y_ref - y| = {float(tracking_rms(result)):.4g}"


def cmd_simulate(args) -> int:
    import nmp_jax as nj

    scenario = _load(args.config)
    out = Path(args.out)
    if out.suffix != ".npz" and not out.is_dir():
        out = out.with_name(out.name + ".npz")  # what np.savez writes, so what we report
    if out.is_dir():
        raise nj.ScenarioError(
            "--out", f"{out} is a folder; name the file, e.g. {out / 'traj.npz'}"
        )
    out.parent.mkdir(parents=True, exist_ok=True)  # fail before the run, not after it
    result = nj.run(scenario, network_enabled=False if args.no_network else None)
    np.savez(out, **result.to_numpy())
    print(_describe("run", result))
    print(f"wrote {out}")
    if result.status_name != "finished":
        print(f"nmp-jax: the run did not finish ({result.status_name})", file=sys.stderr)
        return EXIT_NOT_FINISHED
    return 0


def _variant(scenario, *, variant: str | None = None, compensator: bool | None = None):
    s = scenario
    if variant is not None:
        s = replace(s, observer=replace(s.observer, variant=variant))
    if compensator is not None:
        s = replace(s, compensator=replace(s.compensator, enabled=compensator))
    return s


def reproduction_runs(scenario) -> dict[str, object]:
    """The runs behind Figs. 2-3 and ``metrics.json``, by name."""
    import nmp_jax as nj

    runs = {
        "nominal": nj.run(_variant(scenario, compensator=False), network_enabled=False),
        "compensator_only": nj.run(_variant(scenario, compensator=True), network_enabled=False),
    }
    for variant in ("known_input", "printed"):
        for comp in (True, False):
            name = f"nn_{variant}" + ("" if comp else "_no_compensator")
            runs[name] = nj.run(
                _variant(scenario, variant=variant, compensator=comp), network_enabled=True
            )
    return runs


def cmd_reproduce(args) -> int:
    import nmp_jax as nj
    from nmp_jax import plots
    from nmp_jax._fields import finite_or_none
    from nmp_jax._metrics import run_metrics

    t0 = time.perf_counter()
    scenario = _load(args.config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = reproduction_runs(scenario)
    variant = scenario.observer.variant
    main_nn = f"nn_{variant}" + ("" if scenario.compensator.enabled else "_no_compensator")
    fig = plots.output_response({"without NN": runs["nominal"], "with NN": runs[main_nn]})
    fig.savefig(out / "fig2.png", dpi=120)
    fig = plots.modelling_error(runs[main_nn])
    fig.savefig(out / "fig3.png", dpi=120)
    fig = plots.observer_comparison(
        {
            "known_input observer": runs["nn_known_input"],
            "printed observer (21)": runs["nn_printed"],
        },
        t_max=min(20.0, scenario.simulation.t1),
    )
    fig.savefig(out / "fig_observers.png", dpi=120)
    metrics = {}
    for name, r in runs.items():
        m = run_metrics(r)
        metrics[name] = {
            "status": r.status_name,
            "t_diverged": finite_or_none(r.t_diverged),
            **{k: finite_or_none(v) for k, v in m.items() if k not in ("status", "t_diverged")},
        }
    # Why an observer variant holds or fails: min Re W(j omega) (nmp_jax._analysis)
    omega = np.logspace(-3, 3, 2000)
    passivity = {}
    for v in ("known_input", "printed"):
        W = nj.adaptation_frequency_response(nj.build(_variant(scenario, variant=v)), omega)
        i = int(np.argmin(np.real(W)))
        passivity[v] = {"min_re_W": float(np.real(W[i])), "at_omega_rad_s": float(omega[i])}
    summary = {
        "runs": metrics,
        "adaptation_passivity": passivity,
        "figure2_runs": {"without NN": "nominal", "with NN": main_nn},
        "scenario": args.config or "nmp_jax/examples/cdc2002.toml",
        "wall_time_s": round(time.perf_counter() - t0, 2),
    }
    (out / "metrics.json").write_text(
        json.dumps(finite_or_none(summary), indent=2, allow_nan=False)
    )
    for name, r in runs.items():
        print(_describe(name, r))
    print(
        f"wrote {out / 'fig2.png'}, {out / 'fig3.png'}, {out / 'fig_observers.png'}, {out / 'metrics.json'}"
    )
    # the printed observer's runs may diverge (they do in the paper's example); Fig. 2's
    # may not: the figures would show a diverged run
    failed = [n for n in ("nominal", main_nn) if runs[n].status_name != "finished"]
    if failed:
        states = ", ".join(f"{n} ({runs[n].status_name})" for n in failed)
        print(f"nmp-jax: Fig. 2's runs did not finish: {states}", file=sys.stderr)
        return EXIT_NOT_FINISHED
    return 0


def _checkpoints_arg(text: str) -> int | str | None:
    """``--checkpoints``: ``auto``, ``none`` or an integer (checked by the Objective)."""
    if text.lower() in ("auto", "none"):
        return None if text.lower() == "none" else "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be auto, none or an integer, got {text!r}"
        ) from None


def _default_traces(K: int, most: int = 100) -> int:
    """The largest divisor of the sample count K not above ``most``."""
    return max(d for d in range(1, most + 1) if K % d == 0)


def cmd_sweep(args) -> int:
    from nmp_jax import plots
    from nmp_jax._scenario import ScenarioError, require_seed
    from nmp_jax._sweep import default_perturbations, load_sweep_file, sweep

    scenario = _load(args.config)
    settings: dict = {}
    if args.sweep:
        perturbations, settings = load_sweep_file(args.sweep)
    else:
        perturbations = default_perturbations(scenario)
    n = args.n if args.n is not None else settings.get("n", 1000)
    seed = args.seed if args.seed is not None else settings.get("seed", 0)
    require_seed("--seed" if args.seed is not None else "sweep.seed", seed)
    chunk = args.chunk_size if args.chunk_size is not None else settings.get("chunk_size", 256)
    K = scenario.simulation.num_samples(scenario.sample_period)
    traces = settings.get("traces", _default_traces(K))
    out = Path(args.out)
    t0 = time.perf_counter()
    try:
        result = sweep(
            scenario, perturbations, n, seed, chunk_size=chunk, out=out,
            resume=not args.no_resume, traces=traces, progress=not args.no_progress,
        )  # fmt: skip
    except ScenarioError as e:
        # a setting the sweep file gave (not overridden by an option): named as its key
        if e.key in settings and getattr(args, e.key, None) is None:
            raise ScenarioError(f"sweep.{e.key}", str(e).split(": ", 1)[1]) from None
        raise
    wall = time.perf_counter() - t0
    runs = result.runs
    plots.sweep_envelope(runs).savefig(out / "envelope.png", dpi=120)
    plots.sweep_histogram(runs).savefig(out / "histogram.png", dpi=120)
    written = ["summary.json", "runs.npz", "envelope.png", "histogram.png"]
    if len(result.plan.grids) == 2:
        # one pair of maps per structural variant (map_bounded_0.png, ...)
        several = len(result.plan.variants) > 1
        for j in range(len(result.plan.variants)) if several else (None,):
            suffix = "" if j is None else f"_{j}"
            for quantity, name in (("bounded_rate", "map_bounded"), ("median_rms", "map_rms")):
                fig = plots.sweep_map(result, quantity=quantity, variant=j)
                fig.savefig(out / f"{name}{suffix}.png", dpi=120)
                written.append(f"{name}{suffix}.png")
    s = result.summary
    # with structural variants: the nominal loop once (it is the same in each), the
    # adaptive loop per variant
    blocks = [("nominal", s["nominal"])] + (
        [(_variant_label(v["variant"]), v["nn"]) for v in s["per_variant"]]
        if "per_variant" in s
        else [("nn", s["nn"])]
    )
    for label, b in blocks:
        ci = b["bounded_rate_ci95"]
        median = b["rms_error"]["q50"]
        print(
            f"{label:8s}: bounded {b['bounded']}/{b['runs']}"
            + (f" (95% CI {ci[0]:.3f}-{ci[1]:.3f})" if ci else "")
            + (f", median RMS {median:.4g}" if median is not None else ", no run bounded")
            + (f"; {b['design_failed']} runs' drawn design failed its checks"
               if b["design_failed"] else "")
        )  # fmt: skip
    print(
        f"{s['total_runs']} paired runs in {wall:.1f} s; wrote {', '.join(str(out / w) for w in written)}"
    )
    return 0


def _variant_label(variant: dict) -> str:
    """``nn (network.hidden = 4)``: the adaptive loop of one structural variant."""
    return "nn (" + ", ".join(f"{k} = {v}" for k, v in variant.items()) + ")"


def _nominal_summary(results: dict) -> dict:
    """The RMS tracking error and status of each named run (``{"default": r, "tuned":
    r}``) for ``report.json``; a run that did not finish is also said on stderr. The
    RMS is over the samples before a divergence, so the status goes with it."""
    import nmp_jax as nj

    for name, r in results.items():
        if r.status_name != "finished":
            print(
                f"nmp-jax: the {name} scenario's nominal run did not finish ({r.status_name})",
                file=sys.stderr,
            )
    return {
        "nominal_scenario_rms": {k: float(nj.tracking_rms(r)) for k, r in results.items()},
        "nominal_scenario_status": {k: r.status_name for k, r in results.items()},
    }


def cmd_tune(args) -> int:
    import optax

    import nmp_jax as nj
    from nmp_jax import plots
    from nmp_jax._fields import finite_or_none
    from nmp_jax._scenario import require_int, require_seed
    from nmp_jax._sweep import default_perturbations, load_sweep_file
    from nmp_jax._tune import (
        LossWeights,
        Objective,
        evaluate_heldout,
        initial_theta,
        resolve_tunables,
        sensitivity,
        sensitivity_objective,
        tune,
        value,
    )

    if not (math.isfinite(args.lr) and args.lr > 0):
        raise nj.ScenarioError("lr", f"must be a finite number > 0, got {args.lr}")
    if args.heldout < 0:
        raise nj.ScenarioError("heldout", f"must be >= 0, got {args.heldout}")
    # the held-out draws follow the training batch (below): their indices must fit too
    last = max(args.batch or 0, 1) + HELDOUT_OFFSET + args.heldout - 1
    if args.heldout and last > nj._sweep.MAX_RUN_INDEX:
        raise nj.ScenarioError(
            "heldout",
            f"draws up to index {last:,}, past {nj._sweep.MAX_RUN_INDEX:,}; give a smaller "
            "--batch or --heldout",
        )
    # checked before any work, so that a bad value costs nothing and writes nothing
    require_int("steps", args.steps, 1)
    require_int("patience", args.patience, 1, optional=True)
    require_seed("seed", args.seed)
    if args.sweep and not args.batch:
        raise nj.ScenarioError("sweep", "gives the draws of a batch: set --batch >= 1")
    scenario = _load(args.config)
    names = [p.strip() for p in args.params.split(",") if p.strip()]
    tuned_in, tunables = resolve_tunables(scenario, names)
    perturbations = default_perturbations(scenario)
    if args.sweep:
        perturbations, settings = load_sweep_file(args.sweep)
        # the batch and its seed come from the command line; a sweep file that says
        # otherwise would be silently overruled
        for key, given in (("n", args.batch), ("seed", args.seed)):
            if key in settings and settings[key] != given:
                raise nj.ScenarioError(
                    f"sweep.{key}",
                    f"is {settings[key]} in {args.sweep}, but tuning takes it from "
                    f"--{'batch' if key == 'n' else 'seed'} ({given}); make them agree",
                )
    weights = LossWeights(
        ise=args.w_ise, itae=args.w_itae, effort=args.w_effort, weight_norm=args.w_weights
    )
    objective = Objective(
        tuned_in, tuple(tunables), weights, tuple(perturbations), batch=args.batch,
        robust=args.robust, alpha=args.alpha, key=args.seed, checkpoints=args.checkpoints,
    )  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"params": names}
    if args.sensitivity:
        obj_all, _ = sensitivity_objective(objective)
        report["sensitivity_abs_dloss_dtheta"] = sensitivity(
            obj_all, initial_theta(obj_all.scenario, obj_all.tunables)
        )
        print(
            "sensitivity |d loss / d theta| (theta: the log of positive gains, bias as it "
            "is, Q and lqr_Q: the norm over their Cholesky factors):"
        )
        for k, v in sorted(report["sensitivity_abs_dloss_dtheta"].items(), key=lambda kv: -kv[1]):
            print(f"  {k:22s} {v:.4g}")
    result = tune(
        objective, steps=args.steps, optimizer=optax.adam(args.lr), patience=args.patience,
        out=out, resume=not args.no_resume, progress=not args.no_progress, mode=args.mode,
    )  # fmt: skip
    # the final iterate, unless an earlier step had a lower training loss
    final_loss = float(value(objective, result.theta))
    best_loss = result.history["loss"][result.best_step] if result.history["loss"] else final_loss
    use_final = final_loss <= best_loss
    tuned = result.scenario if use_final else result.best_scenario
    chosen_theta = result.theta if use_final else result.best_theta
    (out / "tuned.toml").write_text(nj.scenario_to_toml(tuned))
    plots.tuning_loss(result.history).savefig(out / "loss.png", dpi=120)
    before, after = nj.run(tuned_in), nj.run(tuned)
    plots.output_response(
        {"default": before, "tuned": after}, title="Before and after tuning"
    ).savefig(out / "responses.png", dpi=120)
    report |= {
        "mode": result.mode,
        "initial_loss": result.history["loss"][0],
        "final_loss": final_loss,
        "chosen": "final iterate" if use_final else f"best step {result.best_step}",
        "chosen_loss": min(final_loss, best_loss),
        "steps": len(result.history["loss"]),
        "initial_params": result.history["params"][0],
        "tuned_params": nj._tune.parameter_values(result.tunables, chosen_theta),
        **_nominal_summary({"default": before, "tuned": after}),
    }
    if args.heldout:
        train = range(args.batch) if args.batch else ()
        report["heldout"] = evaluate_heldout(
            tuned_in, tuned, perturbations, args.heldout, key=args.seed,
            first_index=max(args.batch, 1) + HELDOUT_OFFSET, training_indices=train,
        )  # fmt: skip
    (out / "report.json").write_text(json.dumps(finite_or_none(report), indent=2, allow_nan=False))
    print(
        f"loss {report['initial_loss']:.5g} -> {report['final_loss']:.5g} in {report['steps']} steps"
    )
    print("tuned:", json.dumps(report["tuned_params"]))
    if "heldout" in report:
        h = report["heldout"]
        print(
            f"held-out ({h['n']} draws): median RMS default {h['default']['rms_error_median']}, tuned {h['tuned']['rms_error_median']}; "
            f"bounded {h['default']['bounded']} vs {h['tuned']['bounded']}"
        )
    print(
        f"wrote {out / 'history.json'}, {out / 'tuned.toml'}, {out / 'report.json'}, {out / 'loss.png'}, {out / 'responses.png'}"
    )
    # as `simulate`: the tuned scenario is the product, so its run not finishing is exit 3
    # (stderr has said so); the default's not finishing is what tuning may have mended
    return 0 if after.status_name == "finished" else EXIT_NOT_FINISHED


#: the most threads or host devices the options take: far above any CPU, and below the
#: counts at which XLA spends minutes setting devices up
MAX_CPU_COUNT = 1024


def _int_in(minimum: int, maximum: int):
    """An argparse ``type``: an integer in ``[minimum, maximum]``."""

    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = minimum - 1
        if not minimum <= n <= maximum:
            raise argparse.ArgumentTypeError(
                f"expected an integer in [{minimum}, {maximum}], got {text!r}"
            )
        return n

    return parse


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nmp-jax",
        description="Adaptive output-feedback control of non-minimum-phase plants "
        "(Hovakimyan, Yang & Calise, CDC 2002), simulated in JAX.",
    )
    p.add_argument(
        "--cpu-threads",
        type=_int_in(0, MAX_CPU_COUNT),
        default=None,
        metavar="N",
        help="threads of XLA:CPU's intra-op pool (PJRT_NPROC; 0: one per core, XLA's "
        "default). Default: PJRT_NPROC if set, else 1, measured faster for this loop's "
        "small kernels. No effect on a GPU's kernels",
    )
    p.add_argument(
        "--host-devices",
        type=_int_in(1, MAX_CPU_COUNT),
        default=None,
        metavar="N",
        help="CPU devices for JAX (jax_num_cpu_devices). Default: one per usable core for "
        "sweep, which shards its chunks over them; JAX's default (1) otherwise",
    )
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="simulate one scenario and write its arrays")
    s.add_argument("--config", help="scenario TOML (default: the paper's example)")
    s.add_argument("--out", required=True, help="output .npz")
    s.add_argument(
        "--no-network",
        action="store_true",
        help="u_NN = 0, weights frozen (the Section 4 compensator stays as configured)",
    )
    s.set_defaults(func=cmd_simulate)
    r = sub.add_parser("reproduce", help="reproduce Figs. 2 and 3 of the paper")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--config", help="scenario TOML (default: the paper's example)")
    r.set_defaults(func=cmd_reproduce)
    w = sub.add_parser("sweep", help="paired Monte Carlo robustness sweep (NN vs nominal)")
    w.add_argument("--config", help="scenario TOML (default: the paper's example)")
    w.add_argument(
        "--sweep",
        help="sweep TOML with [[perturbation]] tables (default: "
        "+/-20 %% uniform on every plant coefficient, amplitude U[0.5, 2.0])",
    )
    w.add_argument("--n", type=int, help="draws (per grid point, with grids); default 1000")
    w.add_argument(
        "--out", required=True, help="output folder (chunks, summary.json, runs.npz, plots)"
    )
    w.add_argument("--seed", type=int, help="seed of the draws (default 0)")
    w.add_argument("--chunk-size", type=int, help="runs per vmapped chunk (default 256)")
    w.add_argument("--no-resume", action="store_true", help="discard finished chunks in --out")
    w.add_argument("--no-progress", action="store_true", help="no progress bar")
    w.set_defaults(func=cmd_sweep)
    t = sub.add_parser("tune", help="tune design parameters by gradient through the simulation")
    t.add_argument("--config", help="scenario TOML (default: the paper's example)")
    t.add_argument(
        "--params",
        required=True,
        help="comma-separated: F,G,k,Q,speed,lqr_R,ltr_q,lqr_Q,slope,bias,init_scale,amplitude or dotted paths",
    )
    t.add_argument(
        "--batch",
        type=int,
        default=0,
        help="robust loss over this many perturbed draws (0: the scenario alone)",
    )
    t.add_argument(
        "--sweep",
        help="sweep TOML giving the perturbations of the batch (default: the sweep default)",
    )
    t.add_argument("--robust", choices=("mean", "cvar"), default="mean")
    t.add_argument("--alpha", type=float, default=0.2, help="CVaR fraction")
    t.add_argument("--steps", type=int, default=30, help="optimiser steps (default 30)")
    t.add_argument("--lr", type=float, default=0.05, help="Adam learning rate (in theta)")
    t.add_argument("--patience", type=int, default=10, help="early stopping patience")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument(
        "--checkpoints",
        type=_checkpoints_arg,
        default="auto",
        help="reverse-mode checkpoints: auto (about sqrt of the steps, as blocks), a number, "
        "or none (store every step); forward mode does not use them",
    )
    t.add_argument(
        "--mode",
        choices=("auto", "reverse", "forward"),
        default="auto",
        help="how to differentiate: forward (one tangent per tuned number, memory flat in "
        "the horizon, no checkpoints; faster for a handful, e.g. F,G,k), reverse, or auto "
        "(default: forward up to nmp_jax._tune.FORWARD_MAX_SCALARS tuned numbers, and "
        "no treeverse; a resumed run keeps its mode)",
    )
    t.add_argument("--heldout", type=int, default=0, help="evaluate on this many held-out draws")
    t.add_argument(
        "--sensitivity",
        action="store_true",
        help="report |d loss/d theta| for every tunable parameter first",
    )
    t.add_argument("--w-ise", type=float, default=1.0)
    t.add_argument("--w-itae", type=float, default=0.0)
    t.add_argument("--w-effort", type=float, default=0.0)
    t.add_argument("--w-weights", type=float, default=0.0)
    t.add_argument("--out", required=True)
    t.add_argument("--no-resume", action="store_true")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=cmd_tune)
    return p


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    # the process-wide defaults only when this is the process's command line (argv from
    # sys.argv), not when a program calls main([...]) in its own process
    own = argv is None
    _set_cpu_threads(args.cpu_threads, defaults=own)
    _set_host_devices(args.host_devices, args.command, defaults=own)
    _enable_x64()
    from nmp_jax import ScenarioError

    try:
        return args.func(args)
    except ScenarioError as e:
        print(f"nmp-jax: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        # shape and structure checks of the library name their argument too
        print(f"nmp-jax: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        # an unreadable input or unwritable --out: name the path
        where = "" if e.filename is None else f"{e.filename}: "
        print(f"nmp-jax: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nmp-jax: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # the command line never shows a traceback
        if os.environ.get("NMP_JAX_TRACEBACK"):
            raise
        first = (str(e).strip().splitlines() or [""])[0]
        print(
            f"nmp-jax: internal error: {type(e).__name__}: {first} "
            "(set NMP_JAX_TRACEBACK=1 for the traceback, and please report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
