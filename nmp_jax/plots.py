"""Figures. Each function takes :class:`~nmp_jax.Result` objects and returns the figure.

matplotlib is imported lazily, with the non-interactive backend when no display is set,
so importing :mod:`nmp_jax` never needs it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ._simulate import Result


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
    runs: Mapping[str, Result], *, title: str = "Output response comparison", t_max: float | None = None
):
    """Fig. 2 of the paper: ``y_ref`` and the plant output ``y`` of each run.

    Parameters
    ----------
    runs
        Label -> result; the first run's ``y_ref`` is drawn as the reference model.
    title
        Figure title.
    t_max
        Right end of the time axis (default: the whole run).
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4))
    first = next(iter(runs.values()))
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


def modelling_error(result: Result, *, t_max: float = 40.0, title: str = "Modelling error and adaptive signal"):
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


def observer_comparison(runs: Mapping[str, Result], *, t_max: float | None = None):
    """Tracking error ``y_ref - y`` and ``u_NN`` of several runs (e.g. both observers)."""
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
