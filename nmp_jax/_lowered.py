"""The loop lowered for fixed-step explicit Runge-Kutta: fewer, cheaper operations per
stage, the same numbers to roundoff.

Two rewrites of :meth:`ClosedLoop.vector_field`, exact in exact arithmetic:

- The linear parts (controller (3), reference model (6), observer (21), compensator
  (24), and ``r = E_hat^T P bbar`` of (22)) are one matrix ``W``, the Jacobian of
  :meth:`ClosedLoop.linear_part`, taken once per simulation.
- Over a sample interval ``eta`` is held, so (22) keeps ``N`` in the set
  ``alpha N_k + eta beta^T`` (``N' = -G [r eta g^T + k N]``): the stages advance the
  scalar ``alpha`` and the ``(n2,)`` vector ``beta``, and ``N^T eta = alpha N_k^T eta +
  |eta|^2 beta``. ``N`` itself is formed once, at the end of the interval. Runge-Kutta
  methods commute with this linear change of coordinates, so the steps are the same.

The plant, the disturbance and the network's sigmoid stay the modules' own functions.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._closed_loop import ClosedLoop, Held, LoopState


class FastState(eqx.Module):
    """The continuous state between sample intervals: ``lin`` stacks the controller,
    reference, observer and compensator states (``LoopState`` order)."""

    plant: Array
    lin: Array
    M: Array
    N: Array


class StageState(eqx.Module):
    """The state within one interval: ``M = [m0; m]``, ``N = alpha N_k + eta_k beta^T``."""

    plant: Array
    lin: Array
    m0: Array
    m: Array
    alpha: Array
    beta: Array


class Interval(NamedTuple):
    """What is fixed over one interval: the held values and ``N_k^T eta``, ``|eta|^2``."""

    held: Held
    v0: Array
    eta2: Array


class StageSignals(NamedTuple):
    """The signals the sampler and the running metrics need."""

    y: Array
    y_ref: Array
    u: Array
    u_nn: Array


class LoweredLoop(eqx.Module):
    """:class:`ClosedLoop` with its linear parts as one matrix (see the module doc)."""

    loop: ClosedLoop
    WT: Array  # W^T, where [lin'; u; y_ref; r] = W [lin; y_meas; yc; u_nn]
    sizes: tuple[int, int, int, int] = eqx.field(static=True)  # controller .. compensator

    @property
    def n_lin(self) -> int:
        return sum(self.sizes)

    def to_fast(self, x: LoopState) -> FastState:
        lin = jnp.concatenate([x.controller, x.reference, x.E_hat, x.compensator])
        return FastState(x.plant, lin, x.M, x.N)

    def to_loop_state(self, x: FastState) -> LoopState:
        i = [0]
        for n in self.sizes:
            i.append(i[-1] + n)
        xc, xl, e_hat, xdc = (x.lin[a:b] for a, b in zip(i[:-1], i[1:], strict=True))
        return LoopState(x.plant, xc, xl, e_hat, xdc, x.M, x.N)

    def start(self, x: FastState, held: Held) -> tuple[StageState, Interval]:
        """The interval's initial stage state (``alpha = 1``, ``beta = 0``)."""
        eta = held.eta
        v0 = x.N.T @ eta
        one = jnp.ones((), x.N.dtype)
        s = StageState(x.plant, x.lin, x.M[0], x.M[1:], one, jnp.zeros_like(v0))
        return s, Interval(held, v0, eta @ eta)

    def finish(self, s: StageState, N0: Array, c: Interval) -> FastState:
        """Back to ``N`` at the end of the interval."""
        N = s.alpha * N0 + jnp.outer(c.held.eta, s.beta)
        M = jnp.concatenate([jnp.reshape(s.m0, (1,)), s.m])
        return FastState(s.plant, s.lin, M, N)

    def rates(self, t: Array, s: StageState, c: Interval) -> tuple[StageState, StageSignals]:
        """The right-hand side in the interval's coordinates, and the signals at ``t``."""
        loop, net, n = self.loop, self.loop.network, self.n_lin
        yc = loop.command(t)
        y = loop.plant.output(s.plant)
        y_meas = y + c.held.y_noise
        if loop.network_enabled:
            v = s.alpha * c.v0 + c.eta2 * s.beta  # N^T eta
            u_nn = net.output_of(s.m0, s.m, v)  # (16)
        else:
            u_nn = jnp.zeros_like(y)
        # w^T W^T, not W w: the batch axis of vmap stays first
        w = jnp.concatenate([s.lin, jnp.stack([y_meas, yc.astype(y.dtype), u_nn])])
        out = w @ self.WT
        lin_dot, u, y_ref, r = out[:n], out[n], out[n + 1], out[n + 2]
        u_plant = loop.disturbance.plant_input(t, u)
        plant_dot = loop.disturbance.active_plant(t, loop.plant).vector_field(s.plant, u_plant)
        if loop.network_enabled:
            m0_dot, m_dot, g = net.rates_of(s.m0, s.m, v, r)  # (22)
            alpha_dot = -net.G * net.k * s.alpha
            beta_dot = -net.G * (r * g + net.k * s.beta)
        else:
            m0_dot, m_dot, alpha_dot, beta_dot = (
                jnp.zeros_like(a) for a in (s.m0, s.m, s.alpha, s.beta)
            )
        rates = StageState(plant_dot, lin_dot, m0_dot, m_dot, alpha_dot, beta_dot)
        return rates, StageSignals(y, y_ref, u, u_nn)


def lower(loop: ClosedLoop) -> LoweredLoop:
    """``W``: the Jacobian of the (linear) :meth:`ClosedLoop.linear_part`, with the row
    ``(P bbar)^T`` of ``r`` in (22)."""
    x = loop.initial_state()
    sizes = tuple(a.shape[0] for a in (x.controller, x.reference, x.E_hat, x.compensator))
    n = sum(sizes)
    Pb = loop.P @ loop.observer.bbar

    def f(w):
        i = [0]
        for m in sizes:
            i.append(i[-1] + m)
        xc, xl, e_hat, xdc = (w[a:b] for a, b in zip(i[:-1], i[1:], strict=True))
        lp = loop.linear_part(xc, xl, e_hat, xdc, w[n], w[n + 1], w[n + 2])
        rates = (lp.controller_dot, lp.reference_dot, lp.E_hat_dot, lp.compensator_dot)
        return jnp.concatenate([*rates, jnp.stack([lp.u, lp.y_ref, e_hat @ Pb])])

    W = jax.jacfwd(f)(jnp.zeros(n + 3, x.plant.dtype))
    return LoweredLoop(loop, W.T, sizes)
