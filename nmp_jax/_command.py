"""The command ``yc(t)``: a continuous-time input, evaluated at the solver's own times,
and :func:`after`, the time switch it shares with the disturbance's step and fault.

A Runge-Kutta step over ``[t0, t0 + h]`` integrates the inputs on the open interval, so
a stage at the step's end (``c = 1``) takes an input's left limit there: a switch that
falls on a step's end then belongs to the next step, and a fixed step keeps its order
across it (right-continuous values there would put an error of order ``h`` into every
step that ends on a switch). A stage past the step's end (``c > 1``, Kvaerno4's and
Kvaerno5's) takes the left limits at the step's end (``end``): a switch there, or between
the end and the stage, is the next step's too. Everything else takes the
right-continuous value."""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._fields import numeric

CommandKind = Literal["step", "square", "sine"]
COMMAND_KINDS: tuple[str, ...] = ("step", "square", "sine")

#: a switch within this many ulps of ``t`` counts as at ``t``: times such as ``t_k + h``
#: are rounded, and a switch they meet must not fall on the wrong side of them (a few
#: ulps of ``t``, so that in float32 too the tolerance stays far below a step)
SWITCH_ULPS = 4


def _time(t: ArrayLike) -> Array:
    t = jnp.asarray(t)
    return t if jnp.issubdtype(t.dtype, jnp.floating) else t.astype(float)


def _switch_tol(t: Array) -> Array:
    return SWITCH_ULPS * jnp.finfo(t.dtype).eps * jnp.abs(t)


def _switch_time(t: Array, left: ArrayLike, end: ArrayLike | None) -> Array:
    # a stage past its step's end sees the switches as at the end (module doc)
    return t if end is None else jnp.where(left, jnp.minimum(t, end), t)


def after(
    t: ArrayLike, T: ArrayLike, *, left: ArrayLike = False, end: ArrayLike | None = None
) -> Array:
    """Whether the switch at ``T`` has happened at ``t``: ``t >= T`` (the
    right-continuous value), or with ``left`` true ``t > T`` (the left limit at ``t``,
    for a stage at a step's end). A ``T`` within a few ulps of ``t`` counts as ``t``.

    Parameters
    ----------
    t
        The time (a float array).
    T
        The switch time (``inf``: never).
    left
        The left limit (a bool, or bools broadcasting with ``t``).
    end
        The end of the step the stage at ``t`` belongs to (``None``: ``t``): with
        ``left``, the left limit at ``min(t, end)``, for a stage past the step's end.
    """
    t = _switch_time(_time(t), left, end)
    tol = _switch_tol(t)
    # a side known at trace time is a constant select, which XLA folds
    return jnp.where(left, t - tol > T, t + tol >= T)


class Command(eqx.Module):
    """``step``: ``A`` for ``t >= 0``; ``square``: ``+A`` while ``(t mod period) <
    period / 2``, else ``-A``; ``sine``: ``A sin(2 pi t / period)``. Right-continuous;
    ``command(t, left=True)`` is the left limit ``yc(t^-)``, and with ``end`` the one at
    ``min(t, end)`` for the switches of ``step`` and ``square`` (module doc).

    Parameters
    ----------
    kind
        ``"step"``, ``"square"`` or ``"sine"``.
    amplitude
        ``A``.
    period
        Period in seconds (unused by ``step``).
    """

    kind: CommandKind = eqx.field(default="square", static=True)
    amplitude: Array = numeric(1.0)
    period: Array = numeric(20.0)

    def __check_init__(self):
        if self.kind not in COMMAND_KINDS:
            raise ValueError(f"command `kind` must be one of {COMMAND_KINDS}, got {self.kind!r}.")

    def __call__(
        self, t: ArrayLike, *, left: ArrayLike = False, end: ArrayLike | None = None
    ) -> Array:
        t = _time(t)
        A = jnp.asarray(self.amplitude, t.dtype)
        if self.kind == "step":
            return jnp.where(after(t, 0.0, left=left, end=end), A, jnp.zeros_like(A))
        if self.kind == "square":
            t = _switch_time(t, left, end)
            # +A on [0, P/2) of each period: the right limit at phase p is +A for p < P/2,
            # the left limit for p in (0, P/2] (a phase of 0 is P from the left); a
            # switch within the tolerance of t counts as at t
            P, tol = self.period, _switch_tol(t)
            p = jnp.mod(t + jnp.where(left, -tol, tol), P)  # just inside the side asked
            plus = jnp.where(left, (p > 0) & (p <= 0.5 * P), p < 0.5 * P)
            return jnp.where(plus, A, -A)
        return A * jnp.sin(2 * jnp.pi * t / self.period)  # continuous: both limits
