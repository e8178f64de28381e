"""Section 4 linear compensator (23)-(24) and the augmented error dynamics (26)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._linear import kalman_gain, lqr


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
    """

    A_dc: Array
    B_dc: Array
    c_dc: Array
    d_dc: Array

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

    So ``A_dc = Abar - bbar K - Lf Cbar``, ``B_dc = Lf``, ``c_dc = -K``, ``d_dc = 0``.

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
    K = lqr(Abar, bbar[:, None], lqr_Q, R)[0]
    W = jnp.eye(n, dtype=Abar.dtype) + jnp.asarray(ltr_q, Abar.dtype) ** 2 * jnp.outer(bbar, bbar)
    Lf = kalman_gain(Abar, Cbar, W, jnp.eye(p, dtype=Abar.dtype))
    A_dc = Abar - jnp.outer(bbar, K) - Lf @ Cbar
    return Compensator(A_dc=A_dc, B_dc=Lf, c_dc=-K, d_dc=jnp.zeros(p, Abar.dtype))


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
