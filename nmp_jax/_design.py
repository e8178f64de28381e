"""Design model (2), linear controller (3), reference model (4)-(6) and the matrices of
the error dynamics (19)-(20)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._linear import transfer_function_to_ss


def _vec(x) -> Array:
    return jnp.atleast_1d(jnp.asarray(x, dtype=float))


def check_normal_form(F0: Array, g0: Array, h0: Array, a: Array, b: Array) -> None:
    """The shapes of a normal form (2) (``ValueError`` naming the argument), and a
    nonzero ``b`` where it is concrete (``delta1`` divides by it)."""
    q = F0.shape[0]
    if F0.shape != (q, q):
        raise ValueError(f"`F0` must be square, got shape {F0.shape}.")
    for name, v in (("g0", g0), ("h0", h0)):
        if v.shape != (q,):
            raise ValueError(f"`{name}` must have shape ({q},) to match F0, got {v.shape}.")
    if a.ndim != 1 or a.shape[0] < 1:
        raise ValueError(
            f"`a` must hold r >= 1 coefficients (r the relative degree), got shape {a.shape}."
        )
    if b.shape != ():
        raise ValueError(f"`b` must be a scalar, got shape {b.shape}.")
    if not isinstance(b, jax.core.Tracer) and not bool(b != 0):
        raise ValueError(f"`b` must be nonzero (the input gain), got {float(b)}.")


class DesignModel(eqx.Module):
    """Linear design model (2) in normal form::

        zl' = F0 zl + g0 xl_1,   xl_1' = xl_2, ..., xl_r' = h0^T zl + a^T xl + b u,
        yl = xl_1

    Parameters
    ----------
    F0
        ``(m - r, m - r)`` zero-dynamics matrix.
    g0, h0
        ``(m - r,)`` couplings.
    a
        ``(r,)`` last-row coefficients ``[a1 .. ar]``; its length is the relative degree.
    b
        Input gain, nonzero.
    """

    F0: Array
    g0: Array
    h0: Array
    a: Array
    b: Array

    def __init__(self, F0: ArrayLike, g0: ArrayLike, h0: ArrayLike, a: ArrayLike, b: ArrayLike):
        self.F0 = jnp.atleast_2d(jnp.asarray(F0, dtype=float))
        self.g0 = _vec(g0)
        self.h0 = _vec(h0)
        self.a = _vec(a)
        self.b = jnp.asarray(b, dtype=float)
        check_normal_form(self.F0, self.g0, self.h0, self.a, self.b)

    @property
    def relative_degree(self) -> int:
        return self.a.shape[0]

    @property
    def order(self) -> int:
        """``m``: the model's dimension."""
        return self.a.shape[0] + self.F0.shape[0]

    def matrices(self) -> tuple[Array, Array, Array, Array]:
        """``Am`` (companion, last row ``a``), ``bm``, ``cm``, ``Bz`` of (5)."""
        r, q = self.relative_degree, self.F0.shape[0]
        Am = jnp.zeros((r, r)).at[:-1, 1:].set(jnp.eye(r - 1)).at[-1].set(self.a)
        bm = jnp.zeros(r).at[-1].set(self.b)
        cm = jnp.zeros(r).at[0].set(1.0)
        Bz = jnp.zeros((r, q)).at[-1].set(self.h0)
        return Am, bm, cm, Bz

    def delta1(self, h: Array, z1: Array, xi: Array, u: Array) -> Array:
        """Matched modelling error (11): ``(h - h0^T z1 - a^T xi - b u) / b``."""
        return (h - self.h0 @ z1 - self.a @ xi - self.b * u) / self.b

    def delta2(self, f1: Array, z1: Array, y: Array) -> Array:
        """Unmatched modelling error (9): ``f1 - F0 z1 - g0 y``."""
        return f1 - self.F0 @ z1 - self.g0 * y


class LinearController(eqx.Module):
    """Linear controller (3)::

    xc' = Ac xc + bc (yc - y),   u_ec = cc^T xc + dc (yc - y)

    Parameters
    ----------
    Ac, bc
        The state matrix and the input vector from the tracking error ``yc - y``.
    cc, dc
        The output row and the direct term of ``u_ec``.
    """

    Ac: Array
    bc: Array
    cc: Array
    dc: Array

    def __init__(self, Ac: ArrayLike, bc: ArrayLike, cc: ArrayLike, dc: ArrayLike):
        self.Ac = jnp.atleast_2d(jnp.asarray(Ac, dtype=float))
        self.bc = _vec(bc)
        self.cc = _vec(cc)
        self.dc = jnp.asarray(dc, dtype=float)
        nc = self.Ac.shape[0]
        if self.Ac.shape != (nc, nc) or self.bc.shape != (nc,) or self.cc.shape != (nc,):
            raise ValueError(
                f"controller shapes do not fit: Ac {self.Ac.shape}, bc {self.bc.shape}, "
                f"cc {self.cc.shape}."
            )

    @classmethod
    def from_transfer_function(cls, num: ArrayLike, den: ArrayLike) -> LinearController:
        """``u_ec(s) / (yc(s) - y(s)) = num(s) / den(s)``, e.g. (30) is
        ``from_transfer_function([-1, -1], [1, 2.6])``."""
        A, b, c, d = transfer_function_to_ss(num, den)
        return cls(A, b, c, d)

    @property
    def order(self) -> int:
        return self.Ac.shape[0]

    def vector_field(self, xc: Array, e: Array) -> Array:
        """(3), with ``e = yc - y``."""
        return self.Ac @ xc + self.bc * e

    def output(self, xc: Array, e: Array) -> Array:
        """``u_ec`` of (3)."""
        return self.cc @ xc + self.dc * e


class ReferenceModel(eqx.Module):
    """Reference model (4)-(6): the design model (2) under the controller (3).

    State ``x_l = [xi_l; z_l; x_cl]``. Also carries the matrices of the error dynamics
    (19)-(20): ``bbar = [bm; 0; 0]``, ``B = [0; I; 0]``, ``Cbar``.

    Parameters
    ----------
    Abar
        The closed-loop matrix (4) of the design model under the controller.
    br
        The input vector from ``yc``.
    cy
        The output row: ``y_l = cy^T x_l``.
    bbar
        ``[bm; 0; 0]``, the direction ``u_NN`` enters the error dynamics (19).
    B
        ``[0; I; 0]``, the direction ``Delta2`` enters (19).
    Cbar
        The measured error's matrix (20), ``z = Cbar E``.
    """

    Abar: Array
    br: Array
    cy: Array
    bbar: Array
    B: Array
    Cbar: Array

    def vector_field(self, x_l: Array, yc: Array) -> Array:
        """(6)."""
        return self.Abar @ x_l + self.br * yc

    def output(self, x_l: Array) -> Array:
        return self.cy @ x_l


def reference_model(model: DesignModel, controller: LinearController) -> ReferenceModel:
    """Assemble ``Abar`` and ``br`` of (4) from the design model and the controller.

    Parameters
    ----------
    model
        The design model (2).
    controller
        The linear controller (3).
    """
    Am, bm, cm, Bz = model.matrices()
    r, q, nc = model.relative_degree, model.F0.shape[0], controller.order
    Ac, bc, cc, dc = controller.Ac, controller.bc, controller.cc, controller.dc
    Abar = jnp.block(
        [
            [Am - dc * jnp.outer(bm, cm), Bz, jnp.outer(bm, cc)],
            [jnp.outer(model.g0, cm), model.F0, jnp.zeros((q, nc))],
            [-jnp.outer(bc, cm), jnp.zeros((nc, q)), Ac],
        ]
    )
    br = jnp.concatenate([bm * dc, jnp.zeros(q), bc])
    cy = jnp.concatenate([cm, jnp.zeros(q + nc)])
    bbar = jnp.concatenate([bm, jnp.zeros(q + nc)])
    B = jnp.concatenate([jnp.zeros((r, q)), jnp.eye(q), jnp.zeros((nc, q))])
    # (20): z = [y_l - y; x_cl - xc]
    Cbar = jnp.block(
        [
            [cm[None, :], jnp.zeros((1, q + nc))],
            [jnp.zeros((nc, r + q)), jnp.eye(nc)],
        ]
    )
    return ReferenceModel(Abar=Abar, br=br, cy=cy, bbar=bbar, B=B, Cbar=Cbar)
