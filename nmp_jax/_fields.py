"""Field and array helpers shared by the modules."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any, TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array


def _to_float_array(x):
    # Keep tracers and arrays as they are (vmap, grad); lift Python numbers to arrays of
    # the default float dtype, so jit treats them as data, not as static constants.
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return jnp.asarray(x, dtype=float)
    return x


_F = TypeVar("_F", bound=Callable)


def _strong(x):
    if isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) and x.weak_type:
        return jnp.asarray(x, dtype=x.dtype)
    return x


def strongly_typed(fn: _F) -> _F:
    """``fn`` with the weakly typed arrays among its arguments made strongly typed (the
    same dtype and values) first. A weakly typed leaf (``jnp.asarray(2.0)``, as in
    ``eqx.tree_at(..., jnp.asarray(2.0))``) has another abstract signature than the
    strongly typed one it replaces, so a jitted ``fn`` would compile anew for it."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        args, kwargs = jax.tree_util.tree_map(_strong, (args, kwargs))
        return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def numeric(default=None, **kwargs):
    """A numeric (traceable, sweepable, differentiable) field; ``None``: no default."""
    if default is None:
        return eqx.field(converter=_to_float_array, **kwargs)
    return eqx.field(default=default, converter=_to_float_array, **kwargs)


def optional_numeric(**kwargs):
    """A :func:`numeric` field that may be ``None`` (its default): a setting that is
    off unless given. A number given is lifted to an array as in :func:`numeric`, so
    that it is traced, not a static constant (which would compile anew per value and
    could not be swept)."""
    return eqx.field(default=None, converter=_to_float_array, **kwargs)


def stack_scalars(*xs: Array) -> Array:
    """``jnp.stack(xs)`` of scalars, as a concatenation of 1-vectors. Under ``vmap`` a
    stack lowers to a transpose of ``(len(xs), batch)``, which XLA:CPU fuses into its
    consumers; the concatenation keeps the batch axis first with no transpose (measured:
    with the stage vector ``w`` of the lowered loop built this way, the batch-64 forward
    pass 15-20 % faster)."""
    return jnp.concatenate([jnp.reshape(x, (1,)) for x in xs])


def require_instance(name: str, value: Any, cls: type | tuple[type, ...]) -> None:
    """Raise ``TypeError`` naming the argument ``name`` unless ``value`` is a ``cls``."""
    if not isinstance(value, cls):
        names = " or ".join(c.__name__ for c in (cls if isinstance(cls, tuple) else (cls,)))
        article = "an" if names[0] in "AEIOU" else "a"
        raise TypeError(
            f"`{name}` must be {article} {names}, got {type(value).__name__}: {one_line(value)}"
        )


def one_line(value: Any, width: int = 80) -> str:
    """``repr(value)`` on one line (a module's repr spans many), cut at ``width``."""
    text = " ".join(repr(value).split())
    return text if len(text) <= width else text[: width - 3] + "..."


def static_problem(value: Any, kind: str = "number") -> str | None:
    """What is wrong with ``value`` as a static setting of ``kind`` (``"number"``: a
    finite real > 0; ``"non-negative"``: a finite real >= 0; ``"integer"``: an integer
    >= 1; ``"bool"``), or ``None``. Static
    settings are hashed into the key of the compiled program, so an array there fails
    inside ``jit`` (and leaves the cache broken); a Python or NumPy scalar is needed."""
    is_bool = isinstance(value, bool | np.bool_)
    if kind == "bool":
        return None if is_bool else f"must be True or False, got {value!r}"
    types = int | np.integer if kind == "integer" else int | float | np.integer | np.floating
    if is_bool or not isinstance(value, types):
        what = "an integer" if kind == "integer" else "a number"
        if isinstance(value, jax.Array | np.ndarray):
            what += " (a static setting: a Python scalar, not an array)"
        return f"must be {what}, got {value!r}"
    if kind == "integer":
        return None if value >= 1 else f"must be an integer >= 1, got {value!r}"
    if kind == "non-negative":
        ok, what = math.isfinite(value) and value >= 0, ">= 0"
    else:
        ok, what = math.isfinite(value) and value > 0, "> 0"
    return None if ok else f"must be a finite number {what}, got {value!r}"


def finite_or_none(x: Any) -> Any:
    """``x`` for JSON, which has no inf or NaN: a non-finite number becomes ``None``,
    through dicts, lists and arrays (which become nested lists); numbers become floats,
    integer and boolean scalars (numpy's too) ints and bools, strings stay as they are."""
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    if x is None or isinstance(x, (str, bool, int)):
        return x
    a = np.asarray(x)
    if a.ndim:
        return finite_or_none(a.tolist())
    if a.dtype.kind in "biu":
        return a.item()
    v = float(a)
    return v if math.isfinite(v) else None
