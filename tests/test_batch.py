"""chunked_vmap: the same runs as jax.vmap, in the same order, and its gradient."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import adaptive_scenario, build_jit

import nmp_jax as nj

CFG = nj.SimulationConfig(t1=0.5, save_every=10)


@pytest.fixture(scope="module")
def loop():
    return build_jit(adaptive_scenario())


def _one(loop, amplitude, F):
    lp = eqx.tree_at(lambda q: (q.command.amplitude, q.network.F), loop, (amplitude, F))
    return nj.simulate(lp, CFG)


def _assert_same(a: nj.Result, b: nj.Result, rtol: float) -> None:
    for name in (*nj.Result.ARRAYS, "M_final", "N_final", "t_diverged"):
        np.testing.assert_allclose(
            getattr(a, name), getattr(b, name), rtol=rtol, atol=1e-14, err_msg=name
        )
    np.testing.assert_array_equal(a.status, b.status)


def test_chunked_vmap_equals_vmap_run_by_run(loop):
    batch = 10  # 3 chunks of 3 and a tail of 1
    amps = jnp.linspace(0.5, 2.0, batch)
    Fs = jnp.linspace(5.0, 15.0, batch)
    f = lambda a, F: _one(loop, a, F)
    chunked = eqx.filter_jit(nj.chunked_vmap(f, chunk_size=3))(amps, Fs)
    _assert_same(chunked, jax.vmap(f)(amps, Fs), rtol=1e-12)
    # the order: a run from a middle chunk and the tail's run, each simulated alone
    for i in (4, batch - 1):
        alone = _one(loop, amps[i], Fs[i])
        _assert_same(jax.tree.map(lambda a, i=i: a[i], chunked), alone, rtol=1e-12)


@pytest.mark.parametrize("batch,chunk", [(12, 4), (13, 4), (7, 4), (3, 4), (8, 1)])
def test_chunked_vmap_layout_against_numpy(batch, chunk):
    # whole chunks, a tail, plain vmap (batch < 2 chunk), chunks of one; an output and
    # an argument with a trailing axis, non-array leaves passed and returned as they are
    a = np.arange(batch, dtype=float)
    b = np.arange(2 * batch, dtype=float).reshape(batch, 2)
    f = lambda x, y, p: {"v": x * y + jnp.sin(x), "s": jnp.sum(y) * x**p, "name": "run"}
    out = eqx.filter_jit(nj.chunked_vmap(f, chunk_size=chunk))(a, b, 2)
    np.testing.assert_allclose(out["v"], a[:, None] * b + np.sin(a)[:, None], rtol=1e-15)
    np.testing.assert_allclose(out["s"], b.sum(axis=1) * a**2, rtol=1e-15)
    assert out["name"] == "run"


def test_chunked_vmap_gradients_against_closed_form():
    # 3 chunks of 4 and a tail of 1: the gradient of a shared parameter sums over every
    # run, and each run's own input gets its own derivative back, in order
    a = np.linspace(0.1, 2.0, 13)
    theta = 0.7
    f = lambda x, th: jnp.sin(th * x) * x

    def loss(th, x):
        return jnp.sum(nj.chunked_vmap(lambda xi: f(xi, th), chunk_size=4)(x))

    g_th, g_x = jax.jit(jax.grad(loss, argnums=(0, 1)))(theta, jnp.asarray(a))
    np.testing.assert_allclose(float(g_th), np.sum(np.cos(theta * a) * a**2), rtol=1e-13)
    np.testing.assert_allclose(g_x, np.cos(theta * a) * theta * a + np.sin(theta * a), rtol=1e-13)


@pytest.mark.parametrize("bad", [0, -3, True, 2.5, "8"])
def test_chunked_vmap_rejects_a_bad_chunk_size(bad):
    with pytest.raises(ValueError, match="chunk_size"):
        nj.chunked_vmap(jnp.sin, chunk_size=bad)


def test_chunked_vmap_rejects_arguments_without_one_batch_axis():
    f = nj.chunked_vmap(lambda a, b: a + b, chunk_size=2)
    with pytest.raises(ValueError, match=r"leading sizes \[3, 4\]"):
        f(jnp.ones(3), jnp.ones(4))
    with pytest.raises(ValueError, match="and a scalar"):
        f(jnp.ones(3), jnp.asarray(1.0))
    with pytest.raises(ValueError, match="no array"):
        f(1.0, 2.0)
