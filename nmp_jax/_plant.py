"""Plants in normal form (1), and the paper's example plant (27)."""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from ._design import check_normal_form
from ._fields import numeric, stack_scalars


class AbstractPlant(eqx.Module):
    """A SISO plant in normal form (1).

    State layout ``x = [xi_1 .. xi_r, z0_1 .. z0_{n-r}]``::

        z0' = f(z0, xi),  xi_1' = xi_2, ..., xi_r' = h(z0, xi, u),  y = xi_1

    Subclasses give :meth:`internal` (``f``) and :meth:`h`; the chain of integrators
    and the output are fixed by the normal form. The first ``m - r`` entries of ``z0``
    are the modelled internal states ``z1`` of Assumption 1, the rest are ``z2``.
    ``z1`` must be in the design model's own coordinates (for
    ``design_from_control``'s models, the companion form, ``g0 = e_q``): the modelling
    errors ``Delta1`` and ``Delta2`` are defined against them, so the same plant written
    with ``z1`` scaled reports nonzero errors, though its transfer function is the same.

    Parameters
    ----------
    relative_degree
        ``r``: the length of the chain of integrators ``xi`` (a subclass's static field).
    order
        ``n``: the plant's order, ``r`` plus the internal states ``z0``.
    """

    relative_degree: eqx.AbstractVar[int]
    order: eqx.AbstractVar[int]

    @abc.abstractmethod
    def internal(self, z0: Array, xi: Array) -> Array:
        """``f(z0, xi)``: the internal (zero) dynamics, shape ``(n - r,)``."""

    @abc.abstractmethod
    def h(self, z0: Array, xi: Array, u: Array) -> Array:
        """``h(z0, xi, u)``: the last integrator's right-hand side, a scalar."""

    def split(self, x: Array) -> tuple[Array, Array]:
        """``x -> (xi, z0)``."""
        return x[: self.relative_degree], x[self.relative_degree :]

    def vector_field(self, x: Array, u: Array) -> Array:
        """Right-hand side of (1)."""
        xi, z0 = self.split(x)
        xi_dot = jnp.concatenate([xi[1:], jnp.reshape(self.h(z0, xi, u), (1,))])
        return jnp.concatenate([xi_dot, self.internal(z0, xi)])

    def output(self, x: Array) -> Array:
        """``y = xi_1``."""
        return x[0]


class CDC2002Plant(AbstractPlant):
    """The example plant (27) of Hovakimyan, Yang and Calise (CDC 2002)::

        xi' = xi_xi xi + xi_z1 z1 + xi_z2 z2 + xi_u u
        z1' = z1_z1 z1 + z1_z1z2sq z1 z2^2 + z1_xi xi^xi_power_z1
        z2' = z2_z2 z2 + z2_z1 z1 + z2_xi xi^xi_power_z2
        y   = xi

    Field names read "row_term": ``z1_xi`` is the coefficient of ``xi`` in ``z1'``.
    Defaults are the paper's numbers; the powers of ``xi`` default to 1 (the stray
    digits in the extracted text are read as figure tick labels, the paper's Section 5).

    Parameters
    ----------
    xi_xi, xi_z1, xi_z2, xi_u
        The coefficients of ``xi``, ``z1``, ``z2`` and ``u`` in ``xi'``.
    z1_z1, z1_z1z2sq, z1_xi
        The coefficients of ``z1``, ``z1 z2^2`` and ``xi^xi_power_z1`` in ``z1'``.
    z2_z2, z2_z1, z2_xi
        The coefficients of ``z2``, ``z1`` and ``xi^xi_power_z2`` in ``z2'``.
    xi_power_z1, xi_power_z2
        The integer powers of ``xi`` in ``z1'`` and ``z2'`` **[choice]**: 1.
    """

    xi_xi: Array = numeric(-2.0)
    xi_z1: Array = numeric(-0.9)
    xi_z2: Array = numeric(-0.5)
    xi_u: Array = numeric(1.0)
    z1_z1: Array = numeric(0.9)
    z1_z1z2sq: Array = numeric(0.1)
    z1_xi: Array = numeric(1.7)
    z2_z2: Array = numeric(-3.0)
    z2_z1: Array = numeric(1.0)
    z2_xi: Array = numeric(1.0)
    xi_power_z1: int = eqx.field(default=1, static=True)
    xi_power_z2: int = eqx.field(default=1, static=True)
    relative_degree: int = eqx.field(default=1, static=True, init=False)
    order: int = eqx.field(default=3, static=True, init=False)

    def __check_init__(self):
        for name in ("xi_power_z1", "xi_power_z2"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                # x^1.5 of a negative xi is NaN, x^-1 at xi = 0 infinite
                raise ValueError(f"`{name}` must be a non-negative integer, got {v!r}.")

    def internal(self, z0: Array, xi: Array) -> Array:
        z1, z2 = z0[0], z0[1]
        x = xi[0]
        z1_dot = self.z1_z1 * z1 + self.z1_z1z2sq * z1 * z2**2 + self.z1_xi * x**self.xi_power_z1
        z2_dot = self.z2_z2 * z2 + self.z2_z1 * z1 + self.z2_xi * x**self.xi_power_z2
        return stack_scalars(z1_dot, z2_dot)

    def h(self, z0: Array, xi: Array, u: Array) -> Array:
        return self.xi_xi * xi[0] + self.xi_z1 * z0[0] + self.xi_z2 * z0[1] + self.xi_u * u


class LinearNormalFormPlant(AbstractPlant):
    """A linear plant in normal form, the same parameters as a design model (2)::

        z' = F0 z + g0 xi_1,   xi_r' = h0^T z + a^T xi + b u

    With the design model's own numbers this plant *is* the design model, so the error
    ``E`` of (18) stays zero: a check of the whole loop. Extra stable modes can be
    appended with ``F_extra`` (unmodelled ``z2``, driven by ``xi_1`` through
    ``g_extra`` and fed back into ``h`` through ``h_extra``). The fields
    ``relative_degree`` (``r``, the length of ``a``) and ``order`` (``r`` plus the
    sizes of ``F0`` and ``F_extra``) follow from the arguments. Whether the extra modes
    are stable is not checked: the method assumes it, and an unstable one is a way to
    see the loop fail.

    Parameters
    ----------
    F0, g0, h0, a, b
        The design model's (2) numbers: ``z' = F0 z + g0 xi_1``,
        ``xi_r' = h0^T z + a^T xi + b u``.
    F_extra, g_extra, h_extra
        Extra stable modes ``z2' = F_extra z2 + g_extra xi_1``, fed back into ``xi_r'``
        through ``h_extra^T z2``; ``None`` (the default) for none. Keyword-only.
    """

    F0: Array
    g0: Array
    h0: Array
    a: Array
    b: ArrayLike
    F_extra: Array
    g_extra: Array
    h_extra: Array
    relative_degree: int = eqx.field(static=True)
    order: int = eqx.field(static=True)

    def __init__(
        self,
        F0: ArrayLike,
        g0: ArrayLike,
        h0: ArrayLike,
        a: ArrayLike,
        b: ArrayLike,
        *,
        F_extra: ArrayLike | None = None,
        g_extra: ArrayLike | None = None,
        h_extra: ArrayLike | None = None,
    ):
        self.F0 = jnp.atleast_2d(jnp.asarray(F0, dtype=float))
        self.g0 = jnp.atleast_1d(jnp.asarray(g0, dtype=float))
        self.h0 = jnp.atleast_1d(jnp.asarray(h0, dtype=float))
        self.a = jnp.atleast_1d(jnp.asarray(a, dtype=float))
        self.b = jnp.asarray(b, dtype=float)
        ne = 0 if F_extra is None else jnp.atleast_2d(jnp.asarray(F_extra)).shape[0]
        self.F_extra = (
            jnp.zeros((0, 0))
            if F_extra is None
            else jnp.atleast_2d(jnp.asarray(F_extra, dtype=float))
        )
        self.g_extra = (
            jnp.zeros(ne) if g_extra is None else jnp.atleast_1d(jnp.asarray(g_extra, dtype=float))
        )
        self.h_extra = (
            jnp.zeros(ne) if h_extra is None else jnp.atleast_1d(jnp.asarray(h_extra, dtype=float))
        )
        check_normal_form(self.F0, self.g0, self.h0, self.a, self.b)
        if F_extra is None and (g_extra is not None or h_extra is not None):
            which = "g_extra" if g_extra is not None else "h_extra"
            raise ValueError(f"`{which}` needs `F_extra`, the extra modes it couples to.")
        if self.F_extra.shape != (ne, ne):
            raise ValueError(f"`F_extra` must be square, got shape {self.F_extra.shape}.")
        for name, v in (("g_extra", self.g_extra), ("h_extra", self.h_extra)):
            if v.shape != (ne,):
                raise ValueError(
                    f"`{name}` must have shape ({ne},) to match F_extra, got {v.shape}."
                )
        self.relative_degree = int(self.a.shape[0])
        self.order = int(self.a.shape[0] + self.F0.shape[0] + ne)

    def internal(self, z0: Array, xi: Array) -> Array:
        m = self.F0.shape[0]
        z1, z2 = z0[:m], z0[m:]
        return jnp.concatenate(
            [self.F0 @ z1 + self.g0 * xi[0], self.F_extra @ z2 + self.g_extra * xi[0]]
        )

    def h(self, z0: Array, xi: Array, u: Array) -> Array:
        m = self.F0.shape[0]
        z1, z2 = z0[:m], z0[m:]
        return self.h0 @ z1 + self.h_extra @ z2 + self.a @ xi + self.b * u
