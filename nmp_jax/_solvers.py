"""Solvers by name: diffrax's, plus classical RK4 as a ButcherTableau."""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import numpy as np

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
    """

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau
    interpolation_cls: ClassVar[
        Callable[..., diffrax.ThirdOrderHermitePolynomialInterpolation]
    ] = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        del terms
        return 4


_EXPLICIT = {
    "rk4": RK4,
    "euler": diffrax.Euler,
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
SOLVERS: tuple[str, ...] = tuple(_EXPLICIT) + tuple(_IMPLICIT)
# solvers with an embedded error estimate, usable with an adaptive step
ADAPTIVE_SOLVERS: tuple[str, ...] = tuple(s for s in SOLVERS if s not in ("rk4", "euler"))


def make_solver(
    name: str, *, root_rtol: float = 1e-8, root_atol: float = 1e-8
) -> diffrax.AbstractSolver:
    """The solver called ``name`` (one of :data:`SOLVERS`).

    Implicit solvers get a ``VeryChord`` root finder with the given tolerances (on
    fixed steps there is no step-size controller to lend its tolerances).
    """
    if name in _EXPLICIT:
        return _EXPLICIT[name]()
    if name in _IMPLICIT:
        return _IMPLICIT[name](root_finder=diffrax.VeryChord(rtol=root_rtol, atol=root_atol))
    raise ValueError(f"unknown `solver` {name!r}; choose one of {SOLVERS}.")


def solver_order(name: str) -> int:
    """Order of convergence of the solver called ``name``."""
    return int(make_solver(name).order(None))
