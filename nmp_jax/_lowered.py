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
The state is packed in one vector per stage (and ``[plant; lin; M]`` plus ``N``
between intervals) and unpacked by one ``split``: the stage combinations, the freeze of
a dead run and the divergence check are then one operation each, and in reverse mode the
unpacking transposes to one concatenation rather than a padded cotangent per part
(measured: about 20 % off a single run, 40 % off its gradient, on CPU).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from ._closed_loop import ClosedLoop, Held, LoopState
from ._fields import stack_scalars


class FastState(eqx.Module):
    """The continuous state between sample intervals: ``x = [plant; lin; M]`` in one
    vector (``lin`` stacks the controller, reference, observer and compensator states in
    ``LoopState`` order), and ``N``. One vector, so that the stage combinations and the
    freeze of a dead run are one operation each rather than one per part."""

    x: Array
    N: Array


class StageState(eqx.Module):
    """The state within one interval, ``z = [plant; lin; m0; m; alpha; beta]`` (so
    ``z[:n_x]`` is ``FastState.x``), with ``N = alpha N_k + eta_k beta^T``."""

    z: Array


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


@jax.custom_jvp
def _hidden_input_tangent_major(N: Array, eta: Array) -> Array:
    """``N^T eta``, the hidden layer's input of (16), for forward mode."""
    return N.T @ eta


@_hidden_input_tangent_major.defjvp
def _hidden_input_jvp(primals, tangents):
    # The tangent as eta^T N products, the tangents on the left: under jacfwd they come
    # out tangent-major, with no transpose (batch-64 forward-mode gradient 1.1-1.2x
    # faster). Reverse mode transposes this form into slower products (1.2-1.25x), so
    # it keeps JAX's own rule. The primal stays N^T eta, which XLA fuses into fewer
    # kernels than eta^T N (40 against 43 per step for one run).
    (N, eta), (dN, deta) = primals, tangents
    return N.T @ eta, deta @ N + eta @ dN


class LoweredLoop(eqx.Module):
    """:class:`ClosedLoop` with its linear parts as one matrix (see the module doc)."""

    loop: ClosedLoop
    WT: Array  # W^T, where [lin'; u; y_ref; r] = W [lin; y_meas; yc; u_nn]
    sizes: tuple[int, ...] = eqx.field(static=True)  # plant, controller .. compensator, M
    tangent_major: bool = eqx.field(default=False, static=True)  # forward-mode form

    @property
    def n_lin(self) -> int:
        return sum(self.sizes[1:5])

    @property
    def n_x(self) -> int:
        return sum(self.sizes)

    def to_fast(self, x: LoopState) -> FastState:
        parts = (x.plant, x.controller, x.reference, x.E_hat, x.compensator, x.M)
        return FastState(jnp.concatenate(parts), x.N)

    def to_loop_state(self, x: FastState) -> LoopState:
        return LoopState(*jnp.split(x.x, np.cumsum(self.sizes)[:-1]), x.N)

    def start(self, x: FastState, held: Held) -> tuple[StageState, Interval]:
        """The interval's initial stage state (``alpha = 1``, ``beta = 0``)."""
        eta = held.eta
        v0 = _hidden_input_tangent_major(x.N, eta) if self.tangent_major else x.N.T @ eta
        z = jnp.concatenate([x.x, jnp.ones(1, x.x.dtype), jnp.zeros_like(v0)])
        return StageState(z), Interval(held, v0, eta @ eta)

    def finish(self, s: StageState, N0: Array, c: Interval) -> FastState:
        """Back to ``N`` at the end of the interval."""
        x, alpha, beta = jnp.split(s.z, [self.n_x, self.n_x + 1])
        return FastState(x, alpha[0] * N0 + jnp.outer(c.held.eta, beta))

    def rates(
        self,
        t: Array,
        s: StageState,
        c: Interval,
        yc: Array | None = None,
        left: ArrayLike = False,
    ) -> tuple[StageState, StageSignals]:
        """The right-hand side in the interval's coordinates, and the signals at ``t``;
        ``yc``: the command at ``t``, if already evaluated; ``left``: the time-switched
        inputs' left limits at ``t`` (a stage at a step's end, :mod:`._command`)."""
        loop, net, n = self.loop, self.loop.network, self.n_lin
        z, np_, nx = s.z, self.sizes[0], self.n_x
        # one split, whose transpose is one concatenation (slices would transpose to
        # a padded full-length cotangent each)
        plant, lin, m0, m, alpha, beta = jnp.split(z, [np_, np_ + n, np_ + n + 1, nx, nx + 1])
        m0, alpha = m0[0], alpha[0]
        yc = loop.command(t, left=left) if yc is None else yc
        y = loop.plant.output(plant)
        y_meas = y + c.held.y_noise
        if loop.network_enabled:
            v = alpha * c.v0 + c.eta2 * beta  # N^T eta
            u_nn = net.output_of(m0, m, v)  # (16)
        else:
            u_nn = jnp.zeros_like(y)
        # w^T W^T, not W w: the batch axis of vmap stays first
        w = jnp.concatenate([lin, stack_scalars(y_meas, yc.astype(y.dtype), u_nn)])
        out = w @ self.WT
        lin_dot, u, y_ref, r = jnp.split(out, [n, n + 1, n + 2])
        u, y_ref, r = u[0], y_ref[0], r[0]
        u_plant = loop.disturbance.plant_input(t, u, left=left)
        active = loop.disturbance.active_plant(t, loop.plant, left=left)
        plant_dot = active.vector_field(plant, u_plant)
        if loop.network_enabled:
            m0_dot, m_dot, g = net.rates_of(m0, m, v, r)  # (22)
            alpha_dot = -net.G * net.k * alpha
            beta_dot = -net.G * (r * g + net.k * beta)
            rest = [jnp.reshape(m0_dot, (1,)), m_dot, jnp.reshape(alpha_dot, (1,)), beta_dot]
        else:
            rest = [jnp.zeros(z.shape[0] - np_ - n, z.dtype)]
        rates = StageState(jnp.concatenate([plant_dot, lin_dot, *rest]))
        return rates, StageSignals(y, y_ref, u, u_nn)


def lower(loop: ClosedLoop, *, tangent_major: bool = False) -> LoweredLoop:
    """``W``: the Jacobian of the (linear) :meth:`ClosedLoop.linear_part`, with the row
    ``(P bbar)^T`` of ``r`` in (22); ``tangent_major``: the form of ``N^T eta`` whose
    derivative runs faster in forward mode."""
    x = loop.initial_state()
    lin_sizes = tuple(a.shape[0] for a in (x.controller, x.reference, x.E_hat, x.compensator))
    n = sum(lin_sizes)
    Pb = loop.P @ loop.observer.bbar

    def f(w):
        xc, xl, e_hat, xdc = jnp.split(w[:n], np.cumsum(lin_sizes)[:-1])
        lp = loop.linear_part(xc, xl, e_hat, xdc, w[n], w[n + 1], w[n + 2])
        rates = (lp.controller_dot, lp.reference_dot, lp.E_hat_dot, lp.compensator_dot)
        return jnp.concatenate([*rates, jnp.stack([lp.u, lp.y_ref, e_hat @ Pb])])

    W = jax.jacfwd(f)(jnp.zeros(n + 3, x.plant.dtype))
    sizes = (x.plant.shape[0], *lin_sizes, x.M.shape[0])
    return LoweredLoop(loop, W.T, sizes, tangent_major)
