"""nmp_jax._observer: the error observer (21) and its known-input variant."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import ADAPTIVE_M0, build_jit, paper_scenario

import nmp_jax as nj


@pytest.mark.parametrize("variant", ["printed", "known_input"])
def test_observer_vector_field(variant):
    rng = np.random.default_rng(0)
    n, p = 6, 5
    A, C, K = (
        rng.standard_normal((n, n)),
        rng.standard_normal((p, n)),
        rng.standard_normal((n, p)),
    )
    bbar = np.r_[1.0, np.zeros(n - 1)]
    obs = nj.ErrorObserver(
        A=jnp.asarray(A),
        C=jnp.asarray(C),
        K=jnp.asarray(K),
        bbar=jnp.asarray(bbar),
        variant=variant,
    )
    for _ in range(3):
        E_hat, z, u_nn = (
            rng.standard_normal(n),
            rng.standard_normal(p),
            rng.standard_normal(),
        )
        expected = A @ E_hat + K @ (z - C @ E_hat)  # (21)
        if variant == "known_input":
            expected = expected + bbar * u_nn
        got = obs.vector_field(jnp.asarray(E_hat), jnp.asarray(z), jnp.asarray(u_nn))
        np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-13, atol=1e-13)


def test_unknown_variant_rejected():
    with pytest.raises(ValueError, match="variant"):
        nj.ErrorObserver(
            A=jnp.eye(1), C=jnp.eye(1), K=jnp.eye(1), bbar=jnp.ones(1), variant="kalman"
        )


def test_paper_observer_poles_three_times_faster():
    # "the error observer is built so that its poles are 3 times faster than those of
    # the error dynamics": eig(A - K C) = 3 eig(A), with and without the compensator
    from helpers import match_multisets

    for comp in (False, True):
        loop = build_jit(paper_scenario(compensator={"enabled": comp}))
        o = loop.observer
        A, K, C = (np.asarray(m) for m in (o.A, o.K, o.C))
        assert A.shape == ((6, 6) if comp else (3, 3))
        ev = np.linalg.eigvals(A)
        assert np.all(ev.real < 0)
        assert match_multisets(np.linalg.eigvals(A - K @ C), 3.0 * ev) < 1e-8 * np.abs(ev).max()


# -- in the loop: plant = design model, so Delta1 = Delta2 = 0 ---------------------------


def _design_model_plant():
    m = nj.Scenario().model
    return nj.LinearNormalFormPlant(m.F0, m.g0, m.h0, m.a, m.b)


@pytest.fixture(scope="module")
def matched_loop_runs():
    """Plant = design model, NN on with M0 != 0 (so u_NN != 0 and E != 0)."""
    out = {}
    for name, x0 in (("x0=0", np.zeros(2)), ("x0!=0", np.array([0.4, -0.3]))):
        s = paper_scenario(
            plant=_design_model_plant(),
            t1=3.0,
            plant_x0=x0,
            network={"M0": ADAPTIVE_M0},
        )
        loop = build_jit(s)
        out[name] = (loop, nj.simulate(loop, s.simulation))
    return out


def test_known_input_observer_tracks_error_exactly(matched_loop_runs):
    # E' = L E + bbar u_NN and E_hat' = L E_hat + bbar u_NN + K C (E - E_hat):
    # with E(0) = E_hat(0) = 0 the observer reproduces E exactly, while E itself moves
    loop, r = matched_loop_runs["x0=0"]
    E, E_hat = np.asarray(r.E), np.asarray(r.E_hat)
    assert np.max(np.abs(np.asarray(r.u_nn))) > 1e-2 and np.max(np.abs(E)) > 1e-3
    np.testing.assert_allclose(E_hat, E, rtol=0, atol=1e-12)


def test_known_input_observer_error_decays_as_matrix_exponential(matched_loop_runs):
    # e = E - E_hat obeys e' = (A - K C) e exactly: e(t) = expm((A - K C) t) e(0)
    loop, r = matched_loop_runs["x0!=0"]
    o = loop.observer
    Acl = np.asarray(o.A) - np.asarray(o.K) @ np.asarray(o.C)
    e = np.asarray(r.E) - np.asarray(r.E_hat)
    e0 = e[0]
    np.testing.assert_allclose(e0[:2], [-0.4, 0.3], atol=0)  # E(0) = x_l(0) - [xi; z] = -x0
    t = np.asarray(r.t)
    expected = np.array([scipy.linalg.expm(Acl * tk) @ e0 for tk in t])
    # rk4 at h = 0.01 on the fastest observer pole (about -29, h lambda = 0.29)
    np.testing.assert_allclose(e, expected, rtol=0, atol=5e-5)
    # sharper: RK methods commute with linear maps, so the rk4 solution of the whole loop
    # projected on e is exactly e_k = R(h Acl)^k e0, R(Z) = I + Z + Z^2/2 + Z^3/6 + Z^4/24
    h = loop.sample_period
    Z = h * Acl
    R = np.eye(len(e0)) + Z + Z @ Z / 2 + Z @ Z @ Z / 6 + Z @ Z @ Z @ Z / 24
    ek, discrete = e0.copy(), []
    for _ in t:
        discrete.append(ek)
        ek = R @ ek
    np.testing.assert_allclose(e, np.array(discrete), rtol=0, atol=1e-12)
