"""Scalar summaries of a run, taken from the statistics that :func:`simulate`
accumulates at every sample instant up to a divergence (so they never hold NaN from the
diverged part, and do not depend on ``save_every``). All are differentiable."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from ._simulate import Result


def tracking_rms(result: Result) -> Array:
    """RMS of ``y_ref - y`` over the sample instants before any divergence (0 if there
    is none: a run that diverged at once; its ``status`` says so).

    Parameters
    ----------
    result
        The run (its running metrics: every sample, whatever ``save_every``).
    """
    m = result.metrics
    return jnp.sqrt(m.sum_e2 / jnp.maximum(m.count, 1))


def tracking_max(result: Result) -> Array:
    """``max |y_ref - y|`` over the sample instants before any divergence.

    Parameters
    ----------
    result
        The run (its running metrics: every sample, whatever ``save_every``).
    """
    return result.metrics.max_abs_e


def run_metrics(result: Result) -> dict[str, Array]:
    """The per-run metrics: status, RMS and max tracking error, max ``|u|`` and
    ``|u_NN|``, final weight norms and divergence time (``inf`` if none).

    Parameters
    ----------
    result
        The run.
    """
    return dict(
        status=result.status,
        t_diverged=result.t_diverged,
        rms_error=tracking_rms(result),
        max_error=tracking_max(result),
        max_u=result.metrics.max_abs_u,
        max_u_nn=result.metrics.max_abs_u_nn,
        norm_M=jnp.linalg.norm(result.M_final, axis=-1),
        norm_N=jnp.linalg.norm(result.N_final, axis=(-2, -1)),
    )
