"""Scenarios: every [choice] of the paper in one pytree, read from and written to TOML.

A :class:`Scenario` holds the *configuration* (numbers as given); :func:`build` turns it
into a :class:`~nmp_jax.ClosedLoop` (designs the observer, ``P``, the compensator).
``build`` is traceable, so a batch of scenarios that differ in numeric leaves can be
built and simulated under one ``vmap``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._buffer import buffer_length
from ._closed_loop import ClosedLoop, Design, assemble, checked, design
from ._command import COMMAND_KINDS, Command
from ._compensator import Compensator, design_compensator
from ._design import DesignModel, LinearController, reference_model
from ._disturbance import Disturbance
from ._fields import (
    numeric,
    one_line,
    optional_numeric,
    require_instance,
    static_problem,
    strongly_typed,
)
from ._linear import eigenvalues
from ._network import AdaptiveElement, eta_length, initial_weights
from ._observer import OBSERVER_VARIANTS
from ._plant import AbstractPlant, CDC2002Plant, LinearNormalFormPlant
from ._sharding import auto_axes_when_explicit
from ._simulate import Result, SimulationConfig, simulate
from ._solvers import SOLVERS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


#: largest ``len(eta) x n2`` (entries of ``N``) and ring-buffer length a scenario may ask for
MAX_WEIGHTS = 10**6
MAX_BUFFER = 10**6


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the offending key.

    Parameters
    ----------
    key
        The offending key (``"network.F"``) or argument (``"lr"``); kept as ``.key``.
    message
        What is wrong with it; the error reads ``"key: message"``.
    """

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}")


#: NetworkConfig's static settings, checked as such (``static_problem``)
_NETWORK_STATICS = {"enabled": "bool", "hidden": "integer", "delay": "number", "window": "integer"}


def _int_array(x):
    return jnp.asarray(x, dtype=jnp.int32) if isinstance(x, int) else x


class NetworkConfig(eqx.Module):
    """``[network]``: the adaptive element (15), (16), (22) and its initial weights.

    Parameters
    ----------
    enabled
        ``False``: ``u_NN = 0`` and frozen weights.
    hidden
        ``n2``, the hidden units.
    delay
        ``d`` of (15), a positive multiple of the sample period.
    window
        ``n1`` of (15), at least the plant's order.
    bias, slope
        ``b_w`` and ``a`` of the sigmoid layer.
    F, G
        The adaptation gains of (22) (positive).
    k
        The sigma-modification gain of (22) (non-negative).
    init_seed, init_scale
        The seed and the half-width of the uniform draw of ``N0`` (:func:`initial_weights`).
    N0, M0
        Explicit initial weights, overriding the draw (``M0``: zero by default).
    """

    enabled: bool = eqx.field(default=True, static=True)
    hidden: int = eqx.field(default=10, static=True)
    delay: float = eqx.field(default=0.2, static=True)
    window: int = eqx.field(default=3, static=True)
    bias: Array = numeric(1.0)
    slope: Array = numeric(1.0)
    F: Array = numeric(10.0)
    G: Array = numeric(10.0)
    k: Array = numeric(0.1)
    init_seed: Array = eqx.field(default=0, converter=_int_array)
    init_scale: Array = numeric(0.5)
    N0: Array | None = None
    M0: Array | None = None

    def __check_init__(self):
        for name, kind in _NETWORK_STATICS.items():
            if problem := static_problem(getattr(self, name), kind):
                raise ScenarioError(f"network.{name}", problem)


class ObserverConfig(eqx.Module):
    """``[observer]``: the error observer (21).

    Parameters
    ----------
    variant
        ``"known_input"`` (the default) or ``"printed"`` (21).
    speed
        The observer's poles are ``speed`` times those of the error dynamics.
    K
        An explicit observer gain, overriding ``speed``.
    """

    variant: str = eqx.field(default="known_input", static=True)
    speed: Array = numeric(3.0)
    K: Array | None = None


class CompensatorConfig(eqx.Module):
    """``[compensator]``: the Section 4 compensator (23)-(26).

    Parameters
    ----------
    enabled
        Whether the loop has the compensator.
    lqr_R, lqr_Q
        The LQR's input and state weights (``lqr_Q``: identity by default).
    ltr_q
        The LTR observer's recovery gain.
    A, B, c, d
        An explicit compensator (24), overriding the LQR/LTR design.
    """

    enabled: bool = eqx.field(default=True, static=True)
    lqr_R: Array = numeric(1.0)
    ltr_q: Array = numeric(10.0)
    lqr_Q: Array | None = None
    A: Array | None = None
    B: Array | None = None
    c: Array | None = None
    d: Array | None = None


class DisturbanceConfig(eqx.Module):
    """``[disturbance]``: measurement noise, input disturbance, actuator saturation.

    Parameters
    ----------
    noise_std
        The standard deviation of the measurement noise on ``y`` (``None``: none).
    noise_seed
        The seed of the noise.
    input_constant
        A constant added to the plant input.
    input_step, input_step_time
        A step of size ``input_step`` added to the plant input from ``input_step_time``.
    saturation
        The actuator limit (``inf``: none).
    """

    noise_std: Array | None = optional_numeric()
    noise_seed: Array = eqx.field(default=0, converter=_int_array)
    input_constant: Array = numeric(0.0)
    input_step: Array = numeric(0.0)
    input_step_time: Array = numeric(float("inf"))
    saturation: Array = numeric(float("inf"))


class FaultConfig(eqx.Module):
    """``[fault]``: from ``time`` on, plant coefficient ``coefficient`` equals ``value``.

    Parameters
    ----------
    coefficient
        The name of a scalar coefficient of the plant (a numeric field, such as those
        of :class:`CDC2002Plant`), or ``None``.
    value
        Its value from ``time`` on.
    time
        When the fault happens (``inf``: never).
    """

    coefficient: str | None = eqx.field(default=None, static=True)
    value: Array = numeric(0.0)
    time: Array = numeric(float("inf"))


def _paper_model() -> DesignModel:
    # (28): xi_l' = -2 xi_l - z_l + u, z_l' = z_l + 2 xi_l
    return DesignModel(F0=[[1.0]], g0=[2.0], h0=[-1.0], a=[-2.0], b=1.0)


def _paper_controller() -> LinearController:
    # (30): u_ec / (yc - y) = -(s + 1) / (s + 2.6)
    return LinearController.from_transfer_function([-1.0, -1.0], [1.0, 2.6])


class Scenario(eqx.Module):
    """A whole experiment. Defaults reproduce Section 5 of the paper.

    Parameters
    ----------
    plant
        The true plant; any :class:`~nmp_jax.AbstractPlant`.
    model
        The design model (2).
    controller
        The linear controller (3).
    command
        ``yc(t)``.
    network, observer, compensator
        Sections of the same names.
    Q
        Right-hand side of the Lyapunov equation for ``P`` (``None``: identity).
    disturbance, fault
        Noise, input disturbance, saturation; a step change of a plant coefficient.
    simulation
        Horizon and solver.
    sample_period
        ``Ts``, the period of the sampler that feeds the network.
    plant_x0
        Initial plant state (``None``: zero).
    """

    plant: AbstractPlant = eqx.field(default_factory=CDC2002Plant)
    model: DesignModel = eqx.field(default_factory=_paper_model)
    controller: LinearController = eqx.field(default_factory=_paper_controller)
    command: Command = eqx.field(default_factory=Command)
    network: NetworkConfig = eqx.field(default_factory=NetworkConfig)
    observer: ObserverConfig = eqx.field(default_factory=ObserverConfig)
    compensator: CompensatorConfig = eqx.field(default_factory=CompensatorConfig)
    Q: Array | None = None
    disturbance: DisturbanceConfig = eqx.field(default_factory=DisturbanceConfig)
    fault: FaultConfig = eqx.field(default_factory=FaultConfig)
    simulation: SimulationConfig = eqx.field(default_factory=SimulationConfig)
    sample_period: float = eqx.field(default=0.01, static=True)
    plant_x0: Array | None = None

    def __check_init__(self):
        for name, cls in _SECTION_TYPES.items():
            require_instance(name, getattr(self, name), cls)
        if problem := static_problem(self.sample_period):
            raise ScenarioError("simulation.sample_period", problem)

    @property
    def delay_steps(self) -> int:
        """``d / Ts``; raises if ``d`` is not a whole multiple of ``Ts``."""
        ratio = self.network.delay / self.sample_period
        if not ratio <= MAX_BUFFER:  # also inf, from a tiny sample period
            raise ScenarioError(
                "network.delay",
                f"delay d={self.network.delay} is {ratio:.3g} sample periods, more than "
                f"{MAX_BUFFER}",
            )
        D = round(ratio)
        if D < 1 or abs(D * self.sample_period - self.network.delay) > 1e-9 * max(
            1.0, self.network.delay
        ):
            raise ScenarioError(
                "network.delay",
                f"delay d={self.network.delay} must be a positive integer multiple of "
                f"the sample period Ts={self.sample_period}",
            )
        return D


#: the type of each section of a :class:`Scenario`
_SECTION_TYPES = {
    "plant": AbstractPlant, "model": DesignModel, "controller": LinearController,
    "command": Command, "network": NetworkConfig, "observer": ObserverConfig,
    "compensator": CompensatorConfig, "disturbance": DisturbanceConfig, "fault": FaultConfig,
    "simulation": SimulationConfig,
}  # fmt: skip

#: the sections of a scenario that its design reads (:func:`design_of`): a setting
#: elsewhere (the plant, the command, the network, the horizon) never changes it
DESIGN_SECTIONS = ("model", "controller", "observer", "Q", "compensator")


def touches_design(path: str) -> bool:
    """Whether the setting ``path`` (``"plant.z1_z1"``, ``"Q"``) feeds the design."""
    return path.split(".", 1)[0] in DESIGN_SECTIONS


def _compensator(
    model: DesignModel, controller: LinearController, cfg: CompensatorConfig
) -> Compensator | None:
    if not cfg.enabled:
        return None
    explicit = [cfg.A, cfg.B, cfg.c, cfg.d]
    if all(m is not None for m in explicit):
        return Compensator(
            A_dc=jnp.asarray(cfg.A, float),
            B_dc=jnp.asarray(cfg.B, float),
            c_dc=jnp.asarray(cfg.c, float),
            d_dc=jnp.asarray(cfg.d, float),
        )
    ref = reference_model(model, controller)
    n = ref.Abar.shape[0]
    lqr_Q = jnp.eye(n) if cfg.lqr_Q is None else jnp.asarray(cfg.lqr_Q, float)
    return design_compensator(
        ref.Abar, ref.bbar, ref.Cbar, lqr_Q=lqr_Q, lqr_R=cfg.lqr_R, ltr_q=cfg.ltr_q
    )


@eqx.filter_jit
@auto_axes_when_explicit  # the checks' solves too, not only `design`'s
def _design_program(model, controller, observer, Q, compensator):
    # its own compiled program, keyed by the design sections alone: one compile serves
    # every plant, command, network and horizon of a design (run, sweeps, objectives,
    # validate), with its checks' verdicts or without them
    d = design(
        model=model,
        controller=controller,
        observer_variant=observer.variant,
        observer_speed=observer.speed,
        observer_K=observer.K,
        Q=Q,
        compensator=_compensator(model, controller, compensator),
        checks=False,
    )
    return d, d.checks()


def design_of(scenario: Scenario, *, checks: bool = True) -> Design:
    """The :func:`~nmp_jax.design` of ``scenario``: its compensator (LQR and LTR), the
    observer gain, ``P``. Traceable; jit-compiled once per design structure, from the
    :data:`DESIGN_SECTIONS` alone.

    Parameters
    ----------
    scenario
        The scenario.
    checks
        Attach the design checks (``eqx.error_if``), as :func:`build` does.
    """
    d, verdicts = _design_verdicts(scenario)
    return checked(d, verdicts) if checks else d


def _design_verdicts(scenario: Scenario) -> tuple[Design, list[tuple[Array, str]]]:
    """``design_of(scenario, checks=False)`` and its :meth:`~nmp_jax.Design.checks`."""
    sc = scenario
    return _design_program(sc.model, sc.controller, sc.observer, sc.Q, sc.compensator)


def design_passing(scenario: Scenario) -> tuple[Design, Array]:
    """``design_of(scenario, checks=False)`` and whether it passes every one of its
    checks: traced, for a design drawn or tuned inside a batch (a sweep's
    ``design_failed``, a tuning loss's)."""
    d, verdicts = _design_verdicts(scenario)
    return d, jnp.all(jnp.stack([ok for ok, _ in verdicts]))


def _disturbance(scenario: Scenario) -> Disturbance:
    d, f = scenario.disturbance, scenario.fault
    fault_plant = None
    if f.coefficient is not None:
        fault_plant = eqx.tree_at(lambda p: getattr(p, f.coefficient), scenario.plant, f.value)
    return Disturbance(
        noise_std=d.noise_std,
        noise_key=jax.random.PRNGKey(d.noise_seed),
        input_constant=d.input_constant,
        input_step=d.input_step,
        input_step_time=d.input_step_time,
        saturation=d.saturation,
        fault_plant=fault_plant,
        fault_time=f.time,
    )


def build(
    scenario: Scenario,
    *,
    network_enabled: bool | None = None,
    checks: bool = True,
    design: Design | None = None,
) -> ClosedLoop:
    """Design and assemble the loop that ``scenario`` describes. Traceable.

    Parameters
    ----------
    scenario
        The scenario.
    network_enabled
        Override ``scenario.network.enabled`` (``False``: ``u_NN = 0``; the compensator
        stays as the scenario sets it, so for the nominal loop, the controller alone,
        use :func:`nominal_scenario`).
    checks
        Attach the design checks (``eqx.error_if``); :func:`validate` turns them off
        to evaluate them itself with messages naming the keys.
    design
        ``design_of(s)`` of a scenario ``s`` whose :data:`DESIGN_SECTIONS` equal
        ``scenario``'s (default: ``design_of(scenario, checks=checks)``).
    """
    require_instance("scenario", scenario, Scenario)
    check_concrete(scenario, network_enabled=network_enabled)
    if design is None:
        design = design_of(scenario, checks=checks)
    else:
        require_instance("design", design, Design)
        # a design of other DESIGN_SECTIONS would be taken silently (the sizes aside)
        if (design.compensator is None) == scenario.compensator.enabled or (
            design.observer.variant != scenario.observer.variant
        ):
            raise ScenarioError(
                "design",
                "is not of this scenario: its compensator or observer variant differs "
                "(give design_of(s) of a scenario s with the same design sections)",
            )
    net = scenario.network
    D = scenario.delay_steps
    r = scenario.model.relative_degree
    n_eta = eta_length(net.window, r)
    if net.N0 is None or net.M0 is None:
        M0, N0 = initial_weights(
            net.hidden, n_eta, net.init_scale, key=jax.random.PRNGKey(net.init_seed)
        )
    if net.M0 is not None:
        M0 = jnp.asarray(net.M0, float)
    if net.N0 is not None:
        N0 = jnp.asarray(net.N0, float)
    return assemble(
        plant=scenario.plant,
        model=scenario.model,
        controller=scenario.controller,
        command=scenario.command,
        network=AdaptiveElement(
            hidden=net.hidden, bias=net.bias, slope=net.slope, F=net.F, G=net.G, k=net.k
        ),
        M0=M0,
        N0=N0,
        sample_period=scenario.sample_period,
        delay_steps=D,
        window=net.window,
        network_enabled=net.enabled if network_enabled is None else network_enabled,
        plant_x0=scenario.plant_x0,
        disturbance=_disturbance(scenario),
        design=design,
    )


@strongly_typed
def run(scenario: Scenario, *, network_enabled: bool | None = None) -> Result:
    """``simulate(build(scenario), scenario.simulation)``, jit-compiled as two programs:
    the design (:func:`design_of`, compiled once per design structure, whatever the
    horizon, plant or command) and the simulation. Under ``jit``, ``vmap`` or ``grad``
    both are traced into the caller's program, the design on the gradient path.

    Parameters
    ----------
    scenario
        The scenario.
    network_enabled
        Override ``scenario.network.enabled`` (``False``: ``u_NN = 0``, the compensator
        kept; :func:`nominal_scenario` gives the nominal loop).
    """
    require_instance("scenario", scenario, Scenario)
    check_concrete(scenario, network_enabled=network_enabled)
    try:
        scenario.simulation.check_run(scenario.sample_period)
    except ValueError as e:
        raise _simulation_error(e) from None
    d, verdicts = _design_verdicts(scenario)
    raise_failed_checks(scenario, verdicts)  # with the key, where they are concrete
    return _run(scenario, checked(d, verdicts), network_enabled)


def _simulation_error(e: ValueError) -> ScenarioError:
    """``e`` from :class:`SimulationConfig`, keyed ``simulation.<field>``: its messages
    open with the offending field in backticks."""
    name = str(e).split("`")[1] if str(e).startswith("`") else ""
    known = name in SCHEMA["simulation"]
    return ScenarioError(f"simulation.{name}" if known else "simulation", str(e))


@eqx.filter_jit
def _run(scenario: Scenario, design: Design, network_enabled: bool | None) -> Result:
    loop = build(scenario, network_enabled=network_enabled, design=design)
    return simulate(loop, scenario.simulation)


# --------------------------------------------------------------------------------------
# TOML
# --------------------------------------------------------------------------------------

_FLOAT, _INT, _BOOL, _STR, _MATRIX, _VECTOR = "float", "int", "bool", "str", "matrix", "vector"
_PLANT_COEFFS = (
    "xi_xi", "xi_z1", "xi_z2", "xi_u", "z1_z1", "z1_z1z2sq", "z1_xi", "z2_z2", "z2_z1", "z2_xi",
)  # fmt: skip

# section -> key -> type
SCHEMA: dict[str, dict[str, str]] = {
    "simulation": {
        "t1": _FLOAT, "sample_period": _FLOAT, "substeps": _INT, "solver": _STR,
        "adaptive": _BOOL, "rtol": _FLOAT, "atol": _FLOAT, "max_steps": _INT,
        "divergence_bound": _FLOAT, "save_every": _INT,
    },
    "command": {"kind": _STR, "amplitude": _FLOAT, "period": _FLOAT},
    "plant": {
        **{c: _FLOAT for c in _PLANT_COEFFS},
        "xi_power_z1": _INT, "xi_power_z2": _INT, "initial_state": _VECTOR,
    },
    "model": {"F0": _MATRIX, "g0": _VECTOR, "h0": _VECTOR, "a": _VECTOR, "b": _FLOAT},
    "controller": {
        "num": _VECTOR, "den": _VECTOR, "Ac": _MATRIX, "bc": _VECTOR, "cc": _VECTOR, "dc": _FLOAT,
    },
    "network": {
        "enabled": _BOOL, "hidden": _INT, "delay": _FLOAT, "window": _INT, "bias": _FLOAT,
        "slope": _FLOAT, "F": _FLOAT, "G": _FLOAT, "k": _FLOAT, "init_seed": _INT,
        "init_scale": _FLOAT, "N0": _MATRIX, "M0": _VECTOR,
    },
    "observer": {"variant": _STR, "speed": _FLOAT, "K": _MATRIX},
    "lyapunov": {"Q": _MATRIX},
    "compensator": {
        "enabled": _BOOL, "lqr_R": _FLOAT, "ltr_q": _FLOAT, "lqr_Q": _MATRIX,
        "A": _MATRIX, "B": _MATRIX, "c": _VECTOR, "d": _VECTOR,
    },
    "disturbance": {
        "noise_std": _FLOAT, "noise_seed": _INT, "input_constant": _FLOAT,
        "input_step": _FLOAT, "input_step_time": _FLOAT, "saturation": _FLOAT,
    },
    "fault": {"coefficient": _STR, "value": _FLOAT, "time": _FLOAT},
}  # fmt: skip


_POSITIVE = (lambda v: v > 0, "must be > 0")
_NON_NEGATIVE = (lambda v: v >= 0, "must be >= 0")
_SEED = (lambda v: 0 <= v < 2**31, "must lie in [0, 2**31)")

#: the values a bounded setting may take: (test, what the message says). The loader
#: checks a file's values against it, and a sweep the values its draws can reach.
BOUNDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "command.period": _POSITIVE,
    "plant.xi_u": (lambda v: v != 0, "the input gain must be nonzero"),
    "model.b": (lambda v: v != 0, "the model's input gain b must be nonzero"),
    "network.F": (_POSITIVE[0], "adaptation gain must be > 0"),
    "network.G": (_POSITIVE[0], "adaptation gain must be > 0"),
    "network.k": (_NON_NEGATIVE[0], "sigma-modification gain must be >= 0"),
    "network.hidden": (lambda v: v >= 1, "must be >= 1"),
    "network.window": (lambda v: v >= 1, "must be >= 1"),
    "network.delay": _POSITIVE,
    "network.slope": _POSITIVE,
    "network.init_seed": _SEED,
    "network.init_scale": _NON_NEGATIVE,
    "observer.speed": (lambda v: v > 0 and v != 1.0, "must be > 0 and != 1"),
    "compensator.lqr_R": _POSITIVE,
    "compensator.ltr_q": _POSITIVE,
    "disturbance.noise_std": _NON_NEGATIVE,
    "disturbance.noise_seed": _SEED,
    "disturbance.saturation": _POSITIVE,
}


def out_of_bounds(path: str, value: Any) -> tuple[Any, str] | None:
    """The first entry of ``value`` outside the :data:`BOUNDS` of setting ``path`` and
    what they say, or ``None`` (within them, no bounds, or traced)."""
    if path not in BOUNDS or isinstance(value, jax.core.Tracer):
        return None
    test, what = BOUNDS[path]
    for x in np.ravel(np.asarray(value)):
        # an integer past int64 (a TOML 2**64) is a Python int in an object array
        x = x.item() if isinstance(x, np.generic) else x
        if not test(x):
            return x, what
    return None


def require_seed(key: str, value: Any) -> None:
    """Raise :class:`ScenarioError` naming ``key`` unless ``value`` is an integer in
    ``[0, 2**63)``, the seeds ``jax.random.PRNGKey`` takes."""
    require_int(key, value, 0)
    if value >= 2**63:
        raise ScenarioError(key, f"must be an integer in [0, 2**63), got {value}")


def _typed(key: str, kind: str, v: Any) -> Any:
    """Check one value's type (and finiteness); return it as a Python/NumPy value."""
    if kind == _BOOL:
        if not isinstance(v, bool):
            raise ScenarioError(key, f"must be true or false, got {v!r}")
        return v
    if kind == _STR:
        if not isinstance(v, str):
            raise ScenarioError(key, f"must be a string, got {v!r}")
        return v
    if kind == _INT:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ScenarioError(key, f"must be an integer, got {v!r}")
        return v
    if kind == _FLOAT:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(key, f"must be a number, got {v!r}")
        # a divergence bound of inf: only a non-finite state is a divergence
        if not math.isfinite(v) and not (key == "simulation.divergence_bound" and v > 0):
            raise ScenarioError(key, f"must be finite, got {v!r}")
        return float(v)
    ndim = 2 if kind == _MATRIX else 1
    if _holds_bool(v):
        raise ScenarioError(key, f"must be a {kind} of numbers, got {v!r}")
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(key, f"must be a {kind} of numbers, got {v!r}") from None
    if ndim == 1 and a.ndim == 0:
        a = a[None]
    if a.ndim != ndim or a.size == 0:
        raise ScenarioError(key, f"must be a non-empty {kind} (a {ndim}-D array), got {v!r}")
    if not np.all(np.isfinite(a)):
        raise ScenarioError(key, "must hold finite numbers only")
    return a


def _holds_bool(v: Any) -> bool:
    """Whether a (nested) list or an array holds a bool, which NumPy would take as 0 or 1."""
    if isinstance(v, list | tuple):
        return any(_holds_bool(x) for x in v)
    return isinstance(v, bool | np.bool_) or np.asarray(v).dtype == bool


def _require(key: str, ok: bool, message: str) -> None:
    if not ok:
        raise ScenarioError(key, message)


def require_int(
    key: str, value: Any, minimum: int, *, maximum: int | None = None, optional: bool = False
) -> None:
    """Raise :class:`ScenarioError` naming ``key`` unless ``value`` is an integer (not a
    bool) ``>= minimum`` (and ``<= maximum``, if given), or ``None`` when ``optional``."""
    if optional and value is None:
        return
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if not (ok and value >= minimum and (maximum is None or value <= maximum)):
        either = "None or " if optional else ""
        what = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum:,}]"
        raise ScenarioError(key, f"must be {either}an integer {what}, got {value!r}")


def scenario_from_dict(data: dict[str, Any]) -> Scenario:
    """A validated :class:`Scenario` from a nested dict (parsed TOML).

    Raises
    ------
    ScenarioError
        For unknown sections or keys, wrong types or shapes, bad values, and designs
        that fail the method's conditions; the message names the key.

    Parameters
    ----------
    data
        Sections to dicts of keys, as ``tomllib`` parses a scenario file.
    """
    if not isinstance(data, dict):
        raise ScenarioError("scenario", "must be a table of sections")
    for section, table in data.items():
        if section not in SCHEMA:
            raise ScenarioError(section, f"unknown section; known sections: {sorted(SCHEMA)}")
        if not isinstance(table, dict):
            raise ScenarioError(section, "must be a table ([section])")
        for key in table:
            if key not in SCHEMA[section]:
                raise ScenarioError(
                    f"{section}.{key}", f"unknown key; known keys: {sorted(SCHEMA[section])}"
                )
    v = {
        s: {k: _typed(f"{s}.{k}", SCHEMA[s][k], x) for k, x in data.get(s, {}).items()}
        for s in SCHEMA
    }
    sim, cmd, pl, md, ct, net, obs, lya, cmp, dist, flt = (v[s] for s in SCHEMA)
    for section, table in v.items():
        for k, x in table.items():
            if bad := out_of_bounds(f"{section}.{k}", x):
                raise ScenarioError(f"{section}.{k}", f"{bad[1]}, got {bad[0]}")

    # -- simulation
    for k in ("t1", "sample_period", "divergence_bound"):
        if k in sim:
            _require(f"simulation.{k}", sim[k] > 0, f"must be > 0, got {sim[k]}")
    for k in ("rtol", "atol"):  # 0 as in Python: a purely absolute or relative test
        if k in sim:
            _require(f"simulation.{k}", sim[k] >= 0, f"must be >= 0, got {sim[k]}")
    for k in ("substeps", "max_steps", "save_every"):
        if k in sim:
            _require(f"simulation.{k}", sim[k] >= 1, f"must be >= 1, got {sim[k]}")
    if "solver" in sim:
        _require(
            "simulation.solver",
            sim["solver"] in SOLVERS,
            f"must be one of {SOLVERS}, got {sim['solver']!r}",
        )
    Ts = sim.pop("sample_period", 0.01)
    try:
        simulation = SimulationConfig(**sim)
        simulation.num_samples(Ts)
    except ValueError as e:
        raise _simulation_error(e) from None

    # -- command
    if "kind" in cmd:
        _require(
            "command.kind",
            cmd["kind"] in COMMAND_KINDS,
            f"must be one of {COMMAND_KINDS}, got {cmd['kind']!r}",
        )
    command = Command(**cmd)

    # -- plant
    x0 = pl.pop("initial_state", None)
    try:
        plant = CDC2002Plant(**pl)
    except ValueError as e:  # its messages open with the field in backticks
        raise ScenarioError(f"plant.{str(e).split('`')[1]}", str(e)) from None
    if x0 is not None:
        _require(
            "plant.initial_state",
            x0.shape == (plant.order,),
            f"must have {plant.order} entries, got {x0.shape[0]}",
        )

    # -- design model
    d = _paper_model()
    F0 = md.get("F0", np.asarray(d.F0))
    q = F0.shape[0]
    _require("model.F0", F0.shape == (q, q), f"must be square, got shape {F0.shape}")
    for k in ("g0", "h0"):
        val = md.get(k, np.asarray(getattr(d, k)))
        _require(
            f"model.{k}",
            val.shape == (q,),
            f"must have {q} entries to match F0, got {val.shape[0]}",
        )
    model = DesignModel(
        F0=F0, g0=md.get("g0", d.g0), h0=md.get("h0", d.h0), a=md.get("a", d.a), b=md.get("b", d.b)
    )  # b != 0 (BOUNDS), r and m against the plant's: check_concrete

    # -- controller
    tf_keys = {"num", "den"} & ct.keys()
    ss_keys = {"Ac", "bc", "cc", "dc"} & ct.keys()
    if tf_keys and ss_keys:
        raise ScenarioError("controller", "give either num/den or Ac/bc/cc/dc, not both")
    if ss_keys:
        missing = {"Ac", "bc", "cc", "dc"} - ss_keys
        _require(
            "controller",
            not missing,
            f"state-space form needs all of Ac, bc, cc, dc; missing {sorted(missing)}",
        )
        nc = ct["Ac"].shape[0]
        _require(
            "controller.Ac", ct["Ac"].shape == (nc, nc), f"must be square, got {ct['Ac'].shape}"
        )
        for k in ("bc", "cc"):
            _require(
                f"controller.{k}",
                ct[k].shape == (nc,),
                f"must have {nc} entries, got {ct[k].shape[0]}",
            )
        controller = LinearController(ct["Ac"], ct["bc"], ct["cc"], ct["dc"])
    elif tf_keys:
        _require(
            "controller", tf_keys == {"num", "den"}, "transfer-function form needs both num and den"
        )
        _require("controller.den", ct["den"][0] != 0, "leading coefficient must be nonzero")
        _require(
            "controller.num",
            ct["num"].shape[0] <= ct["den"].shape[0],
            "improper: len(num) > len(den)",
        )
        _require(
            "controller.den",
            ct["den"].shape[0] >= 2,
            "the controller must be dynamic (len(den) >= 2)",
        )
        controller = LinearController.from_transfer_function(ct["num"], ct["den"])
    else:
        controller = _paper_controller()

    # -- network
    network = NetworkConfig(**net)

    # -- observer
    if "variant" in obs:
        _require(
            "observer.variant",
            obs["variant"] in OBSERVER_VARIANTS,
            f"must be one of {OBSERVER_VARIANTS}, got {obs['variant']!r}",
        )
    observer = ObserverConfig(**obs)

    # -- compensator
    compensator = CompensatorConfig(**cmp)

    # -- disturbance and fault
    disturbance = DisturbanceConfig(**dist)
    _require("fault", "coefficient" in flt or not flt, "a fault needs `coefficient`")
    fault = FaultConfig(**flt)

    scenario = Scenario(
        plant=plant,
        model=model,
        controller=controller,
        command=command,
        network=network,
        observer=observer,
        compensator=compensator,
        Q=lya.get("Q"),
        disturbance=disturbance,
        fault=fault,
        simulation=simulation,
        sample_period=Ts,
        plant_x0=x0,
    )
    validate(scenario)
    return scenario


#: settings that may be infinite: a step or a fault that never comes, no saturation
_MAY_BE_INFINITE = ("disturbance.input_step_time", "disturbance.saturation", "fault.time")
#: the scalar settings of the sections (a vector there would broadcast through the loop)
_SCALARS = tuple(
    f"{section}.{key}"
    for section in ("command", "network", "observer", "compensator", "disturbance", "fault")
    for key, kind in SCHEMA[section].items()
    if kind in (_FLOAT, _INT)
)
_INTEGERS = ("network.init_seed", "disturbance.noise_seed")  # seeds, the traced integers


def _plant_coefficients(plant: AbstractPlant) -> tuple[str, ...]:
    """The names of the plant's numeric fields, in order: what a fault may change."""
    return tuple(
        f.name
        for f in dataclasses.fields(plant)
        if not f.metadata.get("static", False) and _is_number(getattr(plant, f.name, None))
    )


def _is_number(v: Any) -> bool:
    """An array or a Python real (not a bool): a leaf that a fault can set."""
    return eqx.is_array(v) or (isinstance(v, int | float) and not isinstance(v, bool))


def unused_because(
    scenario: Scenario, path: str, *, network_enabled: bool | None = None
) -> str | None:
    """Why the loop of ``scenario`` never reads the numeric setting ``path``, or
    ``None``; ``network_enabled`` overrides ``network.enabled`` (as in :func:`run`)."""
    net_on = scenario.network.enabled if network_enabled is None else network_enabled
    cfg = scenario.compensator
    if path == "observer.speed" and scenario.observer.K is not None:
        return "the scenario gives an explicit observer.K"
    if path.startswith("compensator.") and not cfg.enabled:
        return "the compensator is off"
    if (
        path in ("compensator.lqr_R", "compensator.ltr_q", "compensator.lqr_Q")
        and cfg.A is not None
    ):
        return "the compensator's matrices are given explicitly"
    if path in ("network.F", "network.G", "network.k", "network.bias", "network.slope"):
        return None if net_on else "the network is off"
    if path in ("network.init_scale", "network.init_seed") and scenario.network.N0 is not None:
        return "the scenario gives N0 explicitly"
    return None


def switched_off_because(
    scenario: Scenario, path: str, *, varied: Collection[str] = ()
) -> str | None:
    """Why the numeric setting ``path`` cannot change a run of ``scenario``, since what
    would make it act is off or comes after the horizon ``t1``; or ``None``.
    ``varied``: the settings varied beside it (a sweep's), so that a switch time among
    them may bring it in."""
    t1 = scenario.simulation.t1

    def after_horizon(t: Any) -> bool:  # a traced time may come before t1
        return not isinstance(t, jax.core.Tracer) and bool(np.all(np.asarray(t) > t1))

    f, d = scenario.fault, scenario.disturbance
    if path.startswith("fault.") and f.coefficient is None:
        return "the scenario has no fault (fault.coefficient is unset)"
    if path == "fault.value" and "fault.time" not in varied and after_horizon(f.time):
        return (
            f"fault.time = {float(f.time)} is after the horizon t1 = {t1}, so the fault never comes"
        )
    if (
        path == "disturbance.input_step"
        and "disturbance.input_step_time" not in varied
        and after_horizon(d.input_step_time)
    ):
        return (
            f"disturbance.input_step_time = {float(d.input_step_time)} is after the horizon "
            f"t1 = {t1}, so the step never comes"
        )
    if path == "command.period" and scenario.command.kind == "step":
        return "a step command has no period"
    return None


def check_concrete(scenario: Scenario, *, network_enabled: bool | None = None) -> None:
    """Raise :class:`ScenarioError` naming the setting for what the loader refuses in a
    scenario made in Python: a number that is NaN, infinite (but for
    ``_MAY_BE_INFINITE``) or outside :data:`BOUNDS`, a string where a number goes, a
    list or a vector for a scalar setting, a structure that does not fit (window,
    weights, compensator matrices, fault coefficient, relative degrees) and sizes that
    would exhaust memory. A setting the loop never reads (:func:`unused_because`) is not
    checked; a plant of the user's own (not one of the two built-in classes) only for
    NaN. Traced numbers are skipped: a sweep checks its draws' reach in ``make_plan``,
    and ``jit`` or ``vmap`` callers check theirs before tracing.

    Parameters
    ----------
    scenario
        The scenario.
    network_enabled
        An override of ``network.enabled``, as :func:`run` and :func:`build` take.
    """
    # a plant of the user's own may hold other leaves (functions, keys, inf limits)
    own_plant = type(scenario.plant) not in (CDC2002Plant, LinearNormalFormPlant)
    for path, leaf in jax.tree_util.tree_leaves_with_path(scenario):
        if isinstance(leaf, jax.core.Tracer):
            continue
        attrs = [k.name for k in path if isinstance(k, jax.tree_util.GetAttrKey)]
        name = ".".join(attrs)  # the setting (a list's entries are its leaves)
        if own_plant and path[0].name == "plant":
            floats = eqx.is_array(leaf) and jnp.issubdtype(leaf.dtype, jnp.floating)
            if floats and np.isnan(np.asarray(leaf)).any():
                raise ScenarioError(name, "must not be NaN")
            continue
        if unused_because(scenario, name, network_enabled=network_enabled):
            continue
        in_list = len(attrs) < len(path)
        if isinstance(leaf, str) or not eqx.is_array_like(leaf):
            raise ScenarioError(name, f"must be a number or an array, got {one_line(leaf)}")
        a = np.asarray(leaf)
        if name in _SCALARS and (in_list or a.shape != ()):
            got = "a list" if in_list else f"shape {a.shape}"
            raise ScenarioError(name, f"must be a scalar, got {got}")
        if name in _INTEGERS and a.dtype.kind not in "iu":
            raise ScenarioError(name, f"must be an integer, got {leaf!r}")
        if a.dtype.kind == "f":
            if np.isnan(a).any():
                raise ScenarioError(name, "must not be NaN")
            if name not in _MAY_BE_INFINITE and np.isinf(a).any():
                if path[0].name == "controller":  # from a transfer function, most likely
                    raise ScenarioError(
                        "controller",
                        f"{name} is not finite: the controller's coefficients overflow (a "
                        "leading denominator coefficient near zero?)",
                    )
                raise ScenarioError(name, "must be finite")
        if bad := out_of_bounds(name, leaf):
            raise ScenarioError(name, f"{bad[1]}, got {bad[0]}")
    plant, model, network = scenario.plant, scenario.model, scenario.network
    _require(
        "model.a",
        model.relative_degree == plant.relative_degree,
        f"relative degree r={model.relative_degree} (len(a)) must equal the plant's "
        f"r={plant.relative_degree}",
    )
    _require(
        "model.F0",
        model.order <= plant.order,
        f"model order m={model.order} exceeds the plant's n={plant.order}",
    )
    _require(
        "network.window",
        network.window >= plant.order,
        f"window n1={network.window} is smaller than the plant order n={plant.order}; (15) needs n1 >= n",
    )
    # sizes beyond any sensible scenario (typos): refused before they exhaust memory
    n_eta = eta_length(network.window, plant.relative_degree)
    _require(
        "network.window" if n_eta > network.hidden else "network.hidden",
        n_eta * network.hidden <= MAX_WEIGHTS,
        f"hidden={network.hidden} with window n1={network.window} gives "
        f"{n_eta * network.hidden} weights in N, more than {MAX_WEIGHTS}",
    )
    length = buffer_length(network.window, scenario.delay_steps)
    _require(
        "network.delay",
        length <= MAX_BUFFER,
        f"d/Ts={scenario.delay_steps} with window n1={network.window} needs a ring buffer "
        f"of {length} samples, more than {MAX_BUFFER}",
    )
    if network.N0 is not None:
        _require(
            "network.N0",
            np.shape(network.N0) == (n_eta, network.hidden),
            f"must have shape ({n_eta}, {network.hidden}) = (len(eta), hidden), got {np.shape(network.N0)}",
        )
    if network.M0 is not None:
        _require(
            "network.M0",
            np.shape(network.M0) == (network.hidden + 1,),
            f"must have {network.hidden + 1} entries (hidden + 1), got {np.size(network.M0)}",
        )
    cfg = scenario.compensator
    explicit = [k for k in ("A", "B", "c", "d") if getattr(cfg, k) is not None]
    _require(
        "compensator",
        len(explicit) in (0, 4),
        f"explicit matrices need all of A, B, c, d; got only {explicit}",
    )
    # Abar of (4) is (m + nc) square; z of (20) is [y_l - y; x_cl - xc]
    nc = scenario.controller.order
    _shape_checks(scenario, model.order + nc, 1 + nc)
    lqr_Q = scenario.compensator.lqr_Q
    unused = unused_because(scenario, "compensator.lqr_Q")
    if not unused and lqr_Q is not None and not isinstance(lqr_Q, jax.core.Tracer):
        Ql = np.asarray(lqr_Q)
        _require(
            "compensator.lqr_Q",
            np.allclose(Ql, Ql.T) and np.min(np.linalg.eigvalsh(Ql)) >= 0,
            "must be symmetric positive semi-definite",
        )
    coefficient = scenario.fault.coefficient
    if coefficient is not None:
        coefficients = _plant_coefficients(plant)
        _require(
            "fault.coefficient",
            coefficient in coefficients,
            f"must be one of the plant coefficients {coefficients}, got {coefficient!r}",
        )
        # `value` is one number: on an array it would set every entry (a matrix of
        # -1s for one entry's fault) and on an empty one nothing
        shape = np.shape(getattr(plant, coefficient))
        _require(
            "fault.coefficient",
            shape == (),
            f"a fault sets one number, but {coefficient} is an array of shape {shape}",
        )


def _shape_checks(scenario: Scenario, nx: int, nz: int) -> None:
    """Shapes of the optional matrices, for an error dynamics of size nx with nz outputs."""
    cfg = scenario.compensator
    if cfg.enabled and cfg.A is not None:
        nd = np.shape(cfg.A)[0]
        _require(
            "compensator.A", np.shape(cfg.A) == (nd, nd), f"must be square, got {np.shape(cfg.A)}"
        )
        _require(
            "compensator.B",
            np.shape(cfg.B) == (nd, nz),
            f"must have shape ({nd}, {nz}), got {np.shape(cfg.B)}",
        )
        _require(
            "compensator.c",
            np.shape(cfg.c) == (nd,),
            f"must have {nd} entries, got {np.size(cfg.c)}",
        )
        _require(
            "compensator.d",
            np.shape(cfg.d) == (nz,),
            f"must have {nz} entries, got {np.size(cfg.d)}",
        )
    if cfg.enabled and cfg.lqr_Q is not None:
        _require(
            "compensator.lqr_Q",
            np.shape(cfg.lqr_Q) == (nx, nx),
            f"must have shape ({nx}, {nx}), got {np.shape(cfg.lqr_Q)}",
        )
    nd = 0 if not cfg.enabled else (nx if cfg.A is None else np.shape(cfg.A)[0])
    ne = nx + nd
    if scenario.Q is not None:
        _require(
            "lyapunov.Q",
            np.shape(scenario.Q) == (ne, ne),
            f"must have shape ({ne}, {ne}), got {np.shape(scenario.Q)}",
        )
    if scenario.observer.K is not None:
        nzo = nz + nd
        _require(
            "observer.K",
            np.shape(scenario.observer.K) == (ne, nzo),
            f"must have shape ({ne}, {nzo}), got {np.shape(scenario.observer.K)}",
        )


_CHECK_KEYS = {
    "controller": "controller",
    "observer": "observer.K",
    "lyapunov": "lyapunov.Q",
    "compensator": "compensator",
}


def raise_failed_checks(scenario: Scenario, checks: list[tuple[Array, str]]) -> None:
    """Raise :class:`ScenarioError` naming the key for the first failed design check
    (:meth:`~nmp_jax.Design.checks` of ``scenario``'s design); traced verdicts are left
    to the ``eqx.error_if`` that :func:`checked` attaches."""
    for ok, message in checks:
        if not isinstance(ok, jax.core.Tracer) and not bool(ok):
            section = message.split(":")[0]
            key = _CHECK_KEYS.get(section, section)
            if section == "observer" and scenario.observer.K is None:
                key = "observer.speed"
            raise ScenarioError(key, message.split(": ", 1)[1])


def validate(scenario: Scenario) -> None:
    """Check a scenario eagerly, raising :class:`ScenarioError` naming keys: its values
    and structure (:func:`check_concrete`, as :func:`run` does), and the design
    conditions: Abar Hurwitz (the controller stabilises the design model), ``Q``
    positive definite, ``A - K C`` Hurwitz, and with the compensator ``L`` Hurwitz.

    Parameters
    ----------
    scenario
        The scenario to check.
    """
    _ = scenario.delay_steps  # d a whole multiple of Ts (raises naming network.delay)
    check_concrete(scenario)
    ref = reference_model(scenario.model, scenario.controller)
    _require(
        "controller",
        bool(np.all(np.isfinite(np.asarray(ref.Abar)))),
        "Abar of (4) is not finite: the controller's coefficients overflow (a leading "
        "denominator coefficient near zero?)",
    )
    ev = eigenvalues(ref.Abar)
    _require(
        "controller",
        bool(np.all(ev.real < 0)),
        f"Abar of (4) is not Hurwitz (eigenvalues {np.round(ev, 4)}); the controller does not stabilise the design model",
    )
    d, checks = _design_verdicts(scenario)
    raise_failed_checks(scenario, checks)
    # the horizon, solver, Ts and d do not change the initial weights: fixed values for
    # these static fields keep one compiled check per structure
    neutral = dataclasses.replace(
        scenario,
        simulation=SimulationConfig(),
        sample_period=1.0,
        network=dataclasses.replace(scenario.network, delay=1.0),
    )
    for name, ok in _finite(neutral, d).items():
        _require(
            {"P": "lyapunov.Q", "M0": "network.M0", "N0": "network.N0"}[name],
            bool(ok),
            f"the design produced a non-finite {name}",
        )


@eqx.filter_jit
def _finite(scenario: Scenario, design: Design) -> dict[str, Array]:
    # compiled, not eager: loading (or fuzzing) many scenarios of one structure repeats
    # it; the design is an input, made by its own program
    loop = build(scenario, checks=False, design=design)
    return {name: jnp.all(jnp.isfinite(getattr(loop, name))) for name in ("P", "M0", "N0")}


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file (the keys: README, "Scenario files";
    ``nmp_jax._scenario.SCHEMA``). A bad file is a :class:`ScenarioError` naming the key.

    Parameters
    ----------
    path
        The TOML file.
    """
    path = Path(path)
    return loads_scenario(read_text(path), source=str(path))


def read_text(path: Path) -> str:
    """The text of a TOML file, or a :class:`ScenarioError` naming ``path``."""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as e:
        raise ScenarioError(str(path), f"cannot read the file ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ScenarioError(
            str(path), f"not a UTF-8 text file ({e.reason} at byte {e.start})"
        ) from None


def loads_scenario(text: str, *, source: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML text (the keys: README, "Scenario files").

    Parameters
    ----------
    text
        The TOML text.
    source
        The name of where the text came from, for error messages.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(source, f"malformed TOML ({e})") from None
    return scenario_from_dict(data)


def scenario_to_dict(scenario: Scenario) -> dict[str, dict[str, Any]]:
    """The scenario as nested plain data, the inverse of :func:`scenario_from_dict`.

    Only scenarios whose plant is the paper's :class:`CDC2002Plant` can be written.

    Parameters
    ----------
    scenario
        The scenario.
    """
    if not isinstance(scenario.plant, CDC2002Plant):
        raise ValueError("only scenarios with a CDC2002Plant plant can be written as TOML")

    def num(x):
        a = np.asarray(x, dtype=float)
        return float(a) if a.ndim == 0 else a.tolist()

    s = scenario
    sim = {
        "t1": s.simulation.t1, "sample_period": s.sample_period,
        "substeps": s.simulation.substeps, "solver": s.simulation.solver,
        "adaptive": s.simulation.adaptive, "rtol": s.simulation.rtol,
        "atol": s.simulation.atol, "max_steps": s.simulation.max_steps,
        "divergence_bound": s.simulation.divergence_bound,
        "save_every": s.simulation.save_every,
    }  # fmt: skip
    plant = {c: num(getattr(s.plant, c)) for c in _PLANT_COEFFS}
    plant |= {"xi_power_z1": s.plant.xi_power_z1, "xi_power_z2": s.plant.xi_power_z2}
    if s.plant_x0 is not None:
        plant["initial_state"] = num(s.plant_x0)
    n = s.network
    network = {
        "enabled": n.enabled, "hidden": n.hidden, "delay": n.delay, "window": n.window,
        "bias": num(n.bias), "slope": num(n.slope), "F": num(n.F), "G": num(n.G),
        "k": num(n.k), "init_seed": int(n.init_seed), "init_scale": num(n.init_scale),
    }  # fmt: skip
    for k in ("N0", "M0"):
        if getattr(n, k) is not None:
            network[k] = num(getattr(n, k))
    out = {
        "simulation": sim,
        "command": {
            "kind": s.command.kind,
            "amplitude": num(s.command.amplitude),
            "period": num(s.command.period),
        },
        "plant": plant,
        "model": {
            "F0": num(s.model.F0),
            "g0": num(s.model.g0),
            "h0": num(s.model.h0),
            "a": num(s.model.a),
            "b": num(s.model.b),
        },
        "controller": {
            "Ac": num(s.controller.Ac),
            "bc": num(s.controller.bc),
            "cc": num(s.controller.cc),
            "dc": num(s.controller.dc),
        },
        "network": network,
        "observer": {"variant": s.observer.variant, "speed": num(s.observer.speed)},
        "compensator": {
            "enabled": s.compensator.enabled,
            "lqr_R": num(s.compensator.lqr_R),
            "ltr_q": num(s.compensator.ltr_q),
        },
    }
    d = s.disturbance
    out["disturbance"] = {
        "noise_seed": int(d.noise_seed), "input_constant": num(d.input_constant),
        "input_step": num(d.input_step), "input_step_time": num(d.input_step_time),
        "saturation": num(d.saturation),
    }  # fmt: skip
    if d.noise_std is not None:
        out["disturbance"]["noise_std"] = num(d.noise_std)
    if s.fault.coefficient is not None:
        out["fault"] = {
            "coefficient": s.fault.coefficient,
            "value": num(s.fault.value),
            "time": num(s.fault.time),
        }
    if s.observer.K is not None:
        out["observer"]["K"] = num(s.observer.K)
    if s.Q is not None:
        out["lyapunov"] = {"Q": num(s.Q)}
    for k in ("lqr_Q", "A", "B", "c", "d"):
        if getattr(s.compensator, k) is not None:
            out["compensator"][k] = num(getattr(s.compensator, k))
    # but for the divergence bound, whose default is finite
    return {s: table if s == "simulation" else _drop_infinite(table) for s, table in out.items()}


def _drop_infinite(table: dict[str, Any]) -> dict[str, Any]:
    # inf means "never" / "no limit": the default, and not a TOML value we accept
    return {k: v for k, v in table.items() if not (isinstance(v, float) and math.isinf(v))}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def scenario_to_toml(scenario: Scenario) -> str:
    """TOML text that :func:`loads_scenario` reads back to the same scenario.

    Parameters
    ----------
    scenario
        The scenario (its plant a :class:`CDC2002Plant`).
    """
    lines = []
    for section, table in scenario_to_dict(scenario).items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    return "\n".join(lines)
