"""Batches sharded with explicit mesh axes (``jax.make_mesh``'s default in recent jax).

Under ``vmap`` over an explicitly sharded batch, every operation that meets a batched
(sharded) operand and an unbatched (replicated) one, such as a ``concatenate`` of the
plant state with a held constant or the ring buffer's ``dynamic_update_slice``, raises
``ShardingTypeError``: explicit sharding asks each such operation to be resharded by
hand. The loop does nothing across runs, so its body is run with the mesh's axes as
``Auto`` (``jax.sharding.auto_axes``), where XLA places the replicated operands itself;
the batch stays sharded as given.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import equinox as eqx
import jax

_F = TypeVar("_F", bound=Callable[..., Any])


def _is_explicit(mesh: Any) -> bool:
    axis_type = getattr(jax.sharding, "AxisType", None)  # older jax: no explicit axes
    types = getattr(mesh, "axis_types", ())
    return axis_type is not None and any(t == axis_type.Explicit for t in types)


def explicit_mesh(tree: Any) -> Any:
    """The mesh with explicit axes that the context or ``tree``'s arrays are typed
    with (tracers included), or ``None``."""
    if not hasattr(jax, "typeof"):
        return None
    mesh = jax.sharding.get_abstract_mesh()
    if _is_explicit(mesh):
        return mesh
    for leaf in jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_array)):
        mesh = getattr(jax.typeof(leaf).sharding, "mesh", None)
        if _is_explicit(mesh):
            return mesh
    return None


def auto_axes_when_explicit(fn: _F) -> _F:
    """``fn`` as is, or, when its arguments are typed with an explicit mesh, with that
    mesh's axes ``Auto`` inside and its outputs replicated within each run."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        mesh = explicit_mesh((args, kwargs))
        if mesh is None:
            return fn(*args, **kwargs)
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        out_static = []

        def inner(dynamic):
            a, k = eqx.combine(dynamic, static)
            out, o_static = eqx.partition(fn(*a, **k), eqx.is_array)
            out_static.append(o_static)
            return out

        spec = jax.sharding.PartitionSpec()  # per run; vmap adds the sharded batch axis
        with jax.sharding.use_abstract_mesh(mesh):
            out = jax.sharding.auto_axes(inner, out_sharding=spec)(dynamic)
        return eqx.combine(out, out_static[0])

    return wrapper  # type: ignore[return-value]
