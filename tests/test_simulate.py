"""nmp_jax.simulate: agreement with independent integrations, convergence order,
invariants of the loop, vmap/jit, gradients, and the divergence status."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    ADAPTIVE_M0,
    ADAPTIVE_T1,
    NOMINAL_T1,
    TS,
    X0,
    NominalLoopODE,
    adaptive_scenario,
    build_jit,
    central_fd_richardson,
    delta1_formula,
    delta2_formula,
    nominal_scenario,
    paper_scenario,
    simulate_scenario,
    sine_command,
)

import nmp_jax as nj

# ======================================================================================
# 4. The loop without the network against scipy.integrate.solve_ivp
# ======================================================================================

NOMINAL_CASES = {
    # compensator on: the LTR observer has a pole near -29, so rk4 needs h = Ts/4
    "compensator-rk4": dict(compensator=True, substeps=4),
    "no-compensator-rk4": dict(compensator=False, substeps=1),
    "compensator-tsit5-adaptive": dict(
        compensator=True, solver="tsit5", adaptive=True, rtol=1e-10, atol=1e-12
    ),
}


@pytest.mark.parametrize("case", list(NOMINAL_CASES))
def test_nominal_loop_matches_solve_ivp(case):
    s = nominal_scenario(**NOMINAL_CASES[case])
    r = simulate_scenario(s)
    assert r.status_name == "finished"
    t = np.asarray(r.t)
    np.testing.assert_allclose(t, TS * np.arange(round(NOMINAL_T1 / TS) + 1), atol=1e-12)
    ode = NominalLoopODE.from_loop(build_jit(s), sine_command())
    ref = ode.solve(X0, t, rtol=1e-10, atol=1e-12)
    for name in ("yc", "y", "y_ref", "u", "u_dc", "E", "E_hat"):
        got = np.asarray(getattr(r, name))
        np.testing.assert_allclose(
            got, ref[name].reshape(got.shape), rtol=0, atol=1e-6, err_msg=name
        )
    # the recorded uncertainties are the stated formulas along the trajectory
    np.testing.assert_allclose(
        np.asarray(r.delta1), [delta1_formula(x) for x in ref["x"]], atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(r.delta2).reshape(-1),
        [delta2_formula(x) for x in ref["x"]],
        atol=1e-6,
    )
    # and the network stays silent
    np.testing.assert_array_equal(np.asarray(r.u_nn), 0.0)
    # the run is non-trivial: the plant does not track (no NN), y moves by O(1)
    assert np.ptp(ref["y"]) > 0.5


# ======================================================================================
# 5. Plant = design model: E stays 0, y = y_ref, with the NN enabled
# ======================================================================================


def _design_model_plant():
    m = nj.Scenario().model
    return nj.LinearNormalFormPlant(m.F0, m.g0, m.h0, m.a, m.b)


LINEAR_T1 = 3.0


@pytest.fixture(scope="module")
def matched_run():
    s = paper_scenario(plant=_design_model_plant(), t1=LINEAR_T1)
    loop = build_jit(s)
    return s, loop, nj.simulate(loop, s.simulation)


def test_matched_plant_zero_error(matched_run):
    s, loop, r = matched_run
    assert loop.network_enabled and r.status_name == "finished"
    np.testing.assert_allclose(np.asarray(r.y), np.asarray(r.y_ref), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.E), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.E_hat), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.u_nn), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.delta1), 0.0, atol=1e-12)
    # the loop is really driven: y follows the square command's reference
    assert np.max(np.abs(np.asarray(r.y))) > 0.3


def test_matched_plant_weights_decay_by_sigma_modification(matched_run):
    # with E_hat = 0 the laws (22) reduce to M' = -F k M (M0 = 0 stays 0) and
    # N' = -G k N: N(t) = N0 exp(-G k t)
    s, loop, r = matched_run
    G, k = float(s.network.G), float(s.network.k)
    np.testing.assert_allclose(np.asarray(r.M_final), 0.0, atol=1e-14)
    np.testing.assert_allclose(
        np.asarray(r.N_final),
        np.asarray(loop.N0) * np.exp(-G * k * LINEAR_T1),
        rtol=1e-8,
    )
    norm_N0 = np.linalg.norm(np.asarray(loop.N0))
    np.testing.assert_allclose(
        np.asarray(r.norm_N), norm_N0 * np.exp(-G * k * np.asarray(r.t)), rtol=1e-8
    )


# ======================================================================================
# 6. Convergence order of the fixed-step solvers
# ======================================================================================

CONV_TS = 0.04  # a coarse sample period, halved by substeps; network off: a smooth ODE


@pytest.fixture(scope="module")
def convergence_reference():
    s = nominal_scenario(compensator=False, sample_period=CONV_TS)
    loop = build_jit(s)
    t = CONV_TS * np.arange(round(NOMINAL_T1 / CONV_TS) + 1)
    ref = NominalLoopODE.from_loop(loop, sine_command()).solve(X0, t, rtol=1e-13, atol=1e-15)
    return loop, ref


def _error(r, ref):
    return max(
        np.max(np.abs(np.asarray(getattr(r, k)).reshape(ref[k].shape) - ref[k]))
        for k in ("y", "y_ref", "E", "E_hat")
    )


def _observed_orders(loop, ref, solver, substeps):
    errs = []
    for m in substeps:
        cfg = nj.SimulationConfig(t1=NOMINAL_T1, solver=solver, substeps=m)
        errs.append(_error(nj.simulate(loop, cfg), ref))
    errs = np.array(errs)
    return errs, np.log2(errs[:-1] / errs[1:])


@pytest.mark.parametrize("solver,order", [("euler", 1), ("heun", 2), ("rk4", 4)])
def test_convergence_order(convergence_reference, solver, order):
    loop, ref = convergence_reference
    errs, p = _observed_orders(loop, ref, solver, (1, 2, 4))
    assert errs[-1] > 1e-12, "the error must stay above the reference's accuracy"
    assert abs(p[-1] - order) < 0.15, (errs, p)
    assert abs(p[0] - order) < 0.25, (errs, p)


@pytest.mark.slow
@pytest.mark.parametrize("solver,order", [("midpoint", 2), ("ralston", 2), ("bosh3", 3)])
def test_convergence_order_more_solvers(convergence_reference, solver, order):
    loop, ref = convergence_reference
    errs, p = _observed_orders(loop, ref, solver, (1, 2, 4))
    assert abs(p[-1] - order) < 0.2, (errs, p)


def test_implicit_solver_runs_nominal_loop_adaptively(convergence_reference):
    # diffrax's implicit solvers are made for adaptive steps: a step whose Newton solve
    # fails is retried smaller. On the paper's loop from a nonzero state that is needed.
    loop, ref = convergence_reference
    cfg = nj.SimulationConfig(
        t1=NOMINAL_T1, solver="kvaerno3", adaptive=True, rtol=1e-8, atol=1e-10
    )
    r = nj.simulate(loop, cfg)
    assert r.status_name == "finished"
    assert _error(r, ref) < 1e-6


def test_fixed_step_implicit_failure_is_reported_not_garbage(convergence_reference):
    # On fixed steps the same solve fails at the first step (the PID controller above
    # needed steps of ~5e-4 there); the run says so instead of returning garbage.
    loop, _ = convergence_reference
    r = nj.simulate(loop, nj.SimulationConfig(t1=NOMINAL_T1, solver="kvaerno3"))
    assert r.status_name == "solver_failure"
    assert float(r.t_diverged) == pytest.approx(CONV_TS)
    assert np.all(np.isnan(np.asarray(r.y)[1:]))


@pytest.mark.parametrize("solver", ["kvaerno4", "kvaerno5"])
def test_fixed_step_implicit_solvers_at_tolerances_near_roundoff(solver):
    # VeryChord judged its iteration diverged once its corrections reached roundoff:
    # at rtol 1e-12, atol 1e-14 the example was solver_failure within 0.22 s. The root
    # tolerances are now at least 100 ulps; the run agrees with RK4's (to its error)
    cfg = nj.SimulationConfig(t1=0.3, solver=solver, rtol=1e-12, atol=1e-14)
    r = nj.run(nj.Scenario(simulation=cfg))
    assert r.status_name == "finished"
    rk4 = nj.run(nj.Scenario(simulation=nj.SimulationConfig(t1=0.3)))
    np.testing.assert_allclose(np.asarray(r.y), np.asarray(rk4.y), rtol=0, atol=1e-8)


# ======================================================================================
# 7. vmap equals a loop of single runs; jit equals eager
# ======================================================================================


def _with(s, amplitude, F):
    return eqx.tree_at(lambda s: (s.command.amplitude, s.network.F), s, (amplitude, F))


def test_vmap_equals_loop_of_single_runs():
    s = adaptive_scenario(network={"M0": ADAPTIVE_M0})
    amps, Fs = jnp.array([1.0, 0.5, -0.8]), jnp.array([10.0, 2.0, 30.0])
    batched = jax.vmap(lambda a, F: nj.run(_with(s, a, F)))(amps, Fs)
    assert batched.y.shape == (3, round(ADAPTIVE_T1 / TS) + 1)
    assert list(batched.status_name) == ["finished"] * 3
    for i in range(3):
        single = simulate_scenario(_with(s, amps[i], Fs[i]))
        for name in nj.Result.ARRAYS + ("M_final", "N_final"):
            np.testing.assert_allclose(
                np.asarray(getattr(batched, name))[i], np.asarray(getattr(single, name)),
                rtol=1e-10, atol=1e-12, err_msg=name,
            )  # fmt: skip
    # the batch members really differ (the vmap did not broadcast one run)
    assert np.max(np.abs(np.asarray(batched.u_nn[0] - batched.u_nn[2]))) > 1e-3


def test_jit_equals_eager():
    s = adaptive_scenario(network={"M0": ADAPTIVE_M0})
    loop = build_jit(s)
    jitted = nj.simulate(loop, s.simulation)  # t1 = 5, compiled (shared with other tests)
    short = nj.SimulationConfig(t1=0.03)
    with jax.disable_jit():
        eager = nj.simulate(loop, short)
    n = 4
    for name in ("y", "y_ref", "u", "u_nn", "u_dc", "E", "E_hat", "norm_M", "norm_N"):
        np.testing.assert_allclose(
            np.asarray(getattr(eager, name)), np.asarray(getattr(jitted, name))[:n],
            rtol=1e-12, atol=1e-14, err_msg=name,
        )  # fmt: skip
    assert np.max(np.abs(np.asarray(eager.u_nn))) > 1e-3  # the network is active


# ======================================================================================
# 8. Gradients w.r.t. F, G, k against central finite differences
# ======================================================================================


def _with_gains(s, p):
    return eqx.tree_at(lambda s: (s.network.F, s.network.G, s.network.k), s, (p[0], p[1], p[2]))


def test_gradient_of_tracking_loss_matches_finite_differences():
    s = adaptive_scenario(network={"M0": ADAPTIVE_M0})

    def loss(p):
        r = nj.run(_with_gains(s, p))
        return jnp.mean((r.y - r.y_ref) ** 2)

    p0 = np.array([10.0, 10.0, 0.1])
    value, grad = jax.jit(jax.value_and_grad(loss))(jnp.asarray(p0))
    grad = np.asarray(grad)
    assert np.all(np.isfinite(grad)) and np.all(grad != 0.0)

    def loss_fd(p):  # a separate path: jit-compiled build, then simulate
        r = simulate_scenario(_with_gains(s, jnp.asarray(p)))
        return float(jnp.mean((r.y - r.y_ref) ** 2))

    assert loss_fd(p0) == pytest.approx(float(value), rel=1e-12)
    fd = central_fd_richardson(loss_fd, p0, 1e-3 * np.abs(p0))
    rel = np.abs(grad - fd) / np.abs(fd)
    assert np.all(rel <= 1e-5), (grad, fd, rel)


# ======================================================================================
# 15. Status: diverged runs are never silent
# ======================================================================================


def _check_divergence_record(r, t1):
    assert r.status_name == "diverged"
    t_div = float(r.t_diverged)
    assert 0 < t_div <= t1 and np.isfinite(t_div)
    assert abs(t_div / TS - round(t_div / TS)) < 1e-9  # at a sample instant
    t = np.asarray(r.t)
    before, after = t < t_div - 1e-9, t >= t_div - 1e-9
    assert after.any() and before.any()
    for name in ("y", "y_ref", "u", "u_nn", "E", "E_hat", "norm_M"):
        a = np.asarray(getattr(r, name))
        assert np.all(np.isfinite(a[before])), name
        assert np.all(np.isnan(a[after])), name
    return t_div


def test_divergence_check_is_the_max_norm_bound_with_nan_as_diverged():
    # the per-step check against its definition, max |x_i| <= bound over every leaf
    # (NaN and inf count as beyond it), on entries at, inside and beyond the bound
    from nmp_jax._simulate import _within

    rng = np.random.default_rng(0)
    # bound = inf: only a non-finite state is a divergence (|inf| <= inf held, so an
    # infinite state ran on as alive, found by a review)
    for bound in (1e6, np.inf):
        for case in range(40):
            x = rng.normal(size=27) * 10.0 ** rng.integers(0, 8)
            N = rng.normal(size=(6, 10)) * 10.0 ** rng.integers(0, 8)
            if case % 5 == 1:
                x[rng.integers(27)] = np.nan
            if case % 5 == 2:
                N[rng.integers(6), rng.integers(10)] = -np.inf
            if case % 5 == 3:
                N[0, 0] = -min(bound, 1e300)  # at the bound (or huge): within
            v = np.abs(np.concatenate([x, N.ravel()]))
            expected = np.isfinite(v).all() and v.max() <= bound
            got = bool(_within((jnp.asarray(x), jnp.asarray(N)), bound))
            assert got == bool(expected), (bound, case)


def test_an_infinite_state_is_a_divergence_without_a_bound():
    # huge gains overflow within 0.05 s; with no bound the first infinite state ends
    # the run, and every sample before it is finite
    sc = nj.Scenario(
        network=nj.NetworkConfig(F=1e6, G=1e6),
        simulation=nj.SimulationConfig(t1=0.1, divergence_bound=float("inf")),
    )
    r = nj.run(sc)
    t_div = _check_divergence_record(r, 0.1)
    bounded = nj.run(dataclasses.replace(sc, simulation=nj.SimulationConfig(t1=0.1)))
    assert float(bounded.t_diverged) < t_div  # 1e6 is crossed before inf


def test_forward_mode_form_gives_the_same_tangents():
    # SimulationConfig.differentiation changes only the form of N^T eta's derivative:
    # the tangents of a run (network gains F, G, k) agree, values bit for bit
    loop = build_jit(adaptive_scenario())
    cfg = nj.SimulationConfig(t1=0.5, save_every=50)

    def f(gains, c):
        net = eqx.tree_at(lambda n: (n.F, n.G, n.k), loop.network, gains)
        return nj.simulate(eqx.tree_at(lambda lp: lp.network, loop, net), c).metrics.sum_e2

    gains = (loop.network.F, loop.network.G, loop.network.k)
    ones = tuple(jnp.ones_like(g) for g in gains)
    fwd = dataclasses.replace(cfg, differentiation="forward")
    v_r, t_r = jax.jvp(lambda g: f(g, cfg), (gains,), (ones,))
    v_f, t_f = jax.jvp(lambda g: f(g, fwd), (gains,), (ones,))
    assert float(v_r) == float(v_f)
    np.testing.assert_allclose(float(t_f), float(t_r), rtol=1e-12)
    assert abs(float(t_r)) > 0
    with pytest.raises(ValueError, match="`differentiation`"):
        nj.SimulationConfig(differentiation="sideways")


def test_printed_observer_diverges_in_the_example():
    # observer (21) as printed does not see u_NN; in the example
    # the adaptive loop with it blows up within a few seconds (README)
    s = adaptive_scenario(observer={"variant": "printed"})
    r = simulate_scenario(s)
    t_div = _check_divergence_record(r, ADAPTIVE_T1)
    assert t_div < 3.0
    # what blows up is the adaptation: |M| grows by orders of magnitude before t_div
    norm_M = np.asarray(r.norm_M)
    assert np.nanmax(norm_M) > 100 * max(norm_M[10], 1e-3)


def test_known_input_observer_finishes():
    r = simulate_scenario(adaptive_scenario())
    assert r.status_name == "finished"
    assert np.isinf(float(r.t_diverged))
    for name in nj.Result.ARRAYS:
        assert np.all(np.isfinite(np.asarray(getattr(r, name)))), name


def test_large_command_finite_time_escape_matches_solve_ivp():
    # a big command drives the nominal loop into the finite-time escape of z1 z2^2;
    # solve_ivp locates the time the state crosses the divergence bound 1e6
    amplitude = 30.0
    s = nominal_scenario(compensator=False, command=nj.Command("sine", amplitude, 3.0))
    r = simulate_scenario(s)
    t_div = _check_divergence_record(r, NOMINAL_T1)
    ode = NominalLoopODE.from_loop(build_jit(s), sine_command(amplitude, 3.0))

    def crossing(t, w):
        return np.max(np.abs(w)) - 1e6

    crossing.terminal = True
    sol = ode.solve(X0, [0.0, NOMINAL_T1], events=crossing, rtol=1e-10, atol=1e-10)["sol"]
    (t_cross,) = sol.t_events[0]
    # the sampler checks at t_k: the first sample instant at or after the crossing
    assert t_cross <= t_div + 1e-9 and t_div - t_cross < 2 * TS + 1e-9, (t_cross, t_div)


def test_same_config_moderate_command_finishes():
    # the same (compiled) nominal loop with a moderate command stays bounded
    s = nominal_scenario(compensator=False, command=nj.Command("sine", 3.0, 3.0))
    assert simulate_scenario(s).status_name == "finished"


# ======================================================================================
# Down-sampling
# ======================================================================================


def test_save_every_keeps_every_nth_sample():
    s = nominal_scenario(compensator=False)
    full = simulate_scenario(s)
    s10 = nominal_scenario(compensator=False, save_every=10)
    sub = simulate_scenario(s10)
    np.testing.assert_allclose(np.asarray(sub.t), np.asarray(full.t)[::10], atol=1e-12)
    for name in ("y", "y_ref", "u", "E", "E_hat"):
        np.testing.assert_allclose(
            np.asarray(getattr(sub, name)),
            np.asarray(getattr(full, name))[::10],
            rtol=1e-12,
            atol=1e-14,
        )


def test_the_saved_file_keeps_the_metrics_of_every_sample():
    # traj.npz (Result.to_numpy) left the running metrics out: with save_every > 1 the
    # file could not give the RMS or max |u| that the command line prints
    full = simulate_scenario(nominal_scenario(compensator=False))
    saved = simulate_scenario(nominal_scenario(compensator=False, save_every=10)).to_numpy()
    e = np.asarray(full.y_ref) - np.asarray(full.y)
    assert int(saved["metrics.count"]) == e.size
    np.testing.assert_allclose(saved["metrics.sum_e2"], np.sum(e**2), rtol=1e-12)
    np.testing.assert_allclose(saved["metrics.max_abs_u"], np.max(np.abs(full.u)), rtol=1e-12)
    assert saved["y"].size < e.size / 9


def test_static_controller_runs():
    # nc = 0: u_ec = dc (yc - y), z is just y_ref - y; plant = model, so y = y_ref
    dc = 0.4
    lin = dict(F0=[[-1.0]], g0=[1.0], h0=[1.0], a=[-1.0], b=1.0)
    s = nj.Scenario(
        controller=nj.LinearController(np.zeros((0, 0)), np.zeros(0), np.zeros(0), dc),
        compensator=nj.CompensatorConfig(enabled=False),
        plant=nj.LinearNormalFormPlant(**lin),
        model=nj.DesignModel(**lin),
        command=nj.Command(kind="step", amplitude=1.0),
    )
    s = dataclasses.replace(
        s,
        simulation=nj.SimulationConfig(t1=120.0),
        network=dataclasses.replace(s.network, window=2),
    )
    r = nj.run(s, network_enabled=False)
    assert r.status_name == "finished"
    # slowest closed-loop pole -0.18: settled to 1e-9 by t = 120. Independent steady
    # state of x = [xi; z]: xi' = -xi + z + dc (1 - xi), z' = -z + xi
    Acl = np.array([[-1.0 - dc, 1.0], [1.0, -1.0]])
    x_ss = np.linalg.solve(Acl, -np.array([dc, 0.0]))
    np.testing.assert_allclose(float(r.y[-1]), x_ss[0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(r.y), np.asarray(r.y_ref), atol=1e-12)


# ======================================================================================
# 16. The lowered fixed-step path (nmp_jax._lowered) against the modules' own functions
# ======================================================================================

LOWERED_CASES = {
    "paper": dict(),
    "printed-observer": dict(observer={"variant": "printed"}),
    "no-compensator": dict(compensator={"enabled": False}),
    "no-network": dict(network={"enabled": False}),
    "disturbed": dict(
        disturbance=nj.DisturbanceConfig(
            noise_std=0.05,
            input_constant=0.1,
            input_step=0.3,
            input_step_time=0.0,
            saturation=0.7,
        ),
        fault=nj.FaultConfig("z1_z1", 0.5, 0.0),
    ),  # fmt: skip
}


@pytest.mark.parametrize("case", list(LOWERED_CASES))
def test_lowered_rates_match_vector_field(case):
    """On random states, ``N = alpha N_k + eta beta^T``, the lowered right-hand side
    equals ClosedLoop.vector_field (the LoopState's rates, ``N' = alpha' N_k + eta
    beta'^T``) and its signals equal ClosedLoop.signals."""
    from nmp_jax._closed_loop import Held
    from nmp_jax._lowered import StageState, lower

    s = paper_scenario(**LOWERED_CASES[case])
    loop = build_jit(s)
    low = lower(loop)
    rng = np.random.default_rng(5)
    x0 = loop.initial_state()
    for trial in range(4):
        x = jax.tree_util.tree_map(lambda a: jnp.asarray(rng.normal(size=a.shape)), x0)
        eta = jnp.asarray(rng.normal(size=loop.n_eta))
        held = Held(eta, jnp.asarray(rng.normal() * 0.1))
        t = jnp.asarray(rng.uniform(0.0, 30.0))
        alpha, beta = (
            jnp.asarray(rng.uniform(0.5, 1.5)),
            jnp.asarray(rng.normal(size=x.M[1:].shape)),
        )
        s0, c = low.start(low.to_fast(x), held)
        n = low.n_x  # z = [plant; lin; M; alpha; beta]
        st = StageState(s0.z.at[n].set(alpha).at[n + 1 :].set(beta))
        N = alpha * x.N + jnp.outer(eta, beta)
        xN = eqx.tree_at(lambda q: q.N, x, N)
        want = loop.vector_field(t, xN, held)
        sig = loop.signals(t, xN, held)
        got, gsig = low.rates(t, st, c)
        wfast = low.to_fast(want)
        pairs = [
            ("plant, lin, M", got.z[:n], wfast.x),
            ("N", got.z[n] * x.N + jnp.outer(eta, got.z[n + 1 :]), want.N),
            ("y", gsig.y, sig.y),
            ("y_ref", gsig.y_ref, sig.y_ref),
            ("u", gsig.u, sig.u),
            ("u_nn", gsig.u_nn, sig.u_nn),
        ]
        for name, a, b in pairs:
            scale = max(1.0, float(np.max(np.abs(np.asarray(b)), initial=0.0)))
            np.testing.assert_allclose(
                np.asarray(a), np.asarray(b), rtol=0, atol=1e-12 * scale,
                err_msg=f"{case} trial {trial}: {name}",
            )  # fmt: skip
        back = low.to_loop_state(low.to_fast(x))
        assert all(
            np.array_equal(a, b)
            for a, b in zip(
                jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(x), strict=True
            )
        )


@pytest.mark.parametrize(
    "sim",
    [
        dict(),
        # slow (two compiles each): test_every_path_takes_the_left_limits_at_a_step_end
        # compares the two steppers with two substeps and with another tableau (dopri5)
        pytest.param(dict(substeps=2), marks=pytest.mark.slow),
        pytest.param(dict(solver="bosh3"), marks=pytest.mark.slow),
    ],
    ids=["rk4", "rk4-substeps2", "bosh3"],
)
def test_lowered_path_matches_flat_path(sim):
    """The default ("unrolled", lowered) stepper and the diffrax stepper (the solver's
    own step on the flat state, ClosedLoop.vector_field) give the same run to roundoff,
    with noise, a disturbance, a fault and the network active."""
    s = paper_scenario(t1=3.0, network={"M0": ADAPTIVE_M0}, **LOWERED_CASES["disturbed"], **sim)
    loop = build_jit(s)
    fast = nj.simulate(loop, s.simulation)
    flat = nj.simulate(loop, dataclasses.replace(s.simulation, stepper="diffrax"))
    assert fast.status_name == flat.status_name == "finished"
    for name in nj.Result.ARRAYS + ("M_final", "N_final"):
        a, b = np.asarray(getattr(fast, name)), np.asarray(getattr(flat, name))
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-12, err_msg=name)
    for name in ("sum_e2", "sum_t_abs_e", "sum_u2", "max_abs_e", "max_abs_u", "max_abs_u_nn"):
        a, b = getattr(fast.metrics, name), getattr(flat.metrics, name)
        assert float(a) == pytest.approx(float(b), rel=1e-11, abs=1e-12), name
    assert int(fast.metrics.count) == int(flat.metrics.count)
    assert np.max(np.abs(np.asarray(fast.u_nn))) > 1e-3


def test_lowered_path_gradient_matches_flat_path_and_finite_differences():
    """Reverse mode through the lowered path (W depends on Q through P of (22)) equals
    reverse mode through the flat path, and central differences."""
    s = adaptive_scenario(t1=2.0, network={"M0": ADAPTIVE_M0})
    q0 = np.array([1.0, 2.0])

    def loss(q, stepper):
        Q = jnp.diag(jnp.concatenate([q, jnp.ones(4)]))
        sc = eqx.tree_at(lambda a: a.Q, s, Q, is_leaf=lambda a: a is None)
        cfg = dataclasses.replace(sc.simulation, stepper=stepper)
        r = nj.simulate(nj.build(sc, checks=False), cfg)
        return r.metrics.sum_e2 + jnp.sum(r.M_final**2)

    # the differences' values from the same compiled program as g_fast (one compile
    # fewer; its gradient output is unused there)
    fast = jax.jit(jax.value_and_grad(lambda q: loss(q, "unrolled")))
    g_fast = fast(jnp.asarray(q0))[1]
    g_flat = jax.jit(jax.grad(lambda q: loss(q, "diffrax")))(jnp.asarray(q0))
    np.testing.assert_allclose(np.asarray(g_fast), np.asarray(g_flat), rtol=1e-9)
    fd = central_fd_richardson(lambda q: float(fast(jnp.asarray(q))[0]), q0, 1e-3 * q0)
    np.testing.assert_allclose(np.asarray(g_fast), fd, rtol=1e-5)
    assert np.all(np.abs(fd) > 0)


def test_block_checkpointing_with_recorded_samples_equals_the_plain_scan():
    """Blocks over both scans of ``simulate``: 30 recorded blocks (3 checkpointed blocks
    of 8, xs reshaped, and a remainder of 6) each holding its 10 steps (3 blocks of 3
    and a remainder of 1). The trajectory and a gradient through it equal the plain
    scan's (both from one compiled program per scheme: the run is the gradient's
    auxiliary output)."""
    loop = build_jit(paper_scenario())
    runs, grads = [], []
    for ck in (None, 4):
        cfg = nj.SimulationConfig(t1=3.0, save_every=10, checkpoints=ck)

        def loss(F, cfg=cfg):
            r = nj.simulate(eqx.tree_at(lambda lp: lp.network.F, loop, F), cfg)
            return jnp.sum(r.y**2) + jnp.sum(r.E**2), r

        g, r = jax.jit(jax.grad(loss, has_aux=True))(loop.network.F)
        runs.append(r)
        grads.append(float(g))
    for name in nj.Result.ARRAYS:
        np.testing.assert_allclose(
            getattr(runs[1], name), getattr(runs[0], name), rtol=1e-12, atol=1e-14, err_msg=name
        )
    assert grads[0] != 0.0
    np.testing.assert_allclose(grads[1], grads[0], rtol=1e-12)


def test_command_limits_at_a_switch_survive_rounding():
    # the square wave of period 20 switches to -1 at 10 s and back to +1 at 20 s; the
    # times k Ts and (k - 1) Ts + Ts that meet a switch are rounded either side of it
    sq = nj.Command("square", 1.0, 20.0)
    for T, before, after_ in ((10.0, 1.0, -1.0), (20.0, -1.0, 1.0)):
        for t in (np.nextafter(T, 0.0), T, np.nextafter(T, 99.0)):
            assert float(sq(jnp.float64(t))) == after_, (T, t)
            assert float(sq(jnp.float64(t), left=True)) == before, (T, t)
        # away from the switch both sides are the value there
        assert float(sq(jnp.float64(T - 1e-6), left=True)) == before
        assert float(sq(jnp.float64(T + 1e-6), left=False)) == after_
    step = nj.Command("step", 2.0)
    assert [float(step(jnp.float64(0.0), left=lf)) for lf in (False, True)] == [2.0, 0.0]
    # float32 (a review in session 21: a tolerance floored at 16 ulps of 1 was wider than
    # a step of 1e-7 s): times near 0 keep their own few-ulp tolerance
    fast = nj.Command("square", 1.0, 2e-6)
    for t, right, left in ((0.0, 1.0, -1.0), (5e-7, 1.0, 1.0), (1e-6, -1.0, 1.0)):
        assert float(fast(jnp.float32(t))) == right, t
        assert float(fast(jnp.float32(t), left=True)) == left, t
    t32 = np.nextafter(np.float32(10.0), np.float32(99.0))
    assert float(sq(jnp.float32(t32), left=True)) == 1.0
    assert not bool(nj._command.after(jnp.float32(0.0), 1e-6))
    sine = nj.Command("sine", 1.0, 3.0)  # continuous: both limits are its value
    t = jnp.float64(0.7)
    assert float(sine(t, left=True)) == float(sine(t))
    assert float(sine(t)) == pytest.approx(np.sin(2 * np.pi * 0.7 / 3.0), rel=1e-14)


#: a switch on a sample instant (a fixed step's end) of each kind: the square command
#: (every 0.2 s), a step of the input disturbance, a fault
SWITCHES = {
    "command": dict(command=nj.Command("square", 1.0, 0.4)),
    "input_step": dict(disturbance=nj.DisturbanceConfig(input_step=0.3, input_step_time=0.5)),
    "fault": dict(fault=nj.FaultConfig(coefficient="z1_z1", value=1.2, time=0.3)),
}


def _switched(kinds, **sim):
    kw = {k: v for kind in kinds for k, v in SWITCHES[kind].items()}
    sc = paper_scenario(t1=1.0, **kw)
    return simulate_scenario(dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, **sim)))  # fmt: skip


def _max_diff(a, b) -> float:
    return max(
        float(np.max(np.abs(np.asarray(getattr(a, n)) - np.asarray(getattr(b, n)))))
        for n in ("y", "u", "u_nn")
    )


#: adaptive steps inside each interval (which has no switch inside): the reference
_ACCURATE = dict(solver="dopri5", adaptive=True, rtol=1e-12, atol=1e-14)


# the square command in the default run; the other kinds take the same left limits
# (nmp_jax._command.after), and test_every_path_takes_the_left_limits_at_a_step_end
# checks all three against the accurate reference (slow: three compiles each)
@pytest.mark.parametrize(
    "kind",
    ["command", *(pytest.param(k, marks=pytest.mark.slow) for k in SWITCHES if k != "command")],
)
def test_fixed_steps_keep_their_order_across_a_switch_on_a_step_end(kind):
    # A step integrates the inputs on its open interval: a stage at its end takes their
    # left limits (nmp_jax._command), so RK4 stays fourth order across a switch there.
    # Before session 21 that stage took the new values: an error of order h per switch
    # (3.3e-3 in y at 10 s in the paper's example), halved with h (measured here: error
    # ratios 2.00 for each kind, and 6e-3, 2.4e-3, 4.3e-5 at one step per interval).
    ref = _switched([kind], **_ACCURATE)
    e1 = _max_diff(_switched([kind], solver="rk4"), ref)
    e2 = _max_diff(_switched([kind], solver="rk4", substeps=2), ref)
    assert e1 < 1e-5  # measured 2.6e-8, 3.3e-6, 1.6e-8
    assert e1 / e2 > 10  # fourth order: 16 (measured 16.0-16.2)


@pytest.mark.parametrize(
    "solver,kind,order",
    [
        # the fault, where the Newton solve failed; the other two are slow (three compiles each)
        ("kvaerno5", "fault", 5),
        pytest.param("kvaerno5", "command", 5, marks=pytest.mark.slow),
        pytest.param("kvaerno4", "fault", 4, marks=pytest.mark.slow),
    ],
)
def test_a_stage_past_the_step_end_takes_the_left_limits_at_the_end(solver, kind, order):
    # Kvaerno4's and Kvaerno5's last stages lie past the step's end (c = 1.146, 1.230).
    # Until session 22 they took the new values of a switch there: first order (error
    # ratios 2.0 per halving of h, for every kind), and at the fault the Newton solve
    # failed in both (status solver_failure at 0.3 s). At the end's left limits they
    # keep their order (measured: Kvaerno5 ratios 32-40, Kvaerno4 15.5).
    ref = _switched([kind], **_ACCURATE)
    r1 = _switched([kind], solver=solver)
    assert r1.status_name == "finished"
    e1 = _max_diff(r1, ref)
    e2 = _max_diff(_switched([kind], solver=solver, substeps=2), ref)
    assert e1 < 2e-5  # measured up to 1.0e-5 (Kvaerno4), 4.2e-8 (Kvaerno5)
    assert e1 / e2 > 0.6 * 2**order


def test_every_path_takes_the_left_limits_at_a_step_end():
    kinds = list(SWITCHES)
    ref = _switched(kinds, **_ACCURATE)
    lowered = _switched(kinds, solver="rk4")
    # the flat state's path, through diffrax's own RK4 step
    flat = _switched(kinds, solver="rk4", stepper="diffrax")
    assert _max_diff(flat, lowered) < 1e-12
    # an FSAL method: its last stage, at the step's end, must not start the next step
    dopri = [_switched(kinds, solver="dopri5", stepper=s) for s in ("unrolled", "diffrax")]
    assert _max_diff(dopri[0], ref) < 1e-6  # measured 2.0e-8; 1e-3 before
    assert _max_diff(dopri[1], dopri[0]) < 1e-12
    # nor inside an interval: a fault between samples, on a substep's end (a review in
    # session 21: with FSAL kept after the first substep, 1e-8 apart)
    mid = dict(fault=nj.FaultConfig(coefficient="z1_z1", value=1.2, time=0.305))
    sc = paper_scenario(t1=0.5, substeps=2, **mid)
    runs = [
        simulate_scenario(
            dataclasses.replace(
                sc, simulation=dataclasses.replace(sc.simulation, solver="dopri5", stepper=s)
            )
        )  # fmt: skip
        for s in ("unrolled", "diffrax")
    ]
    assert _max_diff(runs[1], runs[0]) < 1e-12


@pytest.mark.parametrize("stepper", ["unrolled", "diffrax"])
def test_many_substeps_run_in_a_loop_with_the_unrolled_steps_numbers(stepper, monkeypatch):
    # an interval's fixed steps are unrolled into the program up to UNROLLED_SUBSTEPS
    # and looped beyond: 1,000 substeps, which the scenario check accepts, exhausted
    # 24 GB compiling when every step was unrolled (found by a review in session 21).
    # The loop takes the same steps: with the unrolling cut to 1, 4 substeps give the
    # unrolled program's numbers (a horizon no other test compiles, so no cached
    # program is reused)
    sc = paper_scenario(
        command=nj.Command("square", 1.0, 0.2),
        simulation={"t1": 0.37, "substeps": 4, "stepper": stepper},
    )
    unrolled = simulate_scenario(sc)
    monkeypatch.setattr(nj._simulate, "UNROLLED_SUBSTEPS", 1)
    looped = simulate_scenario(dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, t1=0.38)))  # fmt: skip
    n = unrolled.y.shape[0]
    for name in ("y", "u", "u_nn", "E_hat"):
        np.testing.assert_allclose(
            np.asarray(getattr(looped, name))[:n], np.asarray(getattr(unrolled, name)),
            rtol=0, atol=1e-13, err_msg=name,
        )  # fmt: skip
    if stepper == "unrolled":
        monkeypatch.undo()
        many = dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, t1=0.02, substeps=1000))  # fmt: skip
        r = simulate_scenario(many)
        assert r.status_name == "finished"
        np.testing.assert_allclose(np.asarray(r.y), np.asarray(unrolled.y)[:3], rtol=0, atol=1e-12)
