"""Property tests (hypothesis): random stable designs, the Lyapunov equation, the ring
buffer, and sweeps invariant to their chunking. The README's "Reliability" section quotes
the example counts of :data:`EXAMPLES`.

test_sweep.py holds the fixed-chunk check and sharding invariance (two host devices,
in a subprocess); here hypothesis picks the chunk sizes.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from helpers import assert_same_runs
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import nmp_jax as nj
from nmp_jax._buffer import buffer_length
from nmp_jax._network import eta_length
from nmp_jax._sweep import Perturbation, sweep

EXAMPLES = {"matched_plant": 25, "lyapunov": 100, "ring_buffer": 60, "chunking": 1}


def _settings(n: int) -> settings:
    return settings(
        max_examples=n,
        deadline=None,
        derandomize=True,  # the same cases on every CI run
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )


def _hurwitz(A) -> bool:
    return bool(np.max(np.linalg.eigvals(np.asarray(A, float)).real) < -1e-3)


# -- plant = design model: E stays 0 -------------------------------------------------------

HIDDEN, T1, TS, DELAY = 4, 4.0, 0.01, 5


@st.composite
def matched_designs(draw, q: int):
    """A random design model (2) with ``q`` zero-dynamics states and relative degree 1,
    and a random first-order controller (3) that stabilises it (Abar Hurwitz).

    Few random pairs are stable (the zero dynamics may be unstable, as in the paper),
    so hypothesis draws the seed of a search that tries pairs until one is."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    for _ in range(2000):
        F0, g0, h0, a = (rng.uniform(-3, 3, s) for s in ((q, q), q, q, 1))
        b = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 3.0)
        Ac, (bc, cc, dc) = rng.uniform(-5.0, -0.2), rng.uniform(-3, 3, 3)
        # Abar of (4) for this structure, written out: states [xi, z, xc]
        Abar = np.block(
            [
                [np.array([[a[0] - b * dc]]), h0[None, :], np.array([[b * cc]])],
                [g0[:, None], F0, np.zeros((q, 1))],
                [np.array([[-bc]]), np.zeros((1, q)), np.array([[Ac]])],
            ]
        )
        if _hurwitz(Abar):
            model = nj.DesignModel(F0=F0, g0=g0, h0=h0, a=a, b=b)
            controller = nj.LinearController(Ac=[[Ac]], bc=[bc], cc=[cc], dc=dc)
            key = jax.random.PRNGKey(int(rng.integers(2**20)))
            return model, controller, jnp.asarray(rng.uniform(0.1, 3.0)), key
    assume(False)


@eqx.filter_jit
def _matched_run(model, controller, amplitude, key):
    window = model.order + 1
    n_eta = eta_length(window, 1)
    M0, N0 = nj.initial_weights(HIDDEN, n_eta, 0.5, key=key)
    loop = nj.assemble(
        plant=nj.LinearNormalFormPlant(model.F0, model.g0, model.h0, model.a, model.b),
        model=model,
        controller=controller,
        command=nj.Command("square", amplitude, 2.0),
        network=nj.AdaptiveElement(hidden=HIDDEN),
        M0=M0,
        N0=N0,
        sample_period=TS,
        delay_steps=DELAY,
        window=window,
        observer_variant="known_input",
        checks=False,
    )
    return nj.simulate(loop, nj.SimulationConfig(t1=T1))


@_settings(EXAMPLES["matched_plant"])
@given(st.integers(1, 2).flatmap(matched_designs))
def test_plant_equal_to_model_keeps_E_at_zero(design):
    r = _matched_run(*design)
    assert r.status_name == "finished"
    scale = max(1.0, float(np.max(np.abs(np.asarray(r.y_ref)))))
    # (18) vanishes identically: the plant and the reference model are one ODE
    assert float(np.max(np.abs(np.asarray(r.E)))) <= 1e-9 * scale
    np.testing.assert_allclose(np.asarray(r.y), np.asarray(r.y_ref), rtol=0, atol=1e-9 * scale)
    # M0 = 0 and E_hat (driven by z = 0) stay at roundoff: (22) leaves M, and u_NN, at 0
    assert float(np.max(np.abs(np.asarray(r.u_nn)))) <= 1e-9 * scale


# -- the Lyapunov equation -----------------------------------------------------------------


@st.composite
def hurwitz_and_spd(draw):
    n = draw(st.integers(1, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    A = rng.standard_normal((n, n)) * draw(st.floats(0.1, 10.0))
    # shift to put the spectrum at a random distance left of the axis
    A -= (np.max(np.linalg.eigvals(A).real) + draw(st.floats(0.05, 5.0))) * np.eye(n)
    R = rng.standard_normal((n, n))
    Q = R @ R.T + draw(st.floats(1e-3, 1.0)) * np.eye(n)
    return A, Q


_lyapunov = jax.jit(nj.solve_lyapunov)


@_settings(EXAMPLES["lyapunov"])
@given(hurwitz_and_spd())
def test_lyapunov_solution_satisfies_its_equation(AQ):
    A, Q = AQ
    P = np.asarray(_lyapunov(jnp.asarray(A), jnp.asarray(Q)))
    residual = A.T @ P + P @ A + Q
    scale = 2 * np.linalg.norm(A) * np.linalg.norm(P) + np.linalg.norm(Q)
    assert np.linalg.norm(residual) <= 1e-10 * scale
    np.testing.assert_array_equal(P, P.T)
    assert np.min(np.linalg.eigvalsh(P)) > 0  # A Hurwitz, Q > 0 => P > 0


# -- the ring buffer -----------------------------------------------------------------------


@_settings(EXAMPLES["ring_buffer"])
@given(
    stride=st.integers(1, 12),
    window=st.integers(1, 6),
    steps=st.integers(1, 80),
    seed=st.integers(0, 2**32 - 1),
)
def test_ring_buffer_returns_the_delayed_samples(stride, window, steps, seed):
    seq = np.random.default_rng(seed).standard_normal((steps, 2))
    buf = nj.RingBuffer.zeros(buffer_length(window, stride), 2)
    for k in range(steps):
        buf = buf.push(jnp.asarray(seq[k]))
        for ch, count in ((0, window), (1, max(1, window - 1))):
            got = np.asarray(buf.taps(ch, count, stride))
            want = [seq[k - j * stride, ch] if k - j * stride >= 0 else 0.0 for j in range(count)]
            np.testing.assert_array_equal(got, want)


# -- sweeps do not depend on their chunking ------------------------------------------------

SWEEP_N = 12


def _short():
    sc = nj.scenario_from_dict({"simulation": {"t1": 2.0}, "network": {"hidden": 4}})
    return sc, [
        Perturbation("plant.*", "uniform", relative=0.2),
        Perturbation("command.amplitude", "uniform", low=0.5, high=2.0),
    ]


_REFERENCE = {}


def _reference_runs():
    if not _REFERENCE:
        sc, perts = _short()
        _REFERENCE.update(sweep(sc, perts, SWEEP_N, 7, chunk_size=SWEEP_N, progress=False).runs)
    return _REFERENCE


@_settings(EXAMPLES["chunking"])
@given(st.integers(1, SWEEP_N - 1))
def test_sweep_results_do_not_depend_on_the_chunk_size(chunk):
    sc, perts = _short()
    runs = sweep(sc, perts, SWEEP_N, 7, chunk_size=chunk, progress=False).runs
    # a batch of another size is vectorised differently: the last bits move
    assert_same_runs(runs, _reference_runs(), rtol=1e-12)


def test_property_strategies_are_not_vacuous():
    # the matched-plant strategy must draw designs of both sizes that pass its filter
    found = set()

    @settings(max_examples=30, deadline=None, derandomize=True)
    @given(st.integers(1, 2).flatmap(matched_designs))
    def collect(design):
        model, controller = design[:2]
        found.add(model.order)
        # the hand-written Abar of the search is the library's (4)
        assert _hurwitz(nj.reference_model(model, controller).Abar)

    collect()
    assert found == {2, 3}
