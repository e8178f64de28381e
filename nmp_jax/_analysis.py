"""Linear analysis of the adaptive loop (reporting, not on the simulation path)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._closed_loop import ClosedLoop


def adaptation_frequency_response(loop: ClosedLoop, omega: ArrayLike) -> Array:
    """``W(j omega)``: from ``u_NN`` to the adaptation signal ``E_hat^T P bbar``.

    The laws (22) are gradient laws driven by ``r = E_hat^T P bbar``; with the
    modelling errors set to zero, ``r = W(s) u_NN``. For the ``known_input`` observer
    ``E_hat`` reproduces ``E`` and ``W(s) = bbar^T P (sI - A)^{-1} bbar``, which is
    positive real by the Lyapunov equation (KYP lemma), the property the proof needs.
    For the ``printed`` observer (21), ``u_NN`` reaches ``E_hat`` only through the
    observer, ``W(s) = bbar^T P (sI - A + KC)^{-1} K C (sI - A)^{-1} bbar``, which need
    not be: where ``Re W(j omega) < 0`` the adaptation is positive feedback.

    Parameters
    ----------
    loop
        An assembled loop.
    omega
        Frequencies (rad/s).

    Returns
    -------
    Complex array of ``W(j omega)``, the shape of ``omega``.
    """
    obs = loop.observer
    A, C, K, b = obs.A, obs.C, obs.K, obs.bbar
    Pb = loop.P @ b
    eye = jnp.eye(A.shape[0])
    omega = jnp.asarray(omega, dtype=A.dtype)

    def one(w):
        s = 1j * w
        E = jnp.linalg.solve(s * eye - A, b.astype(s.dtype))
        if obs.variant == "known_input":
            E_hat = E
        else:
            E_hat = jnp.linalg.solve(s * eye - A + K @ C, K @ (C @ E))
        return Pb @ E_hat

    return jax.vmap(one)(omega.reshape(-1)).reshape(omega.shape)
