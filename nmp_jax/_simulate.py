"""One simulation: a ``lax.scan`` over sample intervals, a diffrax solver inside each.

Semantics (fixed; see README "Semantics"):

- At ``t_k = k Ts`` the sampler stores ``(u(t_k^-), y(t_k))`` and assembles ``eta_k``.
- Over ``[t_k, t_k+1)`` the continuous states are advanced by the solver with ``eta_k``
  held; ``yc(t)`` is evaluated at the solver's own stage times, a stage at a step's end
  taking the left limits of the time-switched inputs (:mod:`._command`).
- Fixed steps of ``Ts / substeps`` by default; with ``adaptive`` a PID step-size
  controller runs inside each interval (``diffrax.diffeqsolve``).
- After every interval the state is checked: non-finite or past ``divergence_bound``
  marks the run diverged at that time; the state is then frozen and every later sample
  of the result is NaN, and ``status`` says so.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._closed_loop import ETA_NAME, ClosedLoop, LoopState, Signals
from ._fields import require_instance, static_problem, strongly_typed
from ._lowered import lower
from ._sharding import auto_axes_when_explicit
from ._solvers import (
    ADAPTIVE_SOLVERS,
    SOLVERS,
    explicit_rk_step,
    make_solver,
    stage_nodes,
    tableau_of,
)


class Status(enum.IntEnum):
    """How a run ended. ``DESIGN_FAILED`` is a sweep's: a run whose drawn settings give a
    design that fails a condition of :meth:`~nmp_jax.Design.checks` (it still runs, as
    the batch does, but it is not a run of the method and is not counted as bounded)."""

    FINISHED = 0
    DIVERGED = 1
    SOLVER_FAILURE = 2
    DESIGN_FAILED = 3

    @property
    def label(self) -> str:
        return self.name.lower()


#: limits of :class:`SimulationConfig`
MAX_SUBSTEPS = 1000
#: the most sample periods ``K = t1 / Ts``: the K + 1 samples are counted in int32
MAX_SAMPLES = 2**31 - 2
#: the most steps an adaptive interval may take: a 64-bit count (and at most
#: 2**31 - 1 without jax_enable_x64, checked by `simulate`, as diffrax counts in JAX's
#: default integer)
MAX_STEPS = 2**63 - 1
#: the most samples a Result saves: a typo in t1 would otherwise exhaust memory
MAX_SAVED = 10**7
#: checkpointing schemes of :class:`SimulationConfig`
CHECKPOINTING = ("blocks", "treeverse")
#: SimulationConfig's static numbers and counts, checked as such (``static_problem``)
STATIC_KINDS = {
    "t1": "number", "rtol": "non-negative", "atol": "non-negative",
    "divergence_bound": "number",
    "substeps": "integer", "save_every": "integer", "max_steps": "integer", "adaptive": "bool",
}  # fmt: skip


class SimulationConfig(eqx.Module):
    """How to integrate: horizon, solver, step, divergence bound. All static.

    Parameters
    ----------
    t1
        Final time (s); a whole number of sample periods.
    solver
        A name from :data:`nmp_jax.SOLVERS` (default ``"rk4"``).
    substeps
        Solver steps per sample period (the step is ``Ts / substeps``; with
        ``adaptive``, the first step tried in each interval).
    adaptive
        Use an adaptive step (PID controller) inside each sample interval.
    rtol, atol
        Tolerances of the adaptive step, and of implicit solvers' root finder.
    max_steps
        Most solver steps per sample interval when ``adaptive``.
    divergence_bound
        A state entry beyond this magnitude counts as divergence.
    save_every
        Keep every ``save_every``-th sample in the result (down-sampling).
    stepper
        Fixed-step explicit solvers: ``"unrolled"`` (default) runs the solver's Butcher
        tableau with its stages unrolled on the lowered loop (:mod:`nmp_jax._lowered`:
        the linear parts as one matrix, ``N`` in rank-one coordinates over each
        interval); ``"diffrax"`` calls the solver's own ``step`` on the flat state with
        :meth:`ClosedLoop.vector_field` (the same numbers to roundoff, slower on CPU).
        Implicit solvers and adaptive steps always use ``"diffrax"``.
    checkpoints
        ``None``: plain ``lax.scan`` (reverse mode stores the carry of every step). An
        integer: reverse mode stores that many checkpoints instead; see
        ``checkpointing``.
    checkpointing
        How the ``checkpoints`` are used. ``"blocks"`` (default): the steps are split
        into ``checkpoints`` blocks; reverse mode stores the carry at each block's start
        and recomputes one block at a time, so each step is recomputed once (a gradient
        costs about one forward pass more than with ``None``) and memory is
        ``checkpoints + steps / checkpoints`` carries (least at ``sqrt(steps)``
        checkpoints). ``"treeverse"``: online treeverse checkpointing, memory of
        exactly ``checkpoints`` carries whatever the horizon, at the price of more
        recomputation and bookkeeping; not forward-mode differentiable.
    differentiation
        The mode of automatic differentiation the program is written for:
        ``"reverse"`` (default) or ``"forward"``. The numbers are the same, derivatives
        included; only the form of the derivative of ``N^T eta`` (16) on the default
        fixed-step (``"unrolled"``) path differs, the one XLA runs faster in that mode
        (batch 64, measured: either mode 1.1-1.25x slower in the other's form). The
        ``"diffrax"`` stepper and adaptive steps ignore it. :func:`nmp_jax.gradient` and
        :func:`nmp_jax.tune` set it for the mode they use.
    """

    t1: float = eqx.field(default=90.0, static=True)
    solver: str = eqx.field(default="rk4", static=True)
    substeps: int = eqx.field(default=1, static=True)
    adaptive: bool = eqx.field(default=False, static=True)
    rtol: float = eqx.field(default=1e-6, static=True)
    atol: float = eqx.field(default=1e-8, static=True)
    max_steps: int = eqx.field(default=4096, static=True)
    divergence_bound: float = eqx.field(default=1e6, static=True)
    save_every: int = eqx.field(default=1, static=True)
    stepper: str = eqx.field(default="unrolled", static=True)
    checkpoints: int | None = eqx.field(default=None, static=True)
    checkpointing: str = eqx.field(default="blocks", static=True)
    differentiation: str = eqx.field(default="reverse", static=True)

    def __check_init__(self):
        for name, kind in STATIC_KINDS.items():
            v = getattr(self, name)
            if name == "divergence_bound" and v == float("inf"):
                continue  # only a non-finite state is a divergence then
            if problem := static_problem(v, kind):
                raise ValueError(f"`{name}` {problem}.")
        if self.differentiation not in ("reverse", "forward"):
            raise ValueError(
                f"`differentiation` must be 'reverse' or 'forward', got {self.differentiation!r}."
            )
        if self.checkpointing not in CHECKPOINTING:
            raise ValueError(
                f"`checkpointing` must be one of {CHECKPOINTING}, got {self.checkpointing!r}."
            )
        if self.stepper not in ("unrolled", "diffrax"):
            raise ValueError(f"`stepper` must be 'unrolled' or 'diffrax', got {self.stepper!r}.")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown `solver` {self.solver!r}; choose one of {SOLVERS}.")
        if self.adaptive and self.solver not in ADAPTIVE_SOLVERS:
            raise ValueError(
                f"`solver` {self.solver!r} has no error estimate; with `adaptive = true` "
                f"choose one of {ADAPTIVE_SOLVERS}."
            )
        if self.substeps > MAX_SUBSTEPS:
            raise ValueError(
                f"`substeps` must be at most {MAX_SUBSTEPS}, got {self.substeps}; for finer "
                "steps use `adaptive = true`."
            )
        if self.max_steps > MAX_STEPS:
            raise ValueError(f"`max_steps` must be at most {MAX_STEPS:,}, got {self.max_steps}.")
        if self.checkpoints is not None and (
            isinstance(self.checkpoints, bool)
            or not isinstance(self.checkpoints, int)
            or self.checkpoints < 1
        ):
            raise ValueError(
                f"`checkpoints` must be None or a positive integer, got {self.checkpoints!r}."
            )

    def num_samples(self, sample_period: float) -> int:
        """``K = t1 / Ts``, checked to be a whole number."""
        ratio = self.t1 / sample_period
        if not ratio <= MAX_SAMPLES:  # also inf (a tiny sample period) and NaN
            raise ValueError(
                f"`t1`={self.t1} is {ratio:.3g} sample periods, more than {MAX_SAMPLES} "
                "(sample indices are 32-bit)."
            )
        K = round(ratio)
        if K < 1 or abs(K * sample_period - self.t1) > 1e-9 * max(1.0, self.t1):
            raise ValueError(
                f"`t1`={self.t1} is not a whole number of sample periods "
                f"(`sample_period`={sample_period})."
            )
        if K % self.save_every:
            raise ValueError(
                f"`save_every`={self.save_every} must divide the number of samples {K}."
            )
        return K

    def check_run(self, sample_period: float) -> int:
        """:meth:`num_samples`, also checked for what :func:`simulate` stores and counts.

        Raises ``ValueError`` opening with the offending field in backticks.
        """
        K = self.num_samples(sample_period)
        S = self.save_every
        if K // S > MAX_SAVED:
            # a saved sample of the example is 25 float64 numbers: 10^7 of them are 2 GB
            raise ValueError(
                f"`save_every`={S} saves {K // S} of the {K} samples, more than {MAX_SAVED} "
                "(about 200 bytes each); raise it (the statistics still cover every sample)."
            )
        most = int(jnp.iinfo(jnp.asarray(0).dtype).max)  # int32 without jax_enable_x64
        if self.adaptive and self.max_steps > most:
            raise ValueError(
                f"`max_steps`={self.max_steps} is more than {most:,}, the largest step count "
                "of JAX's default integer here (int32 without jax_enable_x64)."
            )
        return K


class RunningMetrics(eqx.Module):
    """Statistics accumulated at *every* sample instant while the run is alive, so they
    do not depend on ``save_every`` and need no stored trajectory.

    Parameters
    ----------
    count
        The samples accumulated.
    sum_e2, sum_t_abs_e
        The sums of ``(y_ref - y)^2`` and of ``t |y_ref - y|`` (ISE, ITAE).
    sum_u2
        The sum of ``u^2`` (control effort).
    max_abs_e, max_abs_u, max_abs_u_nn
        The largest ``|y_ref - y|``, ``|u|`` and ``|u_NN|``.
    """

    count: Array
    sum_e2: Array
    sum_t_abs_e: Array
    sum_u2: Array
    max_abs_e: Array
    max_abs_u: Array
    max_abs_u_nn: Array

    @classmethod
    def zeros(cls, dtype) -> RunningMetrics:
        z = jnp.zeros((), dtype)
        return cls(jnp.zeros((), jnp.int32), z, z, z, z, z, z)

    def update(self, alive: Array, t: Array, e: Array, u: Array, u_nn: Array) -> RunningMetrics:
        # a sample whose signals are not finite (a NaN reaching a traced input) is not
        # counted: the statistics stay those of the finite part
        alive = alive & jnp.isfinite(e) & jnp.isfinite(u) & jnp.isfinite(u_nn)
        w = jnp.where(alive, 1.0, 0.0).astype(e.dtype)
        ae = jnp.where(alive, jnp.abs(e), 0.0)
        return RunningMetrics(
            count=self.count + alive.astype(jnp.int32),
            sum_e2=self.sum_e2 + w * ae**2,
            sum_t_abs_e=self.sum_t_abs_e + w * t * ae,
            sum_u2=self.sum_u2 + w * jnp.where(alive, u, 0.0) ** 2,
            max_abs_e=jnp.maximum(self.max_abs_e, ae),
            max_abs_u=jnp.maximum(self.max_abs_u, jnp.where(alive, jnp.abs(u), 0.0)),
            max_abs_u_nn=jnp.maximum(self.max_abs_u_nn, jnp.where(alive, jnp.abs(u_nn), 0.0)),
        )


class Result(eqx.Module):
    """A simulated run: named arrays sampled at ``t`` (every ``save_every`` samples).

    Signals at a sample instant are right-continuous: taken just after the sample
    update, with the new ``eta`` held. After a divergence every entry is NaN; ``status``
    and ``t_diverged`` say when it happened. ``metrics`` are accumulated over every
    sample instant up to the divergence (if any). Batched runs (``vmap``) carry a
    leading batch axis on every field.

    Parameters
    ----------
    t
        The sample instants saved.
    y, y_meas, y_ref, yc
        The plant output, its measurement (with noise), the reference model's output and
        the command.
    u, u_plant, u_nn, u_dc
        The controller's output, the plant's input (disturbed, saturated), the network's
        and the compensator's outputs.
    delta1, delta2
        The modelling errors (11) and (9) of the plant in force, at the input it gets
        (``u_plant``): an input disturbance or saturation is not part of ``delta1``, so
        under an input step ``u_nn`` learns ``delta1`` plus the step.
    E, E_hat
        The true error (18) and the observer's estimate (21).
    norm_M, norm_N
        The weights' norms (Frobenius for ``N``).
    M_final, N_final
        The weights at the end (at the divergence, if the run diverged).
    status
        A :class:`Status` code; ``status_name`` gives its name.
    t_diverged
        When the run diverged or its solver failed; ``inf`` if it finished.
    metrics
        The :class:`RunningMetrics` of every sample up to the divergence.
    """

    t: Array
    y: Array
    y_meas: Array
    y_ref: Array
    yc: Array
    u: Array
    u_plant: Array
    u_nn: Array
    u_dc: Array
    delta1: Array
    delta2: Array
    E: Array
    E_hat: Array
    norm_M: Array
    norm_N: Array
    M_final: Array
    N_final: Array
    status: Array
    t_diverged: Array
    metrics: RunningMetrics

    ARRAYS = (
        "t", "y", "y_meas", "y_ref", "yc", "u", "u_plant", "u_nn", "u_dc", "delta1", "delta2", "E",
        "E_hat", "norm_M", "norm_N",
    )  # fmt: skip

    @property
    def status_name(self) -> str | np.ndarray:
        """``"finished"``, ``"diverged"``, ``"solver_failure"`` or (a sweep's)
        ``"design_failed"``; an array if batched."""
        s = np.asarray(self.status)
        names = np.vectorize(lambda c: Status(int(c)).label, otypes=[object])(s)
        return str(names) if names.ndim == 0 else names.astype(str)

    @property
    def finished(self) -> Array:
        return self.status == Status.FINISHED

    def to_numpy(self) -> dict[str, np.ndarray]:
        """All arrays by name, ``status`` by its name, and the running metrics as
        ``metrics.count``, ``metrics.sum_e2``, ... (every sample, whatever
        ``save_every``), as ``traj.npz`` stores them."""
        out = {name: np.asarray(getattr(self, name)) for name in self.ARRAYS}
        out["M_final"] = np.asarray(self.M_final)
        out["N_final"] = np.asarray(self.N_final)
        out["t_diverged"] = np.asarray(self.t_diverged)
        out["status"] = np.asarray(self.status_name)
        for f in dataclasses.fields(self.metrics):
            out[f"metrics.{f.name}"] = np.asarray(getattr(self.metrics, f.name))
        return out


def _record(loop: ClosedLoop, t: Array, x: LoopState, s: Signals) -> dict[str, Array]:
    delta1, delta2 = loop.modelling_errors(t, x, s.u_plant)
    return dict(
        t=t,
        y=s.y,
        y_meas=s.y_meas,
        y_ref=s.y_ref,
        yc=s.yc,
        u=s.u,
        u_plant=s.u_plant,
        u_nn=s.u_nn,
        u_dc=s.u_dc,
        delta1=delta1,
        delta2=delta2,
        E=s.E,
        E_hat=x.E_hat,
        norm_M=jnp.linalg.norm(x.M),
        norm_N=jnp.linalg.norm(x.N),
    )


def _interval(loop, config, solver, term, vf, t0, x, held):
    """Advance ``x`` over ``[t0, t0 + Ts]`` with ``held`` fixed. Returns ``(x, ok)``.
    The vector field's ``args`` are ``(held, t_end)``: stages at ``t_end``, the step's
    end, take the inputs' left limits (:mod:`._command`)."""
    Ts = loop.sample_period
    dt = Ts / config.substeps
    if config.adaptive:
        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0,
            t0 + Ts,
            dt,
            x,
            # the interval's end takes the left limits; a switch inside the interval is
            # met by the step-size controller
            args=(held, t0 + Ts),
            stepsize_controller=diffrax.PIDController(rtol=config.rtol, atol=config.atol),
            saveat=diffrax.SaveAt(t1=True),
            max_steps=config.max_steps,
            throw=False,
        )
        x1 = jax.tree_util.tree_map(lambda a: a[-1], sol.ys)
        return x1, sol.result == diffrax.RESULTS.successful
    # (fixed-step explicit tableaus with the unrolled stepper take the lowered path)

    def solver_step(j, carry):
        x, state, ok = carry
        ta = t0 + j * dt
        # eta jumps at t0; and an FSAL stage, taken with the left limits at ta, must not
        # start the next step: every step is told of a jump
        x, _, _, state, res = solver.step(
            term, ta, ta + dt, x, (held, ta + dt), state, made_jump=True
        )
        return x, state, ok & (res == diffrax.RESULTS.successful)

    state = solver.init(term, t0, t0 + dt, x, (held, t0 + dt))
    x, _, ok = _substeps(config.substeps, solver_step, (x, state, jnp.array(True)))
    return x, ok


#: fixed steps per sample interval unrolled into the compiled program; more run in a
#: loop (an unrolled program grows with them: 1,000 substeps exhausted 24 GB compiling,
#: found in session 21)
UNROLLED_SUBSTEPS = 8


def _substeps(n: int, step, carry, first: int = 0):
    """``carry`` after ``step(j, carry)`` for ``j = first, ..., n - 1``: unrolled up to
    :data:`UNROLLED_SUBSTEPS` steps, a ``fori_loop`` beyond (``j`` then traced)."""
    if n <= UNROLLED_SUBSTEPS:
        for j in range(first, n):
            carry = step(j, carry)
        return carry
    return jax.lax.fori_loop(first, n, step, carry)


def _block_scan(f, init, xs, length: int | None = None, *, blocks: int):
    """``lax.scan(f, init, xs, length)`` in ``blocks`` checkpointed blocks: reverse mode
    keeps the carry at each block's start and recomputes the block (its steps' carries)
    when it gets there. A last, shorter block takes the remainder."""
    if length is None:
        length = jax.tree_util.tree_leaves(xs)[0].shape[0]
    size = -(-length // blocks)  # ceil: at most `blocks` blocks
    full, rest = divmod(length, size)

    def block(c, xb):
        return jax.lax.scan(f, c, xb, length=size)

    head = jax.tree_util.tree_map(lambda a: a[: full * size].reshape(full, size, *a.shape[1:]), xs)
    carry, ys = jax.lax.scan(jax.checkpoint(block, prevent_cse=False), init, head, length=full)
    ys = jax.tree_util.tree_map(lambda a: a.reshape(full * size, *a.shape[2:]), ys)
    if rest:
        tail = jax.tree_util.tree_map(lambda a: a[full * size :], xs)
        carry, ys_tail = jax.lax.scan(f, carry, tail, length=rest)
        ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), ys, ys_tail)
    return carry, ys


def _where(c: Array, a, b):
    return jax.tree_util.tree_map(lambda u, v: jnp.where(c, u, v), a, b)


def _within(x, bound: float) -> Array:
    """Every entry of every leaf of ``x`` within ``[-bound, bound]`` and finite (NaN is
    not within; with ``bound = inf``, infinities are not either)."""
    if math.isinf(bound):  # |inf| <= inf holds
        leaves = [jnp.all(jnp.isfinite(a)) for a in jax.tree_util.tree_leaves(x) if a.size]
    else:
        leaves = [jnp.all(jnp.abs(a) <= bound) for a in jax.tree_util.tree_leaves(x) if a.size]
    return functools.reduce(jnp.logical_and, leaves)


def _flat_path(loop: ClosedLoop, config: SimulationConfig, solver):
    """The solver on one flat vector (adaptive steps, the diffrax stepper, implicit
    solvers); the loop's own functions see the LoopState. Returns ``(x0, to_state,
    advance)``; ``advance(t, x, held)`` gives ``(x(t + Ts), ok, signals at t, u_end)``
    with ``u_end(keep)`` the controller output ``u(t_{k+1}^-)``."""
    x0, unravel = jax.flatten_util.ravel_pytree(loop.initial_state())

    dt = loop.sample_period / config.substeps

    def vf(t, x, args):
        held, t_end = args
        # a stage at the step's end (no tableau has a node in (0.999, 1)); a time
        # resolution coarser than that (float32 at very long horizons) blurs it
        left = t >= t_end - 1e-3 * dt
        # a stage past the end (c > 1: Kvaerno4/5) takes the left limits at the end
        rhs = loop.vector_field(t, unravel(x), held, left=left, end=t_end)
        return jax.flatten_util.ravel_pytree(rhs)[0]

    term = diffrax.ODETerm(vf)

    def advance(t, x, held):
        s = loop.signals(t, unravel(x), held)
        x_new, ok = _interval(loop, config, solver, term, vf, t, x, held)

        def u_end(keep):
            t1 = t + loop.sample_period
            return loop.signals(t1, unravel(jnp.where(keep, x_new, x)), held, left=True).u

        return x_new, ok, s, u_end

    return x0, unravel, advance


def _lowered_path(loop: ClosedLoop, config: SimulationConfig, tableau):
    """Fixed-step explicit Runge-Kutta on the lowered loop (:mod:`._lowered`); the same
    contract as :func:`_flat_path`."""
    low = lower(loop, tangent_major=config.differentiation == "forward")
    Ts = loop.sample_period
    dt = Ts / config.substeps

    nodes = stage_nodes(tableau)

    def vf(t, s, cy):
        return low.rates(t, s, *cy)[0]

    # a stage at a step's end takes the inputs' left limits (module doc of ._command)
    ends = [bool(ci == 1.0) for ci in nodes]

    def advance(t, x, held):
        s0, c = low.start(x, held)
        unrolled = config.substeps <= UNROLLED_SUBSTEPS
        # the command at every stage time (and t + Ts) in one vector operation: fewer,
        # not smaller, kernels per step; the times are those explicit_rk_step uses
        n = config.substeps if unrolled else 1  # a loop evaluates its own
        times = [t + j * dt + ci * dt for j in range(n) for ci in nodes]
        yc = loop.command(jnp.stack([*times, t + Ts]), left=np.array([*ends * n, True]))
        k0, sig = low.rates(t, s0, c, yc[0])

        def rk_step(j, s):
            if isinstance(j, int) and j < n:
                ycs = yc[j * len(nodes) : (j + 1) * len(nodes)]
            else:
                ycs = loop.command(t + j * dt + np.asarray(nodes) * dt, left=np.array(ends))
            per_stage = [(c, ycs[i], ends[i]) for i in range(len(nodes))]
            k = k0 if isinstance(j, int) and j == 0 else None
            return explicit_rk_step(tableau, vf, t + j * dt, dt, s, None, k, per_stage)

        s = _substeps(config.substeps, rk_step, rk_step(0, s0), first=1)

        def u_end(keep):  # u(t_{k+1}^-): the left limits at t + Ts
            return low.rates(t + Ts, _where(keep, s, s0), c, yc[-1], True)[1].u

        return low.finish(s, x.N, c), jnp.array(True), sig, u_end

    return low.to_fast(loop.initial_state()), low.to_loop_state, advance


@strongly_typed
@eqx.filter_jit
@auto_axes_when_explicit
def simulate(loop: ClosedLoop, config: SimulationConfig | None = None) -> Result:
    """Simulate the closed loop from ``t = 0`` to ``config.t1``.

    One jit-compiled function; works under ``jax.vmap`` (batch the loop's arrays) and
    under ``jax.grad`` / ``jax.jvp``.

    Parameters
    ----------
    loop
        The assembled loop (:func:`nmp_jax.assemble` or :func:`nmp_jax.build`).
    config
        Horizon, solver and step; see :class:`SimulationConfig` (default: its defaults).

    Returns
    -------
    Result
    """
    config = SimulationConfig() if config is None else config
    require_instance("loop", loop, ClosedLoop)
    require_instance("config", config, SimulationConfig)
    K = config.check_run(loop.sample_period)
    S = config.save_every
    Ts = loop.sample_period
    dtype = loop.initial_state().plant.dtype
    solver = make_solver(config.solver, root_rtol=config.rtol, root_atol=config.atol, dtype=dtype)
    tableau = tableau_of(config.solver)
    zero = jnp.zeros((), dtype)
    if not config.adaptive and tableau is not None and config.stepper == "unrolled":
        x0, to_state, advance = _lowered_path(loop, config, tableau)
    else:
        x0, to_state, advance = _flat_path(loop, config, solver)

    def observe(carry, k):
        """The sample update at ``t_k``: ``(t, xt, buffer, held, alive)``."""
        x, buffer, u_before, status, _, _ = carry
        t = (k * Ts).astype(dtype)
        xt = to_state(x)
        buffer, held = loop.sample(k, buffer, xt, u_before)
        return t, xt, buffer, held, status == Status.FINISHED

    def recorded(t, xt, held, alive, s=None):
        s = loop.signals(t, xt, held) if s is None else s
        return jax.tree_util.tree_map(
            lambda a: jnp.where(alive, a, jnp.nan), _record(loop, t, xt, s)
        )

    def record_at(carry, k):
        t, xt, _, held, alive = observe(carry, k)
        return recorded(t, xt, held, alive)

    def sample_step(carry, k, record: bool):
        x, _, _, status, t_div, metrics = carry
        t, xt, buffer, held, alive = observe(carry, k)
        rec = recorded(t, xt, held, alive) if record else None
        # A dead run keeps stepping from a harmless state so that no inf/NaN enters
        # the computation (nor, under grad, its cotangents).
        x_in = _where(alive, x, x0)
        x_new, ok, s, u_end = advance(t, x_in, held)
        metrics = metrics.update(alive, t, s.y_ref - s.y, s.u, s.u_nn)
        # NaN compares false, so test "not within the bound"
        bad = ~_within(x_new, config.divergence_bound)
        failed = jnp.where(~ok, Status.SOLVER_FAILURE, Status.DIVERGED)
        new_status = jnp.where(alive & (~ok | bad), failed, status).astype(status.dtype)
        keep = new_status == Status.FINISHED
        t_div = jnp.where(alive & ~keep, t + Ts, t_div)
        x = _where(keep, x_new, x)
        u_before = jnp.where(keep, u_end(keep), zero)
        return (x, buffer, u_before, new_status, t_div, metrics), rec

    if config.checkpoints is None:
        scan = jax.lax.scan
    elif config.checkpointing == "blocks":
        scan = functools.partial(_block_scan, blocks=config.checkpoints)
    else:
        scan = functools.partial(eqxi.scan, kind="checkpointed", checkpoints=config.checkpoints)

    # reverse mode recomputes each step from its carry rather than storing its
    # intermediates: fewer, smaller kernels per reverse step on CPU. It keeps eta_k
    # (15), so the ring buffer it is read from is not stored at every step (the
    # buffer's own derivative needs only the shared head): the 41 x 2 samples of the
    # example per run and step become eta's 6 (one run at 90 s, every step stored:
    # 4.3x the forward pass against 4.9x, XLA's buffers 6.5 against 11.8 MiB)
    save_eta = jax.checkpoint_policies.save_only_these_names(ETA_NAME)

    def step(carry, k, record: bool):
        f = functools.partial(sample_step, record=record)
        return jax.checkpoint(f, prevent_cse=False, policy=save_eta)(carry, k)

    def unrecorded(ck, _):
        c, k = ck
        return (step(c, k, record=False)[0], k + 1), None

    def save_block(carry, j):
        if S == 1:
            return step(carry, j, record=True)
        # record at the block's first sample, then its S steps: the record is taken
        # from the carry, so the step is compiled once (not a recorded copy and an
        # unrecorded one); the sample index is carried, not scanned over, so no array
        # grows with S
        rec = jax.checkpoint(record_at, prevent_cse=False)(carry, j * S)
        (carry, _), _ = scan(unrecorded, (carry, j * S), None, length=S)
        return carry, rec

    carry0 = (
        x0,
        loop.initial_buffer(),
        zero,
        jnp.asarray(Status.FINISHED, jnp.int32),
        jnp.asarray(jnp.inf, dtype),
        RunningMetrics.zeros(dtype),
    )
    carry, recs = scan(save_block, carry0, jnp.arange(K // S))
    # the final instant t1, with its own sample update
    t, xt, _, held, alive = observe(carry, jnp.asarray(K))
    status, t_div, metrics = carry[3:]
    s = loop.signals(t, xt, held)
    metrics = metrics.update(alive, t, s.y_ref - s.y, s.u, s.u_nn)
    last = recorded(t, xt, held, alive, s)
    recs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), recs, last)
    # the time axis is known exactly, divergence or not
    recs["t"] = (jnp.arange(K // S + 1) * (S * Ts)).astype(dtype)
    return Result(
        **recs,
        M_final=xt.M,
        N_final=xt.N,
        status=status,
        t_diverged=t_div,
        metrics=metrics,
    )
