"""nmp_jax._compensator: the Section 4 compensator (23)-(26), and the error dynamics
(19)/(26) of the assembled loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import (
    ABAR,
    ADAPTIVE_M0,
    BBAR,
    BZ,
    CBAR,
    build_jit,
    delta1_formula,
    delta2_formula,
    loop_state,
    match_multisets,
    paper_scenario,
    sigmoid,
)

import nmp_jax as nj


def scipy_lqr_ltr(A, b, C, lqr_Q, lqr_R, ltr_q):
    """LQR gain and LTR Kalman gain, from scipy's CARE."""
    X = scipy.linalg.solve_continuous_are(A, b[:, None], lqr_Q, np.array([[lqr_R]]))
    K = (b @ X) / lqr_R
    W = np.eye(A.shape[0]) + ltr_q**2 * np.outer(b, b)
    Y = scipy.linalg.solve_continuous_are(A.T, C.T, W, np.eye(C.shape[0]))
    return K, Y @ C.T


@pytest.mark.parametrize("lqr_R,ltr_q", [(1.0, 10.0), (0.3, 2.0), (5.0, 30.0)])
def test_separation_principle(lqr_R, ltr_q):
    comp = nj.design_compensator(
        jnp.asarray(ABAR),
        jnp.asarray(BBAR),
        jnp.asarray(CBAR),
        lqr_Q=jnp.eye(3),
        lqr_R=lqr_R,
        ltr_q=ltr_q,
    )
    K, Lf = scipy_lqr_ltr(ABAR, BBAR, CBAR, np.eye(3), lqr_R, ltr_q)
    np.testing.assert_allclose(np.asarray(comp.c_dc), -K, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(np.asarray(comp.B_dc), Lf, rtol=1e-9, atol=1e-11)
    L = np.asarray(
        nj.augmented_error_matrix(jnp.asarray(ABAR), jnp.asarray(BBAR), jnp.asarray(CBAR), comp)
    )
    expected = np.r_[
        np.linalg.eigvals(ABAR - np.outer(BBAR, K)), np.linalg.eigvals(ABAR - Lf @ CBAR)
    ]
    assert match_multisets(np.linalg.eigvals(L), expected) < 1e-7 * np.abs(expected).max()


@pytest.mark.parametrize("ltr_q", [10.0, 1e8, 1e9, 1e12])
def test_large_recovery_gain_L_is_hurwitz_by_its_separated_form(ltr_q):
    # at ltr_q >= 1e8 the Lyapunov test of L itself fails on its scaling although both
    # factors of the separated spectrum are stable (numpy's eig on each factor); the
    # check now tests L in the coordinates (E, E - x_dc), where it is block triangular
    comp = nj.design_compensator(
        jnp.asarray(ABAR), jnp.asarray(BBAR), jnp.asarray(CBAR),
        lqr_Q=jnp.eye(3), lqr_R=1.0, ltr_q=ltr_q,
    )  # fmt: skip
    assert bool(nj.care_converged(comp.riccati_residual))
    K, Lf = -np.asarray(comp.c_dc), np.asarray(comp.B_dc)
    factors = (ABAR - np.outer(BBAR, K), ABAR - Lf @ CBAR)
    assert all(np.max(np.linalg.eigvals(f).real) < 0 for f in factors)
    L = nj.augmented_error_matrix(jnp.asarray(ABAR), jnp.asarray(BBAR), jnp.asarray(CBAR), comp)
    T = np.asarray(nj.separation_coordinates(L, 3))
    np.testing.assert_allclose(T[:3, :3], factors[0], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(T[3:, 3:], factors[1], rtol=1e-13, atol=1e-13 * np.abs(Lf).max())
    assert np.max(np.abs(T[3:, :3])) <= 1e-15 * np.abs(Lf).max()
    assert bool(nj.is_hurwitz(jnp.asarray(T)))
    s = paper_scenario(compensator={"ltr_q": ltr_q})
    checks = nj.design_of(s, checks=False).checks()
    assert [bool(ok) for ok, m in checks if "L of (26)" in m] == [True]


def test_separation_coordinates_is_a_similarity():
    # any L of the right size: the same spectrum as numpy's eig of L; shapes checked
    rng = np.random.default_rng(3)
    L = rng.standard_normal((8, 8))
    T = np.asarray(nj.separation_coordinates(jnp.asarray(L), 4))
    assert match_multisets(np.linalg.eigvals(T), np.linalg.eigvals(L)) < 1e-12
    with pytest.raises(ValueError, match="`L` must have shape"):
        nj.separation_coordinates(jnp.asarray(L), 3)


def test_riccati_that_did_not_converge_is_a_design_failure():
    # the compensator's Riccati verdict is a design check, keyed "compensator"
    s = paper_scenario(compensator={"ltr_q": 1e14})
    failed = [m for ok, m in nj.design_of(s, checks=False).checks() if not bool(ok)]
    assert failed and failed[0].startswith("compensator: the LQR or LTR Riccati equation")
    # a number, not a flag, so that designs stay trees of floats (a bool field broke
    # jax.grad and tree arithmetic over designs, and lax.cond of designed and explicit)
    designed = nj.design_of(paper_scenario(), checks=False).compensator
    explicit = nj.Compensator(
        A_dc=designed.A_dc, B_dc=designed.B_dc, c_dc=designed.c_dc, d_dc=designed.d_dc
    )
    assert float(explicit.riccati_residual) == 0.0
    assert jax.tree.structure(explicit) == jax.tree.structure(designed)
    g = jax.grad(lambda c: jnp.sum(c.A_dc**2))(designed)
    np.testing.assert_allclose(np.asarray(g.A_dc), 2 * np.asarray(designed.A_dc), rtol=1e-15)


def test_L_check_takes_either_coordinates():
    # the separated form is the better scaled one for the observer-based compensator
    # at a large ltr_q (above); for the same compensator with its state x_dc scaled by
    # 1e-6 (the same transfer function, L's eigenvalues unchanged) it is the worse one,
    # and the first version of this check refused it (found by a review)
    designed = nj.design_compensator(
        jnp.asarray(ABAR), jnp.asarray(BBAR), jnp.asarray(CBAR),
        lqr_Q=jnp.eye(3), lqr_R=1.0, ltr_q=10.0,
    )  # fmt: skip
    s = 1e-6
    scaled = nj.Compensator(
        A_dc=designed.A_dc, B_dc=designed.B_dc * s, c_dc=designed.c_dc / s, d_dc=designed.d_dc
    )
    L = nj.augmented_error_matrix(jnp.asarray(ABAR), jnp.asarray(BBAR), jnp.asarray(CBAR), scaled)
    assert np.max(np.linalg.eigvals(np.asarray(L)).real) < 0
    assert not bool(nj.is_hurwitz(nj.separation_coordinates(L, 3)))
    loop = nj.build(nj.Scenario())
    d = nj.design(model=loop.model, controller=loop.controller, compensator=scaled, checks=False)
    assert all(bool(ok) for ok, _ in d.checks())


def test_loop_uses_the_designed_compensator():
    # the scenario keys reach the design: eig of the loop's L = LQR poles U LTR poles
    s = paper_scenario(compensator={"lqr_R": 0.5, "ltr_q": 4.0})
    loop = build_jit(s)
    K, Lf = scipy_lqr_ltr(ABAR, BBAR, CBAR, np.eye(3), 0.5, 4.0)
    expected = np.r_[
        np.linalg.eigvals(ABAR - np.outer(BBAR, K)), np.linalg.eigvals(ABAR - Lf @ CBAR)
    ]
    assert (
        match_multisets(np.linalg.eigvals(np.asarray(loop.observer.A)), expected)
        < 1e-7 * np.abs(expected).max()
    )


def test_augmented_error_matrix_is_26():
    rng = np.random.default_rng(0)
    p, nd = 2, 4
    Ad, Bd, c, d = (
        rng.standard_normal((nd, nd)),
        rng.standard_normal((nd, p)),
        rng.standard_normal(nd),
        rng.standard_normal(p),
    )
    comp = nj.Compensator(
        A_dc=jnp.asarray(Ad),
        B_dc=jnp.asarray(Bd),
        c_dc=jnp.asarray(c),
        d_dc=jnp.asarray(d),
    )
    L = np.asarray(
        nj.augmented_error_matrix(jnp.asarray(ABAR), jnp.asarray(BBAR), jnp.asarray(CBAR), comp)
    )
    expected = np.block([[ABAR + np.outer(BBAR, d @ CBAR), np.outer(BBAR, c)], [Bd @ CBAR, Ad]])
    np.testing.assert_allclose(L, expected, rtol=1e-14, atol=1e-14)
    # and the compensator's own equations (24)
    x, z = rng.standard_normal(nd), rng.standard_normal(p)
    np.testing.assert_allclose(
        np.asarray(comp.vector_field(jnp.asarray(x), jnp.asarray(z))),
        Ad @ x + Bd @ z,
        atol=1e-14,
    )
    assert float(comp.output(jnp.asarray(x), jnp.asarray(z))) == pytest.approx(
        c @ x + d @ z, abs=1e-14
    )


# -- the error dynamics of the assembled loop ------------------------------------------


@pytest.mark.parametrize("compensator", [False, True])
def test_loop_error_dynamics_are_19_and_26(compensator):
    """At random states: E' = L E + [bbar; 0] (u_NN - Delta1) - [B; 0] Delta2.

    ``E' `` is the time derivative of E(x) along the loop's own vector field (a jvp);
    L is built by hand from the paper's Abar and the compensator's matrices; u_NN from
    NumPy; Delta1, Delta2 from the stated formulas. The command yc(t) must cancel.
    """
    s = paper_scenario(compensator={"enabled": compensator}, network={"M0": ADAPTIVE_M0})
    loop = build_jit(s)
    rng = np.random.default_rng(1)
    nd = 3 if compensator else 0
    if compensator:
        c = loop.compensator
        Ad, Bd, cd, dd = (np.asarray(m) for m in (c.A_dc, c.B_dc, c.c_dc, c.d_dc))
        L = np.block([[ABAR + np.outer(BBAR, dd @ CBAR), np.outer(BBAR, cd)], [Bd @ CBAR, Ad]])
    else:
        L = ABAR
    b_a, B_a = np.r_[BBAR, np.zeros(nd)], np.r_[BZ, np.zeros(nd)]
    x0 = loop.initial_state()
    for trial in range(3):
        x = loop_state(
            loop,
            plant=rng.uniform(-1, 1, 3),
            controller=rng.uniform(-1, 1, 1),
            reference=rng.uniform(-1, 1, 3),
            E_hat=rng.uniform(-1, 1, x0.E_hat.shape[0]),
            compensator=rng.uniform(-1, 1, nd),
            M=rng.uniform(-1, 1, x0.M.shape[0]),
            N=rng.uniform(-1, 1, x0.N.shape),
        )
        t = jnp.asarray(0.37 + trial)
        _, held = loop.sample(
            jnp.asarray(5), loop.initial_buffer(), x, jnp.asarray(rng.uniform(-1, 1))
        )
        xdot = loop.vector_field(t, x, held)
        E, Edot = jax.jvp(lambda x, t=t, held=held: loop.signals(t, x, held).E, (x,), (xdot,))
        E, Edot = np.asarray(E), np.asarray(Edot)
        xp = np.asarray(x.plant)
        eta = np.asarray(held.eta)
        u_nn = np.asarray(x.M) @ np.r_[1.0, sigmoid(np.asarray(x.N).T @ eta)]
        expected = L @ E + b_a * (u_nn - delta1_formula(xp)) - B_a * delta2_formula(xp)
        np.testing.assert_allclose(Edot, expected, rtol=1e-12, atol=1e-12)
