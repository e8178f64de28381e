"""nmp_jax._control: design model and controller from python-control objects.

Expected values are independent of the code under test: transfer functions are
evaluated here from the DesignModel's own matrices (numpy, ``c^T (sI - A)^{-1} b``) or
from the input polynomials (``numpy.polyval``); the paper's numbers are those of
its Section 5. Tests that need python-control are skipped when it is absent; the
coefficient-list path (:func:`nmp_jax.design_model_from_transfer_function`) is tested
regardless.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

import nmp_jax as nj

OMEGA = np.logspace(-3, 3, 61)
S = np.concatenate([1j * OMEGA, 0.37 + 1j * OMEGA[::7], -0.55 + 0.8j + OMEGA[::9]])

#: the paper's (28) and (30), written out by hand (the paper's Section 5)
PAPER_MODEL = dict(F0=[[1.0]], g0=[2.0], h0=[-1.0], a=[-2.0], b=1.0)
PAPER_NUM, PAPER_DEN = [1.0, -1.0], [1.0, 1.0, 0.0]  # (29): (s - 1) / (s (s + 1))
PAPER_ABAR_EIG = np.array([-1.0, -0.8 - 0.6j, -0.8 + 0.6j])


@pytest.fixture(scope="module")
def ct():
    return pytest.importorskip("control")


# -- independent evaluation -------------------------------------------------------------


def model_state_space(dm: nj.DesignModel):
    """``(A, b, c)`` of (2), state ``[xi; zl]``, from ``DesignModel.matrices``."""
    Am, bm, cm, Bz = (np.asarray(M, float) for M in dm.matrices())
    F0, g0 = np.asarray(dm.F0, float), np.asarray(dm.g0, float)
    q = F0.shape[0]
    A = np.block([[Am, Bz], [np.outer(g0, cm), F0]])
    return A, np.concatenate([bm, np.zeros(q)]), np.concatenate([cm, np.zeros(q)])


def freq(A, b, c, d=0.0, s=S):
    n = A.shape[0]
    return np.array([c @ np.linalg.solve(si * np.eye(n) - A, b) + d for si in s])


def model_tf(dm, s=S):
    return freq(*model_state_space(dm), s=s)


def poly_tf(num, den, s=S):
    return np.polyval(num, s) / np.polyval(den, s)


def assert_same_response(H, G, rtol=1e-9):
    np.testing.assert_allclose(H, G, rtol=rtol, atol=rtol * np.max(np.abs(G)))


def sorted_eig(A):
    ev = np.linalg.eigvals(np.asarray(A))
    return ev[np.lexsort((np.round(ev.imag, 9), np.round(ev.real, 9)))]


# -- the paper's example ----------------------------------------------------------------


def test_paper_model_round_trip_transfer_function(ct):
    dm = nj.design_model_from_control(ct.tf(PAPER_NUM, PAPER_DEN))
    paper = nj.DesignModel(**PAPER_MODEL)
    assert dm.relative_degree == 1 and dm.order == 2
    # same transfer function as the paper's (28), and as (29) itself
    assert_same_response(model_tf(dm), model_tf(paper))
    assert_same_response(model_tf(dm), poly_tf(PAPER_NUM, PAPER_DEN))
    # the coordinate-free numbers: zero dynamics eigenvalue +1, a, b, and g0 h0
    np.testing.assert_allclose(np.asarray(dm.F0), [[1.0]])
    np.testing.assert_allclose(np.asarray(dm.a), [-2.0])
    np.testing.assert_allclose(float(dm.b), 1.0)
    np.testing.assert_allclose(float(dm.g0[0] * dm.h0[0]), 2.0 * -1.0)


def test_paper_controller(ct):
    c = nj.controller_from_control(ct.tf([-1.0, -1.0], [1.0, 2.6]))
    np.testing.assert_allclose(np.asarray(c.Ac), [[-2.6]])
    np.testing.assert_allclose(np.asarray(c.bc), [1.0])
    np.testing.assert_allclose(np.asarray(c.cc), [1.6])
    np.testing.assert_allclose(float(c.dc), -1.0)


def test_paper_reference_model(ct):
    """Abar's eigenvalues and y_l / yc = (1 - s) / (s^2 + 1.6 s + 1) (the paper's Section 5),
    with the model and controller given as python-control objects."""
    dm, c = nj.design_from_control(
        ct.tf(PAPER_NUM, PAPER_DEN),
        ct.tf([-1.0, -1.0], [1.0, 2.6]),
        plant=nj.CDC2002Plant(),
    )
    ref = nj.reference_model(dm, c)
    np.testing.assert_allclose(sorted_eig(ref.Abar), PAPER_ABAR_EIG, atol=1e-12)
    Abar, br, cy = (np.asarray(M, float) for M in (ref.Abar, ref.br, ref.cy))
    assert_same_response(freq(Abar, br, cy), poly_tf([-1.0, 1.0], [1.0, 1.6, 1.0]))
    # the same as the paper's own reference model
    paper_ref = nj.reference_model(nj.DesignModel(**PAPER_MODEL), c)
    np.testing.assert_allclose(sorted_eig(ref.Abar), sorted_eig(paper_ref.Abar), atol=1e-12)
    # and to_control gives that transfer function back
    sys_ref = nj.to_control(ref)
    assert_same_response(
        np.array([sys_ref(si) for si in S]).ravel(),
        poly_tf([-1.0, 1.0], [1.0, 1.6, 1.0]),
    )


def test_paper_model_from_state_space(ct):
    """A (minimal) state-space realisation, here not in normal form, gives the same
    transfer function; so does a non-monic, scaled transfer function."""
    sys_ss = ct.ss(ct.tf(PAPER_NUM, PAPER_DEN))
    T = np.array([[2.0, 1.0], [-0.5, 3.0]])
    sys_ss = ct.similarity_transform(sys_ss, T)
    dm = nj.design_model_from_control(sys_ss)
    assert_same_response(model_tf(dm), poly_tf(PAPER_NUM, PAPER_DEN))
    dm2 = nj.design_model_from_control(ct.tf([3.0, -3.0], [3.0, 3.0, 0.0]))
    assert_same_response(model_tf(dm2), poly_tf(PAPER_NUM, PAPER_DEN))


def test_paper_nominal_loop_unchanged(ct):
    """The converted model differs from (28) only by the scaling of zl; the plant, the
    controller and the reference model output are the same, so the nominal loop (no
    network, no compensator) gives the same y and y_ref."""
    dm, c = nj.design_from_control(ct.tf(PAPER_NUM, PAPER_DEN), ct.tf([-1.0, -1.0], [1.0, 2.6]))
    base = nj.Scenario(compensator=nj.CompensatorConfig(enabled=False))
    base = dataclasses.replace(base, simulation=nj.SimulationConfig(t1=2.0))
    conv = dataclasses.replace(base, model=dm, controller=c)
    nj.validate(conv)
    r0 = nj.run(base, network_enabled=False)
    r1 = nj.run(conv, network_enabled=False)
    np.testing.assert_allclose(np.asarray(r1.y), np.asarray(r0.y), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r1.y_ref), np.asarray(r0.y_ref), rtol=1e-10, atol=1e-12)


# -- the normal form in general ----------------------------------------------------------

SYSTEMS = [
    # (num, den): relative degree 1..4, zero dynamics of dimension 0..3, stable and not
    ([1.0, -1.0], [1.0, 1.0, 0.0]),
    ([2.0], [1.0, 3.0, 2.0]),
    ([-0.5, 1.0], [1.0, 2.0, 3.0, 1.0]),
    ([1.0, -2.0, 5.0], [2.0, 1.0, 4.0, 0.5, 3.0]),
    ([3.0, 1.0, -4.0, 2.0], [1.0, 0.5, -2.0, 1.0, 7.0]),
    ([-2.0, 0.3], [1.0, 0.0, 0.0, 0.0, 0.0, -1.0]),
    ([1.0, 0.0, 4.0], [1.0, 1.0, 2.0, 3.0, 4.0, 5.0]),
    ([0.0, 0.0, 1.5, -3.0], [1.0, 4.0, 6.0, 4.0]),  # leading zeros in num
]


@pytest.mark.parametrize("num,den", SYSTEMS)
def test_normal_form_transfer_function(num, den):
    dm = nj.design_model_from_transfer_function(num, den)
    n = np.trim_zeros(np.asarray(num, float), "f")
    d = np.asarray(den, float)
    assert dm.relative_degree == (d.size - 1) - (n.size - 1)
    assert dm.order == d.size - 1
    assert_same_response(model_tf(dm), poly_tf(n, d))
    # the zero dynamics have the zeros of G as eigenvalues; b is the high-frequency gain
    if n.size > 1:
        np.testing.assert_allclose(sorted_eig(dm.F0), sorted_eig(np.diag(np.roots(n))), atol=1e-9)
    np.testing.assert_allclose(float(dm.b), n[0] / d[0], rtol=1e-12)


@pytest.mark.parametrize("eps", [1e-2, 1e-4, 1e-5])
@pytest.mark.parametrize("r", [1, 2])
def test_slow_models_keep_their_remainder(eps, r):
    # zeros at eps, 2 eps; poles at -eps .. -(2 + r) eps: the remainder's coefficients
    # scale as eps^k. np.polydiv (before session 24) dropped those below 1e-8, so h0
    # was lost (response off by 120 %) from time constants of 1e4 s on
    n = np.poly([eps, 2 * eps])
    d = np.poly(-eps * np.arange(1, 3 + r))
    dm = nj.design_model_from_transfer_function(n, d)
    assert dm.relative_degree == r
    assert_same_response(model_tf(dm, s=eps * S), poly_tf(n, d, s=eps * S))


@pytest.mark.parametrize("num,den", SYSTEMS)
def test_control_objects_match_coefficients(ct, num, den):
    """TransferFunction, a similarity-transformed StateSpace, and to_control agree."""
    G = ct.tf(num, den)
    want = poly_tf(np.trim_zeros(np.asarray(num, float), "f"), den)
    dm_tf = nj.design_model_from_control(G)
    assert_same_response(model_tf(dm_tf), want)
    sys_ss = ct.ss(G)
    rng = np.random.default_rng(len(den))
    T = np.eye(sys_ss.nstates) + 0.3 * rng.standard_normal((sys_ss.nstates, sys_ss.nstates))
    dm_ss = nj.design_model_from_control(ct.similarity_transform(sys_ss, T))
    assert dm_ss.relative_degree == dm_tf.relative_degree
    assert_same_response(model_tf(dm_ss), want, rtol=1e-7)
    back = nj.to_control(dm_tf)
    assert_same_response(np.array([back(si) for si in S]).ravel(), want)


def test_round_off_leading_coefficients_dropped(ct):
    """python-control arithmetic can leave a round-off leading numerator coefficient;
    it must not turn a relative degree 1 model into a relative degree 0 one."""
    dm = nj.design_model_from_control(ct.tf([1e-17, 1.0, -1.0], [1.0, 1.0, 0.0]))
    assert dm.relative_degree == 1
    assert_same_response(model_tf(dm), poly_tf(PAPER_NUM, PAPER_DEN))
    # a model built by python-control arithmetic: (s - 1)/s * 1/(s + 1)
    G = ct.tf([1.0, -1.0], [1.0, 0.0]) * ct.tf([1.0], [1.0, 1.0])
    assert_same_response(model_tf(nj.design_model_from_control(G)), poly_tf(PAPER_NUM, PAPER_DEN))


def test_controller_state_space_kept(ct):
    A = np.array([[0.0, 1.0], [-2.0, -3.0]])
    B, C, D = np.array([[0.0], [1.0]]), np.array([[1.0, 0.5]]), np.array([[-0.7]])
    c = nj.controller_from_control(ct.ss(A, B, C, D))
    np.testing.assert_allclose(np.asarray(c.Ac), A)
    np.testing.assert_allclose(np.asarray(c.bc), B[:, 0])
    np.testing.assert_allclose(np.asarray(c.cc), C[0])
    np.testing.assert_allclose(float(c.dc), -0.7)
    # a strictly proper controller transfer function (dc = 0), and to_control back
    c2 = nj.controller_from_control(ct.tf([1.0, 2.0], [1.0, 3.0, 5.0]))
    np.testing.assert_allclose(float(c2.dc), 0.0)
    back = nj.to_control(c2)
    assert_same_response(
        np.array([back(si) for si in S]).ravel(), poly_tf([1.0, 2.0], [1.0, 3.0, 5.0])
    )


# -- errors -----------------------------------------------------------------------------


def _model_errors(ct):
    return [
        (ct.tf([1.0, 0.0, 0.0], [1.0, 1.0]), "improper"),
        (ct.tf([1.0, 1.0], [1.0, 2.0]), "relative degree 0"),
        (ct.ss([[-1.0]], [[1.0]], [[1.0]], [[2.0]]), "feedthrough"),
        (ct.tf([1.0, 1.0], [1.0, 3.0, 2.0]), "cancellation"),  # (s+1)/((s+1)(s+2))
        (
            ct.tf([1.0, -1.0], [1.0, 0.0, -1.0]),
            "cancellation",
        ),  # an unstable cancelled pair
        (
            ct.ss([[-1.0, 0.0], [0.0, -2.0]], [[1.0], [0.0]], [[1.0, 1.0]], [[0.0]]),
            "cancellation",
        ),  # not minimal
        (ct.tf([1.0], [1.0, 0.5], 0.1), "discrete-time"),
        (ct.tf([[[1.0], [1.0]]], [[[1.0, 1.0], [1.0, 2.0]]]), "SISO"),
        (
            ct.ss(np.zeros((2, 2)), np.zeros((2, 1)), np.zeros((1, 2)), np.zeros((1, 1))),
            "zero transfer function",
        ),
        (ct.tf([0.0], [1.0, 1.0]), "identically zero"),
    ]


def test_model_errors_name_the_argument(ct):
    for sys_, words in _model_errors(ct):
        with pytest.raises(ValueError, match="`model`") as e:
            nj.design_model_from_control(sys_)
        assert words in str(e.value), (words, str(e.value))


def test_relative_degree_and_order_must_fit_the_plant(ct):
    plant = nj.CDC2002Plant()  # r = 1, n = 3
    with pytest.raises(ValueError, match=r"`model` has relative degree r=2.*r=1 is needed"):
        nj.design_from_control(ct.tf([1.0], [1.0, 1.0, 1.0]), ct.tf([1.0], [1.0, 1.0]), plant=plant)
    with pytest.raises(ValueError, match=r"`model` has order m=4, more than the `plant`'s n=3"):
        nj.design_from_control(
            ct.tf([1.0, 1.0, 1.0, 1.0], [1.0, 2.0, 3.0, 4.0, 5.0]),
            ct.tf([1.0], [1.0, 1.0]),
            plant=plant,
        )
    with pytest.raises(ValueError, match=r"`model` has relative degree r=1.*r=3 is needed"):
        nj.design_model_from_control(ct.tf(PAPER_NUM, PAPER_DEN), relative_degree=3)


def test_controller_errors_name_the_argument(ct):
    cases = [
        (ct.tf([1.0, 0.0, 1.0], [1.0, 1.0]), "improper"),
        (ct.tf([2.0], [1.0]), "static gain"),
        (
            ct.ss(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[2.0]]),
            "static gain",
        ),
        (ct.tf([1.0], [1.0, 1.0], True), "discrete-time"),
        (ct.tf([[[1.0]], [[1.0]]], [[[1.0, 1.0]], [[1.0, 2.0]]]), "SISO"),
        (ct.tf([0.0], [1.0, 1.0]), "identically zero"),
    ]
    for sys_, words in cases:
        with pytest.raises(ValueError, match="`controller`") as e:
            nj.controller_from_control(sys_)
        assert words in str(e.value), (words, str(e.value))


def test_wrong_types(ct):
    with pytest.raises(TypeError, match="`model` must be a control.TransferFunction"):
        nj.design_model_from_control(([1.0], [1.0, 1.0]))
    with pytest.raises(TypeError, match="`controller` must be a control.TransferFunction"):
        nj.controller_from_control(-1.0)
    with pytest.raises(TypeError, match="`obj`"):
        nj.to_control(nj.CDC2002Plant())
    with pytest.raises(TypeError, match="`plant` must be an nmp_jax.AbstractPlant"):
        nj.design_from_control(
            ct.tf([1.0, -1.0], [1.0, 1.0, 0.0]), ct.tf([1.0], [1.0, 1.0]), plant="CDC2002"
        )


def test_coefficient_errors():
    with pytest.raises(ValueError, match="improper"):
        nj.design_model_from_transfer_function([1.0, 0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="relative degree 0"):
        nj.design_model_from_transfer_function([1.0, 2.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="cancellation at s = -2"):
        nj.design_model_from_transfer_function([1.0, 2.0], [1.0, 5.0, 6.0])
    with pytest.raises(ValueError, match="identically zero"):
        nj.design_model_from_transfer_function([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="`den`"):
        nj.design_model_from_transfer_function([1.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="`num`"):
        nj.design_model_from_transfer_function([[1.0, 2.0]], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="`den`.*non-finite"):
        nj.design_model_from_transfer_function([1.0], [1.0, np.nan])
    # a near cancellation counts only within the tolerance
    nj.design_model_from_transfer_function([1.0, 2.0 + 1e-3], [1.0, 5.0, 6.0])
    with pytest.raises(ValueError, match="cancellation"):
        nj.design_model_from_transfer_function([1.0, 2.0 + 1e-3], [1.0, 5.0, 6.0], cancel_tol=1e-2)
    # a NaN or negative tolerance switched the test off: (s + 1) / ((s + 1) (s + 2)) ran
    for tol in (np.nan, -1.0, np.inf):
        with pytest.raises(ValueError, match="`cancel_tol` must be a finite number >= 0"):
            nj.design_model_from_transfer_function([1.0, 1.0], [1.0, 3.0, 2.0], cancel_tol=tol)


# -- python-control stays optional ------------------------------------------------------


def test_missing_control_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)  # makes `import control` fail
    with pytest.raises(ImportError, match=r"pip install nmp_jax\[control\]"):
        nj.design_model_from_control(object())
    with pytest.raises(ImportError, match=r"pip install nmp_jax\[control\]"):
        nj.to_control(nj.DesignModel(**PAPER_MODEL))
    # the coefficient path does not need it
    dm = nj.design_model_from_transfer_function(PAPER_NUM, PAPER_DEN)
    assert_same_response(model_tf(dm), poly_tf(PAPER_NUM, PAPER_DEN))


def test_import_does_not_load_control():
    code = "import sys, nmp_jax; print('control' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
