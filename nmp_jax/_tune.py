"""Gradient-based tuning of design parameters through the whole closed-loop simulation.

Parameters are tuned in an unconstrained space (``theta``): positive gains through
``log``, matrices that must stay positive definite through a Cholesky factor. The loss
is computed from the statistics that :func:`simulate` accumulates at every sample, so
no trajectory is stored; reverse mode through long horizons stores only checkpoints of
the carry (``SimulationConfig.checkpoints``, ``checkpointing``): by default about
``sqrt(steps)`` block starts, each block recomputed once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
import time
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from ._closed_loop import Design
from ._fields import finite_or_none, one_line, require_instance, strongly_typed
from ._linear import is_positive_definite
from ._scenario import (
    Scenario,
    ScenarioError,
    _design_verdicts,
    build,
    check_concrete,
    design_passing,
    raise_failed_checks,
    require_int,
    require_seed,
    switched_off_because,
    touches_design,
    unused_because,
)
from ._simulate import CHECKPOINTING, Result, Status, simulate
from ._solvers import IMPLICIT_SOLVERS
from ._sweep import (
    MAX_RUN_INDEX,
    Perturbation,
    _get,
    _set,
    draw_varies,
    draws_changed,
    make_plan,
    perturbed,
)

# -- losses -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms; see :func:`loss_terms`.

    Parameters
    ----------
    ise, itae, effort, weight_norm
        Weights of the terms of the same names.
    divergence
        Penalty of a run that diverges at ``t_div``: ``divergence (1 - t_div / t1)``
        is added (the earlier, the worse); the terms above count up to ``t_div``.
    """

    ise: float = 1.0
    itae: float = 0.0
    effort: float = 0.0
    weight_norm: float = 0.0
    divergence: float = 100.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ScenarioError(f"weights.{f.name}", f"must be a finite number >= 0, got {v!r}")


def loss_terms(result: Result, sample_period: float, t1: float) -> dict[str, jax.Array]:
    """The differentiable loss terms of one run (time integrals by the rectangle rule
    over the sample instants, up to any divergence):

    - ``ise``: ``int (y_ref - y)^2 dt``
    - ``itae``: ``int t |y_ref - y| dt``
    - ``effort``: ``int u^2 dt``
    - ``weight_norm``: ``|M|^2 + |N|_F^2`` at the end
    - ``divergence``: ``1 - t_div / t1`` if the run diverged, else 0

    Parameters
    ----------
    result
        The run.
    sample_period
        ``Ts``, the rectangle rule's width.
    t1
        The horizon, which the divergence term is relative to.
    """
    m = result.metrics
    alive = result.status == Status.FINISHED
    frac = jnp.where(alive, 0.0, 1.0 - jnp.minimum(result.t_diverged, t1) / t1)
    wn = jnp.sum(result.M_final**2) + jnp.sum(result.N_final**2)
    return dict(
        ise=sample_period * m.sum_e2,
        itae=sample_period * m.sum_t_abs_e,
        effort=sample_period * m.sum_u2,
        weight_norm=jnp.where(alive, wn, 0.0),
        divergence=frac,
    )


def weighted_loss(terms: dict[str, jax.Array], weights: LossWeights) -> jax.Array:
    return sum(getattr(weights, k) * v for k, v in terms.items())


def cvar(losses: jax.Array, alpha: float) -> jax.Array:
    """Conditional value at risk: the mean of the worst ``alpha`` fraction of ``losses``.

    Parameters
    ----------
    losses
        One loss per run, shape ``(B,)``.
    alpha
        The fraction in ``(0, 1]``; the worst ``ceil(alpha B)`` losses are averaged.
    """
    if not 0 < alpha <= 1:
        raise ValueError(f"`alpha` must lie in (0, 1], got {alpha}.")
    return jnp.mean(jnp.sort(losses)[-cvar_count(losses.shape[0], alpha) :])


def cvar_count(n: int, alpha: float) -> int:
    """How many of ``n`` losses the CVaR at ``alpha`` averages: ``ceil(alpha n)``, at
    least one."""
    # less a rounding margin: 0.07 * 100 is 7.000000000000001 in floating point
    return max(1, math.ceil(alpha * n - 1e-9))


# -- parameters -------------------------------------------------------------------------

ALIASES = {
    "F": "network.F", "G": "network.G", "k": "network.k", "slope": "network.slope",
    "bias": "network.bias", "init_scale": "network.init_scale", "speed": "observer.speed",
    "lqr_R": "compensator.lqr_R", "ltr_q": "compensator.ltr_q", "Q": "Q",
    "lqr_Q": "compensator.lqr_Q", "amplitude": "command.amplitude",
}  # fmt: skip
# positive by construction: tuned as log(value)
POSITIVE = {
    "network.F", "network.G", "network.k", "network.slope", "network.init_scale",
    "observer.speed", "compensator.lqr_R", "compensator.ltr_q", "command.period",
    "disturbance.noise_std", "disturbance.saturation",
}  # fmt: skip
# positive definite matrices: tuned through a Cholesky factor
PD_MATRICES = {"Q", "compensator.lqr_Q"}


@dataclasses.dataclass(frozen=True)
class Tunable:
    """One tuned setting: its path and how ``theta`` maps to its value."""

    path: str
    transform: Literal["log", "cholesky", "identity"]
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        """Scalars in ``theta`` (a Cholesky factor: its lower triangle)."""
        if self.transform == "cholesky":
            return self.shape[0] * (self.shape[0] + 1) // 2
        return math.prod(self.shape)

    def to_theta(self, value: jax.Array) -> jax.Array:
        if self.transform == "log":
            return jnp.log(value)
        if self.transform == "cholesky":
            L = jnp.linalg.cholesky(value)
            n = L.shape[0]
            # log of the diagonal keeps it positive
            return L[jnp.tril_indices(n)].at[_diag_positions(n)].set(jnp.log(jnp.diag(L)))
        return value

    def from_theta(self, theta: jax.Array) -> jax.Array:
        if self.transform == "log":
            return jnp.exp(theta)
        if self.transform == "cholesky":
            n = self.shape[0]
            t = theta.at[_diag_positions(n)].set(jnp.exp(theta[_diag_positions(n)]))
            L = jnp.zeros((n, n), theta.dtype).at[jnp.tril_indices(n)].set(t)
            return L @ L.T
        return theta


def _diag_positions(n: int) -> np.ndarray:
    rows, cols = np.tril_indices(n)
    return np.flatnonzero(rows == cols)


def _default_matrix(scenario: Scenario, path: str) -> jax.Array:
    """``Q`` / ``lqr_Q`` default to the identity when the scenario leaves them unset."""
    loop = build(scenario, checks=False)
    if path == "Q":
        return jnp.eye(loop.observer.A.shape[0])
    return jnp.eye(loop.reference.Abar.shape[0])


def _inactive(scenario: Scenario, path: str) -> str | None:
    """Why the numeric setting ``path`` has an exactly zero gradient, or ``None``."""
    if not bool(jnp.all(jnp.isfinite(jnp.asarray(_get(scenario, path))))):
        return "it is not finite (inf switches the setting off)"
    if reason := switched_off_because(scenario, path):
        return reason
    if path == "command.period" and scenario.command.kind == "square":
        return "a square wave is piecewise constant in its period (zero gradient almost everywhere)"
    if path in ("fault.time", "disturbance.input_step_time"):
        return "it is a switch time, which the loop reads only through a comparison (zero gradient almost everywhere)"
    return None


def resolve_tunables(scenario: Scenario, names: Sequence[str]) -> tuple[Scenario, list[Tunable]]:
    """Check the named parameters and pick their transforms.

    Returns the scenario (with defaulted matrices made explicit) and the tunables.
    Raises :class:`ScenarioError` naming the parameter when it cannot be tuned by
    gradient: structural or integer settings, and settings the scenario does not use
    (whose gradient would be a silent zero).

    Parameters
    ----------
    scenario
        The scenario whose settings are tuned.
    names
        Short names (``ALIASES``: ``F``, ``G``, ``k``, ``Q``, ``speed``, ...) or dotted
        paths (``network.slope``, ``plant.z1_xi``).
    """
    require_instance("scenario", scenario, Scenario)
    check_concrete(scenario)
    return _resolve_tunables(scenario, names)


def _resolve_tunables(scenario: Scenario, names: Sequence[str]) -> tuple[Scenario, list[Tunable]]:
    """:func:`resolve_tunables` of a scenario already checked by ``check_concrete``."""
    names = names if isinstance(names, str) else list(names)  # a generator, once
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ScenarioError(
            "params", f"must be a list of names, such as ['F', 'G', 'k'], got {names!r}"
        )
    if not names:
        raise ScenarioError("params", "name at least one parameter")
    out = []
    for name in names:
        path = ALIASES.get(name, name)
        if path in ("network.hidden", "network.window", "network.delay", "network.enabled",
                    "compensator.enabled", "observer.variant"):  # fmt: skip
            raise ScenarioError(
                name,
                f"{path} is structural (it sets shapes or code paths); it cannot be tuned by gradient, sweep it instead",
            )
        if path in ("network.init_seed", "disturbance.noise_seed"):
            raise ScenarioError(name, f"{path} is an integer seed; it has no gradient")
        # what the loop never reads, and what tuning cannot move: explicit compensator
        # matrices, and with the network off its weights (init_scale stays: the
        # weight-norm penalty reads the frozen N0)
        reason = unused_because(scenario, path)
        if (
            reason is None
            and path.startswith("compensator.")
            and scenario.compensator.A is not None
        ):
            reason = "the compensator's matrices are given explicitly"
        if reason is None and path.startswith("network.") and path != "network.init_scale":
            reason = None if scenario.network.enabled else "the network is off"
        if reason is None and path in ("observer.speed", "Q") and not scenario.network.enabled:
            # E_hat (21) and P (22) feed only r, the adaptive laws' error signal
            reason = "the network is off, and the error observer and Q only drive its adaptation"
        if reason:
            raise ScenarioError(name, f"{path} has no effect: {reason}")
        if path in PD_MATRICES:
            if _get(scenario, path) is None:
                scenario = _set(scenario, path, _default_matrix(scenario, path))
            value = jnp.asarray(_get(scenario, path), float)
            if not isinstance(value, jax.core.Tracer) and not is_positive_definite(value):
                raise ScenarioError(
                    name,
                    f"{path} must be positive definite to be tuned through its Cholesky factor",
                )
            out.append(Tunable(path, "cholesky", tuple(value.shape)))
            continue
        try:
            value = _get(scenario, path)
        except ScenarioError:
            raise ScenarioError(
                name, f"no such parameter (known short names: {sorted(ALIASES)}, or a dotted path)"
            ) from None
        if value is None or not eqx.is_array(value):
            raise ScenarioError(name, f"{path} is not a numeric setting of this scenario")
        if not jnp.issubdtype(jnp.result_type(value), jnp.floating):
            raise ScenarioError(name, f"{path} is not a real number; it has no gradient")
        inactive = _inactive(scenario, path)
        if inactive:
            raise ScenarioError(name, f"{path} has no effect: {inactive}")
        if path in POSITIVE:
            if not bool(jnp.all(jnp.asarray(value) > 0)):
                raise ScenarioError(
                    name, f"{path} must be > 0 to be tuned on a log scale, got {value}"
                )
            out.append(Tunable(path, "log", tuple(jnp.shape(value))))
        else:
            out.append(Tunable(path, "identity", tuple(jnp.shape(value))))
    paths = [t.path for t in out]
    if len(set(paths)) != len(paths):
        raise ScenarioError("params", "a parameter is named twice")
    return scenario, out


def initial_theta(scenario: Scenario, tunables: Sequence[Tunable]) -> dict[str, jax.Array]:
    """The unconstrained parameters of ``tunables`` at ``scenario``'s values (the inverse
    of :func:`apply_theta`): a log for a positive number, a Cholesky factor's log-diagonal
    and lower triangle for ``Q``, the value itself otherwise.

    Parameters
    ----------
    scenario
        The scenario the values are read from (as :func:`resolve_tunables` returns it, with
        a default ``Q`` made explicit).
    tunables
        The tunables, from :func:`resolve_tunables`.
    """
    _require_tunables(tunables)
    return {t.path: t.to_theta(jnp.asarray(_get(scenario, t.path), float)) for t in tunables}


def _require_tunables(tunables: Any) -> None:
    if isinstance(tunables, str) or not all(isinstance(t, Tunable) for t in tunables):
        raise ScenarioError(
            "tunables", f"must be Tunables from resolve_tunables, got {one_line(tunables, 120)}"
        )


def apply_theta(
    scenario: Scenario, tunables: Sequence[Tunable], theta: dict[str, jax.Array]
) -> Scenario:
    """The scenario with the tuned values put in. Traceable.

    Parameters
    ----------
    scenario
        The scenario the values go into.
    tunables
        The tunables, from :func:`resolve_tunables`.
    theta
        Unconstrained parameters by path, as :func:`initial_theta` gives them.
    """
    _require_tunables(tunables)
    if not isinstance(theta, dict) or not {t.path for t in tunables} <= set(theta):
        got = sorted(theta) if isinstance(theta, dict) else type(theta).__name__
        raise ScenarioError(
            "theta", f"must be a dict with the keys {[t.path for t in tunables]}, got {got}"
        )
    for t in tunables:
        scenario = _set(scenario, t.path, t.from_theta(theta[t.path]))
    return scenario


def parameter_values(tunables: Sequence[Tunable], theta: dict[str, jax.Array]) -> dict[str, Any]:
    """Plain values (floats or nested lists) for reports."""
    out = {}
    for t in tunables:
        v = np.asarray(t.from_theta(theta[t.path]))
        out[t.path] = float(v) if v.ndim == 0 else v.tolist()
    return out


# -- the objective ----------------------------------------------------------------------


#: :func:`auto_blocks` takes a divisor of the steps if it stores at most this much more
AUTO_BLOCKS_SLACK = 1.1


def auto_blocks(steps: int) -> int:
    """The number of ``"blocks"`` checkpoints that ``checkpoints="auto"`` takes.

    Memory is ``b + ceil(steps / b)`` carries for ``b`` blocks, least near
    ``sqrt(steps)``. A count that does not divide the steps leaves a shorter last
    block, which is a second copy of the step in the compiled program (measured: the
    ``F, G, k`` reverse gradient of the example compiles in 11-15 s with a divisor, 21 s
    without, at 3 s and 90 s). So this is the divisor of ``steps`` with the least
    memory, if that memory is within :data:`AUTO_BLOCKS_SLACK` of ``ceil(sqrt(steps))``
    blocks' (it is equal at 90 s and 900 s of the example), and ``ceil(sqrt(steps))``
    otherwise.

    Parameters
    ----------
    steps
        The number of sample steps (at least 1).

    Returns
    -------
    The number of blocks, between 1 and ``steps``.
    """
    b = math.ceil(math.sqrt(steps))
    cost = lambda n: n + -(-steps // n)
    divisors = [d for d in range(1, math.isqrt(steps) + 1) if steps % d == 0]
    best = min((q for d in divisors for q in (d, steps // d)), key=lambda n: (cost(n), n))
    return best if cost(best) <= AUTO_BLOCKS_SLACK * cost(b) else b


def _list_as_tuple(x: Any) -> Any:
    # static fields are hashed: a list (as resolve_tunables gives) becomes a tuple
    return tuple(x) if isinstance(x, list) else x


class Objective(eqx.Module):
    """What is minimised: the loss of the scenario, or a robust loss over a batch.

    A pytree: its arrays (the scenario's numbers) are traced, the rest is static, so
    objectives that differ only in numbers share one compiled gradient. Holding arrays,
    it is not hashable: compile it with ``eqx.filter_jit(objective)`` or pass it as an
    argument of the jitted function, not as ``jax.jit(objective)``.

    Parameters
    ----------
    scenario
        The scenario being tuned (with the tuned settings at their current values).
    tunables
        From :func:`resolve_tunables`.
    weights
        Loss weights.
    perturbations
        For a robust loss: the draws of the batch (as in :func:`nmp_jax.sweep`), random
        ones only (no grids or structural variants). A tuned setting may be drawn only
        around its value (``relative``, or ``normal`` without ``mean``): an absolute
        draw would replace it in every run and zero its gradient (an error naming it).
    batch
        Batch size of the robust loss (``0``: the scenario alone).
    robust
        ``"mean"`` or ``"cvar"`` over the batch (``"cvar"`` needs ``batch >= 1``).
    alpha
        The CVaR fraction.
    key
        Seed of the batch draws; training uses run indices ``0 .. batch - 1``.
    checkpoints
        Checkpoints of the reverse-mode pass: ``"auto"`` (default) takes
        :func:`auto_blocks` blocks, about the least memory the ``"blocks"`` scheme can
        give (``2 sqrt(steps)`` carries); an integer sets the number; ``None`` stores every
        step (fastest, memory linear in the horizon). Forward mode (:func:`gradient`,
        :func:`tune`) stores nothing and does not use them.
    checkpointing
        ``"blocks"`` or ``"treeverse"``: see :class:`SimulationConfig`.
    design
        The design (:func:`nmp_jax.design_of` of ``scenario``, ``checks=False``) that
        calling the objective uses; ``None`` (default): it designs the loop itself.
        :func:`value`, :func:`gradient` and :func:`tune` set it afresh from
        ``scenario`` (so a stale one cannot reach them), made once outside their
        compiled programs, when no tuned or perturbed setting feeds it; otherwise the
        design stays inside them, on the gradient path. Giving it when such a setting
        feeds it is an error: its derivative would be a silent zero.
    """

    scenario: Scenario
    tunables: tuple[Tunable, ...] = eqx.field(static=True, converter=_list_as_tuple)
    weights: LossWeights = eqx.field(default=LossWeights(), static=True)
    perturbations: tuple[Perturbation, ...] = eqx.field(
        default=(), static=True, converter=_list_as_tuple
    )
    batch: int = eqx.field(default=0, static=True)
    robust: Literal["mean", "cvar"] = eqx.field(default="mean", static=True)
    alpha: float = eqx.field(default=0.2, static=True)
    key: int = eqx.field(default=0, static=True)
    checkpoints: int | Literal["auto"] | None = eqx.field(default="auto", static=True)
    checkpointing: Literal["blocks", "treeverse"] = eqx.field(default="blocks", static=True)
    design: Design | None = None

    def __check_init__(self):
        require_instance("scenario", self.scenario, Scenario)
        for name, items, cls in (
            ("tunables", self.tunables, Tunable),
            ("perturbations", self.perturbations, Perturbation),
        ):
            if not (isinstance(items, tuple) and all(isinstance(x, cls) for x in items)):
                raise ScenarioError(
                    name, f"must be a tuple of {cls.__name__}, got {one_line(items, 120)}"
                )
        check_concrete(self.scenario)
        concrete = not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(self))
        if self.tunables and concrete:
            # what resolve_tunables refuses (a switched-off setting: a silent zero
            # gradient) is refused here too, for tunables made for another scenario
            _resolve_tunables(self.scenario, [t.path for t in self.tunables])
        require_int("batch", self.batch, 0, maximum=MAX_RUN_INDEX)
        require_seed("key", self.key)
        if not isinstance(self.weights, LossWeights):
            raise ScenarioError(
                "weights", f"must be a LossWeights, got {type(self.weights).__name__}"
            )
        if self.tunables:
            self._check_loss_reads_the_tunables()
        if self.robust not in ("mean", "cvar"):
            raise ScenarioError("robust", f"must be 'mean' or 'cvar', got {self.robust!r}")
        if self.robust == "cvar" and not self.batch:
            raise ScenarioError("robust", "'cvar' is a loss over a batch: set batch >= 1")
        if not (isinstance(self.alpha, numbers.Real) and 0 < self.alpha <= 1):
            raise ScenarioError("alpha", f"must be a number in (0, 1], got {self.alpha!r}")
        if self.batch:
            self._check_draws()
        if self.checkpoints != "auto":
            require_int("checkpoints", self.checkpoints, 1, optional=True)
        if self.checkpointing not in CHECKPOINTING:
            raise ScenarioError(
                "checkpointing", f"must be one of {CHECKPOINTING}, got {self.checkpointing!r}"
            )
        fed = self._feeds_design()
        if self.design is not None and fed is not None:
            raise ScenarioError(
                "design",
                f"is given, but {fed!r} feeds the design, whose derivative would then be "
                "a silent zero; leave `design` as None",
            )

    def _check_loss_reads_the_tunables(self):
        # what the loss terms cannot see has an exactly zero gradient
        w = self.weights
        if not any((w.ise, w.itae, w.effort, w.weight_norm)):
            raise ScenarioError(
                "weights",
                "ise, itae, effort and weight_norm are all 0: the loss is the divergence "
                "penalty alone, piecewise constant in the parameters (zero gradient almost "
                "everywhere); give one of them a weight",
            )
        paths = {t.path for t in self.tunables}
        net_off = not self.scenario.network.enabled
        others = sorted(paths - {"network.init_scale"})
        if net_off and not any((w.ise, w.itae, w.effort)) and others:
            # the weights then stay at M0, N0: the penalty moves with N0 alone
            raise ScenarioError(
                others[0],
                "has no effect: the network is off and the loss is the weight-norm penalty "
                "alone, which only N0 (init_scale) moves",
            )
        if "network.init_scale" in paths and net_off and not w.weight_norm:
            raise ScenarioError(
                "network.init_scale",
                "has no effect: the network is off, so N0 is read only by the weight-norm "
                "penalty, whose weight is 0",
            )

    def _feeds_design(self) -> str | None:
        """A tuned or perturbed setting that the design reads, or ``None``."""
        paths = [t.path for t in self.tunables]
        if self.batch:
            paths += [path for path, _ in make_plan(self.scenario, self.perturbations, 1).draws]
        return next((p for p in paths if touches_design(p)), None)

    def _check_draws(self):
        # a tuned setting that every run draws afresh has a zero gradient; grids and
        # structural variants would not spread over the batch's indices as in `sweep`
        _random_draws_only(self.perturbations, "a tuning batch")
        plan = make_plan(self.scenario, self.perturbations, self.batch)
        std = self.scenario.disturbance.noise_std
        no_noise = std is None or (not isinstance(std, jax.core.Tracer) and not np.any(std))
        tuned = {t.path for t in self.tunables}
        # a draw of zero spread (relative = 0, std = 0, low = high) draws nothing; a
        # tuned setting's value is not known here (tuning moves it, off zero too)
        varies = any(
            draw_varies(p, None if path in tuned else _get(self.scenario, path))
            for path, p in plan.draws
        )
        if self.batch > 1 and not varies and no_noise:
            raise ScenarioError(
                "batch",
                f"is {self.batch}, but no perturbation varies between runs (none is "
                "given, or each has a zero spread) and the scenario has no measurement "
                "noise, so every run would be the same; give perturbations that vary "
                "(or noise), or set batch to 0",
            )
        for path, p in plan.draws:
            absolute = (p.kind == "uniform" and p.relative is None) or p.mean is not None
            if path in tuned and absolute:
                raise ScenarioError(
                    path,
                    f"is tuned, but the perturbation {p.path!r} draws it afresh in every "
                    "run, so its gradient would be zero; drop that perturbation or make it "
                    "relative",
                )

    def _config(self):
        sim = self.scenario.simulation
        K = sim.num_samples(self.scenario.sample_period)
        ck = auto_blocks(K) if self.checkpoints == "auto" else self.checkpoints
        if sim.differentiation == "forward":
            ck = None  # forward mode stores nothing (see _for_mode)
        return dataclasses.replace(
            sim, save_every=K, checkpoints=ck, checkpointing=self.checkpointing
        )

    def run_loss(self, scenario: Scenario) -> jax.Array:
        design = self.design
        ok = True
        if design is None:  # designed here (a tuned or drawn setting feeds it), with
            # the conditions nj.run refuses (booleans: no gradient flows through them)
            design, ok = design_passing(scenario)
        r = simulate(build(scenario, checks=False, design=design), self._config())
        loss = weighted_loss(
            loss_terms(r, scenario.sample_period, scenario.simulation.t1), self.weights
        )
        # a run whose design fails them is not a run of the method: it counts as one that
        # diverged at once (the sweep's status design_failed)
        return jnp.where(ok, loss, self.weights.divergence)

    def _batch_run(self) -> Callable[[dict[str, jax.Array], jax.Array], jax.Array]:
        """``one(theta, i)``: the loss of run ``i`` of the robust loss's batch."""
        plan = make_plan(self.scenario, self.perturbations, self.batch)
        key = jax.random.PRNGKey(self.key)

        def one(th, i):
            sc = apply_theta(self.scenario, self.tunables, th)
            return self.run_loss(perturbed(sc, plan, i, key)[0])

        return one

    def _aggregate(self, losses: jax.Array) -> jax.Array:
        """The robust loss of the batch's ``losses``: their mean or CVaR."""
        return jnp.mean(losses) if self.robust == "mean" else cvar(losses, self.alpha)

    def _batch_losses(self, theta: dict[str, jax.Array], runs: jax.Array) -> jax.Array:
        """The losses of the batch's runs ``runs`` (indices)."""
        # theta is given a batch axis, so that reverse mode sums its cotangent over the
        # batch once, after the scan, rather than at every step inside it
        b = lambda a: jnp.broadcast_to(a, (runs.shape[0], *jnp.shape(a)))
        return jax.vmap(self._batch_run())(jax.tree_util.tree_map(b, theta), runs)

    def __call__(self, theta: dict[str, jax.Array]) -> jax.Array:
        if not self.batch:
            return self.run_loss(apply_theta(self.scenario, self.tunables, theta))
        return self._aggregate(self._batch_losses(theta, jnp.arange(self.batch)))


def value(objective: Objective, theta: dict[str, jax.Array]) -> jax.Array:
    """The objective at ``theta``, jit-compiled (shared by objectives of one structure).

    Parameters
    ----------
    objective
        The objective; its design is made afresh from its scenario.
    theta
        Unconstrained parameters by path (:func:`initial_theta`).
    """
    require_instance("objective", objective, Objective)
    _check_theta(objective, theta)
    return _value(_designed(objective), theta)


@strongly_typed
@eqx.filter_jit
def _value(objective: Objective, theta: dict[str, jax.Array]) -> jax.Array:
    return objective(theta)


def _designed(objective: Objective) -> Objective:
    """``objective`` with the design of its scenario made now, by its own compiled
    program (one compile per design structure), if no tuned or perturbed setting feeds
    it: the programs of the loss and its gradient then take it as an input instead of
    compiling it in. Made afresh even if one is given, which may be stale (a
    ``dataclasses.replace`` of the scenario keeps it)."""
    design, verdicts = _design_verdicts(objective.scenario)
    raise_failed_checks(objective.scenario, verdicts)  # at the scenario's own values
    if objective._feeds_design() is not None:
        return objective
    # tree_at, not replace: the objective is checked already (its __check_init__)
    return eqx.tree_at(lambda o: o.design, objective, design, is_leaf=lambda x: x is None)


#: how :func:`gradient` and :func:`tune` differentiate
MODES = ("reverse", "forward", "auto")
#: ``mode="auto"`` differentiates in forward mode up to this many tuned scalars. Measured
#: (F, G, k, batch 64, one pool thread): forward mode 4.5-4.6x the forward pass, reverse
#: 7.2x (``auto`` blocks, 20 s); each more tangent costs about 1.2 forward passes
FORWARD_MAX_SCALARS = 4


def _treeverse(objective: Objective) -> bool:
    return objective.checkpoints is not None and objective.checkpointing == "treeverse"


def _no_forward_mode(objective: Objective) -> str | None:
    """Why forward mode cannot differentiate ``objective`` (``None``: it can). Forward
    mode runs on the lowered fixed-step path (and Euler's); diffrax's own loops, its
    step and the implicit solvers' root finders are ``custom_vjp`` functions, which have
    no forward-mode rule."""
    sim = objective.scenario.simulation
    if _treeverse(objective):
        return (
            "forward mode needs `checkpoints=None` or `checkpointing='blocks'` in the "
            "Objective (treeverse has no forward-mode rule)"
        )
    if sim.adaptive:
        return "forward mode needs fixed steps: `simulation.adaptive` is true (diffrax's adaptive loop has no forward-mode rule)"
    if sim.solver in IMPLICIT_SOLVERS:
        return f"forward mode needs an explicit solver: `simulation.solver` is {sim.solver!r} (its root finder has no forward-mode rule)"
    if sim.stepper == "diffrax" and sim.solver != "euler":
        return "forward mode needs `simulation.stepper = 'unrolled'` (diffrax's own Runge-Kutta step has no forward-mode rule)"
    return None


def resolve_mode(
    objective: Objective, mode: Literal["reverse", "forward", "auto"]
) -> Literal["reverse", "forward"]:
    """The differentiation mode that ``mode`` stands for.

    Parameters
    ----------
    objective
        The :class:`Objective` to differentiate.
    mode
        ``"reverse"`` or ``"forward"`` (returned as they are), or ``"auto"``: forward
        mode for at most :data:`FORWARD_MAX_SCALARS` tuned scalars, unless the
        objective cannot be differentiated in forward mode (treeverse checkpointing,
        adaptive steps, an implicit solver or the ``"diffrax"`` stepper: they have no
        forward-mode rule); reverse mode otherwise. ``"auto"`` does not look at the
        checkpoints, which forward mode does not use.

    Returns
    -------
    ``"reverse"`` or ``"forward"``.

    Raises
    ------
    ValueError
        If ``mode`` is none of :data:`MODES` (the message names ``mode``).
    """
    if mode not in MODES:
        raise ValueError(f"`mode` must be one of {MODES}, got {mode!r}")
    if mode != "auto":
        return mode
    n = sum(t.size for t in objective.tunables)
    few = n <= FORWARD_MAX_SCALARS
    return "forward" if few and _no_forward_mode(objective) is None else "reverse"


def _for_mode(objective: Objective, mode: str) -> Objective:
    """``objective`` as ``mode`` (resolved) differentiates it: forward mode stores
    nothing, so it drops the checkpoints, and its simulation takes the forward-mode
    form (``SimulationConfig.differentiation``)."""
    if mode == "reverse":
        return objective
    why = _no_forward_mode(objective)
    if why is not None:
        raise ValueError(f"`mode`: {why}; use mode='reverse'")
    sc = objective.scenario
    sim = dataclasses.replace(sc.simulation, differentiation="forward")
    # tree_at, not replace: the objective is checked already (its __check_init__)
    return eqx.tree_at(lambda o: o.scenario, objective, dataclasses.replace(sc, simulation=sim))


def _value_and_grad(objective: Objective, theta: dict[str, jax.Array], mode: str):
    if not objective.batch:
        if mode == "reverse":
            return jax.value_and_grad(lambda th: objective(th))(theta)
        flat, unravel = jax.flatten_util.ravel_pytree(theta)
        jac, loss = jax.jacfwd(_with_aux(lambda v: objective(unravel(v))), has_aux=True)(flat)
        return loss, unravel(jac)
    runs = jnp.arange(objective.batch)
    k = cvar_count(objective.batch, objective.alpha)
    if objective.robust == "mean" or 4 * k > 3 * objective.batch:
        # (a CVaR's tail of most of the batch: the forward pass below would cost more
        # than the runs it spares, a run's gradient costing about 5 forward passes)
        return _runs_value_and_grad(objective, theta, mode, runs, objective._aggregate)
    # CVaR: its gradient is the mean of the worst runs' gradients (the tail, where that
    # is unique), so the batch runs forward once and only the k runs of the tail are
    # differentiated. `argsort` is stable, as is the permutation that differentiates
    # `jnp.sort` in `cvar`, so ties pick the same runs.
    losses = objective._batch_losses(theta, runs)  # as objective(theta)
    _, g = _runs_value_and_grad(objective, theta, mode, jnp.argsort(losses)[-k:], jnp.mean)
    return objective._aggregate(losses), g


def _with_aux(f):
    # the loss as jacfwd's aux: the primal is computed once, beside the tangents (a
    # separate objective(theta) was not merged by XLA: 5.4x instead of 4.5x forward)
    def g(*args):
        loss = f(*args)
        return loss, loss

    return g


def _runs_value_and_grad(objective: Objective, theta, mode: str, runs, aggregate):
    """``aggregate`` of the losses of the batch's ``runs`` (indices), and its gradient."""
    if mode == "reverse":
        return jax.value_and_grad(lambda th: aggregate(objective._batch_losses(th, runs)))(theta)
    one = objective._batch_run()
    # each run's tangents (its Jacobian), then the chain rule through the aggregate. The
    # tangent axis then sits inside the batch axis, so the products keep it there
    # without transposes (measured: 1.05-1.07x faster at 64)
    flat, unravel = jax.flatten_util.ravel_pytree(theta)
    per_run = _with_aux(lambda v, i: one(unravel(v), i))
    jacs, losses = jax.vmap(lambda i: jax.jacfwd(per_run, has_aux=True)(flat, i))(runs)
    loss, pullback = jax.vjp(aggregate, losses)
    (weights,) = pullback(jnp.ones_like(loss))
    return loss, unravel(weights @ jacs)


_gradient = strongly_typed(eqx.filter_jit(_value_and_grad))


def gradient(
    objective: Objective,
    theta: dict[str, jax.Array],
    *,
    mode: Literal["reverse", "forward", "auto"] = "reverse",
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """``(loss, d loss / d theta)``, jit-compiled.

    Parameters
    ----------
    objective
        The :class:`Objective`.
    theta
        The tuned parameters (:func:`initial_theta`).
    mode
        ``"reverse"`` (default): one backward pass whatever the number of parameters,
        memory set by the objective's checkpoints. ``"forward"``: one tangent per
        scalar in ``theta``, carried beside the simulation, so its memory does not grow
        with the horizon and the checkpoints are not used (treeverse checkpointing has
        no forward-mode rule: an error). Faster for a handful of parameters (``F, G,
        k``, 90 s: see the README's benchmarks). ``"auto"``: :func:`resolve_mode`.
        Over a CVaR, either mode runs the batch forward once and differentiates only
        its tail, the worst ``ceil(alpha batch)`` runs, whose gradients' mean is the
        CVaR's gradient wherever that tail is unique (for a tail of more than 3/4 of
        the batch, every run is differentiated instead).

    Returns
    -------
    The loss (a scalar) and its gradient, a dict shaped like ``theta``.
    """
    _require_tuned(objective)
    _check_theta(objective, theta)
    mode = resolve_mode(objective, mode)
    return _gradient(_for_mode(_designed(objective), mode), theta, mode)


def _require_tuned(objective: Any) -> None:
    require_instance("objective", objective, Objective)
    if not objective.tunables:
        raise ScenarioError("tunables", "the objective tunes nothing: there is no gradient to take")


def _check_theta(objective: Objective, theta: Any) -> None:
    """``theta``'s keys and shapes those of ``objective``'s tunables, its concrete
    numbers finite (a NaN would reach the divergence penalty, a finite loss with a zero
    gradient)."""
    expected = sorted(t.path for t in objective.tunables)
    if not isinstance(theta, dict) or sorted(theta) != expected:
        got = sorted(theta) if isinstance(theta, dict) else type(theta).__name__
        raise ValueError(f"`theta` must be a dict with the keys {expected}, got {got}")
    for t in objective.tunables:
        v = theta[t.path]
        shape = jnp.shape(v) if eqx.is_array_like(v) and not isinstance(v, str) else None
        want = (t.size,) if t.transform == "cholesky" else t.shape  # as to_theta gives
        if shape != want:
            raise ValueError(f"`theta[{t.path!r}]` must have shape {want}, got {shape!r}")
        if not jnp.issubdtype(jnp.result_type(v), jnp.floating):
            raise ValueError(f"`theta[{t.path!r}]` must hold floats, got {jnp.result_type(v)}")
        if isinstance(v, jax.core.Tracer):
            continue
        if not np.all(np.isfinite(np.asarray(v))):
            raise ValueError(f"`theta[{t.path!r}]` must be finite, got {v}")
        if not np.all(np.isfinite(np.asarray(t.from_theta(jnp.asarray(v))))):
            # exp(710) is inf: the setting itself would not be finite
            raise ValueError(
                f"`theta[{t.path!r}]` = {one_line(np.asarray(v).tolist(), 60)} makes {t.path} "
                "non-finite (its exp overflows)"
            )


def _fingerprint(objective: Objective) -> dict[str, str]:
    """What fixes the loss of ``objective`` (not how it is differentiated), as strings:
    a resumed run must minimise the same loss."""
    digest = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(objective.scenario):
        digest.update(np.asarray(leaf).tobytes())
    out = {
        "scenario": digest.hexdigest(),
        "simulation": repr(objective.scenario.simulation),
        "weights": repr(objective.weights),
        "batch": repr(objective.batch),
    }
    if objective.batch:  # without a batch, the draws do not enter the loss
        for name in ("perturbations", "robust", "alpha", "key"):
            out[name] = repr(getattr(objective, name))
        if draws_changed(objective.scenario, objective.perturbations):
            out["draws"] = "2"  # drawn otherwise since session 22 (draws_changed)
    return out


def sensitivity(objective: Objective, theta: dict[str, jax.Array]) -> dict[str, float]:
    """``|d loss / d theta|`` per parameter: the Euclidean norm of its ``theta``'s
    gradient. For a log-scaled parameter that is the change of the loss per relative
    change of the parameter; for one tuned as it is (``bias``, ``plant.*``), per unit
    change; for a matrix tuned through its Cholesky factor (``Q``, ``lqr_Q``), the norm
    over the factor's entries (the diagonal's logs), so not comparable entry for entry
    with the scalars. Ranks what matters most.

    Parameters
    ----------
    objective
        The objective differentiated (reverse mode).
    theta
        Where: unconstrained parameters by path (:func:`initial_theta`).
    """
    _, g = gradient(objective, theta)
    return {k: float(jnp.linalg.norm(v)) for k, v in g.items()}


def sensitivity_objective(objective: Objective) -> tuple[Objective, list[str]]:
    """``objective`` with every short-named parameter (:data:`ALIASES`, but the command
    amplitude) that has a gradient in it tuned at once, for :func:`sensitivity`, and
    those names. Left out is what its own checks refuse: a setting the scenario does not
    use, or one that its batch draws afresh in every run.

    Parameters
    ----------
    objective
        The objective whose loss is differentiated (its batch and weights are kept).
    """
    names = []
    for name in (a for a in ALIASES if a != "amplitude"):
        try:
            sc, tun = resolve_tunables(objective.scenario, [name])
            dataclasses.replace(objective, scenario=sc, tunables=tuple(tun))
        except ScenarioError:
            continue
        names.append(name)
    sc, tun = resolve_tunables(objective.scenario, names)
    return dataclasses.replace(objective, scenario=sc, tunables=tuple(tun)), names


# -- the optimiser loop -----------------------------------------------------------------


def _tune_step(objective, optimizer, theta, opt_state, mode, takes_loss):
    # the gradient is :func:`gradient`'s own compiled program (one compile serves both),
    # the update a program of its own
    loss, g = _gradient(objective, theta, mode)
    if takes_loss:
        return (*_update_given_loss(optimizer, objective, theta, opt_state, g, loss), loss)
    return (*_update(optimizer, theta, opt_state, g), loss)


def _takes_loss(optimizer, theta, opt_state) -> bool:
    """Whether ``optimizer.update`` needs the loss (``value``, ``grad``, ``value_fn``:
    optax's line searches, ``reduce_on_plateau``); without it, its trace is a
    ``TypeError`` naming the missing argument."""
    try:
        jax.eval_shape(lambda: optimizer.update(theta, opt_state, theta))
    except TypeError:
        return True
    return False


def _optimizer_update(optimizer, g, state, theta, value, value_fn, **fn_kwargs):
    """``optimizer.update`` given the loss (``value``), its gradient (``grad``) and the
    loss as a function of ``theta`` (``value_fn``), as optax's line searches (L-BFGS)
    and ``reduce_on_plateau`` take them; a transformation that takes none ignores
    them (``optax.with_extra_args_support``)."""
    opt = optax.with_extra_args_support(optimizer)
    return opt.update(g, state, theta, value=value, grad=g, value_fn=value_fn, **fn_kwargs)


def _guarded(g):
    # a diverged run has a finite loss by construction; guard the update anyway, and
    # report the norm before the guard (a NaN shows in the history)
    norm = optax.tree.norm(g)
    return jax.tree_util.tree_map(lambda a: jnp.where(jnp.isfinite(a), a, 0.0), g), norm


@eqx.filter_jit
def _update(optimizer, theta, opt_state, g):
    g, norm = _guarded(g)
    updates, opt_state = optimizer.update(g, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state, norm


@eqx.filter_jit
def _update_given_loss(optimizer, objective, theta, opt_state, g, loss):
    # a line search evaluates `objective` (and differentiates it, by JAX's reverse
    # mode) inside this program
    g, norm = _guarded(g)
    updates, opt_state = _optimizer_update(optimizer, g, opt_state, theta, loss, objective)
    return optax.apply_updates(theta, updates), opt_state, norm


@dataclasses.dataclass
class TuneResult:
    """The final iterate (``scenario``, ``theta``), the best one seen (lowest training
    loss: ``best_scenario``, ``best_theta`` at step ``best_step``), the history, and the
    mode the steps differentiated in (``"reverse"`` or ``"forward"``).

    Parameters
    ----------
    scenario, theta
        The final iterate, as a scenario and as the tuned numbers.
    history
        ``"loss"``, ``"params"``, ``"grad_norm"`` and ``"wall_s"``: lists with one
        entry per step (as in ``history.json``).
    tunables
        What was tuned (from :func:`resolve_tunables`).
    best_theta, best_scenario, best_step
        The iterate with the lowest training loss, and its step.
    mode
        ``"reverse"`` or ``"forward"``: how the steps differentiated.
    """

    scenario: Scenario
    theta: dict[str, jax.Array]
    history: dict[str, list]
    tunables: tuple[Tunable, ...]
    best_theta: dict[str, jax.Array]
    best_scenario: Scenario
    best_step: int
    mode: Literal["reverse", "forward"] = "reverse"


#: how many updates :func:`_optimizer_probe` takes: a schedule that first differs later
#: (a warm-up longer than this, a decay that starts later) is not told apart
PROBE_UPDATES = 32


def _optimizer_probe(optimizer: optax.GradientTransformation, theta) -> np.ndarray:
    """The optimizer's first :data:`PROBE_UPDATES` updates of ``theta`` for a fixed
    sequence of gradients: what a resumed run compares, since an optax transformation
    (its learning rate, its schedule) cannot be inspected."""
    state = optimizer.init(theta)

    # the loss whose gradient is g everywhere (for a line search: the extra arguments)
    def linear(p, slope):
        leaves = jax.tree_util.tree_leaves
        return sum(jnp.vdot(a, b) for a, b in zip(leaves(slope), leaves(p), strict=True))

    def update(g, state, theta):
        return _optimizer_update(optimizer, g, state, theta, linear(theta, g), linear, slope=g)

    # an optimiser that takes the loss compiled (a line search's loops, eagerly: 26 s);
    # the others not: a schedule's float32 arithmetic rounds otherwise under jit (2e-7),
    # and the probes of folders written before session 23 must still match (at 1e-9)
    if _takes_loss(optimizer, theta, state):
        update = jax.jit(update)
    out = []
    for k in range(PROBE_UPDATES):
        # varying in sign and size, so that momentum and normalisation show too; the
        # first is 0.5, the whole probe of the files of session 21
        g = jax.tree_util.tree_map(lambda a, k=k: jnp.full_like(a, 0.5 * np.cos(1.7 * k)), theta)
        updates, state = update(g, state, theta)
        theta = optax.apply_updates(theta, updates)
        out += [np.ravel(np.asarray(u, float)) for u in jax.tree_util.tree_leaves(updates)]
    return np.concatenate(out)


def tune(
    objective: Objective,
    *,
    steps: int = 50,
    optimizer: optax.GradientTransformation | None = None,
    patience: int | None = 10,
    min_delta: float = 1e-6,
    out: str | Path | None = None,
    resume: bool = True,
    progress: bool = True,
    callback: Callable[[int, float], None] | None = None,
    mode: Literal["reverse", "forward", "auto"] = "auto",
) -> TuneResult:
    """Minimise ``objective`` with an optax optimiser.

    Each step runs two compiled programs: the gradient, the very program
    :func:`gradient` runs (so the two compile it once for an objective differentiated
    in one mode), and the optimiser's update.

    Parameters
    ----------
    objective
        The :class:`Objective`.
    steps
        Most optimiser steps.
    optimizer
        Any optax optimiser (default ``optax.adam(0.05)``).
    patience
        Stop after this many steps without an improvement of more than ``min_delta``
        (``None``: never stop early).
    min_delta
        See ``patience``.
    out
        Folder: ``state.npz`` (``theta``, the optimiser state, the tuned paths and the
        history, written atomically after every step, so a killed run continues) and a
        readable copy of the history, ``history.json``.
    resume
        Continue from ``out/state.npz`` if it is there.
    progress
        A tqdm bar showing the loss.
    callback
        Called as ``callback(step, loss)`` after every step.
    mode
        How each step differentiates: ``"reverse"``, ``"forward"`` or ``"auto"``
        (default: forward mode for at most :data:`FORWARD_MAX_SCALARS` tuned scalars,
        such as ``F, G, k``; see :func:`resolve_mode`), as in :func:`gradient`. The same
        steps whichever it is, to roundoff.

    Returns
    -------
    TuneResult
    """
    _require_tuned(objective)
    require_int("steps", steps, 1)
    require_int("patience", patience, 1, optional=True)
    if isinstance(min_delta, bool) or not (isinstance(min_delta, numbers.Real) and min_delta >= 0):
        raise ScenarioError("min_delta", f"must be a number >= 0, got {min_delta!r}")
    if callback is not None and not callable(callback):
        raise ScenarioError("callback", f"must be callable or None, got {callback!r}")
    requested, mode = mode, resolve_mode(objective, mode)
    optimizer = optax.adam(0.05) if optimizer is None else optimizer
    if not isinstance(optimizer, optax.GradientTransformation):
        raise ValueError(
            f"`optimizer` must be an optax GradientTransformation (e.g. optax.adam(0.05)), "
            f"got {type(optimizer).__name__}"
        )
    fingerprint = _fingerprint(objective)
    theta = initial_theta(objective.scenario, objective.tunables)
    opt_state = optimizer.init(theta)
    # saved with the state, and compared when it is resumed
    probe = None if out is None else _optimizer_probe(optimizer, theta)
    history: dict[str, list] = {"loss": [], "params": [], "grad_norm": [], "wall_s": []}
    start = 0
    paths = [t.path for t in objective.tunables]
    out = None if out is None else Path(out)
    if out is not None:
        if out.exists() and not out.is_dir():
            raise ScenarioError("out", f"{out} is a file; name a folder")
        out.mkdir(parents=True, exist_ok=True)
        state_file = out / "state.npz"
        if resume and state_file.exists():
            try:
                with np.load(state_file, allow_pickle=False) as f:
                    saved = json.loads(str(f["params"])) if "params" in f.files else None
                    if saved is not None and saved != paths:
                        raise ScenarioError(
                            "out",
                            f"{state_file} belongs to a run tuning {saved}, not {paths}; "
                            "resume with the same parameters, or start afresh (no resume, "
                            "or another folder)",
                        )
                    # a resumed run keeps its mode, so that it continues bit for bit (files
                    # from before the mode was saved: reverse, the only mode then)
                    saved_mode = str(f["mode"]) if "mode" in f.files else "reverse"
                    if saved_mode not in ("reverse", "forward"):
                        raise ScenarioError(
                            "out", f"{state_file} holds an unknown mode {saved_mode!r}"
                        )
                    if saved_mode != mode and requested != "auto":
                        raise ScenarioError(
                            "mode",
                            f"{state_file} was tuned in {saved_mode} mode, not {mode}; resume "
                            f"with mode {saved_mode!r} (or 'auto'), or start afresh",
                        )
                    mode = saved_mode
                    # files from before the objective was saved are not checked
                    saved_obj = json.loads(str(f["objective"])) if "objective" in f.files else {}
                    for name, v in saved_obj.items():
                        if fingerprint.get(name) != v:
                            raise ScenarioError(
                                name,
                                f"{state_file} was tuned with another {name} of the objective; "
                                "resume with the same scenario and objective, or start afresh",
                            )
                    # files from before the probe was saved are not checked
                    saved_probe = f["optimizer_probe"] if "optimizer_probe" in f.files else None
                    if saved_probe is not None and not np.allclose(
                        saved_probe, probe[: saved_probe.size], rtol=1e-9, atol=0
                    ):
                        raise ScenarioError(
                            "optimizer",
                            f"{state_file} was tuned with another optimizer (or learning "
                            "rate); resume with the same one, or start afresh",
                        )
                    flat = [jnp.asarray(f[f"leaf_{i}"]) for i in range(int(f["n_leaves"]))]
                    start = int(f["step"])
                    # the history travels in the same atomic file as theta, so a kill between
                    # two writes cannot leave them a step apart (older files: history.json)
                    if "history" in f.files:
                        history = json.loads(str(f["history"]))
                    else:
                        history = json.loads((out / "history.json").read_text())
            except ScenarioError:
                raise
            except (KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as e:
                # not a state this function wrote (another command's file, a truncation)
                raise ScenarioError(
                    "out",
                    f"{state_file} cannot be read as a tuning state ({type(e).__name__}: "
                    f"{one_line(str(e), 80)}); start afresh (no resume, or another folder)",
                ) from None
            treedef = jax.tree_util.tree_structure((theta, opt_state))
            if treedef.num_leaves != len(flat):
                raise ScenarioError(
                    "out", f"{state_file} was written by another optimiser; start afresh"
                )
            theta, opt_state = jax.tree_util.tree_unflatten(treedef, flat)
    grad_objective = _for_mode(_designed(objective), mode)

    takes_loss = _takes_loss(optimizer, theta, opt_state)

    def step(theta, opt_state):
        return _tune_step(grad_objective, optimizer, theta, opt_state, mode, takes_loss)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=start, desc="tune", unit="step")
    # replay the early-stopping rule over a resumed history: the same state as unbroken
    best, best_step, since_best = math.inf, 0, 0
    for i, loss in enumerate(history["loss"]):
        since_best = 0 if loss < best - min_delta else since_best + 1
        if loss < best:
            best, best_step = loss, i
    stopped = patience is not None and since_best >= patience
    best_theta = None
    t0 = time.perf_counter()
    for i in range(start, start if stopped else steps):
        new_theta, new_opt_state, gnorm, loss = step(theta, opt_state)
        loss = float(loss)
        theta_before = theta
        # the loss belongs to theta (before the update)
        history["loss"].append(loss)
        history["params"].append(parameter_values(objective.tunables, theta))
        history["grad_norm"].append(float(gnorm))
        history["wall_s"].append(round(time.perf_counter() - t0, 3))
        # theta, and the settings it maps to (exp(710) is inf), finite
        new_values = parameter_values(objective.tunables, new_theta)
        if not all(np.all(np.isfinite(v)) for v in (*new_theta.values(), *new_values.values())):
            if bar is not None:
                bar.close()
            raise ScenarioError(
                "optimizer",
                f"step {i} made the tuned settings non-finite ({new_values}): "
                "a NaN, infinite or too large learning rate?",
            )
        theta, opt_state = new_theta, new_opt_state
        if out is not None:
            leaves = jax.tree_util.tree_leaves((theta, opt_state))
            np.savez(
                out / "state.tmp.npz",
                step=i + 1,
                n_leaves=len(leaves),
                history=np.asarray(json.dumps(history)),
                params=np.asarray(json.dumps(paths)),
                mode=np.asarray(mode),
                objective=np.asarray(json.dumps(fingerprint)),
                optimizer_probe=probe,
                **{f"leaf_{j}": np.asarray(v) for j, v in enumerate(leaves)},
            )
            (out / "state.tmp.npz").replace(out / "state.npz")
            # JSON has no inf or NaN: a non-finite number (a step that overflowed) is null
            (out / "history.json").write_text(
                json.dumps(finite_or_none(history), indent=1, allow_nan=False)
            )
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.5g}")
        if callback is not None:
            callback(i, loss)
        # early stopping counts steps without an improvement of more than min_delta
        since_best = 0 if loss < best - min_delta else since_best + 1
        if loss < best:
            best, best_step, best_theta = loss, i, theta_before
        if patience is not None and since_best >= patience:
            break
    if bar is not None:
        bar.close()
    tuned = apply_theta(objective.scenario, objective.tunables, theta)
    if best_theta is None and history["params"]:  # resumed past the best: rebuild it
        best_theta = {
            t.path: t.to_theta(jnp.asarray(history["params"][best_step][t.path], float))
            for t in objective.tunables
        }
    elif best_theta is None:  # no step taken
        best_theta = theta
    return TuneResult(
        scenario=tuned,
        theta=theta,
        history=history,
        tunables=tuple(objective.tunables),
        best_theta=best_theta,
        best_scenario=apply_theta(objective.scenario, objective.tunables, best_theta),
        best_step=best_step,
        mode=mode,
    )


# -- honest evaluation ------------------------------------------------------------------


def _random_draws_only(perturbations: Sequence[Perturbation], what: str) -> None:
    """Refuse grids and structural variants, which a batch of ``n`` draws (indexed
    ``0 .. n - 1``, paired by index) cannot hold: they multiply the runs."""
    for p in perturbations:
        if p.kind in ("grid", "structural"):
            raise ScenarioError(
                f"perturbation {p.path!r}",
                f"{what} takes random draws (uniform, normal), not {p.kind}; "
                "use nmp-jax sweep for grids and structural variants",
            )


def evaluate_heldout(
    default: Scenario,
    tuned: Scenario,
    perturbations: Sequence[Perturbation],
    n: int,
    *,
    key: int = 0,
    first_index: int,
    training_indices: Sequence[int],
    chunk_size: int = 256,
) -> dict[str, Any]:
    """Compare the tuned and the default scenario on held-out draws.

    Both are run (with the NN) on the same draws ``first_index .. first_index + n - 1``,
    which must be disjoint from ``training_indices``; the result reports the RMS error,
    bounded-run rate and the paired improvement.

    Parameters
    ----------
    default, tuned
        The two scenarios compared.
    perturbations
        What each draw perturbs (as in :func:`sweep`, random draws only: a grid or a
        structural variant is a :class:`ScenarioError`).
    n
        Number of held-out draws.
    key
        Seed of the draws; the training draws must have used the same seed for
        ``training_indices`` to mean anything.
    first_index
        Index of the first held-out draw in the seed's sequence.
    training_indices
        The draws the tuning trained on (``range(objective.batch)``; ``()`` for an
        objective of one scenario); an overlap is a ``ValueError``. Required, so that
        the held-out draws are checked against them (before session 23 it defaulted
        to ``()``, which checked nothing).
    chunk_size
        Runs per ``vmap`` chunk.
    """
    from ._sweep import perturbation_list, sweep, wilson_interval

    perturbations = perturbation_list(perturbations)
    _random_draws_only(perturbations, "a held-out evaluation")
    held = set(range(first_index, first_index + n))
    overlap = held & set(int(i) for i in training_indices)
    if overlap:
        raise ValueError(f"held-out draws overlap the training draws: {sorted(overlap)[:5]}")
    res = {
        name: sweep(
            sc,
            perturbations,
            n,
            key,
            chunk_size=chunk_size,
            progress=False,
            first_index=first_index,
        )
        for name, sc in (("default", default), ("tuned", tuned))
    }
    # paired by run index: the same draws, though a draw relative to a tuned setting
    # (network.F +/- 10 %) takes other values around the tuned value
    if not np.array_equal(res["default"].runs["index"], res["tuned"].runs["index"]):
        raise RuntimeError("the held-out runs of the two scenarios are not paired")
    out: dict[str, Any] = {"n": n, "draw_indices": [first_index, first_index + n - 1]}
    ok = {}
    for name, r in res.items():
        status = r.runs["nn_status"]
        ok[name] = status == Status.FINISHED
        rms = r.runs["nn_rms_error"][ok[name]]
        nb = int(ok[name].sum())
        out[name] = {
            "bounded": nb,
            "design_failed": int((status == Status.DESIGN_FAILED).sum()),
            "bounded_rate": nb / n,
            "bounded_rate_ci95": list(wilson_interval(nb, n)),
            "rms_error_median": float(np.median(rms)) if rms.size else None,
            "rms_error_mean": float(np.mean(rms)) if rms.size else None,
        }
    both = ok["default"] & ok["tuned"]
    rd, rt = res["default"].runs["nn_rms_error"][both], res["tuned"].runs["nn_rms_error"][both]
    # relative to the default's error: undefined where it is 0 (left out, as in the
    # sweep's summary)
    rel = (rd - rt) / np.where(rd > 0, rd, np.nan)
    rel = rel[np.isfinite(rel)]
    out["paired"] = {
        "both_bounded": int(both.sum()),
        "tuned_better_fraction": float(np.mean(rt < rd)) if both.any() else None,
        "relative_rms_improvement_median": float(np.median(rel)) if rel.size else None,
        "relative_rms_improvement_mean": float(np.mean(rel)) if rel.size else None,
    }
    return finite_or_none(out)
