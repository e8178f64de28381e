"""nmp_jax._plant: the example plant (27) and the linear normal-form plant."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_fd, match_multisets, plant27

import nmp_jax as nj


def test_cdc2002_plant_vector_field_is_27():
    p = nj.CDC2002Plant()
    assert p.relative_degree == 1 and p.order == 3
    rng = np.random.default_rng(0)
    for _ in range(10):
        x, u = rng.uniform(-3, 3, 3), rng.uniform(-3, 3)
        got = np.asarray(p.vector_field(jnp.asarray(x), jnp.asarray(u)))
        np.testing.assert_allclose(got, plant27(x, u), rtol=1e-14, atol=1e-14)
        assert float(p.output(jnp.asarray(x))) == x[0]


@pytest.mark.parametrize("p1,p2", [(3, 1), (1, 2), (3, 2)])
def test_cdc2002_plant_xi_powers(p1, p2):
    # the garbled readings of (27): xi^3 in z1', xi^2 in z2'
    p = nj.CDC2002Plant(xi_power_z1=p1, xi_power_z2=p2)
    rng = np.random.default_rng(p1 + 10 * p2)
    for _ in range(5):
        xi, z1, z2 = x = rng.uniform(-2, 2, 3)
        u = rng.uniform(-1, 1)
        expected = [
            -2 * xi - 0.9 * z1 - 0.5 * z2 + u,
            0.9 * z1 + 0.1 * z1 * z2**2 + 1.7 * xi**p1,
            -3 * z2 + z1 + xi**p2,
        ]
        np.testing.assert_allclose(
            np.asarray(p.vector_field(jnp.asarray(x), u)),
            expected,
            rtol=1e-13,
            atol=1e-13,
        )


def test_cdc2002_plant_coefficients_are_parameters():
    p = nj.CDC2002Plant(xi_xi=-1.0, z1_z1z2sq=0.0, z2_xi=0.5, xi_u=2.0)
    x, u = np.array([0.5, -1.0, 2.0]), 0.3
    expected = [-0.5 + 0.9 - 1.0 + 0.6, -0.9 + 0.85, -6.0 - 1.0 + 0.25]
    np.testing.assert_allclose(np.asarray(p.vector_field(jnp.asarray(x), u)), expected, atol=1e-14)


def test_zero_dynamics_are_non_minimum_phase():
    # y = 0 (xi = 0): z1' = 0.9 z1 + 0.1 z1 z2^2, z2' = -3 z2 + z1; linearised at 0
    p = nj.CDC2002Plant()
    f = lambda z: np.asarray(p.internal(jnp.asarray(z), jnp.zeros(1)))
    J_fd = central_fd(f, np.zeros(2), 1e-5).T  # rows: outputs
    np.testing.assert_allclose(J_fd, [[0.9, 0.0], [1.0, -3.0]], atol=1e-9)
    assert match_multisets(np.linalg.eigvals(J_fd), [0.9, -3.0]) < 1e-8


def test_plant_jacobian_autodiff_vs_fd():
    p = nj.CDC2002Plant()
    x0, u0 = np.array([0.4, -0.7, 1.2]), 0.5
    J_ad = np.asarray(jax.jacfwd(lambda x: p.vector_field(x, jnp.asarray(u0)))(jnp.asarray(x0)))
    J_fd = central_fd(lambda x: plant27(x, u0), x0, 1e-6).T
    np.testing.assert_allclose(J_ad, J_fd, rtol=1e-8, atol=1e-9)


def test_linear_normal_form_plant_equals_design_model():
    m = nj.Scenario().model
    p = nj.LinearNormalFormPlant(m.F0, m.g0, m.h0, m.a, m.b)
    assert p.relative_degree == 1 and p.order == 2
    A = np.array([[-2.0, -1.0], [2.0, 1.0]])  # (28): xi' = -2 xi - z + u, z' = z + 2 xi
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, u = rng.standard_normal(2), rng.standard_normal()
        np.testing.assert_allclose(
            np.asarray(p.vector_field(jnp.asarray(x), u)),
            A @ x + np.r_[u, 0.0],
            atol=1e-14,
        )


def test_linear_normal_form_plant_relative_degree_2_with_extra_modes():
    p = nj.LinearNormalFormPlant(
        F0=[[-1.0]], g0=[0.5], h0=[2.0], a=[-1.0, -3.0], b=4.0,
        F_extra=[[-5.0]], g_extra=[1.5], h_extra=[0.25],
    )  # fmt: skip
    assert p.relative_degree == 2 and p.order == 4
    x1, x2, z, w = x = np.array([0.3, -0.2, 0.7, -1.1])
    u = 0.6
    expected = [
        x2,
        2.0 * z + 0.25 * w - x1 - 3.0 * x2 + 4.0 * u,
        -z + 0.5 * x1,
        -5.0 * w + 1.5 * x1,
    ]
    np.testing.assert_allclose(np.asarray(p.vector_field(jnp.asarray(x), u)), expected, atol=1e-14)
