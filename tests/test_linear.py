"""nmp_jax._linear: realisations, Lyapunov/Sylvester/Riccati solves, pole placement.

Independent sources: scipy.signal (ss2tf, freqresp by hand), scipy.linalg
(solve_continuous_lyapunov, solve_sylvester, solve_continuous_are), numpy eig.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from helpers import central_fd_richardson, match_multisets

import nmp_jax as nj


def _stable(rng, n, margin=0.5):
    """A random Hurwitz matrix (shifted so that max Re eig = -margin)."""
    A = rng.standard_normal((n, n))
    return A - (np.max(np.linalg.eigvals(A).real) + margin) * np.eye(n)


def _spd(rng, n):
    X = rng.standard_normal((n, n))
    return X @ X.T + n * np.eye(n)


# -- transfer_function_to_ss ---------------------------------------------------------


def test_paper_controller_realisation():
    # -(s+1)/(s+2.6) = -1 + 1.6/(s+2.6): Ac=-2.6, bc=1, cc=1.6, dc=-1 (the paper's Section 5)
    A, b, c, d = nj.transfer_function_to_ss([-1.0, -1.0], [1.0, 2.6])
    np.testing.assert_allclose(np.asarray(A), [[-2.6]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(b), [1.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(c), [1.6], rtol=0, atol=1e-15)
    assert float(d) == pytest.approx(-1.0, abs=1e-15)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("n,nnum", [(1, 1), (2, 3), (3, 2), (4, 5), (3, 1)])
def test_tf_to_ss_matches_scipy_round_trip(seed, n, nnum):
    rng = np.random.default_rng(100 * seed + 10 * n + nnum)
    den = rng.standard_normal(n + 1)
    den[0] = rng.uniform(0.5, 2.0) * rng.choice([-1, 1])  # non-monic leading coefficient
    num = rng.standard_normal(nnum)
    A, b, c, d = (np.asarray(m, float) for m in nj.transfer_function_to_ss(num, den))
    assert A.shape == (n, n) and b.shape == (n,) and c.shape == (n,)
    # scipy's round trip: ss2tf of our realisation is num/den, normalised by den[0]
    num2, den2 = scipy.signal.ss2tf(A, b[:, None], c[None, :], np.atleast_2d(d))
    num_ref = np.concatenate([np.zeros(n + 1 - nnum), num]) / den[0]
    np.testing.assert_allclose(den2, den / den[0], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(num2[0], num_ref, rtol=1e-9, atol=1e-10)
    # frequency response c^T (jw - A)^-1 b + d against num(jw)/den(jw)
    for w in (0.0, 0.3, 1.0, 7.0):
        s = 1j * w
        if abs(np.polyval(den, s)) < 1e-6:
            continue
        G = c @ np.linalg.solve(s * np.eye(n) - A, b) + d
        np.testing.assert_allclose(G, np.polyval(num, s) / np.polyval(den, s), rtol=1e-9)


def test_tf_to_ss_static_gain_and_improper():
    A, b, c, d = nj.transfer_function_to_ss([3.0], [4.0])
    assert np.asarray(A).shape == (0, 0)
    assert float(d) == pytest.approx(0.75, rel=1e-15)
    with pytest.raises(ValueError, match="improper"):
        nj.transfer_function_to_ss([1.0, 2.0, 3.0], [1.0, 1.0])


# -- Lyapunov / Sylvester --------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 3, 6])
def test_solve_lyapunov_vs_scipy(n):
    rng = np.random.default_rng(n)
    A, Q = _stable(rng, n), _spd(rng, n)
    P = np.asarray(nj.solve_lyapunov(jnp.asarray(A), jnp.asarray(Q)))
    # scipy solves A X + X A^H = Q; ours is A^T P + P A = -Q
    P_ref = scipy.linalg.solve_continuous_lyapunov(A.T, -Q)
    np.testing.assert_allclose(P, P_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(A.T @ P + P @ A, -Q, atol=1e-9 * np.abs(Q).max())
    assert np.min(np.linalg.eigvalsh(P)) > 0  # Hurwitz A, Q > 0  =>  P > 0


def test_paper_P_is_positive_definite_and_solves_lyapunov():
    from helpers import ABAR

    P = np.asarray(nj.solve_lyapunov(jnp.asarray(ABAR), jnp.eye(3)))
    np.testing.assert_allclose(
        P, scipy.linalg.solve_continuous_lyapunov(ABAR.T, -np.eye(3)), rtol=1e-10
    )


@pytest.mark.parametrize("n,m", [(2, 3), (4, 1), (3, 3)])
def test_solve_sylvester_vs_scipy(n, m):
    rng = np.random.default_rng(7 * n + m)
    A, B, C = _stable(rng, n), _stable(rng, m), rng.standard_normal((n, m))
    X = np.asarray(nj.solve_sylvester(jnp.asarray(A), jnp.asarray(B), jnp.asarray(C)))
    np.testing.assert_allclose(X, scipy.linalg.solve_sylvester(A, B, C), rtol=1e-9, atol=1e-12)


# -- Riccati: LQR and Kalman -----------------------------------------------------------


@pytest.mark.parametrize("n,m", [(2, 1), (3, 1), (5, 2)])
def test_lqr_vs_scipy_care(n, m):
    rng = np.random.default_rng(11 * n + m)
    A, B = _stable(rng, n, margin=0.2), rng.standard_normal((n, m))
    Q, R = _spd(rng, n), _spd(rng, m)
    K = np.asarray(nj.lqr(jnp.asarray(A), jnp.asarray(B), jnp.asarray(Q), jnp.asarray(R)))
    X = scipy.linalg.solve_continuous_are(A, B, Q, R)
    np.testing.assert_allclose(K, np.linalg.solve(R, B.T @ X), rtol=1e-9, atol=1e-11)
    assert np.all(np.linalg.eigvals(A - B @ K).real < 0)


@pytest.mark.parametrize("n,p", [(3, 1), (3, 2), (4, 3)])
def test_kalman_gain_is_dual_of_care(n, p):
    rng = np.random.default_rng(13 * n + p)
    A, C = _stable(rng, n, margin=0.2), rng.standard_normal((p, n))
    W, V = _spd(rng, n), _spd(rng, p)
    L = np.asarray(nj.kalman_gain(jnp.asarray(A), jnp.asarray(C), jnp.asarray(W), jnp.asarray(V)))
    Y = scipy.linalg.solve_continuous_are(A.T, C.T, W, V)  # filter Riccati equation
    np.testing.assert_allclose(L, Y @ C.T @ np.linalg.inv(V), rtol=1e-9, atol=1e-11)
    assert np.all(np.linalg.eigvals(A - L @ C).real < 0)


def _example_error_dynamics():
    loop = nj.build(nj.Scenario())
    return tuple(np.asarray(x) for x in (loop.reference.Abar, loop.reference.bbar,
                                         loop.reference.Cbar))  # fmt: skip


def _numpy_care_residuals(A, B, Q, R, X):
    # the residual recomputed in NumPy, relative to the largest term and componentwise
    S = B @ np.linalg.solve(R, B.T)
    terms = (A.T @ X, X @ A, -X @ S @ X, Q)
    res = sum(terms)
    bound = abs(A.T) @ abs(X) + abs(X) @ abs(A) + abs(X) @ abs(S) @ abs(X) + abs(Q)
    normwise = np.max(np.abs(res)) / sum(np.max(np.abs(t)) for t in terms)
    return normwise, np.max(np.abs(res) / bound)


@pytest.mark.parametrize("ltr_q", [10.0, 1e6, 1e9, 1e12, 1e14, 1e16])
def test_kalman_gain_of_a_large_recovery_gain(ltr_q):
    # the LTR noise I + q^2 bbar bbar^T of the example's compensator. From X0 = 0 the
    # Newton-Kleinman error halves per step, longest in the small entries (64 steps at
    # q = 1e9): a fixed 40 left the gain at q = 1e9 0.2 % off and at 1e12 213 % off,
    # silently (found by a review). Against scipy's Riccati solver (a Schur method) and
    # the componentwise residual recomputed in NumPy. From 1e14 on,
    # Newton-Kleinman's small entries are wrong (the (3, 3) entry 2.1 against 0.36)
    # though the residual relative to the largest term is 1e-16: reported as such
    Abar, bbar, Cbar = _example_error_dynamics()
    W = np.eye(3) + ltr_q**2 * np.outer(bbar, bbar)
    Y, residual = nj.solve_care(
        jnp.asarray(Abar.T), jnp.asarray(Cbar.T), jnp.asarray(W), jnp.eye(2)
    )
    Y, ok = np.asarray(Y), nj.care_converged(residual)
    normwise, componentwise = _numpy_care_residuals(Abar.T, Cbar.T, W, np.eye(2), Y)
    assert normwise <= 1e-15
    Yref = scipy.linalg.solve_continuous_are(Abar.T, Cbar.T, W, np.eye(2))
    normwise_error = np.max(np.abs(Y - Yref)) / np.max(np.abs(Yref))
    if ltr_q <= 1e12:
        assert bool(ok)
        assert componentwise <= 1e-11
        # the small entries are ill-conditioned: scipy's, whose componentwise residual
        # is 1e-13 (1e6) to 4e-8 (1e12), differ from these by up to 0.2 at 1e9
        assert normwise_error <= 1e-9
        if ltr_q <= 1e3:
            np.testing.assert_allclose(Y, Yref, rtol=1e-12)
        L = nj.kalman_gain(jnp.asarray(Abar), jnp.asarray(Cbar), jnp.asarray(W), jnp.eye(2))
        np.testing.assert_allclose(np.asarray(L), Y @ Cbar.T, rtol=1e-14)
    else:
        assert not bool(ok)
        assert componentwise > 0.1


def test_solve_care_reports_what_did_not_converge():
    # converged needs both: X stopped changing, and the componentwise residual is
    # within sqrt(eps). Refused: a gain too large for NEWTON_ITERATIONS (q = 1e28), a
    # cut-off iteration whose residual relative to the largest term passes, a NaN
    Abar, bbar, Cbar = _example_error_dynamics()
    A, B = jnp.asarray(Abar.T), jnp.asarray(Cbar.T)
    W = np.eye(3) + 1e56 * np.outer(bbar, bbar)
    _, residual = nj.solve_care(A, B, jnp.asarray(W), jnp.eye(2))
    assert not bool(nj.care_converged(residual))
    W = np.eye(3) + 1e18 * np.outer(bbar, bbar)
    X55, residual = nj.solve_care(A, B, jnp.asarray(W), jnp.eye(2), iterations=55)
    assert not bool(nj.care_converged(residual))
    normwise, componentwise = _numpy_care_residuals(Abar.T, Cbar.T, W, np.eye(2), np.asarray(X55))
    assert normwise < 1e-12 and componentwise > 1e-3
    X, residual = nj.solve_care(A, B, jnp.eye(3), jnp.eye(2), iterations=12)
    assert bool(
        nj.care_converged(residual)
    )  # 12 are enough for the example's filter equation with W = I
    Xref = scipy.linalg.solve_continuous_are(Abar.T, Cbar.T, np.eye(3), np.eye(2))
    np.testing.assert_allclose(np.asarray(X), Xref, rtol=1e-12, atol=1e-14)
    _, residual = nj.solve_care(A, B, jnp.full((3, 3), jnp.nan), jnp.eye(2))
    assert not bool(nj.care_converged(residual))
    # from an unstable A the iteration converges to another root (found by a review):
    # its residual is 1e-16, and it is not scipy's stabilising solution
    X, residual = nj.solve_care(-A, B, jnp.eye(3), jnp.eye(2))
    Xref = scipy.linalg.solve_continuous_are(-Abar.T, Cbar.T, np.eye(3), np.eye(2))
    assert _numpy_care_residuals(-Abar.T, Cbar.T, np.eye(3), np.eye(2), np.asarray(X))[1] < 1e-14
    assert np.max(np.abs(np.asarray(X) - Xref)) > 0.1 and float(residual) == np.inf
    # the iteration reads the symmetric part of Q: so does the residual (an lqr_Q that
    # the loader takes as symmetric, to 1e-5, was refused as not converging)
    Q = np.eye(3) + 1e-6 * np.triu(np.ones((3, 3)), 1)
    X, residual = nj.solve_care(A, B, jnp.asarray(Q), jnp.eye(2))
    assert bool(nj.care_converged(residual))
    Xref = scipy.linalg.solve_continuous_are(Abar.T, Cbar.T, 0.5 * (Q + Q.T), np.eye(2))
    np.testing.assert_allclose(np.asarray(X), Xref, rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="`iterations`"):
        nj.solve_care(A, B, jnp.eye(3), jnp.eye(2), iterations=0)


@pytest.mark.parametrize("n,m", [(3, 1), (4, 2)])
def test_solve_care_derivative_is_the_implicit_one(n, m):
    # the derivative of the solution, not of the iteration: both modes against
    # Richardson differences, in every argument at once along a random direction
    rng = np.random.default_rng(5 * n + m)
    A, B = _stable(rng, n, margin=0.3), rng.standard_normal((n, m))
    Q, R = _spd(rng, n), _spd(rng, m)
    dA, dB = rng.standard_normal((n, n)), rng.standard_normal((n, m))
    dQ, dR = _spd(rng, n) - n * np.eye(n), _spd(rng, m) - m * np.eye(m)
    dQ, dR = 0.5 * (dQ + dQ.T), 0.5 * (dR + dR.T)

    def X_of(h):
        X, _ = nj.solve_care(A + h * dA, B + h * dB, Q + h * dQ, R + h * dR)
        return X

    def X_scipy(h):
        return scipy.linalg.solve_continuous_are(A + h * dA, B + h * dB, Q + h * dQ, R + h * dR)

    fd = central_fd_richardson(X_scipy, 0.0, 1e-3)
    fwd = np.asarray(jax.jacfwd(X_of)(0.0))
    rev = np.asarray(jax.jacrev(X_of)(0.0))
    scale = np.max(np.abs(fd))
    assert np.max(np.abs(fwd - fd)) <= 1e-7 * scale
    np.testing.assert_allclose(rev, fwd, rtol=1e-12, atol=1e-12 * scale)


def test_tf_to_ss_leading_zeros():
    # a zero leading denominator divided by 0 (inf and NaN, refused later as "not
    # Hurwitz"); leading zeros of the numerator are no power of s
    with pytest.raises(ValueError, match="`den` must have a nonzero leading coefficient"):
        nj.transfer_function_to_ss([1.0], [0.0, 1.0, 2.6])
    padded = nj.transfer_function_to_ss([0.0, -1.0, -1.0], [1.0, 2.6])
    for a, b in zip(padded, nj.transfer_function_to_ss([-1.0, -1.0], [1.0, 2.6]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    A, b, c, d = (np.asarray(x) for x in padded)
    num, den = scipy.signal.ss2tf(A, b[:, None], c[None, :], np.atleast_2d(d))
    np.testing.assert_allclose(num[0][-2:], [-1.0, -1.0], rtol=1e-12)
    np.testing.assert_allclose(den, [1.0, 2.6], rtol=1e-12)


# -- pole placement, Hurwitz test ------------------------------------------------------


@pytest.mark.parametrize("speed", [3.0, 2.0, 0.5])
@pytest.mark.parametrize("seed,n,p", [(0, 3, 1), (1, 3, 2), (2, 5, 2), (3, 6, 5)])
def test_observer_gain_scaled_poles(seed, n, p, speed):
    rng = np.random.default_rng(seed)
    A, C = _stable(rng, n, margin=0.3), rng.standard_normal((p, n))
    K = np.asarray(nj.observer_gain_scaled_poles(jnp.asarray(A), jnp.asarray(C), speed))
    assert K.shape == (n, p)
    err = match_multisets(np.linalg.eigvals(A - K @ C), speed * np.linalg.eigvals(A))
    assert err < 1e-7 * max(1.0, speed * np.abs(np.linalg.eigvals(A)).max())


def test_observer_gain_on_paper_abar():
    from helpers import ABAR, CBAR

    K = np.asarray(nj.observer_gain_scaled_poles(jnp.asarray(ABAR), jnp.asarray(CBAR), 3.0))
    expected = 3.0 * np.array([-0.8 + 0.6j, -0.8 - 0.6j, -1.0])
    assert match_multisets(np.linalg.eigvals(ABAR - K @ CBAR), expected) < 1e-9


@pytest.mark.parametrize(
    "A,expected",
    [
        ([[-1.0, 0.0], [0.0, -2.0]], True),
        ([[-1.0, 100.0], [0.0, -1.0]], True),  # non-normal, still Hurwitz
        ([[-0.8, 0.6], [-0.6, -0.8]], True),
        ([[1.0, 0.0], [0.0, -2.0]], False),
        ([[0.5, 0.0], [0.0, -0.5]], False),  # l_i + l_j = 0: singular Lyapunov operator
        ([[0.0, 1.0], [-1.0, 0.0]], False),  # marginal: +/- j
        ([[0.0, 0.0], [0.0, -1.0]], False),  # marginal: 0
        ([[0.5, 1.0], [-1.0, -0.5]], False),  # eigenvalues on the imaginary axis
        ([[1e-6, 0.0], [0.0, -1.0]], False),
        ([[-1e-6, 0.0], [0.0, -1.0]], True),
    ],
)
def test_is_hurwitz_known_matrices(A, expected):
    A = np.asarray(A)
    # the independent truth for the strict cases
    if expected:
        assert np.all(np.linalg.eigvals(A).real < 0)
    assert bool(nj.is_hurwitz(jnp.asarray(A))) is expected


@pytest.mark.parametrize("seed", range(8))
def test_is_hurwitz_random(seed):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((4, 4))
    # shift the spectrum so that the largest real part is +/- 0.05 .. 1: both outcomes
    shift = np.max(np.linalg.eigvals(A).real) + (-1) ** seed * rng.uniform(0.05, 1.0)
    A = A - shift * np.eye(4)
    expected = bool(np.all(np.linalg.eigvals(A).real < 0))
    assert expected == (seed % 2 == 0)
    assert bool(nj.is_hurwitz(jnp.asarray(A))) is expected


@pytest.mark.parametrize("seed", range(40))
def test_is_hurwitz_badly_scaled(seed):
    # D A D^-1 has A's eigenvalues (the truth, from numpy on the unscaled A) with states
    # up to 1e40 apart. Before session 24 (no balancing) 13 % of such matrices scaled
    # 1e20 apart got the wrong verdict (and 11 of these 40), and lqr_R = 1e-300's compensator
    # passed
    rng = np.random.default_rng(1000 + seed)
    n = int(rng.integers(2, 6))
    A = rng.standard_normal((n, n))
    shift = np.max(np.linalg.eigvals(A).real) + (-1) ** seed * rng.uniform(0.05, 1.0)
    A = A - shift * np.eye(n)
    expected = bool(np.all(np.linalg.eigvals(A).real < 0))
    assert expected == (seed % 2 == 0)
    D = 10.0 ** rng.uniform(-20, 20, n)
    assert bool(nj.is_hurwitz(jnp.asarray(A * D[:, None] / D[None, :]))) is expected
