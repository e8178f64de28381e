"""nmp_jax._buffer: the ring buffer of delayed samples, and the network input (15)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import build_jit, loop_state, paper_scenario

import nmp_jax as nj


def delayed(seq: np.ndarray, k: int, lag: int) -> np.ndarray:
    """``seq[k - lag]`` with zero history before the first sample."""
    return seq[k - lag] if k - lag >= 0 else np.zeros_like(seq[0])


@pytest.mark.parametrize(
    "length,count,stride", [(1, 1, 1), (5, 5, 1), (7, 3, 3), (41, 3, 20), (10, 2, 9)]
)
def test_taps_are_delayed_samples(length, count, stride):
    rng = np.random.default_rng(length * 100 + stride)
    seq = rng.standard_normal((3 * length + 5, 2))
    buf = nj.RingBuffer.zeros(length, 2)
    push = jax.jit(lambda b, s: b.push(s))
    taps = jax.jit(lambda b, ch: b.taps(ch, count, stride), static_argnums=1)
    for k in range(seq.shape[0]):
        buf = push(buf, jnp.asarray(seq[k]))
        for ch in (0, 1):
            expected = np.array([delayed(seq, k, j * stride)[ch] for j in range(count)])
            np.testing.assert_array_equal(np.asarray(taps(buf, ch)), expected)


def test_zero_history_before_t0():
    buf = nj.RingBuffer.zeros(10, 2)
    buf = buf.push(jnp.array([3.0, 4.0]))
    np.testing.assert_array_equal(np.asarray(buf.taps(1, 4, 3)), [4.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(buf.taps(0, 10, 1)), [3.0] + [0.0] * 9)


def test_taps_beyond_length_raise():
    buf = nj.RingBuffer.zeros(5, 1)
    with pytest.raises(ValueError, match="cannot hold"):
        buf.taps(0, 3, 3)  # needs 7 samples
    with pytest.raises(ValueError):
        nj.RingBuffer.zeros(0, 1)


def test_network_input_eta_is_15():
    # eta = [1, u(t), u(t-d), ..., u(t-(n1-r-1)d), y(t), ..., y(t-(n1-1)d)], n1=3, r=1
    loop = build_jit(paper_scenario())
    D = loop.delay_steps
    assert D == 20 and loop.window == 3 and loop.n_eta == 6
    rng = np.random.default_rng(0)
    K = 3 * D + 4
    u, y = rng.standard_normal(K), rng.standard_normal(K)
    sample = eqx.filter_jit(lambda k, b, x, u: loop.sample(k, b, x, u))
    buf = loop.initial_buffer()
    for k in range(K):
        x = loop_state(loop, plant=[y[k], 0.3, -0.2])  # y = xi, the first plant state
        buf, held = sample(jnp.asarray(k), buf, x, jnp.asarray(u[k]))
        expected = [
            1.0,
            u[k],
            delayed(u, k, D),
            y[k],
            delayed(y, k, D),
            delayed(y, k, 2 * D),
        ]
        np.testing.assert_array_equal(np.asarray(held.eta), expected)
