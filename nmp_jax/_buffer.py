"""Ring buffer of delayed samples, the discrete part of the loop's augmented state."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array


class RingBuffer(eqx.Module):
    """The last ``length`` samples of ``channels`` signals, taken every ``Ts``.

    ``values[(head - j) mod length]`` is the sample taken ``j`` sample periods ago;
    the history before ``t = 0`` is zero. Pure: :meth:`push` returns a new buffer.
    Under ``vmap`` the ``head`` is shared across the batch (all runs sample together),
    so reads and writes stay unbatched gathers.

    Parameters
    ----------
    values
        The samples, shape ``(length, channels)``.
    head
        The row of the newest sample (a scalar integer).
    """

    values: Array
    head: Array

    @classmethod
    def zeros(cls, length: int, channels: int, dtype=float) -> RingBuffer:
        """An empty buffer: zero history, so ``t < 0`` reads zeros."""
        if length < 1:
            raise ValueError(f"ring buffer `length` must be >= 1, got {length}.")
        # head = -1: the first push writes slot 0
        return cls(jnp.zeros((length, channels), dtype), jnp.asarray(-1, jnp.int32))

    @property
    def length(self) -> int:
        return self.values.shape[0]

    def push(self, sample: Array) -> RingBuffer:
        """Write one sample (shape ``(channels,)``) as the newest entry."""
        head = (self.head + 1) % self.length
        # a dynamic_update_slice: head is in range, so no scatter bounds check
        values = jax.lax.dynamic_update_index_in_dim(self.values, sample, head, 0)
        return RingBuffer(values, head)

    def taps(self, channel: int, count: int, stride: int) -> Array:
        """``[v(t), v(t - d), ..., v(t - (count-1) d)]`` of one channel, ``d = stride Ts``."""
        if (count - 1) * stride >= self.length:
            raise ValueError(
                f"buffer of length {self.length} cannot hold {count} taps {stride} samples apart."
            )
        idx = (self.head - stride * jnp.arange(count)) % self.length
        return self.values[idx, channel]


def buffer_length(window: int, stride: int) -> int:
    """Samples to keep for (15): ``y`` needs ``window`` taps ``stride`` apart (``u``
    needs ``window - r``, fewer)."""
    return (window - 1) * stride + 1
