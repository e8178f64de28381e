"""Field helpers shared by the modules."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp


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
