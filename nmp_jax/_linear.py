"""State-space helpers, all in JAX so that design steps stay on the gradient path.

Small dense systems only (a few tens of states): Lyapunov and Sylvester equations are
solved through their Kronecker form, the Riccati equations by Newton-Kleinman. No
eigendecomposition of a non-symmetric matrix is used, so everything runs on GPU and is
differentiable.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.scipy.linalg
import numpy as np
from jaxtyping import Array, ArrayLike


def transfer_function_to_ss(num: ArrayLike, den: ArrayLike) -> tuple[Array, Array, Array, Array]:
    """Controllable canonical realisation of a proper SISO transfer function.

    Parameters
    ----------
    num, den
        Polynomial coefficients, highest power first (``[-1, -1]``, ``[1, 2.6]`` is
        ``-(s + 1) / (s + 2.6)``). ``len(num) <= len(den)``.

    Returns
    -------
    A, b, c, d
        ``x' = A x + b e``, ``out = c^T x + d e``; ``b`` and ``c`` are vectors.
    """
    num = jnp.atleast_1d(jnp.asarray(num, dtype=float))
    den = jnp.atleast_1d(jnp.asarray(den, dtype=float))
    if num.ndim != 1 or den.ndim != 1:
        raise ValueError("`num` and `den` must be 1-D coefficient sequences.")
    if not isinstance(den, jax.core.Tracer) and not bool(den[0] != 0):
        # it divided by 0: a realisation of inf and NaN, refused later as "not Hurwitz"
        raise ValueError(f"`den` must have a nonzero leading coefficient, got {den.tolist()}.")
    if not isinstance(num, jax.core.Tracer):
        # leading zeros are no power of s: [0, -1, -1] / [1, 2.6] is proper
        nz = np.flatnonzero(np.asarray(num) != 0)
        num = num[nz[0] :] if nz.size else num[-1:]
    if num.shape[0] > den.shape[0]:
        raise ValueError(
            f"transfer function is improper: len(num)={num.shape[0]} > len(den)={den.shape[0]}."
        )
    n = den.shape[0] - 1
    lead = den[0]
    den = den / lead
    num = jnp.concatenate([jnp.zeros(n + 1 - num.shape[0]), num]) / lead
    d = num[0]
    # strictly proper remainder: num - d den, coefficients of s^{n-1} .. s^0
    rem = (num - d * den)[1:]
    if n == 0:
        return jnp.zeros((0, 0)), jnp.zeros(0), jnp.zeros(0), d
    A = jnp.zeros((n, n)).at[:-1, 1:].set(jnp.eye(n - 1)).at[-1, :].set(-den[1:][::-1])
    b = jnp.zeros(n).at[-1].set(1.0)
    c = rem[::-1]
    return A, b, c, d


def solve_lyapunov(A: Array, Q: Array) -> Array:
    """Solve ``A^T P + P A = -Q`` (continuous Lyapunov equation) for ``P``.

    Kronecker form, ``(I kron A^T + A^T kron I) vec(P) = -vec(Q)``; the result is
    symmetrised. Non-finite if ``A`` has eigenvalue pairs with ``l_i + l_j = 0``.

    Parameters
    ----------
    A
        Square, ``(n, n)``.
    Q
        The right-hand side, ``(n, n)``.
    """
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    lhs = jnp.kron(eye, A.T) + jnp.kron(A.T, eye)
    # vec is column-major: vec(A^T P) = (I kron A^T) vec(P), vec(P A) = (A^T kron I) vec(P)
    p = jnp.linalg.solve(lhs, -Q.T.reshape(-1))
    P = p.reshape(n, n).T
    return 0.5 * (P + P.T)


def solve_sylvester(A: Array, B: Array, C: Array) -> Array:
    """Solve ``A X + X B = C`` for ``X`` (Kronecker form).

    Parameters
    ----------
    A, B
        Square, ``(n, n)`` and ``(m, m)``, with no ``eig(A) + eig(B) = 0``.
    C
        The right-hand side, ``(n, m)``.
    """
    n, m = A.shape[0], B.shape[0]
    lhs = jnp.kron(jnp.eye(m, dtype=A.dtype), A) + jnp.kron(B.T, jnp.eye(n, dtype=A.dtype))
    x = jnp.linalg.solve(lhs, C.T.reshape(-1))
    return x.reshape(m, n).T


def _balanced(A: Array, sweeps: int = 16) -> Array:
    """``D^-1 A D`` with ``D`` diagonal powers of two (exact), equalising each state's
    off-diagonal row and column sums: Parlett-Reinsch balancing, as LAPACK's ``gebal``
    scales before ``geev``. The eigenvalues are unchanged."""
    n = A.shape[0]
    off = 1.0 - jnp.eye(n, dtype=A.dtype)

    def sweep(j, logd):
        i = j % n
        B = jnp.abs(A) * jnp.exp2(logd[None, :] - logd[:, None]) * off
        c, r = jnp.sum(B[:, i]), jnp.sum(B[i, :])
        ok = (c > 0) & (r > 0) & jnp.isfinite(c) & jnp.isfinite(r)
        step = jnp.round(0.5 * jnp.log2(jnp.where(ok, r / jnp.where(ok, c, 1.0), 1.0)))
        return logd.at[i].add(step)

    logd = jax.lax.fori_loop(0, sweeps * n, sweep, jnp.zeros(n, A.dtype))
    return A * jnp.exp2(logd[None, :] - logd[:, None])


def is_hurwitz(A: Array) -> Array:
    """``True`` iff every eigenvalue of ``A`` has negative real part.

    Lyapunov's test (``A^T P + P A = -I`` has a positive definite solution), which needs
    only a linear solve and a symmetric eigenvalue problem, so it traces on any backend.
    ``A`` is balanced first (a diagonal similarity, as LAPACK does before ``geev``):
    unbalanced, the solve gave the wrong verdict for 13 % of random 2x2-5x5 matrices
    scaled by states 1e20 apart. The computed ``P`` must then be a certificate itself:
    ``P > 0`` and ``A^T P + P A < 0``, both evaluated. A predicate: no gradient flows.

    Parameters
    ----------
    A
        Square, ``(n, n)``.
    """
    A = _balanced(jax.lax.stop_gradient(A))
    eye = jnp.eye(A.shape[0], dtype=A.dtype)
    P = solve_lyapunov(A, eye)
    R = A.T @ P + P @ A
    ok = jnp.all(jnp.isfinite(P)) & jnp.all(jnp.isfinite(R))
    P, R = jnp.where(ok, P, -eye), jnp.where(ok, R, eye)
    return ok & (jnp.min(jnp.linalg.eigvalsh(P)) > 0) & (jnp.max(jnp.linalg.eigvalsh(R)) < 0)


def is_positive_definite(Q: Array) -> Array:
    """``True`` iff the symmetric matrix ``Q`` is positive definite."""
    sym = jnp.allclose(Q, Q.T, rtol=1e-10, atol=1e-12)
    return sym & (jnp.min(jnp.linalg.eigvalsh(0.5 * (Q + Q.T))) > 0)


def observer_gain_scaled_poles(A: Array, C: Array, speed: ArrayLike) -> Array:
    """Observer gain ``K`` with ``eig(A - K C) = speed * eig(A)``.

    The paper: "the error observer is built so that its poles are 3 times faster than
    those of the error dynamics". With several outputs pole placement is not unique.
    We use the Luenberger-Sylvester form: for any ``G``, ``T A - F T = G C`` with
    ``F = speed A`` gives ``K = T^{-1} G`` and ``A - K C = T^{-1} F T``. ``T`` is linear
    in ``G``; we take the ``G`` whose ``T`` is closest to the identity (least squares),
    so the observer keeps the eigenvectors of ``A`` as nearly as it can. That choice is
    unique, well conditioned (on the paper's example its gains are within 1.6x of
    ``scipy.signal.place_poles``'s robust ones), and smooth in ``A``, ``C``, ``speed``.
    Needs ``speed * l_i != l_j`` for all eigenvalues ``l`` of ``A``.

    Parameters
    ----------
    A, C
        The observed system ``E' = A E``, ``z = C E``.
    speed
        The factor on ``eig(A)`` (the paper's 3).
    """
    n, p = A.shape[0], C.shape[0]
    F = jnp.asarray(speed, dtype=A.dtype) * A
    eye_n = jnp.eye(n, dtype=A.dtype)
    # column-major vec: vec(T A - F T) = (A^T kron I - I kron F) vec(T), vec(G C) = (C^T kron I) vec(G)
    sylvester = jnp.kron(A.T, eye_n) - jnp.kron(eye_n, F)
    T_of_G = jnp.linalg.solve(sylvester, jnp.kron(C.T, eye_n))  # vec(T) = T_of_G vec(G)
    target = eye_n.T.reshape(-1)
    # least squares by QR, not the normal equations, whose squared condition number
    # makes K (and its derivatives) noisy
    Qf, Rf = jnp.linalg.qr(T_of_G)
    g = jax.scipy.linalg.solve_triangular(Rf, Qf.T @ target)
    G = g.reshape(p, n).T
    T = (T_of_G @ g).reshape(n, n).T
    return jnp.linalg.solve(T, G)


#: Newton-Kleinman iterations of :func:`solve_care` at most. From ``X0 = 0`` the error
#: about halves per iteration until it is near, in the small entries of ``X`` for
#: longest: on the example's LTR equation it takes 12 Lyapunov solves at
#: ``ltr_q = 10``, 65 at ``1e9`` and 84 at ``1e12`` (measured; session 26).
NEWTON_ITERATIONS = 200

#: :func:`solve_care` stops when :func:`care_residual` is at most this many ulps, or
#: when no entry of ``X`` changes by more than that relative to itself (entries under
#: 100 ulps of the largest count as that size).
CARE_TOLERANCE_ULPS = 256


def care_residual(A: Array, B: Array, Q: Array, R: Array, X: Array) -> Array:
    """Componentwise relative residual of ``A^T X + X A - X S X + Q = 0``,
    ``S = B R^-1 B^T``: the largest ``|residual|_ij`` over
    ``(|A^T| |X| + |X| |A| + |X| |S| |X| + |Q|)_ij``, the bound of its rounding errors.

    About 1 ulp at a solution and 1 far from it, NaN for a non-finite ``X`` (or one
    whose products overflow); unchanged by a diagonal scaling of the states, so it sees
    the small entries of ``X`` too. (A residual relative to the largest term does not:
    at ``ltr_q = 1e14`` on the example it is 1e-16 for an ``X`` whose ``(3, 3)`` entry
    is 2.1 against 0.36; this one is 0.7.)

    Parameters
    ----------
    A, B, Q, R
        The equation, as in :func:`solve_care`.
    X
        The candidate solution.
    """
    S = B @ jnp.linalg.solve(R, B.T)
    residual = A.T @ X + X @ A - X @ S @ X + Q
    aA, aX = jnp.abs(A), jnp.abs(X)
    bound = aA.T @ aX + aX @ aA + aX @ jnp.abs(S) @ aX + jnp.abs(Q)
    # an entry with a zero bound is exactly zero; NaN still propagates
    return jnp.max(jnp.abs(residual) / jnp.where(bound == 0, 1, bound))


def _relative_change(old: Array, new: Array) -> Array:
    floor = 100 * jnp.finfo(new.dtype).eps * jnp.max(jnp.abs(new))
    return jnp.max(jnp.abs(new - old) / jnp.maximum(jnp.abs(new), floor))


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _care(A: Array, B: Array, Q: Array, R: Array, iterations: int) -> Array:
    Rinv = jnp.linalg.inv(R)
    eps = jnp.finfo(A.dtype).eps
    tol = CARE_TOLERANCE_ULPS * eps

    def newton(X):
        K = Rinv @ B.T @ X
        return solve_lyapunov(A - B @ K, Q + K.T @ R @ K)

    def step(state):
        k, X, residual, _, _ = state
        new = newton(X)
        return k + 1, new, care_residual(A, B, Q, R, new), _relative_change(X, new), residual

    def going(state):
        # either test can stall above its floor where the other does not (measured on
        # the example: the residual at 2e-12 for ltr_q = 1e12, the change at 6e-12 for
        # 1e8), and both can (a review's random badly scaled problems: the residual at
        # 1e-10, against 0.34 ms for 20 iterations, 2.8 ms for 200), so a residual
        # within sqrt(eps) that no longer halves stops it too. NaN compares False: a
        # diverged iterate stops at once
        k, _, residual, change, previous = state
        stalled = (residual <= jnp.sqrt(eps)) & (residual > 0.5 * previous)
        return (k < iterations) & (residual > tol) & (change > tol) & ~stalled

    inf = jnp.asarray(jnp.inf, A.dtype)
    _, X, _, _, _ = jax.lax.while_loop(going, step, (0, jnp.zeros_like(A), inf, inf, inf))
    # one more: the residual test can pass an iterate one quadratic step from roundoff
    # (the example's LQR: 9.5e-15 from scipy's after 7 iterations, 6.7e-16 after 8)
    return newton(X)


@_care.defjvp
def _care_jvp(iterations, primals, tangents):
    # implicit differentiation of the Riccati equation at its solution: one Lyapunov
    # solve with the closed loop, so the derivative is exact whatever the iteration did
    A, B, Q, R = primals
    dA, dB, dQ, dR = tangents
    X = _care(A, B, Q, R, iterations)
    Rinv = jnp.linalg.inv(R)
    dRinv = -Rinv @ dR @ Rinv
    dS = dB @ Rinv @ B.T + B @ dRinv @ B.T + B @ Rinv @ dB.T
    Acl = A - B @ Rinv @ B.T @ X
    dX = solve_lyapunov(Acl, dA.T @ X + X @ dA - X @ dS @ X + dQ)
    return X, dX


def solve_care(
    A: Array, B: Array, Q: Array, R: Array, *, iterations: int = NEWTON_ITERATIONS
) -> tuple[Array, Array]:
    """Stabilising solution ``X`` of ``A^T X + X A - X B R^-1 B^T X + Q = 0`` (the
    continuous algebraic Riccati equation), and its residual.

    Newton-Kleinman iteration from ``X0 = 0``, which needs ``A`` Hurwitz (true wherever
    we call it: the error dynamics ``Abar``; from an unstable ``A`` it can converge to
    another root, whose residual is then ``inf``). Each iteration is one Lyapunov solve;
    it stops when :func:`care_residual`, or the largest relative change of an entry of
    ``X``, is at most :data:`CARE_TOLERANCE_ULPS` ulps, when a residual within
    ``sqrt(eps)`` no longer halves, or after ``iterations``; then it takes one more.
    The solution has converged if :func:`care_residual` is at most ``sqrt(eps)`` (a
    componentwise backward error of half the digits; :func:`care_converged`) and
    ``A - B R^-1 B^T X`` is Hurwitz: on the example's LTR equation up to
    ``ltr_q = 5e12`` (residual 7e-16), not from ``1e13`` (6e-8; at ``1e14`` 0.7, where
    scipy's Schur method's is 7e-7). ``Q`` and ``R`` are read by their symmetric
    parts. The derivative is the implicit one (a Lyapunov solve with the closed loop),
    not that of the iteration.

    Parameters
    ----------
    A, B
        The system ``x' = A x + B u``; ``A`` Hurwitz.
    Q, R
        State and input weights (``Q`` positive semidefinite, ``R`` positive definite).
    iterations
        Newton-Kleinman iterations at most.

    Returns
    -------
    X
        The solution.
    residual
        Its :func:`care_residual` (no gradient), or ``inf`` if ``A - B R^-1 B^T X`` is
        not Hurwitz; :func:`care_converged` of it says whether it converged.
    """
    if iterations < 1:
        raise ValueError(f"`iterations` must be at least 1, got {iterations}.")
    # the iteration reads the symmetric parts alone (the Lyapunov solve symmetrises), so
    # the residual must too: the loader takes an lqr_Q symmetric to 1e-5
    Q, R = 0.5 * (Q + Q.T), 0.5 * (R + R.T)
    X = _care(A, B, Q, R, iterations)
    residual = jax.lax.stop_gradient(care_residual(A, B, Q, R, X))
    closed_loop = A - B @ jnp.linalg.solve(R, B.T @ X)
    # another root of the equation, not the stabilising one (from an unstable A)
    return X, jnp.where(is_hurwitz(closed_loop), residual, jnp.inf)


def care_converged(residual: Array) -> Array:
    """Whether a :func:`care_residual` is small enough for a solution: at most
    ``sqrt(eps)`` of its dtype (``False`` for NaN).

    Parameters
    ----------
    residual
        The residual, as :func:`solve_care` returns it.
    """
    residual = jnp.asarray(residual)
    return residual <= jnp.sqrt(jnp.finfo(residual.dtype).eps)


def lqr(A: Array, B: Array, Q: Array, R: Array, *, iterations: int = NEWTON_ITERATIONS) -> Array:
    """LQR gain ``K`` (``u = -K x``) for ``x' = A x + B u``, cost ``x'Qx + u'Ru``:
    ``R^-1 B^T X`` with ``X`` from :func:`solve_care` (which says whether it converged;
    this gain does not).

    Parameters
    ----------
    A, B
        The system; ``A`` Hurwitz.
    Q, R
        State and input weights (``Q`` positive semidefinite, ``R`` positive definite).
    iterations
        Newton-Kleinman iterations at most.
    """
    X, _ = solve_care(A, B, Q, R, iterations=iterations)
    return jnp.linalg.solve(0.5 * (R + R.T), B.T @ X)


def kalman_gain(
    A: Array, C: Array, W: Array, V: Array, *, iterations: int = NEWTON_ITERATIONS
) -> Array:
    """Steady-state Kalman filter gain ``L`` (``A - L C`` stable); dual of :func:`lqr`.

    Parameters
    ----------
    A, C
        The system ``x' = A x + w``, ``y = C x + v``; ``A`` Hurwitz.
    W, V
        Covariances of the process noise ``w`` and of the measurement noise ``v``.
    iterations
        Newton-Kleinman iterations at most.
    """
    return lqr(A.T, C.T, W, V, iterations=iterations).T


def eigenvalues(A: ArrayLike) -> np.ndarray:
    """Eigenvalues of a concrete matrix, sorted; for messages and reports only."""
    ev = np.linalg.eigvals(np.asarray(A, dtype=float))
    return ev[np.lexsort((ev.imag, ev.real))]
