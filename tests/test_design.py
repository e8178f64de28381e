"""nmp_jax._design: design model (2), controller (3), reference model (4)-(6), and the
uncertainties Delta1, Delta2 of the example.

Expected values are hand-derived facts of the paper's Section 5, closed-form transfer
functions, and scipy.signal.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from helpers import (
    ABAR,
    AC,
    BBAR,
    BC,
    BR,
    BZ,
    CBAR,
    CC,
    CY,
    DC,
    TS,
    build_jit,
    delta1_formula,
    delta2_formula,
    match_multisets,
    paper_scenario,
    reference_step_response,
    simulate_scenario,
)

import nmp_jax as nj


@pytest.fixture(scope="module")
def paper_ref():
    s = nj.Scenario()
    return nj.reference_model(s.model, s.controller)


def test_paper_controller_fields():
    c = nj.Scenario().controller
    np.testing.assert_allclose(np.asarray(c.Ac), [[AC]], atol=1e-15)
    np.testing.assert_allclose(np.asarray(c.bc), [BC], atol=1e-15)
    np.testing.assert_allclose(np.asarray(c.cc), [CC], atol=1e-15)
    assert float(c.dc) == pytest.approx(DC, abs=1e-15)
    # and the realisation is -(s+1)/(s+2.6) at a few frequencies
    Ac, bc, cc, dc = float(c.Ac[0, 0]), float(c.bc[0]), float(c.cc[0]), float(c.dc)
    for w in (0.0, 0.5, 2.0, 10.0):
        s = 1j * w
        assert abs(cc * bc / (s - Ac) + dc + (s + 1) / (s + 2.6)) < 1e-14


def test_abar_br_match_paper(paper_ref):
    np.testing.assert_allclose(np.asarray(paper_ref.Abar), ABAR, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(paper_ref.br), BR, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(paper_ref.cy), CY, atol=0)
    np.testing.assert_allclose(np.asarray(paper_ref.bbar), BBAR, atol=0)
    np.testing.assert_allclose(np.asarray(paper_ref.B)[:, 0], BZ, atol=0)
    np.testing.assert_allclose(np.asarray(paper_ref.Cbar), CBAR, atol=0)


def test_abar_eigenvalues(paper_ref):
    ev = np.linalg.eigvals(np.asarray(paper_ref.Abar))
    assert match_multisets(ev, [-0.8 + 0.6j, -0.8 - 0.6j, -1.0]) < 1e-12


def test_reference_model_transfer_function(paper_ref):
    # y_l(s)/yc(s) = (1 - s)/(s^2 + 1.6 s + 1): unit DC gain, a zero at +1
    A, b, c = (np.asarray(m) for m in (paper_ref.Abar, paper_ref.br, paper_ref.cy))
    for w in (0.0, 0.1, 0.6, 1.0, 3.0, 20.0):
        s = 1j * w
        G = c @ np.linalg.solve(s * np.eye(3) - A, b)
        assert abs(G - (1 - s) / (s**2 + 1.6 * s + 1)) < 1e-12
    # scipy's view: the cubic ss2tf has the extra (s+1) that cancels
    num, den = scipy.signal.ss2tf(A, b[:, None], c[None, :], [[0.0]])
    np.testing.assert_allclose(den, np.polymul([1, 1.6, 1], [1, 1]), atol=1e-12)
    np.testing.assert_allclose(num[0], [0.0, -1.0, 0.0, 1.0], atol=1e-12)  # (1 - s)(s + 1)


def test_design_model_transfer_function():
    # (28)/(29): yl/u = (s - 1)/(s (s + 1)); a non-minimum-phase zero at +1
    m = nj.Scenario().model
    Am, bm, cm, Bz = (np.asarray(x) for x in m.matrices())
    A = np.block([[Am, Bz], [np.asarray(m.g0)[:, None] * cm[None, :], np.asarray(m.F0)]])
    np.testing.assert_allclose(A, [[-2.0, -1.0], [2.0, 1.0]], atol=0)
    b = np.r_[bm, 0.0]
    c = np.r_[cm, 0.0]
    for w in (0.1, 1.0, 5.0):
        s = 1j * w
        G = c @ np.linalg.solve(s * np.eye(2) - A, b)
        assert abs(G - (s - 1) / (s * (s + 1))) < 1e-12


def test_companion_matrices_relative_degree_3():
    # r = 3: Am is companion with last row a, bm = [0,0,b], cm = [1,0,0], Bz last row h0
    m = nj.DesignModel(
        F0=[[-1.0, 0.5], [0.0, -2.0]],
        g0=[1.0, 2.0],
        h0=[3.0, 4.0],
        a=[-1.0, -2.0, -3.0],
        b=2.0,
    )
    Am, bm, cm, Bz = (np.asarray(x) for x in m.matrices())
    np.testing.assert_array_equal(Am, [[0, 1, 0], [0, 0, 1], [-1, -2, -3]])
    np.testing.assert_array_equal(bm, [0, 0, 2])
    np.testing.assert_array_equal(cm, [1, 0, 0])
    np.testing.assert_array_equal(Bz, [[0, 0], [0, 0], [3, 4]])
    assert m.relative_degree == 3 and m.order == 5


def test_reference_model_general_matches_closed_loop_of_design_model():
    # Abar is the design model (2) closed by (3): compare with a hand-built interconnection
    rng = np.random.default_rng(0)
    m = nj.DesignModel(F0=[[-0.5]], g0=[1.0], h0=[0.7], a=[-1.0, -2.0], b=1.5)
    ctl = nj.LinearController(Ac=[[-3.0, 0.2], [0.0, -1.0]], bc=[1.0, 0.5], cc=[0.3, -0.4], dc=-0.8)
    ref = nj.reference_model(m, ctl)
    # state [x1, x2, z, xc1, xc2]; plant x1'=x2, x2'=h0 z + a.x + b u; z'=F0 z + g0 x1
    # u = cc.xc + dc (yc - x1); xc' = Ac xc + bc (yc - x1)
    for _ in range(3):
        x, yc = rng.standard_normal(5), rng.standard_normal()
        x1, x2, z, xc = x[0], x[1], x[2], x[3:]
        u = np.array([0.3, -0.4]) @ xc - 0.8 * (yc - x1)
        rhs = np.r_[
            x2,
            0.7 * z - 1.0 * x1 - 2.0 * x2 + 1.5 * u,
            -0.5 * z + 1.0 * x1,
            np.array([[-3.0, 0.2], [0.0, -1.0]]) @ xc + np.array([1.0, 0.5]) * (yc - x1),
        ]
        got = np.asarray(ref.vector_field(jnp.asarray(x), jnp.asarray(yc)))
        np.testing.assert_allclose(got, rhs, rtol=1e-13, atol=1e-13)


# -- Delta1, Delta2 of the example -----------------------------------------------------


@pytest.fixture(scope="module")
def paper_loop():
    return build_jit(paper_scenario())


def test_modelling_errors_match_stated_formulas(paper_loop):
    rng = np.random.default_rng(3)
    x0 = paper_loop.initial_state()
    for _ in range(8):
        xp, u = rng.uniform(-2, 2, 3), rng.uniform(-3, 3)
        x = nj.LoopState(
            **{
                **{
                    k: getattr(x0, k)
                    for k in (
                        "controller",
                        "reference",
                        "E_hat",
                        "compensator",
                        "M",
                        "N",
                    )
                },
                "plant": jnp.asarray(xp),
            }
        )
        d1, d2 = paper_loop.modelling_errors(jnp.asarray(0.0), x, jnp.asarray(u))
        assert float(d1) == pytest.approx(delta1_formula(xp), rel=1e-13, abs=1e-14)
        np.testing.assert_allclose(np.asarray(d2), [delta2_formula(xp)], rtol=1e-13, atol=1e-14)


def test_delta_from_design_model_methods():
    s = nj.Scenario()
    rng = np.random.default_rng(4)
    for _ in range(5):
        xi, z1, z2, u = rng.standard_normal(4)
        z0, xv = jnp.array([z1, z2]), jnp.array([xi])
        h = s.plant.h(z0, xv, u)
        d1 = s.model.delta1(h, z0[:1], xv, u)
        d2 = s.model.delta2(s.plant.internal(z0, xv)[:1], z0[:1], xv[0])
        assert float(d1) == pytest.approx(0.1 * z1 - 0.5 * z2, abs=1e-14)
        assert float(d2[0]) == pytest.approx(0.1 * z1 * z2**2 - 0.1 * z1 - 0.3 * xi, abs=1e-14)


# -- the reference model inside a simulation: closed-form step response -----------------


def test_reference_step_response_closed_form_vs_scipy():
    # the independent source itself: the closed form against scipy.signal.step
    t = np.linspace(0, 10, 201)
    _, y = scipy.signal.step(([-1.0, 1.0], [1.0, 1.6, 1.0]), T=t)
    np.testing.assert_allclose(reference_step_response(t), y, atol=1e-10)


@pytest.mark.parametrize("amplitude", [1.0, -0.7])
def test_simulated_reference_model_step_response(amplitude):
    s = paper_scenario(
        command=nj.Command("step", amplitude, 20.0),
        network={"enabled": False},
        compensator={"enabled": False},
        t1=6.0,
    )
    r = simulate_scenario(s)
    t = np.asarray(r.t)
    np.testing.assert_allclose(t, TS * np.arange(601), atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(r.y_ref), reference_step_response(t, amplitude), atol=1e-8
    )
    np.testing.assert_allclose(np.asarray(r.yc), amplitude, atol=0)
    # initial undershoot (non-minimum phase): y_ref goes the wrong way first
    assert np.sign(np.asarray(r.y_ref)[5]) == -np.sign(amplitude)
