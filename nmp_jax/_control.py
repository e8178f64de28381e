"""Design models and controllers given as python-control objects.

python-control is an optional extra (``pip install nmp_jax[control]``): it is imported
lazily, inside the functions that take or return its objects, and nothing else in
:mod:`nmp_jax` needs it. :func:`design_model_from_transfer_function` works on plain
coefficient lists and does not need it either.

The normal form (2) of a SISO, strictly proper ``G(s) = N(s) / D(s)``
----------------------------------------------------------------------
Let ``deg D = m``, ``deg N = m - r`` (``r >= 1`` the relative degree), ``D`` monic and
``N(s) = b Nm(s)`` with ``Nm`` monic of degree ``q = m - r``. Divide ``D`` by ``Nm``::

    D(s) = P(s) Nm(s) + R(s),   deg P = r (monic),  deg R < q.

Then ``y / u = b / (P(s) + R(s) / Nm(s))``, i.e. ``P(s) y = b u - (R(s) / Nm(s)) y``.
With ``xi = [y, y', ..., y^(r-1)]`` and ``zl`` the state of the controllable canonical
realisation of ``R(s) / Nm(s)`` driven by ``y`` (Byrnes-Isidori coordinates):

- ``F0`` is the companion matrix of ``Nm`` (last row ``-[n_0, ..., n_{q-1}]``), so the
  zero dynamics ``zl' = F0 zl + g0 y`` have the zeros of ``G`` as eigenvalues;
- ``g0 = e_q``;
- ``h0 = -[rho_0, ..., rho_{q-1}]`` (the coefficients of ``R``, lowest power first), so
  ``h0^T (sI - F0)^{-1} g0 = -R(s) / Nm(s)``;
- ``a_i = -p_{i-1}``, the coefficients of ``P(s) = s^r + p_{r-1} s^{r-1} + ... + p_0``,
  so ``xi_r' = h0^T zl + a^T xi + b u``;
- ``b`` is the high-frequency gain ``N``'s leading coefficient over ``D``'s.

The normal form is unique up to a change of coordinates ``zl -> T zl`` (``F0 -> T F0
T^{-1}``, ``g0 -> T g0``, ``h0 -> T^{-T} h0``); the paper's (28) is one such choice for
``(s - 1) / (s (s + 1))``, this construction gives another (``g0 = 1``, ``h0 = -2``
instead of ``g0 = 2``, ``h0 = -1``) with the same transfer function.

A pole-zero cancellation in ``G`` would put an unobservable mode into the zero dynamics
(a mode of ``F0`` that ``G`` does not show); it is refused, as are MIMO, discrete-time,
improper and biproper models.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._design import DesignModel, LinearController, ReferenceModel
from ._plant import AbstractPlant

_INSTALL_HINT = (
    "python-control is needed for this function (it is an optional extra of nmp_jax); "
    "install it with `pip install nmp_jax[control]` (or `pip install control`)"
)

#: default relative tolerance of the pole-zero cancellation test
CANCEL_TOL = 1e-6


def _control():
    try:
        import control
    except ImportError as e:  # pragma: no cover - exercised only without the extra
        raise ImportError(_INSTALL_HINT) from e
    return control


# -- polynomials ------------------------------------------------------------------------


def _poly(name: str, which: str, coeffs: Any) -> np.ndarray:
    try:
        p = np.atleast_1d(np.asarray(coeffs, dtype=float))
    except (TypeError, ValueError):
        raise ValueError(
            f"`{name}`: the {which} must be a sequence of real numbers, got {coeffs!r}"
        ) from None
    if p.ndim != 1 or p.size == 0:
        raise ValueError(
            f"`{name}`: the {which} must be a non-empty 1-D coefficient sequence, got shape {p.shape}"
        )
    if not np.all(np.isfinite(p)):
        raise ValueError(f"`{name}`: the {which} has non-finite coefficients {p}")
    return p


def _strip(p: np.ndarray, rtol: float = 0.0) -> np.ndarray:
    """Drop leading coefficients that are zero (or, with ``rtol``, negligible)."""
    scale = np.max(np.abs(p)) if p.size else 0.0
    nz = np.flatnonzero(np.abs(p) > rtol * scale) if scale > 0 else np.zeros(0, int)
    return p[nz[0] :] if nz.size else np.zeros(1)


def _cancellations(num: np.ndarray, den: np.ndarray, tol: float) -> list[complex]:
    """Zeros of ``num`` that coincide with roots of ``den`` (relative distance ``tol``)."""
    if num.size < 2 or den.size < 2:
        return []
    zeros, poles = np.roots(num), np.roots(den)
    out = []
    for z in zeros:
        if np.min(np.abs(poles - z)) <= tol * (1.0 + abs(z)):
            out.append(complex(z))
    return out


def _fmt_roots(roots) -> str:
    return ", ".join(
        f"{complex(r).real:.6g}" + (f"{complex(r).imag:+.6g}j" if abs(complex(r).imag) > 0 else "")
        for r in roots
    )


def _divide_by_monic(D: np.ndarray, Nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``D = P Nm + R`` by long division by the monic ``Nm`` (degree ``q``): ``P`` and
    the ``q`` coefficients of ``R``, none dropped. ``np.polydiv`` drops leading remainder
    coefficients below 1e-8 absolute, which lost ``h0`` of models with time constants of
    1e4 s and more."""
    q, rem = Nm.size - 1, np.array(D, dtype=float)
    P = np.zeros(D.size - q)
    for i in range(P.size):
        P[i] = rem[i]
        rem[i : i + q + 1] -= P[i] * Nm
    return P, rem[P.size :]


def _normal_form(name: str, num: np.ndarray, den: np.ndarray, cancel_tol: float) -> DesignModel:
    """``num / den`` (already stripped) -> :class:`DesignModel`; errors name ``name``."""
    if not (isinstance(cancel_tol, int | float | np.floating) and 0 <= cancel_tol < np.inf):
        # NaN or a negative tolerance would switch the cancellation test off
        raise ValueError(f"`cancel_tol` must be a finite number >= 0, got {cancel_tol!r}")
    if den[0] == 0:
        raise ValueError(f"`{name}`: the denominator's leading coefficient is zero")
    if np.all(num == 0):
        raise ValueError(f"`{name}`: the transfer function is identically zero")
    m, k = den.size - 1, num.size - 1
    if k > m:
        raise ValueError(
            f"`{name}` is improper (numerator degree {k} > denominator degree {m}); the "
            "design model must be strictly proper"
        )
    r = m - k
    if r < 1:
        raise ValueError(
            f"`{name}` is biproper (relative degree 0: numerator and denominator both of "
            f"degree {m}); the design model (2) must be strictly proper, relative degree r >= 1"
        )
    common = _cancellations(num, den, cancel_tol)
    if common:
        raise ValueError(
            f"`{name}` has a pole-zero cancellation at s = {_fmt_roots(common)}; the normal "
            "form (2) needs a minimal (coprime) model: cancel the common factor (e.g. "
            "control.minreal) so the zero dynamics hold no hidden mode"
        )
    b = num[0] / den[0]
    D = den / den[0]
    Nm = num / num[0]
    q = k
    P, R = _divide_by_monic(D, Nm)
    # P = s^r + p_{r-1} s^{r-1} + ... + p_0  (highest power first)
    a = -P[1:][::-1]  # [a_1 .. a_r] = -[p_0 .. p_{r-1}]
    F0 = np.zeros((q, q))
    if q:
        F0[:-1, 1:] = np.eye(q - 1)
        F0[-1, :] = -Nm[1:][::-1]
    g0 = np.zeros(q)
    if q:
        g0[-1] = 1.0
    h0 = -R[::-1]
    return DesignModel(F0=F0, g0=g0, h0=h0, a=a, b=b)


def design_model_from_transfer_function(
    num: Any, den: Any, *, cancel_tol: float = CANCEL_TOL
) -> DesignModel:
    """The design model (2) in normal form for ``G(s) = num(s) / den(s)``.

    Does not need python-control. See the module docstring for the construction.

    Parameters
    ----------
    num, den
        Polynomial coefficients, highest power first; ``G`` must be strictly proper,
        ``len(num) < len(den)`` after leading zeros are dropped.
    cancel_tol
        A zero within ``cancel_tol (1 + |z|)`` of a pole counts as a cancellation.

    Raises
    ------
    ValueError
        Naming ``num`` / ``den``: improper or biproper, zero numerator, pole-zero
        cancellation, malformed coefficients.

    Examples
    --------
    The paper's (29), ``(s - 1) / (s (s + 1))``::

        >>> m = design_model_from_transfer_function([1, -1], [1, 1, 0])
        >>> m.F0, m.g0, m.h0, m.a, m.b    # F0 = 1, g0 h0 = -2, a = -2, b = 1
    """
    n = _strip(_poly("num", "numerator", num))
    d = _strip(_poly("den", "denominator", den))
    if d.size == 1 and d[0] == 0:
        raise ValueError("`den`: the denominator is zero")
    return _normal_form("num / den", n, d, cancel_tol)


# -- python-control objects -------------------------------------------------------------


def _check_siso_continuous(name: str, sys: Any):
    control = _control()
    if not isinstance(sys, (control.TransferFunction, control.StateSpace)):
        raise TypeError(
            f"`{name}` must be a control.TransferFunction or control.StateSpace, got "
            f"{type(sys).__name__}"
        )
    if sys.ninputs != 1 or sys.noutputs != 1:
        raise ValueError(
            f"`{name}` must be SISO (one input, one output), got {sys.ninputs} input(s) "
            f"and {sys.noutputs} output(s)"
        )
    if control.isdtime(sys, strict=True):
        raise ValueError(
            f"`{name}` is discrete-time (dt = {sys.dt}); the method needs a continuous-time "
            "system (dt = 0)"
        )
    return control


def _markov_relative_degree(A, B, C, D, rtol: float) -> int:
    """Relative degree of a SISO state-space system from its Markov parameters; 0 if
    ``D`` is not negligible, ``-1`` if every Markov parameter vanishes."""
    nb, nc = np.linalg.norm(B), np.linalg.norm(C)
    na = max(np.linalg.norm(A, 2), 1.0) if A.size else 1.0
    if abs(D[0, 0]) > rtol * max(1.0, nb * nc):
        return 0
    v = B[:, 0]
    for k in range(1, A.shape[0] + 1):
        if abs(C[0] @ v) > rtol * nb * nc * na ** (k - 1):
            return k
        v = A @ v
    return -1


#: leading numerator coefficients below this fraction of the largest one are round-off
#: (python-control's arithmetic, ``feedback``, products) and are dropped
ROUND_OFF = 1e-12


def _tf_coefficients(name: str, sys: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(num, den)`` of a SISO continuous-time transfer function, leading zeros (and
    round-off, see :data:`ROUND_OFF`) of the numerator stripped."""
    num = np.asarray(sys.num[0][0], float)
    den = _strip(np.asarray(sys.den[0][0], float))
    if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
        raise ValueError(f"`{name}` has non-finite coefficients")
    if den.size == 1 and den[0] == 0:
        raise ValueError(f"`{name}` has a zero denominator")
    return _strip(num, ROUND_OFF), den


def _model_coefficients(sys: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(num, den)`` of the design model; for a state-space model the relative degree
    comes from its Markov parameters, so round-off in ``ss2tf`` cannot change it."""
    control = _check_siso_continuous("model", sys)
    if not isinstance(sys, control.StateSpace):
        return _tf_coefficients("model", sys)
    A, B = np.asarray(sys.A, float), np.asarray(sys.B, float)
    C, D = np.asarray(sys.C, float), np.asarray(sys.D, float)
    if not all(np.all(np.isfinite(M)) for M in (A, B, C, D)):
        raise ValueError("`model` has non-finite matrices")
    n = A.shape[0]
    if n == 0:
        return np.atleast_1d(D[0, 0]), np.ones(1)
    r = _markov_relative_degree(A, B, C, D, 1e-10)
    if r == 0:
        raise ValueError(
            f"`model` has a direct feedthrough D = {D[0, 0]:g} (relative degree 0); "
            "the design model (2) must be strictly proper, relative degree r >= 1"
        )
    if r < 0:
        raise ValueError("`model` has a zero transfer function (C A^k B = 0 for all k)")
    tf = control.ss2tf(sys)
    pad = lambda p: np.concatenate([np.zeros(max(0, n + 1 - p.size)), p])[-(n + 1) :]
    num = pad(np.asarray(tf.num[0][0], float))[r:]  # degree n - r, by the Markov parameters
    den = pad(np.asarray(tf.den[0][0], float))
    return num, den


def design_model_from_control(
    model: Any, *, relative_degree: int | None = None, cancel_tol: float = CANCEL_TOL
) -> DesignModel:
    """The design model (2), in normal form, of a python-control system.

    Parameters
    ----------
    model
        ``control.TransferFunction`` or ``control.StateSpace``: SISO, continuous-time,
        strictly proper, no pole-zero cancellation (a state-space model must be a
        minimal realisation). It is converted through its transfer function, so only
        the input-output behaviour counts (the normal form is unique up to ``zl``
        coordinates, see the module docstring). Leading numerator coefficients below
        :data:`ROUND_OFF` times the largest are taken as round-off and dropped; a
        state-space model's relative degree comes from its Markov parameters.
    relative_degree
        If given, the relative degree the model must have (the plant's ``r``).
    cancel_tol
        Relative tolerance of the pole-zero cancellation test.

    Returns
    -------
    DesignModel
        Its transfer function ``cm^T (sI - A)^{-1} bm`` (state ``[xi; zl]``) equals the
        model's; ``F0``'s eigenvalues are the model's zeros; ``len(a)`` is ``r``.

    Raises
    ------
    ValueError
        Naming ``model``: MIMO, discrete-time, improper, biproper (relative degree 0),
        zero, cancelling zeros, or a relative degree other than ``relative_degree``.
    TypeError
        If ``model`` is not a python-control LTI system.
    ImportError
        If python-control is not installed.
    """
    num, den = _model_coefficients(model)
    dm = _normal_form("model", num, den, cancel_tol)
    if relative_degree is not None and dm.relative_degree != int(relative_degree):
        raise ValueError(
            f"`model` has relative degree r={dm.relative_degree} (denominator degree "
            f"{den.size - 1} minus numerator degree {num.size - 1}), but r={relative_degree} "
            "is needed (the plant's relative degree)"
        )
    return dm


def controller_from_control(controller: Any) -> LinearController:
    """The linear controller (3) from a python-control system of ``u_ec / (yc - y)``.

    Parameters
    ----------
    controller
        ``control.TransferFunction`` (realised in controllable canonical form, as
        :meth:`LinearController.from_transfer_function`) or ``control.StateSpace``
        (its own realisation is kept: ``Ac, bc, cc, dc = A, B, C, D``). SISO,
        continuous-time, proper, with at least one state.

    Raises
    ------
    ValueError
        Naming ``controller``: MIMO, discrete-time, improper, static (no state).
    TypeError
        If ``controller`` is not a python-control LTI system.
    ImportError
        If python-control is not installed.

    Examples
    --------
    The paper's (30)::

        >>> controller_from_control(control.tf([-1, -1], [1, 2.6]))   # Ac=-2.6, bc=1, cc=1.6, dc=-1
    """
    control = _check_siso_continuous("controller", controller)
    if isinstance(controller, control.StateSpace):
        A = np.asarray(controller.A, float)
        B, C, D = (np.asarray(M, float) for M in (controller.B, controller.C, controller.D))
        if not all(np.all(np.isfinite(M)) for M in (A, B, C, D)):
            raise ValueError("`controller` has non-finite matrices")
        if A.shape[0] == 0:
            raise ValueError(
                "`controller` is a static gain (no state); the method needs a dynamic "
                "controller (3) with at least one state"
            )
        return LinearController(A, B[:, 0], C[0], D[0, 0])
    num, den = _tf_coefficients("controller", controller)
    if np.all(num == 0):
        raise ValueError("`controller` is identically zero")
    k, m = num.size - 1, den.size - 1
    if k > m:
        raise ValueError(
            f"`controller` is improper (numerator degree {k} > denominator degree {m}); "
            "the controller (3) must be proper"
        )
    if m == 0:
        raise ValueError(
            "`controller` is a static gain (denominator degree 0); the method needs a "
            "dynamic controller (3) with at least one state"
        )
    return LinearController.from_transfer_function(num, den)


def design_from_control(
    model: Any,
    controller: Any,
    *,
    plant: Any | None = None,
    cancel_tol: float = CANCEL_TOL,
) -> tuple[DesignModel, LinearController]:
    """Design model (2) and controller (3) from python-control systems.

    Parameters
    ----------
    model
        The design model ``y / u``; see :func:`design_model_from_control`.
    controller
        ``u_ec / (yc - y)``; see :func:`controller_from_control`.
    plant
        Optional :class:`~nmp_jax.AbstractPlant`: then the model's relative degree must
        equal the plant's, and its order may not exceed the plant's.
    cancel_tol
        Relative tolerance of the pole-zero cancellation test.

    Returns
    -------
    (DesignModel, LinearController)
        Ready for ``nmp_jax.Scenario(model=..., controller=...)`` or
        ``nmp_jax.assemble``. Whether the controller stabilises the model (``Abar``
        Hurwitz) is checked there (``nmp_jax.validate``), or see :func:`to_control`.

    Raises
    ------
    ValueError
        Naming ``model``, ``controller`` or ``plant`` when a form does not fit.
    """
    if plant is not None and not isinstance(plant, AbstractPlant):
        raise TypeError(f"`plant` must be an nmp_jax.AbstractPlant, got {type(plant).__name__}")
    r = None if plant is None else int(plant.relative_degree)
    dm = design_model_from_control(model, relative_degree=r, cancel_tol=cancel_tol)
    if plant is not None and dm.order > int(plant.order):
        raise ValueError(
            f"`model` has order m={dm.order}, more than the `plant`'s n={plant.order}; the "
            "design model may not exceed the plant"
        )
    return dm, controller_from_control(controller)


def to_control(obj: DesignModel | LinearController | ReferenceModel):
    """The python-control ``StateSpace`` of a design model, controller or reference model.

    - :class:`DesignModel`: ``u -> y``, state ``[xi; zl]``.
    - :class:`LinearController`: ``yc - y -> u_ec``, state ``xc``.
    - :class:`ReferenceModel`: ``yc -> y_l``, state ``x_l`` of (4).

    Parameters
    ----------
    obj
        The design model, controller or reference model.
    """
    control = _control()
    if isinstance(obj, DesignModel):
        Am, bm, cm, Bz = (np.asarray(M, float) for M in obj.matrices())
        F0, g0 = np.asarray(obj.F0, float), np.asarray(obj.g0, float)
        q = F0.shape[0]
        A = np.block([[Am, Bz], [np.outer(g0, cm), F0]])
        B = np.concatenate([bm, np.zeros(q)])[:, None]
        C = np.concatenate([cm, np.zeros(q)])[None, :]
        return control.ss(A, B, C, np.zeros((1, 1)))
    if isinstance(obj, LinearController):
        return control.ss(
            np.asarray(obj.Ac, float),
            np.asarray(obj.bc, float)[:, None],
            np.asarray(obj.cc, float)[None, :],
            np.asarray(obj.dc, float).reshape(1, 1),
        )
    if isinstance(obj, ReferenceModel):
        return control.ss(
            np.asarray(obj.Abar, float),
            np.asarray(obj.br, float)[:, None],
            np.asarray(obj.cy, float)[None, :],
            np.zeros((1, 1)),
        )
    raise TypeError(
        f"`obj` must be a DesignModel, LinearController or ReferenceModel, got {type(obj).__name__}"
    )
