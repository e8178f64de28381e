"""The closed loop: the one module that knows all the parts.

Continuous-time states (advanced by the solver): plant, controller, reference model,
error observer, compensator, and the weights ``M``, ``N``. Discrete state (changed
only at the sample instants ``t_k = k Ts``): the ring buffer and the held input
``eta_k`` of the network.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name
from jaxtyping import Array, ArrayLike

from ._buffer import RingBuffer, buffer_length
from ._command import Command
from ._compensator import Compensator, augmented_error_matrix, separation_coordinates
from ._design import DesignModel, LinearController, ReferenceModel, reference_model
from ._disturbance import Disturbance
from ._fields import require_instance, stack_scalars, static_problem
from ._linear import (
    care_converged,
    is_hurwitz,
    is_positive_definite,
    observer_gain_scaled_poles,
    solve_lyapunov,
)
from ._network import AdaptiveElement, eta_length
from ._observer import ErrorObserver, ObserverVariant
from ._plant import AbstractPlant
from ._sharding import auto_axes_when_explicit


class LoopState(eqx.Module):
    """The continuous part of the augmented state.

    Parameters
    ----------
    plant
        The plant's state ``[xi; z0]`` (1).
    controller
        The controller's state ``xc`` (3).
    reference
        The reference model's state ``x_l`` (6).
    E_hat
        The error observer's state (21).
    compensator
        The compensator's state ``x_dc`` (24); empty without it.
    M, N
        The network's weights (16), adapted by (22).
    """

    plant: Array
    controller: Array
    reference: Array
    E_hat: Array
    compensator: Array
    M: Array
    N: Array


#: the name of ``eta_k`` (15) for ``jax.checkpoint`` policies: reverse mode saves it
#: rather than the ring buffer it is read from (see ``simulate``)
ETA_NAME = "nmp_jax.eta"


class Held(NamedTuple):
    """What the sampler holds over ``[t_k, t_k+1)``."""

    eta: Array  # the network input (15)
    y_noise: Array  # the measurement noise on y


class Signals(NamedTuple):
    """Every signal of the loop at one instant (not states: functions of them).

    Parameters
    ----------
    yc
        The command.
    y
        The true plant output.
    y_meas
        What the controller measures, ``y`` plus the noise.
    y_ref
        The reference model's output (6).
    u_ec
        The linear controller's output (3).
    u_nn
        The network's output (16).
    u_dc
        The compensator's output (24); zero without it.
    u
        The controller's output, ``u_ec - u_NN - u_dc`` ((12), (23)).
    u_plant
        What the plant receives (disturbed, saturated).
    z
        The measured error (20), ``[y_l - y; x_cl - xc]``.
    z_obs
        What the observer measures: ``z``, or ``[z; x_dc]`` with the compensator.
    E
        The true error (18) (or ``E_a`` of (26)), for reporting only.
    """

    yc: Array
    y: Array
    y_meas: Array
    y_ref: Array
    u_ec: Array
    u_nn: Array
    u_dc: Array
    u: Array
    u_plant: Array
    z: Array
    z_obs: Array
    E: Array


class LinearPart(NamedTuple):
    """What :meth:`ClosedLoop.linear_part` gives: signals and rates of the linear parts."""

    y_ref: Array
    u_ec: Array
    u_dc: Array
    u: Array
    z: Array
    z_obs: Array
    controller_dot: Array
    reference_dot: Array
    E_hat_dot: Array
    compensator_dot: Array


class Design(eqx.Module):
    """What :func:`design` computes: the reference model (4), the error observer (21) of
    the error dynamics (19) (or of (26), with the compensator), ``Q`` and ``P`` of (22),
    and the compensator.

    It depends on the design model, the controller, the observer settings, ``Q`` and the
    compensator only, so one design serves any plant, command, network, disturbance and
    horizon: :func:`assemble` takes it as ``design``, and the sweeps and the tuning
    objective compute it once, outside their batched programs, when no perturbed or
    tuned setting feeds it.

    Parameters
    ----------
    reference
        The reference model (4)-(6).
    observer
        The error observer (21), with its gain.
    compensator
        The Section 4 compensator (24), or ``None``.
    Q, P
        The Lyapunov equation's right-hand side and its solution ``P`` of (22).
    """

    reference: ReferenceModel
    observer: ErrorObserver
    compensator: Compensator | None
    Q: Array
    P: Array

    def checks(self) -> list[tuple[Array, str]]:
        """``(ok, message)`` for each design condition the method needs.

        One place for these conditions: :func:`design` applies them with
        ``eqx.error_if`` and the scenario loader evaluates them eagerly.
        """
        checks = [
            (
                is_hurwitz(self.reference.Abar),
                "controller: Abar of (4) is not Hurwitz; the controller does not "
                "stabilise the design model",
            ),
            (is_positive_definite(self.Q), "lyapunov: Q is not positive definite"),
        ]
        if self.compensator is not None:
            checks.append(
                (
                    care_converged(self.compensator.riccati_residual),
                    "compensator: the LQR or LTR Riccati equation did not converge "
                    "(componentwise residual above sqrt(eps), or not the stabilising "
                    "solution); lqr_R, lqr_Q or ltr_q is too extreme",
                )
            )
            # before the observer check: the observer is designed from L. Either form's
            # Lyapunov test is a certificate; each fails on a scaling the other has not
            L, n = self.observer.A, self.reference.Abar.shape[0]
            L_ok = is_hurwitz(L)
            if self.compensator.order == n:
                L_ok = L_ok | is_hurwitz(separation_coordinates(L, n))
            checks.append((L_ok, "compensator: L of (26) is not Hurwitz"))
        checks.append(
            (
                is_hurwitz(self.observer.A - self.observer.K @ self.observer.C),
                "observer: A - K C is not Hurwitz; the observer gain K is not stabilising",
            )
        )
        return checks


class ClosedLoop(eqx.Module):
    """The adaptive output-feedback loop of Fig. 1, assembled from its parts.

    Build it with :func:`assemble` (or from a scenario with ``build``); the fields are
    the parts and the design results (``P``, the observer gain, ``L``).

    Parameters
    ----------
    plant
        The true plant (1).
    model
        The design model (2).
    controller
        The linear controller (3).
    reference
        The reference model (4)-(6) and the error dynamics' matrices (19)-(20).
    command
        ``yc(t)``.
    observer
        The error observer (21), designed.
    network
        The adaptive element (16), (22).
    compensator
        The Section 4 compensator (24), or ``None``.
    Q, P
        The Lyapunov equation ``A^T P + P A = -Q`` of (22), solved.
    plant_x0
        The plant's initial state.
    M0, N0
        The initial weights, shapes ``(n2 + 1,)`` and ``(n_eta, n2)``.
    disturbance
        Measurement noise, input disturbance, saturation, plant fault.
    sample_period
        ``Ts``.
    delay_steps
        ``d / Ts``.
    window
        ``n1`` of (15).
    network_enabled
        ``False``: ``u_NN = 0`` and frozen weights.
    """

    plant: AbstractPlant
    model: DesignModel
    controller: LinearController
    reference: ReferenceModel
    command: Command
    observer: ErrorObserver
    network: AdaptiveElement
    compensator: Compensator | None
    Q: Array
    P: Array
    plant_x0: Array
    M0: Array
    N0: Array
    disturbance: Disturbance
    sample_period: float = eqx.field(static=True)
    delay_steps: int = eqx.field(static=True)
    window: int = eqx.field(static=True)
    network_enabled: bool = eqx.field(static=True)

    # -- sizes -------------------------------------------------------------------
    @property
    def n_eta(self) -> int:
        """Length of (15): ``1 + (n1 - r) + n1``."""
        return eta_length(self.window, self.model.relative_degree)

    # -- the sample update -------------------------------------------------------
    def initial_buffer(self) -> RingBuffer:
        length = buffer_length(self.window, self.delay_steps)
        return RingBuffer.zeros(length, 2, self.plant_x0.dtype)

    def initial_state(self) -> LoopState:
        dt = self.plant_x0.dtype
        nc, nl = self.controller.order, self.reference.Abar.shape[0]
        ndc = 0 if self.compensator is None else self.compensator.order
        return LoopState(
            plant=self.plant_x0,
            controller=jnp.zeros(nc, dt),
            reference=jnp.zeros(nl, dt),
            E_hat=jnp.zeros(self.observer.A.shape[0], dt),
            compensator=jnp.zeros(ndc, dt),
            M=self.M0.astype(dt),
            N=self.N0.astype(dt),
        )

    def sample(
        self, k: Array, buffer: RingBuffer, x: LoopState, u_before: Array
    ) -> tuple[RingBuffer, Held]:
        """At ``t_k``: store ``(u(t_k^-), y(t_k))`` and assemble ``eta_k`` of (15).

        ``eta = [1, u(t), u(t-d), ..., u(t-(n1-r-1)d), y(t), ..., y(t-(n1-1)d)]``; the
        current-input entry is ``u(t_k^-)``, which breaks the algebraic loop of
        Assumption 2. ``eta_k`` (and the noise sample) is then held over
        ``[t_k, t_k+1)``. ``u`` is the controller's own output, the signal it knows.
        """
        y_noise = self.disturbance.noise(k, u_before.dtype)
        y_k = self.plant.output(x.plant) + y_noise
        buffer = buffer.push(stack_scalars(u_before, y_k))
        r, n1, D = self.model.relative_degree, self.window, self.delay_steps
        eta = jnp.concatenate(
            [
                jnp.ones(1, y_k.dtype),
                buffer.taps(0, n1 - r, D),
                buffer.taps(1, n1, D),
            ]
        )
        return buffer, Held(checkpoint_name(eta, ETA_NAME), y_noise)

    # -- the continuous part -----------------------------------------------------
    def linear_part(
        self,
        xc: Array,
        x_l: Array,
        E_hat: Array,
        x_dc: Array,
        y_meas: Array,
        yc: Array,
        u_nn: Array,
    ) -> LinearPart:
        """The loop's linear parts (3), (6), (21), (24): outputs and rates from the
        controller, reference, observer and compensator states and the scalars
        ``y_meas``, ``yc``, ``u_nn``. Linear in all of them (``simulate`` lowers it to one
        matrix)."""
        e = yc - y_meas
        y_ref = self.reference.output(x_l)
        u_ec = self.controller.output(xc, e)
        nc = self.controller.order
        # (20): z = [y_l - y; x_cl - xc]; nc may be 0
        z = jnp.concatenate([jnp.reshape(y_ref - y_meas, (1,)), x_l[x_l.shape[0] - nc :] - xc])
        if self.compensator is None:
            u_dc = jnp.zeros_like(y_meas)
            z_obs = z
            dc_dot = x_dc
        else:
            u_dc = self.compensator.output(x_dc, z)
            z_obs = jnp.concatenate([z, x_dc])
            dc_dot = self.compensator.vector_field(x_dc, z)
        # (12) and (23): u_dc enters in the same channel as u_NN (see _compensator.py)
        u = u_ec - u_nn - u_dc
        return LinearPart(
            y_ref=y_ref,
            u_ec=u_ec,
            u_dc=u_dc,
            u=u,
            z=z,
            z_obs=z_obs,
            controller_dot=self.controller.vector_field(xc, e),
            reference_dot=self.reference.vector_field(x_l, yc),
            E_hat_dot=self.observer.vector_field(E_hat, z_obs, u_nn),
            compensator_dot=dc_dot,
        )

    def _evaluate(
        self, t: Array, x: LoopState, held: Held, left: ArrayLike = False, end=None
    ) -> tuple[Signals, LinearPart]:
        yc = self.command(t, left=left, end=end)
        y = self.plant.output(x.plant)
        y_meas = y + held.y_noise
        if self.network_enabled:
            u_nn = self.network.output(x.M, x.N, held.eta)
        else:
            u_nn = jnp.zeros_like(y)
        lp = self.linear_part(x.controller, x.reference, x.E_hat, x.compensator, y_meas, yc, u_nn)
        xi, z0 = self.plant.split(x.plant)
        q = self.model.F0.shape[0]
        E = x.reference - jnp.concatenate([xi, z0[:q], x.controller])  # (18)
        if self.compensator is not None:
            E = jnp.concatenate([E, x.compensator])
        u_plant = self.disturbance.plant_input(t, lp.u, left=left, end=end)
        s = Signals(
            yc, y, y_meas, lp.y_ref, lp.u_ec, u_nn, lp.u_dc, lp.u, u_plant, lp.z, lp.z_obs, E
        )
        return s, lp

    def signals(self, t: Array, x: LoopState, held: Held, *, left: ArrayLike = False) -> Signals:
        """All signals at time ``t`` for state ``x`` and the sampler's ``held`` values;
        ``left``: with the time-switched inputs' left limits at ``t`` (``u(t^-)``)."""
        return self._evaluate(t, x, held, left)[0]

    def vector_field(
        self,
        t: Array,
        x: LoopState,
        held: Held,
        *,
        left: ArrayLike = False,
        end: ArrayLike | None = None,
    ) -> LoopState:
        """Right-hand side of the continuous part, the sampler's values held; ``left``:
        the inputs' left limits at ``t``, for a stage at a step's end, and with ``end``
        (that step's end) at ``min(t, end)``, for a stage past it
        (:mod:`nmp_jax._command`)."""
        s, lp = self._evaluate(t, x, held, left, end)
        if self.network_enabled:
            M_dot, N_dot = self.network.weight_rates(
                x.M, x.N, held.eta, x.E_hat, self.P @ self.observer.bbar
            )
        else:
            M_dot, N_dot = jnp.zeros_like(x.M), jnp.zeros_like(x.N)
        return LoopState(
            plant=self.disturbance.active_plant(t, self.plant, left=left, end=end).vector_field(
                x.plant, s.u_plant
            ),
            controller=lp.controller_dot,
            reference=lp.reference_dot,
            E_hat=lp.E_hat_dot,
            compensator=lp.compensator_dot,
            M=M_dot,
            N=N_dot,
        )

    def modelling_errors(self, t: Array, x: LoopState, u: Array) -> tuple[Array, Array]:
        """``Delta1`` (11) and ``Delta2`` (9), from the plant in force and the model."""
        plant = self.disturbance.active_plant(t, self.plant)
        xi, z0 = plant.split(x.plant)
        q = self.model.F0.shape[0]
        z1 = z0[:q]
        delta1 = self.model.delta1(plant.h(z0, xi, u), z1, xi, u)
        delta2 = self.model.delta2(plant.internal(z0, xi)[:q], z1, xi[0])
        return delta1, delta2

    @property
    def design(self) -> Design:
        """The loop's :class:`Design` (its design checks: ``loop.design.checks()``)."""
        return Design(self.reference, self.observer, self.compensator, self.Q, self.P)


@auto_axes_when_explicit
def design(
    *,
    model: DesignModel,
    controller: LinearController,
    observer_variant: ObserverVariant = "known_input",
    observer_speed: Array | float = 3.0,
    observer_K: Array | None = None,
    Q: Array | None = None,
    compensator: Compensator | None = None,
    checks: bool = True,
) -> Design:
    """The design-time steps: reference model (4), observer (21), ``P`` of (22), (26).

    Traceable (runs under ``jit``/``vmap``/``grad``): every design step is JAX.

    Parameters
    ----------
    model
        The design model (2).
    controller
        The linear controller (3).
    observer_variant
        ``"known_input"`` (the default, as in :class:`Scenario`) or ``"printed"`` (21), which
        diverges in the paper's example (README, "The two observer variants").
    observer_speed
        Observer poles are ``speed x`` the poles of the error dynamics.
    observer_K
        Explicit observer gain; overrides ``observer_speed``.
    Q
        The Lyapunov equation's right-hand side for ``P``; identity by default.
    compensator
        The Section 4 compensator, or ``None``.
    checks
        Attach :meth:`Design.checks` to ``P`` as ``eqx.error_if`` runtime checks.
    """
    if observer_K is None and np.ndim(observer_speed) != 0:
        raise ValueError(
            f"`observer_speed` must be a scalar, got shape {np.shape(observer_speed)}."
        )
    ref = reference_model(model, controller)
    A, C, bbar = ref.Abar, ref.Cbar, ref.bbar
    if compensator is not None:
        A = augmented_error_matrix(ref.Abar, ref.bbar, ref.Cbar, compensator)
        nd = compensator.order
        C = jnp.block(
            [
                [ref.Cbar, jnp.zeros((ref.Cbar.shape[0], nd))],
                [jnp.zeros((nd, ref.Abar.shape[0])), jnp.eye(nd)],
            ]
        )
        bbar = jnp.concatenate([ref.bbar, jnp.zeros(nd)])
    ne = A.shape[0]
    if observer_K is None:
        K = observer_gain_scaled_poles(A, C, observer_speed)
    else:
        K = jnp.asarray(observer_K, A.dtype)
        if K.shape != (ne, C.shape[0]):
            raise ValueError(f"observer `K` must have shape {(ne, C.shape[0])}, got {K.shape}.")
    Q = jnp.eye(ne, dtype=A.dtype) if Q is None else jnp.asarray(Q, A.dtype)
    if Q.shape != (ne, ne):
        raise ValueError(f"lyapunov `Q` must have shape {(ne, ne)}, got {Q.shape}.")
    observer = ErrorObserver(A=A, C=C, K=K, bbar=bbar, variant=observer_variant)
    d = Design(ref, observer, compensator, Q, solve_lyapunov(A, Q))
    return checked(d) if checks else d


def checked(design: Design, verdicts: list[tuple[Array, str]] | None = None) -> Design:
    """``design`` with its checks attached to ``P`` as ``eqx.error_if`` runtime checks
    (they also fire under ``jit``; outside it, at once); ``verdicts``: its
    :meth:`Design.checks`, if already evaluated."""
    P = design.P
    for ok, message in design.checks() if verdicts is None else verdicts:
        P = eqx.error_if(P, jnp.logical_not(ok), message)
    return eqx.tree_at(lambda d: d.P, design, P)


_make_design = design  # for `assemble`, whose argument of that name shadows the function


@auto_axes_when_explicit
def assemble(
    *,
    plant: AbstractPlant,
    model: DesignModel,
    controller: LinearController,
    command: Command,
    network: AdaptiveElement,
    M0: Array,
    N0: Array,
    sample_period: float,
    delay_steps: int,
    window: int,
    network_enabled: bool = True,
    observer_variant: ObserverVariant = "known_input",
    observer_speed: Array | float = 3.0,
    observer_K: Array | None = None,
    Q: Array | None = None,
    compensator: Compensator | None = None,
    plant_x0: Array | None = None,
    disturbance: Disturbance | None = None,
    checks: bool = True,
    design: Design | None = None,
) -> ClosedLoop:
    """Assemble the loop of Fig. 1 from its parts and its :func:`design`.

    Traceable (runs under ``jit``/``vmap``/``grad``): every design step is JAX.

    Parameters
    ----------
    plant
        The true plant (1).
    model
        The design model (2); its relative degree must equal the plant's.
    controller
        The linear controller (3).
    command
        ``yc(t)``.
    network
        The adaptive element (16), (22).
    M0, N0
        Initial weights, shapes ``(n2 + 1,)`` and ``(n_eta, n2)``.
    sample_period
        ``Ts``.
    delay_steps
        ``d / Ts``, a positive integer.
    window
        ``n1`` of (15), at least the plant's order.
    network_enabled
        ``False``: ``u_NN = 0`` and frozen weights; the Section 4 compensator stays as
        given (the nominal loop, the controller alone, also leaves it out).
    observer_variant, observer_speed, observer_K, Q, compensator, checks
        The arguments of :func:`design`, which ``assemble`` calls unless ``design`` is
        given.
    plant_x0
        Initial plant state; zero by default.
    disturbance
        Measurement noise, input disturbance, saturation, plant fault; none by default.
    design
        A :func:`design` of ``model`` and ``controller`` made earlier (with its own
        ``checks``); then the design arguments above are not used.
    """
    for name, value, cls in (
        ("plant", plant, AbstractPlant), ("model", model, DesignModel),
        ("controller", controller, LinearController), ("command", command, Command),
        ("network", network, AdaptiveElement), ("disturbance", disturbance, Disturbance),
        ("design", design, Design), ("M0", M0, (jax.Array, np.ndarray, list, tuple)),
        ("N0", N0, (jax.Array, np.ndarray, list, tuple)),
    ):  # fmt: skip
        if value is not None or name in ("M0", "N0"):
            require_instance(name, value, cls)
    if isinstance(delay_steps, float) and delay_steps.is_integer():
        delay_steps = int(delay_steps)  # 20.0, as a ratio gives it
    for name, value, kind in (
        ("sample_period", sample_period, "number"), ("delay_steps", delay_steps, "integer"),
        ("window", window, "integer"), ("network_enabled", network_enabled, "bool"),
    ):  # fmt: skip
        if problem := static_problem(value, kind):
            raise ValueError(f"`{name}` {problem}.")
    if plant.relative_degree != model.relative_degree:
        raise ValueError(
            f"`model` has relative degree {model.relative_degree} but `plant` has "
            f"{plant.relative_degree}; the method needs them equal."
        )
    if model.order > plant.order:
        raise ValueError(f"`model` order m={model.order} exceeds `plant` order n={plant.order}.")
    if window < plant.order:
        raise ValueError(
            f"`window` n1={window} is smaller than the plant order n={plant.order}; "
            "(15) needs n1 >= n."
        )
    if window <= model.relative_degree:
        raise ValueError(f"`window` n1={window} must exceed the relative degree r.")
    if disturbance is not None and disturbance.fault_plant is not None:
        if jax.tree_util.tree_structure(disturbance.fault_plant) != jax.tree_util.tree_structure(
            plant
        ):
            raise ValueError("`disturbance.fault_plant` must have the same structure as `plant`.")
        leaves = [jax.tree_util.tree_leaves(p) for p in (disturbance.fault_plant, plant)]
        if any(jnp.shape(a) != jnp.shape(b) for a, b in zip(*leaves, strict=True)):
            raise ValueError(
                "`disturbance.fault_plant` must have the same leaf shapes as `plant` (a "
                "fault changes numbers, not sizes)."
            )
    if design is None:
        design = _make_design(
            model=model,
            controller=controller,
            observer_variant=observer_variant,
            observer_speed=observer_speed,
            observer_K=observer_K,
            Q=Q,
            compensator=compensator,
            checks=checks,
        )
    elif design.reference.Abar.shape[0] != model.order + controller.order:
        raise ValueError(
            f"`design` is of a loop with {design.reference.Abar.shape[0]} linear states, "
            f"but `model` and `controller` have {model.order + controller.order}."
        )
    n_eta = eta_length(window, model.relative_degree)
    M0, N0 = jnp.asarray(M0), jnp.asarray(N0)
    if N0.shape != (n_eta, network.hidden):
        raise ValueError(f"network `N0` must have shape {(n_eta, network.hidden)}, got {N0.shape}.")
    if M0.shape != (network.hidden + 1,):
        raise ValueError(f"network `M0` must have shape {(network.hidden + 1,)}, got {M0.shape}.")
    x0 = jnp.zeros(plant.order) if plant_x0 is None else jnp.asarray(plant_x0, dtype=float)
    if x0.shape != (plant.order,):
        raise ValueError(f"`plant_x0` must have shape {(plant.order,)}, got {x0.shape}.")
    return ClosedLoop(
        plant=plant,
        model=model,
        controller=controller,
        reference=design.reference,
        command=command,
        observer=design.observer,
        network=network,
        compensator=design.compensator,
        Q=design.Q,
        P=design.P,
        plant_x0=x0,
        M0=M0,
        N0=N0,
        disturbance=Disturbance() if disturbance is None else disturbance,
        sample_period=float(sample_period),
        delay_steps=int(delay_steps),
        window=int(window),
        network_enabled=bool(network_enabled),
    )
