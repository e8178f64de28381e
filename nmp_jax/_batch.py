"""Large batches a chunk at a time: ``jax.vmap`` inside a ``lax.map`` over chunks.

A vmapped step works on ``(batch, n)`` arrays. Past a few hundred runs per device they
leave the core's cache, and every pass over them goes to slower memory: measured here
(2 MiB L2 per core), batch 1,024 on one device ran at about 0.6x the steps/s of batch 256.
Scanning over chunks keeps each chunk's arrays in cache. The chunks are strided
(chunk ``j`` holds runs ``j, j + m, j + 2m, ...``), so a batch sharded over devices stays
sharded chunk by chunk, with no communication; ``lax.map(..., batch_size=...)`` takes
contiguous chunks, which a sharded batch would have to gather (measured: collectives in
the program, and half the speed of plain ``vmap``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp


def chunked_vmap(fun: Callable[..., Any], *, chunk_size: int) -> Callable[..., Any]:
    """``eqx.filter_vmap(fun)``, evaluated ``chunk_size`` runs at a time.

    The same results as ``eqx.filter_vmap(fun)`` (``jax.vmap`` over the array leaves)
    to roundoff, not bit for bit (XLA vectorises a chunk differently from the whole
    batch); jit-compatible and differentiable (a ``lax.map`` over the chunks). Every
    array leaf of the arguments carries the batch on axis 0 (close over what is shared,
    e.g. with ``functools.partial``); other leaves are passed as they are. The outputs'
    arrays carry the batch on axis 0; their other leaves are returned as they are.

    Parameters
    ----------
    fun
        The function of one run, as given to ``jax.vmap``.
    chunk_size
        Runs per chunk (keyword-only). Fastest here: about 256 runs per device, so
        ``256 * devices`` for a batch sharded over several (measured in
        ``benchmarks/``). A batch that is not a multiple runs its last
        ``batch % chunk_size`` runs as one more ``vmap``; a batch smaller than
        ``2 * chunk_size`` is plain ``vmap``.

    Returns
    -------
    Callable
        The batched function.

    Raises
    ------
    ValueError
        ``chunk_size`` is not a positive integer; at call time, the arguments hold no
        array, or their leading axes differ.
    """
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size: must be an integer >= 1, got {chunk_size!r}")
    batched = eqx.filter_vmap(fun)  # arrays mapped on axis 0, other leaves passed as they are

    @functools.wraps(fun)
    def wrapper(*args):
        dynamic, static = eqx.partition(args, eqx.is_array)
        sizes = {jnp.shape(a)[0] if jnp.ndim(a) else None for a in jax.tree.leaves(dynamic)}
        if not sizes:
            raise ValueError("chunked_vmap: the arguments hold no array to batch over")
        if len(sizes) > 1 or None in sizes:
            raise ValueError(
                f"chunked_vmap: every array argument needs the batch on axis 0 with one "
                f"size; got leading sizes {sorted(s for s in sizes if s is not None)}"
                + (" and a scalar" if None in sizes else "")
            )
        (batch,) = sizes
        m, rest = divmod(batch, chunk_size)
        if m <= 1:
            return batched(*args)

        out_static = []

        def one_chunk(chunk):  # lax.map carries arrays only
            out, o_static = eqx.partition(batched(*eqx.combine(chunk, static)), eqx.is_array)
            out_static.append(o_static)
            return out

        # run r * m + j is in chunk j at position r: each chunk takes every m-th run
        head = jax.tree.map(
            lambda a: jnp.swapaxes(a[: m * chunk_size].reshape(chunk_size, m, *a.shape[1:]), 0, 1),
            dynamic,
        )
        ys = jax.lax.map(one_chunk, head)
        ys = jax.tree.map(lambda y: jnp.swapaxes(y, 0, 1).reshape(m * chunk_size, *y.shape[2:]), ys)
        if rest:
            tail = eqx.combine(jax.tree.map(lambda a: a[m * chunk_size :], dynamic), static)
            t_dyn = eqx.filter(batched(*tail), eqx.is_array)
            ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), ys, t_dyn)
        return eqx.combine(ys, out_static[0])

    return wrapper
