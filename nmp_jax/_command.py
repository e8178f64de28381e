"""The command ``yc(t)``: a continuous-time input, evaluated at the solver's own times."""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._fields import numeric

CommandKind = Literal["step", "square", "sine"]
COMMAND_KINDS: tuple[str, ...] = ("step", "square", "sine")


class Command(eqx.Module):
    """``step``: ``A`` for ``t >= 0``; ``square``: ``+A`` while ``(t mod period) <
    period / 2``, else ``-A``; ``sine``: ``A sin(2 pi t / period)``.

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

    def __call__(self, t: ArrayLike) -> Array:
        t = jnp.asarray(t)
        A = jnp.asarray(self.amplitude, t.dtype)
        if self.kind == "step":
            return jnp.where(t >= 0, A, jnp.zeros_like(A))
        if self.kind == "square":
            phase = jnp.mod(t, self.period)
            return jnp.where(phase < 0.5 * self.period, A, -A)
        return A * jnp.sin(2 * jnp.pi * t / self.period)
