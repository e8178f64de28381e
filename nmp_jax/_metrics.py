"""Scalar summaries of a run, NaN-safe: a diverged run's samples are NaN after
``t_diverged``, so every statistic is taken over the finite part only."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from ._simulate import Result


def _valid(result: Result) -> Array:
    return jnp.isfinite(result.y) & jnp.isfinite(result.y_ref)


def tracking_rms(result: Result) -> Array:
    """RMS of ``y_ref - y`` over the finite samples (NaN if there are none)."""
    ok = _valid(result)
    e2 = jnp.where(ok, (result.y_ref - result.y) ** 2, 0.0)
    n = jnp.sum(ok, axis=-1)
    return jnp.where(n > 0, jnp.sqrt(jnp.sum(e2, axis=-1) / jnp.maximum(n, 1)), jnp.nan)


def max_abs(x: Array) -> Array:
    """``max |x|`` over the last axis, ignoring NaN (NaN if all are NaN)."""
    ok = jnp.isfinite(x)
    m = jnp.max(jnp.where(ok, jnp.abs(x), -jnp.inf), axis=-1)
    return jnp.where(jnp.any(ok, axis=-1), m, jnp.nan)


def tracking_max(result: Result) -> Array:
    """``max |y_ref - y|`` over the finite samples."""
    return max_abs(result.y_ref - result.y)


def run_metrics(result: Result) -> dict[str, Array]:
    """The per-run metrics: status, RMS and max tracking error, max ``|u|`` and
    ``|u_NN|``, final weight norms and divergence time."""
    return dict(
        status=result.status,
        t_diverged=result.t_diverged,
        rms_error=tracking_rms(result),
        max_error=tracking_max(result),
        max_u=max_abs(result.u),
        max_u_nn=max_abs(result.u_nn),
        norm_M=jnp.linalg.norm(result.M_final, axis=-1),
        norm_N=jnp.linalg.norm(result.N_final, axis=(-2, -1)),
    )
