"""Single-hidden-layer network (15)-(16) and its adaptive laws (22)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, PRNGKeyArray

from ._fields import numeric, static_problem


def eta_length(window: int, relative_degree: int) -> int:
    """Length of the network input (15): ``1 + (n1 - r) + n1``."""
    return 1 + (window - relative_degree) + window


class AdaptiveElement(eqx.Module):
    """The adaptive element: ``u_NN = M^T sigma(N^T eta)`` (16), adapted by (22).

    ``sigma(v) = [b_w; s(v_1); ...; s(v_n2)]`` with ``s(x) = 1 / (1 + exp(-a x))``.
    The weights ``M`` ``(n2 + 1,)`` and ``N`` ``(n_eta, n2)`` are states of the loop,
    not fields: this module holds the fixed design numbers only.

    Parameters
    ----------
    hidden
        ``n2``, the number of hidden units.
    bias
        ``b_w``, the bias unit of ``sigma``.
    slope
        ``a``, the sigmoid's slope.
    F, G
        Adaptation gains (positive scalars).
    k
        sigma-modification gain (non-negative).
    """

    hidden: int = eqx.field(static=True)
    bias: Array = numeric(1.0)
    slope: Array = numeric(1.0)
    F: Array = numeric(10.0)
    G: Array = numeric(10.0)
    k: Array = numeric(0.1)

    def __check_init__(self):
        # hidden = 0 ran as a network of the bias weight alone
        if problem := static_problem(self.hidden, "integer"):
            raise ValueError(f"`hidden` {problem}.")

    def _squash(self, v: Array) -> tuple[Array, Array]:
        s = jax.nn.sigmoid(self.slope * v)
        return s, self.slope * s * (1.0 - s)

    def sigma(self, N: Array, eta: Array) -> Array:
        """``sigma(N^T eta)``, shape ``(n2 + 1,)``."""
        return self.sigma_of(N.T @ eta)

    def sigma_of(self, v: Array) -> Array:
        """``sigma(v)`` for the hidden layer's input ``v = N^T eta``."""
        s, _ = self._squash(v)
        return jnp.concatenate([jnp.reshape(self.bias, (1,)), s])

    def output(self, M: Array, N: Array, eta: Array) -> Array:
        """``u_NN`` of (16)."""
        return M @ self.sigma(N, eta)

    def weight_rates(
        self, M: Array, N: Array, eta: Array, E_hat: Array, Pb: Array
    ) -> tuple[Array, Array]:
        """Adaptive laws (22), with ``Pb = P bbar``::

            M' = -F [ (sigma - sigma' N^T eta) E_hat^T P bbar + k M ]
            N' = -G [ eta E_hat^T P bbar M^T sigma' + k N ]

        ``sigma'`` is the Jacobian of ``sigma`` (zero first row: the bias unit).
        """
        r = E_hat @ Pb
        m0_dot, m_dot, g = self.rates_of(M[0], M[1:], N.T @ eta, r)
        N_dot = -self.G * (r * jnp.outer(eta, g) + self.k * N)
        return jnp.concatenate([jnp.reshape(m0_dot, (1,)), m_dot]), N_dot

    def rates_of(self, m0: Array, m: Array, v: Array, r: Array) -> tuple[Array, Array, Array]:
        """(22) from ``v = N^T eta`` and ``r = E_hat^T P bbar``, with ``M = [m0; m]``
        split at the bias unit: ``(m0', m', g)``, ``g = M^T sigma'`` of shape ``(n2,)``
        (so that ``N' = -G [r eta g^T + k N]``)."""
        s, ds = self._squash(v)
        m0_dot = -self.F * (self.bias * r + self.k * m0)
        m_dot = -self.F * ((s - ds * v) * r + self.k * m)
        return m0_dot, m_dot, m * ds

    def output_of(self, m0: Array, m: Array, v: Array) -> Array:
        """``u_NN`` of (16) from ``v = N^T eta``, with ``M = [m0; m]``."""
        s, _ = self._squash(v)
        return m0 * self.bias + jnp.sum(m * s)


def initial_weights(
    hidden: int,
    n_eta: int,
    scale: ArrayLike,
    *,
    key: PRNGKeyArray,
    dtype=float,
) -> tuple[Array, Array]:
    """Initial weights: ``N0 ~ scale * U(-1, 1)``, ``M0 = 0`` **[choice]**.

    ``M0 = 0`` makes ``u_NN(0) = 0``, so the adaptive loop starts as the linear one.

    Parameters
    ----------
    hidden
        ``n2``, the hidden units.
    n_eta
        Length of the input vector ``eta`` (15), its leading 1 included.
    scale
        Half-width of ``N0``'s uniform draw.
    key
        PRNG key of the draw.
    dtype
        The weights' dtype.
    """
    N0 = jnp.asarray(scale, dtype) * jax.random.uniform(
        key, (n_eta, hidden), dtype=dtype, minval=-1.0, maxval=1.0
    )
    return jnp.zeros(hidden + 1, dtype), N0
