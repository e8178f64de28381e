"""Section 4 linear compensator (23)-(24) and the augmented error dynamics (26)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._linear import solve_care


class Compensator(eqx.Module):
    """Linear dynamic compensator (24) acting on the measured error ``z``::

        x_dc' = A_dc x_dc + B_dc z,   u_dc = c_dc^T x_dc + d_dc z

    ``u_dc`` enters the plant as ``u = u_ec - u_NN - u_dc``: in the error dynamics it
    sits in the same channel as ``u_NN``, which is the reading under which (26) holds.

    Parameters
    ----------
    A_dc, B_dc
        The compensator's state matrix and its input matrix from ``z``.
    c_dc, d_dc
        Its output row and direct term, ``u_dc = c_dc^T x_dc + d_dc z``.
    riccati_residual
        From :func:`design_compensator`: the larger residual of its two Riccati solves
        (:func:`~nmp_jax.solve_care`; a design check); 0 for a compensator given by
        its matrices. A number, not a flag, so that designs stay trees of floats.
    """

    A_dc: Array
    B_dc: Array
    c_dc: Array
    d_dc: Array
    riccati_residual: Array = eqx.field(default=0.0, converter=jnp.asarray)

    @property
    def order(self) -> int:
        return self.A_dc.shape[0]

    def vector_field(self, x_dc: Array, z: Array) -> Array:
        return self.A_dc @ x_dc + self.B_dc @ z

    def output(self, x_dc: Array, z: Array) -> Array:
        return self.c_dc @ x_dc + self.d_dc @ z


def design_compensator(
    Abar: Array,
    bbar: Array,
    Cbar: Array,
    *,
    lqr_Q: Array,
    lqr_R: ArrayLike,
    ltr_q: ArrayLike,
) -> Compensator:
    """Observer-based compensator of Section 4: LQR state feedback, LTR observer.

    For the error system ``E' = Abar E + bbar v``, ``z = Cbar E``:

    - LQR: ``v = -K x_dc`` minimising ``int E^T lqr_Q E + lqr_R v^2``.
    - LTR (Doyle-Stein): a Kalman filter with process noise ``I + ltr_q^2 bbar bbar^T``
      and unit measurement noise; large ``ltr_q`` recovers the LQR loop at the input.

    So ``A_dc = Abar - bbar K - Lf Cbar``, ``B_dc = Lf``, ``c_dc = -K``, ``d_dc = 0``,
    and ``riccati_residual`` the larger residual of the two Riccati solves
    (:func:`~nmp_jax.solve_care`), which :meth:`~nmp_jax.Design.checks` tests.

    Parameters
    ----------
    Abar, bbar, Cbar
        The error dynamics (19)-(20).
    lqr_Q, lqr_R
        The LQR's state and input weights.
    ltr_q
        The LTR's recovery gain.
    """
    n, p = Abar.shape[0], Cbar.shape[0]
    R = jnp.reshape(jnp.asarray(lqr_R, Abar.dtype), (1, 1))
    X, lqr_residual = solve_care(Abar, bbar[:, None], lqr_Q, R)
    K = bbar @ X / R[0, 0]
    W = jnp.eye(n, dtype=Abar.dtype) + jnp.asarray(ltr_q, Abar.dtype) ** 2 * jnp.outer(bbar, bbar)
    # the filter Riccati equation is the dual one; unit measurement noise, so Lf = Y Cbar^T
    Y, ltr_residual = solve_care(Abar.T, Cbar.T, W, jnp.eye(p, dtype=Abar.dtype))
    Lf = Y @ Cbar.T
    A_dc = Abar - jnp.outer(bbar, K) - Lf @ Cbar
    return Compensator(
        A_dc=A_dc,
        B_dc=Lf,
        c_dc=-K,
        d_dc=jnp.zeros(p, Abar.dtype),
        riccati_residual=jnp.maximum(lqr_residual, ltr_residual),
    )


def augmented_error_matrix(
    Abar: Array, bbar: Array, Cbar: Array, compensator: Compensator
) -> Array:
    """``L`` of (26): the error dynamics closed by the compensator.

    Parameters
    ----------
    Abar, bbar, Cbar
        The error dynamics (19)-(20).
    compensator
        The compensator (24).
    """
    c = compensator
    return jnp.block(
        [
            [Abar + jnp.outer(bbar, c.d_dc @ Cbar), jnp.outer(bbar, c.c_dc)],
            [c.B_dc @ Cbar, c.A_dc],
        ]
    )


def separation_coordinates(L: Array, n: int) -> Array:
    """``L`` of (26) in the coordinates ``(E, E - x_dc)``, for a compensator of the order
    ``n`` of ``E``: a similarity, so the spectrum is that of ``L``.

    For an observer-based compensator (:func:`design_compensator`) this form is block
    triangular, with ``Abar - bbar K`` and ``Abar - Lf Cbar`` on its diagonal (the
    separation principle). At a large ``ltr_q`` the Lyapunov test of ``L`` itself
    fails on its scaling (from ``ltr_q = 1e8`` on the example, with both factors
    stable); of this form it does not. For other compensators the form can be the
    worse scaled one (a state ``x_dc`` scaled by 1e-4), so the check accepts ``L`` if
    either form passes: each passing test is a certificate of its own.

    Parameters
    ----------
    L
        ``L`` of (26), ``(2 n, 2 n)``.
    n
        The order of ``E`` (and of the compensator).
    """
    if L.shape != (2 * n, 2 * n):
        raise ValueError(f"`L` must have shape {(2 * n, 2 * n)}, got {L.shape}.")
    L11, L12, L21, L22 = L[:n, :n], L[:n, n:], L[n:, :n], L[n:, n:]
    # T L T with T = T^-1 = [[I, 0], [I, -I]], written out blockwise
    return jnp.block([[L11 + L12, -L12], [(L11 + L12) - (L21 + L22), L22 - L12]])
