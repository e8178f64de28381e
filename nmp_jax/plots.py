"""Figures. Each function takes :class:`~nmp_jax.Result` objects and returns the figure.

matplotlib is imported lazily, with the non-interactive backend when no display is set,
so importing :mod:`nmp_jax` never needs it.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

import numpy as np

from ._fields import one_line, require_instance
from ._simulate import Result, Status
from ._sweep import SweepPlan, SweepResult
from ._tune import TuneResult


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        try:
            import IPython  # noqa: F401

            in_notebook = IPython.get_ipython() is not None
        except ImportError:
            in_notebook = False
        if not in_notebook:
            matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _one_run(result: Result, name: str) -> Result:
    """``result``, checked to be one run (a batched one has a batch axis everywhere)."""
    require_instance(name, result, Result)
    if np.ndim(result.t_diverged):
        raise ValueError(
            f"`{name}` is a batch of {np.shape(result.t_diverged)} runs; plot one of them, "
            "e.g. jax.tree_util.tree_map(lambda a: a[0], result)"
        )
    return result


def _labelled_runs(runs: Mapping[str, Result] | Result, name: str = "runs") -> dict[str, Result]:
    """Label -> run, from such a dict or from one run (labelled ``"run"``)."""
    if isinstance(runs, Result):
        runs = {"run": runs}
    if not isinstance(runs, Mapping) or not runs:
        raise TypeError(
            f"`{name}` must be a Result or a non-empty dict of label -> Result, got {one_line(runs, 80)}"
        )
    return {label: _one_run(r, f"{name}[{label!r}]") for label, r in runs.items()}


def _sweep_runs(runs: Mapping[str, np.ndarray] | SweepResult) -> Mapping[str, np.ndarray]:
    """``SweepResult.runs``, from it or from the ``SweepResult``."""
    if isinstance(runs, SweepResult):
        return runs.runs
    if not isinstance(runs, Mapping) or "index" not in runs:
        raise TypeError(
            f"`runs` must be a SweepResult or its `runs` (name -> array), got {one_line(runs, 80)}"
        )
    return runs


def _mark_divergence(ax, result: Result, label: str) -> None:
    t_div = float(np.asarray(result.t_diverged))
    if np.isfinite(t_div):
        ax.axvline(t_div, color="red", ls=":", lw=1)
        ax.annotate(
            f"{label} diverged at t = {t_div:.2f} s",
            (t_div, 0.95),
            xycoords=("data", "axes fraction"),
            color="red",
            fontsize=8,
            ha="left",
            va="top",
        )


def output_response(
    runs: Mapping[str, Result] | Result,
    *,
    title: str = "Output response comparison",
    t_max: float | None = None,
):
    """Fig. 2 of the paper: ``y_ref`` and the plant output ``y`` of each run.

    Parameters
    ----------
    runs
        Label -> result (or one result); ``y_ref`` of the run that stays finite longest
        is drawn as the reference model.
    title
        Figure title.
    t_max
        Right end of the time axis (default: the whole run).
    """
    runs = _labelled_runs(runs)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4))
    # the reference from the run that stayed finite longest (a diverged run's is NaN)
    first = max(runs.values(), key=lambda r: int(np.isfinite(np.asarray(r.y_ref)).sum()))
    ax.plot(first.t, first.yc, color="0.7", lw=1, label="$y_c$ (command)")
    ax.plot(first.t, first.y_ref, "k--", lw=1.5, label="$y_m$ (reference model)")
    for label, r in runs.items():
        ax.plot(r.t, r.y, lw=1.2, label=f"y {label}")
        _mark_divergence(ax, r, label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("y")
    ax.set_title(title)
    if t_max is not None:
        ax.set_xlim(0, t_max)
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def modelling_error(
    result: Result, *, t_max: float = 40.0, title: str = "Modelling error and adaptive signal"
):
    """Fig. 3 of the paper: ``u_NN`` with ``Delta1`` (top) and ``Delta2`` (bottom).

    Parameters
    ----------
    result
        A run with the network on.
    t_max
        Right end of the time axis (the paper shows 40 s).
    title
        Figure title.
    """
    result = _one_run(result, "result")
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    a1.plot(result.t, result.delta1, label=r"$\Delta_1$")
    a1.plot(result.t, result.u_nn, label=r"$u_{NN}$")
    a1.set_ylabel("modelling error")
    a1.legend(fontsize=8)
    delta2 = np.asarray(result.delta2)
    a2.plot(result.t, delta2 if delta2.ndim == 1 else delta2[..., 0], label=r"$\Delta_2$")
    a2.set_ylabel("modelling error")
    a2.set_xlabel("time (s)")
    a2.legend(fontsize=8)
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.set_xlim(0, t_max)
        _mark_divergence(a, result, "run")
    a1.set_title(title)
    fig.tight_layout()
    return fig


def observer_comparison(runs: Mapping[str, Result] | Result, *, t_max: float | None = None):
    """Tracking error ``y_ref - y`` and ``u_NN`` of several runs (e.g. both observers).

    Parameters
    ----------
    runs
        Label -> result (or one result).
    t_max
        Right end of the time axis (default: the whole run).
    """
    runs = _labelled_runs(runs)
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for label, r in runs.items():
        a1.plot(r.t, np.asarray(r.y_ref) - np.asarray(r.y), lw=1, label=label)
        a2.plot(r.t, r.u_nn, lw=1, label=label)
        _mark_divergence(a1, r, label)
    a1.set_ylabel("$y_m - y$ (symlog)")
    a2.set_ylabel("$u_{NN}$ (symlog)")
    a2.set_xlabel("time (s)")
    for a in (a1, a2):
        a.set_yscale("symlog", linthresh=0.1)
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
        if t_max is not None:
            a.set_xlim(0, t_max)
    fig.tight_layout()
    return fig


# -- sweeps ------------------------------------------------------------------------------


def sweep_envelope(
    runs: Mapping[str, np.ndarray] | SweepResult, *, title: str = "Sweep envelope of y"
):
    """Median and 5-95 % band of ``y`` over time, NN vs nominal, against ``y_ref``.

    Parameters
    ----------
    runs
        A :class:`~nmp_jax.SweepResult` (or its ``runs``) of a sweep run with
        ``traces``. Diverged runs are left out of the band from their divergence on
        (their samples are NaN), and runs whose drawn design failed altogether.
    title
        Figure title.
    """
    runs = _sweep_runs(runs)
    plt = _plt()
    if "trace_t" not in runs:
        raise ValueError("the sweep has no traces; run it with `traces` set")
    t = runs["trace_t"][0]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, np.nanmedian(runs["trace_y_ref"], axis=0), "k--", lw=1.5, label="$y_m$ (median)")
    for loop, label, color in (("nominal", "nominal", "C0"), ("nn", "with NN", "C1")):
        failed = runs[f"{loop}_status"] == Status.DESIGN_FAILED  # not runs of the method
        y = np.where(failed[:, None], np.nan, runs[f"trace_y_{loop}"])
        # after every run's divergence the columns are all NaN: a gap in the band
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # "All-NaN slice"
            lo, med, hi = (np.nanpercentile(y, q, axis=0) for q in (5, 50, 95))
        ax.fill_between(t, lo, hi, color=color, alpha=0.25, lw=0, label=f"{label} 5-95 %")
        ax.plot(t, med, color=color, lw=1.2, label=f"{label} median")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("y")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def sweep_histogram(runs: Mapping[str, np.ndarray] | SweepResult, *, bins: int = 40):
    """Histograms of the RMS tracking error of the bounded runs, NN vs nominal.

    Parameters
    ----------
    runs
        A :class:`~nmp_jax.SweepResult` (or its ``runs``).
    bins
        Number of bins.
    """
    runs = _sweep_runs(runs)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    data = {}
    for loop, label in (("nominal", "nominal"), ("nn", "with NN")):
        ok = runs[f"{loop}_status"] == 0
        data[label] = (runs[f"{loop}_rms_error"][ok], int(ok.sum()))
    allv = np.concatenate([v for v, _ in data.values()]) if data else np.zeros(0)
    edges = np.histogram_bin_edges(allv if allv.size else np.zeros(1), bins=bins)
    for label, (v, nb) in data.items():
        ax.hist(v, bins=edges, alpha=0.5, label=f"{label} ({nb} bounded of {len(runs['index'])})")
    ax.set_xlabel("RMS of $y_m - y$")
    ax.set_ylabel("runs")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


#: what :func:`sweep_map` can show
MAP_QUANTITIES = ("bounded_rate", "median_rms")


def sweep_map(
    runs: Mapping[str, np.ndarray] | SweepResult,
    grid: Sequence | SweepPlan | None = None,
    *,
    quantity: str = "bounded_rate",
    variant: int | None = None,
):
    """Heatmaps over a 2-D grid: where each loop holds (bounded rate or median RMS).

    Each run is placed by its own grid values (the last two columns of
    ``runs["params"]``, where the sweep puts its grids), so the map holds for any
    ``first_index`` and for sweeps with structural variants.

    Parameters
    ----------
    runs
        A :class:`~nmp_jax.SweepResult` (or its ``runs``).
    grid
        ``SweepResult.plan.grids``, two ``(path, values)`` pairs, or the plan (default:
        the grids of ``runs``, when it is a ``SweepResult``).
    quantity
        ``"bounded_rate"`` or ``"median_rms"``.
    variant
        The structural variant mapped (``runs["variant"]``); ``None``: every run, which
        a sweep with several variants refuses (their maps would be pooled).
    """
    plan = runs.plan if isinstance(runs, SweepResult) else None
    if grid is None and plan is not None:
        grid = plan.grids
    grid = grid.grids if isinstance(grid, SweepPlan) else grid
    if grid is None:
        raise TypeError("`grid` is needed when `runs` is not a SweepResult: give plan.grids")
    if quantity not in MAP_QUANTITIES:
        raise ValueError(f"`quantity` must be one of {MAP_QUANTITIES}, got {quantity!r}")
    runs = _sweep_runs(runs)
    if len(grid) != 2:
        raise ValueError(f"a map needs a 2-D grid, this sweep has {len(grid)} grid axes")
    (pa, va), (pb, vb) = grid
    params = np.asarray(runs["params"])
    if params.ndim != 2 or params.shape[1] < 2:
        raise ValueError(f"`runs['params']` holds no 2-D grid (shape {params.shape})")
    # draws first, then the grids (SweepPlan.param_names)
    ia, ib = _grid_position(params[:, -2], va, pa), _grid_position(params[:, -1], vb, pb)
    kinds = np.unique(runs["variant"]) if "variant" in runs else np.zeros(1, int)
    if variant is None and kinds.size > 1:
        raise ValueError(
            f"`variant`: this sweep has {kinds.size} structural variants; map one at a time"
        )
    chosen = np.ones(params.shape[0], bool)
    if variant is not None:
        if variant not in kinds:
            raise ValueError(f"`variant` must be one of {kinds.tolist()}, got {variant!r}")
        chosen = np.asarray(runs["variant"]) == variant
    plt = _plt()
    na, nb = len(va), len(vb)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, (loop, label) in zip(axes, (("nominal", "nominal"), ("nn", "with NN")), strict=False):
        Z = np.full((na, nb), np.nan)
        for a in range(na):
            for b in range(nb):
                sel = chosen & (ia == a) & (ib == b)
                ok = runs[f"{loop}_status"][sel] == 0
                if quantity == "bounded_rate":
                    Z[a, b] = ok.mean() if sel.any() else np.nan
                else:
                    v = runs[f"{loop}_rms_error"][sel][ok]
                    Z[a, b] = np.median(v) if v.size else np.nan
        im = ax.pcolormesh(_edges(vb), _edges(va), Z, shading="flat",
                           vmin=0 if quantity == "bounded_rate" else None,
                           vmax=1 if quantity == "bounded_rate" else None,
                           cmap="RdYlGn" if quantity == "bounded_rate" else "viridis_r")  # fmt: skip
        title = f"{label}: {quantity.replace('_', ' ')}"
        if variant is not None and loop == "nn":  # the nominal loop is every variant's
            what = plan.variants[variant] if plan is not None else ()
            title += "\n" + (", ".join(f"{k} = {v}" for k, v in what) or f"variant {variant}")
        ax.set_title(title)
        ax.set_xlabel(pb)
        fig.colorbar(im, ax=ax)
    axes[0].set_ylabel(pa)
    fig.tight_layout()
    return fig


def _grid_position(column: np.ndarray, values: Sequence, path: str) -> np.ndarray:
    """Each run's position in ``values``, from its own grid value."""
    values = np.asarray(values, float)
    match = np.isclose(column[:, None], values[None, :], rtol=1e-6, atol=0)
    if not np.all(match.sum(axis=1) == 1):
        raise ValueError(f"`runs` do not hold the grid of {path} (values {values.tolist()})")
    return np.argmax(match, axis=1)


def _edges(v) -> np.ndarray:
    v = np.asarray(v, float)
    if v.size == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])


# -- tuning ------------------------------------------------------------------------------


def tuning_loss(history: Mapping[str, list] | TuneResult, *, title: str = "Training loss"):
    """The loss against the optimiser step.

    Parameters
    ----------
    history
        A :class:`~nmp_jax.TuneResult` or its ``history`` (``history.json``).
    title
        Figure title.
    """
    history = history.history if isinstance(history, TuneResult) else history
    if not isinstance(history, Mapping) or "loss" not in history:
        raise TypeError(
            f"`history` must be a TuneResult or its history (with 'loss'), got {one_line(history, 80)}"
        )
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(np.arange(len(history["loss"])), history["loss"], marker=".")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
