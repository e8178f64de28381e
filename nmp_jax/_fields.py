"""Field and array helpers shared by the modules."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array


def _to_float_array(x):
    # Keep tracers and arrays as they are (vmap, grad); lift Python numbers to arrays of
    # the default float dtype, so jit treats them as data, not as static constants.
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return jnp.asarray(x, dtype=float)
    return x


def numeric(default=None, **kwargs):
    """A numeric (traceable, sweepable, differentiable) field; ``None``: no default."""
    if default is None:
        return eqx.field(converter=_to_float_array, **kwargs)
    return eqx.field(default=default, converter=_to_float_array, **kwargs)


def stack_scalars(*xs: Array) -> Array:
    """``jnp.stack(xs)`` of scalars, as a concatenation of 1-vectors. Under ``vmap`` a
    stack lowers to a transpose of ``(len(xs), batch)``, which XLA:CPU fuses into its
    consumers; the concatenation keeps the batch axis first with no transpose (measured:
    with the stage vector ``w`` of the lowered loop built this way, the batch-64 forward
    pass 15-20 % faster)."""
    return jnp.concatenate([jnp.reshape(x, (1,)) for x in xs])
