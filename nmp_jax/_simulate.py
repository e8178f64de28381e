"""One simulation: a ``lax.scan`` over sample intervals, a diffrax solver inside each.

Semantics (fixed; see README "Semantics"):

- At ``t_k = k Ts`` the sampler stores ``(u(t_k^-), y(t_k))`` and assembles ``eta_k``.
- Over ``[t_k, t_k+1)`` the continuous states are advanced by the solver with ``eta_k``
  held; ``yc(t)`` is evaluated at the solver's own stage times.
- Fixed steps of ``Ts / substeps`` by default; with ``adaptive`` a PID step-size
  controller runs inside each interval (``diffrax.diffeqsolve``).
- After every interval the state is checked: non-finite or past ``divergence_bound``
  marks the run diverged at that time; the state is then frozen and every later sample
  of the result is NaN, and ``status`` says so.
"""

from __future__ import annotations

import enum

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._closed_loop import ClosedLoop, LoopState
from ._solvers import ADAPTIVE_SOLVERS, SOLVERS, make_solver


class Status(enum.IntEnum):
    """How a run ended."""

    FINISHED = 0
    DIVERGED = 1
    SOLVER_FAILURE = 2

    @property
    def label(self) -> str:
        return self.name.lower()


class SimulationConfig(eqx.Module):
    """How to integrate: horizon, solver, step, divergence bound. All static.

    Parameters
    ----------
    t1
        Final time (s); a whole number of sample periods.
    solver
        A name from :data:`nmp_jax.SOLVERS` (default ``"rk4"``).
    substeps
        Solver steps per sample period (the step is ``Ts / substeps``).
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

    def __check_init__(self):
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown `solver` {self.solver!r}; choose one of {SOLVERS}.")
        if self.adaptive and self.solver not in ADAPTIVE_SOLVERS:
            raise ValueError(
                f"`solver` {self.solver!r} has no error estimate; with `adaptive = true` "
                f"choose one of {ADAPTIVE_SOLVERS}."
            )
        if not self.t1 > 0:
            raise ValueError(f"`t1` must be positive, got {self.t1}.")
        for name in ("substeps", "save_every", "max_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"`{name}` must be a positive integer, got {v!r}.")
        if not self.divergence_bound > 0:
            raise ValueError(f"`divergence_bound` must be positive, got {self.divergence_bound}.")

    def num_samples(self, sample_period: float) -> int:
        """``K = t1 / Ts``, checked to be a whole number."""
        K = round(self.t1 / sample_period)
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


class Result(eqx.Module):
    """A simulated run: named arrays sampled at ``t`` (every ``save_every`` samples).

    Signals at a sample instant are right-continuous: taken just after the sample
    update, with the new ``eta`` held. After a divergence every entry is NaN; ``status``
    and ``t_diverged`` say when it happened. Batched runs (``vmap``) carry a leading
    batch axis on every field.
    """

    t: Array
    y: Array
    y_ref: Array
    yc: Array
    u: Array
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

    ARRAYS = (
        "t", "y", "y_ref", "yc", "u", "u_nn", "u_dc", "delta1", "delta2", "E", "E_hat",
        "norm_M", "norm_N",
    )  # fmt: skip

    @property
    def status_name(self) -> str | np.ndarray:
        """``"finished"``, ``"diverged"`` or ``"solver_failure"`` (an array if batched)."""
        s = np.asarray(self.status)
        names = np.vectorize(lambda c: Status(int(c)).label, otypes=[object])(s)
        return str(names) if names.ndim == 0 else names.astype(str)

    @property
    def finished(self) -> Array:
        return self.status == Status.FINISHED

    def to_numpy(self) -> dict[str, np.ndarray]:
        """All arrays by name, and ``status`` by its name (as ``traj.npz`` stores it)."""
        out = {name: np.asarray(getattr(self, name)) for name in self.ARRAYS}
        out["M_final"] = np.asarray(self.M_final)
        out["N_final"] = np.asarray(self.N_final)
        out["t_diverged"] = np.asarray(self.t_diverged)
        out["status"] = np.asarray(self.status_name)
        return out


def _record(loop: ClosedLoop, t: Array, x: LoopState, eta: Array) -> dict[str, Array]:
    s = loop.signals(t, x, eta)
    delta1, delta2 = loop.modelling_errors(x, s.u)
    return dict(
        t=t,
        y=s.y,
        y_ref=s.y_ref,
        yc=s.yc,
        u=s.u,
        u_nn=s.u_nn,
        u_dc=s.u_dc,
        delta1=delta1,
        delta2=delta2,
        E=s.E,
        E_hat=x.E_hat,
        norm_M=jnp.linalg.norm(x.M),
        norm_N=jnp.linalg.norm(x.N),
    )


def _interval(loop, config, solver, term, t0, x, eta):
    """Advance ``x`` over ``[t0, t0 + Ts]`` with ``eta`` held. Returns ``(x, ok)``."""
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
            args=eta,
            stepsize_controller=diffrax.PIDController(rtol=config.rtol, atol=config.atol),
            saveat=diffrax.SaveAt(t1=True),
            max_steps=config.max_steps,
            throw=False,
        )
        x1 = jax.tree_util.tree_map(lambda a: a[-1], sol.ys)
        return x1, sol.result == diffrax.RESULTS.successful
    state = solver.init(term, t0, t0 + dt, x, eta)
    ok = jnp.array(True)
    for j in range(config.substeps):
        ta = t0 + j * dt
        # eta jumps at t0, so the first step of the interval is told about the jump
        x, _, _, state, res = solver.step(term, ta, ta + dt, x, eta, state, made_jump=j == 0)
        ok = ok & (res == diffrax.RESULTS.successful)
    return x, ok


def _bad(x: LoopState, bound: float) -> Array:
    leaves = jax.tree_util.tree_leaves(x)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in leaves]))
    big = jnp.stack([jnp.max(jnp.abs(a), initial=0.0) for a in leaves]).max()
    return ~finite | (big > bound)


@eqx.filter_jit
def simulate(loop: ClosedLoop, config: SimulationConfig = SimulationConfig()) -> Result:
    """Simulate the closed loop from ``t = 0`` to ``config.t1``.

    One jit-compiled function; works under ``jax.vmap`` (batch the loop's arrays) and
    under ``jax.grad`` / ``jax.jvp``.

    Parameters
    ----------
    loop
        The assembled loop (:func:`nmp_jax.assemble` or :func:`nmp_jax.build`).
    config
        Horizon, solver and step; see :class:`SimulationConfig`.

    Returns
    -------
    Result
    """
    K = config.num_samples(loop.sample_period)
    S = config.save_every
    Ts = loop.sample_period
    solver = make_solver(config.solver, root_rtol=config.rtol, root_atol=config.atol)
    term = diffrax.ODETerm(lambda t, x, eta: loop.vector_field(t, x, eta))
    x0 = loop.initial_state()
    dtype = x0.plant.dtype
    zero = jnp.zeros((), dtype)

    def sample_step(carry, k):
        x, buffer, u_before, status, t_div = carry
        t = (k * Ts).astype(dtype)
        buffer, eta = loop.sample(buffer, loop.plant.output(x.plant), u_before)
        alive = status == Status.FINISHED
        rec = _record(loop, t, x, eta)
        rec = jax.tree_util.tree_map(lambda a: jnp.where(alive, a, jnp.nan), rec)
        # A dead run keeps stepping from a harmless state so that no inf/NaN enters
        # the computation (nor, under grad, its cotangents).
        x_in = jax.tree_util.tree_map(lambda a, b: jnp.where(alive, a, b), x, x0)
        x_new, ok = _interval(loop, config, solver, term, t, x_in, eta)
        bad = _bad(x_new, config.divergence_bound)
        new_status = jnp.where(
            ~alive, status, jnp.where(~ok, Status.SOLVER_FAILURE, jnp.where(bad, Status.DIVERGED, status))
        )
        failed_now = alive & (new_status != Status.FINISHED)
        t_div = jnp.where(failed_now, t + Ts, t_div)
        keep = alive & (new_status == Status.FINISHED)
        x = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), x_new, x)
        u_before = jnp.where(keep, loop.signals(t + Ts, x, eta).u, zero)
        return (x, buffer, u_before, new_status, t_div), rec

    def save_block(carry, j):
        carry, recs = jax.lax.scan(sample_step, carry, j * S + jnp.arange(S))
        return carry, jax.tree_util.tree_map(lambda a: a[0], recs)

    carry0 = (
        x0,
        loop.initial_buffer(),
        zero,
        jnp.asarray(Status.FINISHED, jnp.int32),
        jnp.asarray(jnp.inf, dtype),
    )
    carry, recs = jax.lax.scan(save_block, carry0, jnp.arange(K // S))
    x, buffer, u_before, status, t_div = carry
    # the final instant t1, with its own sample update
    _, eta = loop.sample(buffer, loop.plant.output(x.plant), u_before)
    alive = status == Status.FINISHED
    last = _record(loop, jnp.asarray(K * Ts, dtype), x, eta)
    last = jax.tree_util.tree_map(lambda a: jnp.where(alive, a, jnp.nan), last)
    recs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), recs, last)
    # the time axis is known exactly, divergence or not
    recs["t"] = (jnp.arange(K // S + 1) * (S * Ts)).astype(dtype)
    return Result(
        **recs,
        M_final=x.M,
        N_final=x.N,
        status=status,
        t_diverged=t_div,
    )
