"""Linear error observer (21), in two variants (README, "The two observer variants")."""

from __future__ import annotations

from typing import Literal

import equinox as eqx
from jaxtyping import Array

ObserverVariant = Literal["printed", "known_input"]
OBSERVER_VARIANTS: tuple[str, ...] = ("printed", "known_input")


class ErrorObserver(eqx.Module):
    """Error observer (21) for ``E' = A E + bbar (u_NN - Delta1) - B Delta2``, ``z = C E``.

    ``printed``:      ``E_hat' = A E_hat + K (z - C E_hat)``              (21)
    ``known_input``:  ``E_hat' = A E_hat + bbar u_NN + K (z - C E_hat)``

    ``A`` is ``Abar`` (19), or ``L`` (26) when the Section 4 compensator is on; then
    ``C`` also reads the compensator's own state, which the controller knows.

    Parameters
    ----------
    A
        ``Abar`` (19), or ``L`` (26) with the compensator.
    C
        The measurement matrix, ``z = C E``.
    K
        The observer gain.
    bbar
        The direction ``u_NN`` enters the error dynamics.
    variant
        ``"known_input"`` or ``"printed"`` (21).
    """

    A: Array
    C: Array
    K: Array
    bbar: Array
    variant: ObserverVariant = eqx.field(static=True)

    def __check_init__(self):
        if self.variant not in OBSERVER_VARIANTS:
            raise ValueError(
                f"observer `variant` must be one of {OBSERVER_VARIANTS}, got {self.variant!r}."
            )

    def vector_field(self, E_hat: Array, z: Array, u_nn: Array) -> Array:
        """Right-hand side of (21) (``printed``) or its ``known_input`` variant."""
        rate = self.A @ E_hat + self.K @ (z - self.C @ E_hat)
        if self.variant == "known_input":
            rate = rate + self.bbar * u_nn
        return rate
