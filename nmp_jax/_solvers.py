"""Solvers by name: diffrax's, plus classical RK4 as a ButcherTableau."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

_rk4_tableau = diffrax.ButcherTableau(
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    # RK4 has no embedded pair; a zero error estimate (fixed steps only)
    b_error=np.zeros(4),
    c=np.array([0.5, 0.5, 1.0]),
)


class RK4(diffrax.AbstractERK):
    """Classical 4th-order Runge-Kutta (the "RK4" of textbooks and Simulink's ode4).

    Fixed step only: there is no embedded error estimate.

    Parameters
    ----------
    scan_kind
        diffrax's choice of loop over the stages (``None``, ``"lax"``, ``"checkpointed"``,
        ``"bounded"``; see ``diffrax.AbstractERK``).
    """

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau
    interpolation_cls: ClassVar[Callable[..., diffrax.ThirdOrderHermitePolynomialInterpolation]] = (
        diffrax.ThirdOrderHermitePolynomialInterpolation.from_k
    )

    def order(self, terms):
        del terms
        return 4


class Tableau(NamedTuple):
    """An explicit Butcher tableau in diffrax's layout (``c`` and ``a_lower`` without
    the first stage)."""

    c: np.ndarray
    a_lower: tuple[np.ndarray, ...]
    b_sol: np.ndarray

    @property
    def num_stages(self) -> int:
        return len(self.b_sol)


def tableau_of(name: str) -> Tableau | None:
    """The Butcher tableau of an explicit solver (``None`` for implicit ones)."""
    if name == "euler":  # diffrax's Euler has no tableau object
        return Tableau(np.zeros(0), (), np.array([1.0]))
    if name in _EXPLICIT:
        t = _EXPLICIT[name].tableau
        return Tableau(t.c, t.a_lower, t.b_sol)
    return None


def stage_nodes(tableau: Tableau) -> np.ndarray:
    """The stage nodes ``c`` (``c[0] = 0``): stage ``i`` is evaluated at ``t0 + c[i] dt``."""
    return np.concatenate([[0.0], np.asarray(tableau.c)])


def explicit_rk_step(tableau: Tableau, vf, t0, dt, y0, args, k0=None, stage_args=None):
    """One step of an explicit Runge-Kutta method, stages unrolled.

    The same arithmetic as diffrax's ``AbstractERK.step`` on fixed steps, but the
    stages are unrolled at trace time instead of run in a ``while_loop``; for the
    small systems here that loop's per-iteration cost dominates on CPU (see
    ``benchmarks/``). Stages that no output depends on (the FSAL stage) are skipped.
    ``k0``, if given, is ``vf(t0, y0, args)`` already evaluated. ``stage_args``, if
    given, holds one ``args`` per stage (stage ``i`` at ``t0 + stage_nodes(tableau)[i]
    dt``), for what the caller has evaluated at all stage times at once.
    """
    n = tableau.num_stages
    a = [np.zeros(0)] + [np.asarray(ai) for ai in tableau.a_lower]
    c = stage_nodes(tableau)
    b = np.asarray(tableau.b_sol)
    needed = [bool(b[i] != 0) for i in range(n)]
    for i in reversed(range(n)):
        if needed[i]:
            for j in range(i):
                needed[j] = needed[j] or bool(a[i][j] != 0)

    def combine(coeffs, ks):
        terms = [
            (float(w), k) for w, k in zip(coeffs, ks, strict=False) if w != 0 and k is not None
        ]
        if not terms:
            return y0
        return jax.tree_util.tree_map(
            lambda y, *kk: y + dt * sum(w * k for (w, _), k in zip(terms, kk, strict=False)),
            y0,
            *[k for _, k in terms],
        )

    ks = []
    for i in range(n):
        if i == 0 and k0 is not None:
            ks.append(k0)
        else:
            ai = args if stage_args is None else stage_args[i]
            ks.append(vf(t0 + c[i] * dt, combine(a[i], ks), ai) if needed[i] else None)
    return combine(b, ks)


_EXPLICIT = {
    "rk4": RK4,
    "heun": diffrax.Heun,
    "midpoint": diffrax.Midpoint,
    "ralston": diffrax.Ralston,
    "bosh3": diffrax.Bosh3,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
}
_IMPLICIT = {
    "implicit_euler": diffrax.ImplicitEuler,
    "kvaerno3": diffrax.Kvaerno3,
    "kvaerno4": diffrax.Kvaerno4,
    "kvaerno5": diffrax.Kvaerno5,
}
SOLVERS: tuple[str, ...] = ("euler",) + tuple(_EXPLICIT) + tuple(_IMPLICIT)
IMPLICIT_SOLVERS: tuple[str, ...] = tuple(_IMPLICIT)
# solvers with an embedded error estimate, usable with an adaptive step
ADAPTIVE_SOLVERS: tuple[str, ...] = tuple(s for s in SOLVERS if s not in ("rk4", "euler"))


def make_solver(
    name: str, *, root_rtol: float = 1e-8, root_atol: float = 1e-8, dtype: Any = None
) -> diffrax.AbstractSolver:
    """The solver called ``name`` (one of :data:`SOLVERS`).

    Implicit solvers get a ``VeryChord`` root finder with the given tolerances, but at
    least 100 ulps of the dtype (on fixed steps there is no step-size controller to lend
    its tolerances). Below float64 they get optimistix's ``Chord`` instead:
    ``VeryChord``'s rate test judges the iteration diverged once its corrections reach
    float32 roundoff, so fixed-step Kvaerno runs failed within their first steps
    (measured in session 23, with tolerances floored or not).

    Parameters
    ----------
    name
        The solver's name.
    root_rtol, root_atol
        Tolerances of an implicit solver's root finder (ignored by explicit ones).
    dtype
        The state's floating dtype (``None``: float64's root finder).
    """
    if name == "euler":
        return diffrax.Euler()
    if name in _EXPLICIT:
        return _EXPLICIT[name]()
    if name not in _IMPLICIT:
        raise ValueError(f"unknown `solver` {name!r}; choose one of {SOLVERS}.")
    # tolerances below 100 ulps ask for convergence past roundoff, which VeryChord's
    # rate test then judges divergence (float64 at rtol 1e-12, atol 1e-14 failed
    # within 0.22 s of the benign example, and finished at 2.2e-14)
    floor = 100 * float(jnp.finfo(jnp.float64 if dtype is None else dtype).eps)
    rtol, atol = max(root_rtol, floor), max(root_atol, floor)
    if dtype is None or jnp.finfo(dtype).bits >= 64:
        return _IMPLICIT[name](root_finder=diffrax.VeryChord(rtol=rtol, atol=atol))
    return _IMPLICIT[name](root_finder=optx.Chord(rtol=rtol, atol=atol))


def solver_order(name: str) -> int:
    """Order of convergence of the solver called ``name``."""
    return int(make_solver(name).order(None))
