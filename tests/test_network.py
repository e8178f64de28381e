"""nmp_jax._network: u_NN = M^T sigma(N^T eta) (16) and the adaptive laws (22)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_fd, sigmoid

import nmp_jax as nj


def np_sigma(N, eta, bias, slope):
    return np.concatenate([[bias], sigmoid(N.T @ eta, slope)])


def np_sigma_prime(N, eta, slope):
    """Jacobian of sigma w.r.t. v = N^T eta: (n2+1, n2), zero first row (bias unit)."""
    s = sigmoid(N.T @ eta, slope)
    return np.vstack([np.zeros((1, N.shape[1])), np.diag(slope * s * (1 - s))])


def np_weight_rates(M, N, eta, E_hat, P, bbar, F, G, k, bias, slope):
    """(22), written directly from the paper's Section 3 with explicit matrices."""
    sig = np_sigma(N, eta, bias, slope)
    sp = np_sigma_prime(N, eta, slope)
    r = E_hat @ P @ bbar  # E_hat^T P bbar, a scalar
    M_dot = -F * ((sig - sp @ (N.T @ eta)) * r + k * M)
    N_dot = -G * (np.outer(eta, r * (M @ sp)) + k * N)  # eta E^T P b M^T sigma'
    return M_dot, N_dot


def _random_case(rng, n_eta=6, n2=10, ne=6):
    X = rng.standard_normal((ne, ne))
    return dict(
        M=rng.standard_normal(n2 + 1),
        N=rng.standard_normal((n_eta, n2)),
        eta=np.r_[1.0, rng.standard_normal(n_eta - 1)],
        E_hat=rng.standard_normal(ne),
        P=X @ X.T + np.eye(ne),
        bbar=np.r_[1.0, np.zeros(ne - 1)],
    )


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(
    "F,G,k,bias,slope", [(10.0, 10.0, 0.1, 1.0, 1.0), (2.5, 0.3, 0.0, 0.5, 2.0)]
)
def test_weight_rates_match_numpy(seed, F, G, k, bias, slope):
    rng = np.random.default_rng(seed)
    c = _random_case(rng)
    net = nj.AdaptiveElement(hidden=10, bias=bias, slope=slope, F=F, G=G, k=k)
    Pb = c["P"] @ c["bbar"]
    M_dot, N_dot = net.weight_rates(
        *(jnp.asarray(c[n]) for n in ("M", "N", "eta", "E_hat")), jnp.asarray(Pb)
    )
    M_ref, N_ref = np_weight_rates(
        c["M"], c["N"], c["eta"], c["E_hat"], c["P"], c["bbar"], F, G, k, bias, slope
    )
    np.testing.assert_allclose(np.asarray(M_dot), M_ref, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(np.asarray(N_dot), N_ref, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("seed", range(3))
def test_output_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    c = _random_case(rng)
    net = nj.AdaptiveElement(hidden=10, bias=0.7, slope=1.3)
    u = net.output(jnp.asarray(c["M"]), jnp.asarray(c["N"]), jnp.asarray(c["eta"]))
    assert float(u) == pytest.approx(c["M"] @ np_sigma(c["N"], c["eta"], 0.7, 1.3), rel=1e-13)


def test_sigma_prime_vs_jacfwd_and_fd():
    rng = np.random.default_rng(5)
    n2, slope = 7, 1.7
    net = nj.AdaptiveElement(hidden=n2, slope=slope)
    v = rng.standard_normal(n2) * 2
    sig_of_v = lambda v: net.sigma(jnp.eye(n2), v)  # N = I: sigma(N^T eta) = sigma(v)
    J_ad = np.asarray(jax.jacfwd(sig_of_v)(jnp.asarray(v)))
    J_fd = central_fd(lambda v: np.asarray(sig_of_v(jnp.asarray(v))), v, 1e-6).T
    J_np = np_sigma_prime(np.eye(n2), v, slope)
    np.testing.assert_allclose(J_ad, J_np, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(J_fd, J_np, rtol=1e-7, atol=1e-10)
    assert np.all(J_ad[0] == 0.0)  # bias unit


def test_weight_rates_taylor_terms_via_jacfwd():
    # (22)'s M law uses sigma - sigma' N^T eta and the N law uses M^T sigma':
    # both are the first-order Taylor terms of u_NN, checked with jacfwd of u_NN in N
    rng = np.random.default_rng(6)
    c = _random_case(rng)
    net = nj.AdaptiveElement(hidden=10, F=1.0, G=1.0, k=0.0)
    M, N, eta = jnp.asarray(c["M"]), jnp.asarray(c["N"]), jnp.asarray(c["eta"])
    E, Pb = jnp.asarray(c["E_hat"]), jnp.asarray(c["P"] @ c["bbar"])
    r = float(E @ Pb)
    M_dot, N_dot = net.weight_rates(M, N, eta, E, Pb)
    # d u_NN / d N = eta (M^T sigma') so N' = -r d u_NN/dN when G=1, k=0
    dU_dN = np.asarray(jax.grad(lambda N: net.output(M, N, eta))(N))
    np.testing.assert_allclose(np.asarray(N_dot), -r * dU_dN, rtol=1e-12, atol=1e-14)
    # sigma - sigma' v = sigma(v) - d sigma/dv . v
    v = N.T @ eta
    sv = lambda v: net.sigma(jnp.eye(10), v)
    lin = np.asarray(sv(v) - jax.jacfwd(sv)(v) @ v)
    np.testing.assert_allclose(np.asarray(M_dot), -r * lin, rtol=1e-12, atol=1e-14)


def test_initial_weights():
    M0, N0 = nj.initial_weights(10, 6, 0.5, key=jax.random.PRNGKey(0))
    assert M0.shape == (11,) and N0.shape == (6, 10)
    np.testing.assert_array_equal(np.asarray(M0), 0.0)  # u_NN(0) = 0
    N0 = np.asarray(N0)
    assert np.all(np.abs(N0) <= 0.5) and np.std(N0) > 0.1  # U(-0.5, 0.5): std ~ 0.29
    _, N1 = nj.initial_weights(10, 6, 0.5, key=jax.random.PRNGKey(1))
    assert not np.allclose(N0, np.asarray(N1))
