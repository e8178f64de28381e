"""Gradient tuning: gradients against central finite differences, forward vs reverse,
divergence, a short tuning run, held-out evaluation and resume."""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import DESIGN_PRIMITIVES, central_fd_richardson, compiled_programs, program_primitives

import nmp_jax as nj
from nmp_jax._sweep import Perturbation
from nmp_jax._tune import (
    FORWARD_MAX_SCALARS,
    LossWeights,
    Objective,
    auto_blocks,
    cvar,
    evaluate_heldout,
    gradient,
    initial_theta,
    resolve_mode,
    resolve_tunables,
    tune,
    value,
)

ALL = ["F", "G", "k", "Q", "speed", "lqr_R", "ltr_q", "lqr_Q", "slope", "bias", "init_scale"]


def scenario(t1=10.0, **observer):
    sc = nj.Scenario()
    sc = dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, t1=t1))
    if observer:
        sc = dataclasses.replace(sc, observer=dataclasses.replace(sc.observer, **observer))
    return sc


def richardson_fd(f, theta, path, index, h):
    """``helpers.central_fd_richardson`` of ``f(theta)`` in one entry of ``theta[path]``."""
    shape, flat = theta[path].shape, theta[path].reshape(-1)

    def at(x):
        return float(f({**theta, path: flat.at[index].set(x).reshape(shape)}))

    return float(central_fd_richardson(at, flat[index], h))


# One objective structure for every test below: the compiled value, gradient and tuning
# step are shared (each compile costs tens of seconds on this machine).
WEIGHTS = LossWeights(ise=1.0, itae=0.1, effort=0.01, weight_norm=1.0)
OPT = optax.adam(0.05)


@pytest.fixture(scope="module")
def all_params():
    # 10 s: long enough for the weights to move (|M| grows from 0 to ~1e-2)
    sc, tun = resolve_tunables(scenario(10.0), ALL)
    obj = Objective(sc, tuple(tun), WEIGHTS, checkpoints=16)
    theta = initial_theta(sc, tun)
    loss, grad = gradient(obj, theta)
    return obj, theta, loss, grad


def test_every_tunable_gradient_matches_finite_differences(all_params):
    obj, theta, loss, grad = all_params
    f = lambda th: value(obj, th)
    assert np.isfinite(float(loss))
    gmax = float(np.max(np.abs(np.concatenate([np.ravel(v) for v in grad.values()]))))
    checked = 0
    for path, g in grad.items():
        g = np.asarray(g).reshape(-1)
        for i in range(g.size):
            fd = richardson_fd(f, theta, path, i, h=1e-3)
            scale = max(abs(fd), 1e-3 * gmax)
            assert abs(g[i] - fd) <= 1e-5 * scale, (path, i, g[i], fd)
            checked += 1
    assert checked == sum(np.size(v) for v in theta.values()) >= 11


def test_sensitivity_against_finite_differences(all_params):
    # the README's sensitivity table: |d loss / d theta| by parameter, a matrix's as the
    # norm over its Cholesky factor's entries; against Richardson differences of the
    # loss in theta (a log gain, bias as it is, Q's 21 factor entries)
    from nmp_jax._tune import sensitivity

    obj, theta, _, grad = all_params
    sens = sensitivity(obj, theta)
    assert set(sens) == set(grad)
    f = lambda th: value(obj, th)
    for path in ("network.F", "network.bias", "Q"):
        fd = [richardson_fd(f, theta, path, i, h=1e-3) for i in range(np.size(theta[path]))]
        assert sens[path] == pytest.approx(float(np.linalg.norm(fd)), rel=1e-5), path


def test_adaptation_matters_on_the_gradient_horizon(all_params):
    # the network's gains have a nonzero effect: the loss moves when F does
    obj, theta, _, grad = all_params
    assert abs(float(grad["network.F"])) > 1e-6
    r = nj.run(obj.scenario)
    assert float(jnp.linalg.norm(r.M_final)) > 1e-3


def test_forward_and_reverse_mode_agree(all_params):
    obj, theta, l_rev, g_rev = all_params  # reverse mode, 16 checkpointed blocks
    l_fwd, g_fwd = gradient(obj, theta, mode="forward")
    np.testing.assert_allclose(float(l_rev), float(l_fwd), rtol=1e-12)
    for k in g_rev:
        np.testing.assert_allclose(g_fwd[k], g_rev[k], rtol=1e-8, atol=1e-12)
    with pytest.raises(ValueError, match="treeverse"):
        gradient(dataclasses.replace(obj, checkpointing="treeverse"), theta, mode="forward")
    # "auto" with 11 tunables is reverse mode: the fixture's compiled gradient
    l_auto, g_auto = gradient(obj, theta, mode="auto")
    assert float(l_auto) == float(l_rev)
    for k in g_rev:
        np.testing.assert_array_equal(g_auto[k], g_rev[k])
    for bad in (lambda: gradient(obj, theta, mode="sideways"), lambda: tune(obj, mode="fwd")):
        with pytest.raises(ValueError, match="`mode` must be one of"):
            bad()


def test_auto_mode_is_forward_for_a_handful_of_scalars(all_params):
    obj, _, _, _ = all_params  # 11 tunables, Q among them
    sc, tun, _ = _fgk(3.0)
    fgk = Objective(sc, tun)
    assert resolve_mode(fgk, "auto") == "forward"
    assert (
        resolve_mode(dataclasses.replace(fgk, checkpoints=4, checkpointing="treeverse"), "auto")
        == "reverse"
    )
    assert resolve_mode(obj, "auto") == "reverse"
    # a Cholesky factor counts its lower triangle: Q of an n x n observer error
    (q,) = [t for t in obj.tunables if t.path == "Q"]
    n = q.shape[0]
    assert q.size == n * (n + 1) // 2 == np.size(initial_theta(obj.scenario, (q,))["Q"])
    assert sum(t.size for t in obj.tunables) > FORWARD_MAX_SCALARS >= sum(t.size for t in tun)


@pytest.mark.parametrize(
    "sim,names",
    [
        (dict(solver="dopri5", adaptive=True), "simulation.adaptive"),
        (dict(solver="kvaerno5"), "simulation.solver"),
        (dict(solver="rk4", stepper="diffrax"), "simulation.stepper"),
    ],
)
def test_forward_mode_is_refused_where_it_has_no_rule_and_auto_takes_reverse(sim, names):
    # diffrax's adaptive loop, its own step and the implicit solvers' root finders are
    # custom_vjp functions: jax.jvp of them is a TypeError from deep inside JAX, which
    # the default `auto` mode reached for any handful of tuned numbers (found by a
    # review in session 21)
    sc, tun, theta = _fgk(0.05)
    sc = dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, **sim))
    obj = Objective(sc, tun)
    assert resolve_mode(obj, "auto") == "reverse"
    with pytest.raises(ValueError, match=f"`mode`: .*{names}"):
        gradient(obj, theta, mode="forward")


def _fgk(t1):
    sc, tun = resolve_tunables(scenario(t1), ["F", "G", "k"])
    return sc, tuple(tun), initial_theta(sc, tun)


def test_the_design_is_made_outside_the_gradient_unless_it_is_tuned(monkeypatch):
    # F, G, k do not feed the design: the gradient's program takes it as an input, made
    # once by a program of its own; the same loss and gradient as with the design
    # traced into the gradient's program
    sc, tun, theta = _fgk(3.0)
    obj = Objective(sc, tun, WEIGHTS)
    programs = program_primitives(
        lambda th: nj._tune._gradient(nj._tune._designed(obj), th, "reverse"), theta
    )
    assert set(programs) == {"_design_program", "_value_and_grad"}, programs
    assert not DESIGN_PRIMITIVES & programs["_value_and_grad"]
    loss, g = gradient(obj, theta)
    with monkeypatch.context() as m:
        m.setattr(nj._tune, "_designed", lambda o: o)
        (inside,) = program_primitives(lambda th: nj._tune._gradient(obj, th, "reverse"), theta)
        assert inside == "_value_and_grad"
        loss_in, g_in = gradient(obj, theta)
    np.testing.assert_allclose(float(loss), float(loss_in), rtol=1e-13)
    for k in g:
        np.testing.assert_allclose(g[k], g_in[k], rtol=1e-11, atol=1e-15)
    # a design carried over to another scenario is made afresh: the faster observer's
    # loss, not the old one's
    faster = dataclasses.replace(sc, observer=nj.ObserverConfig(speed=6.0))
    stale = dataclasses.replace(nj._tune._designed(obj), scenario=faster)
    fresh = value(Objective(faster, tun, WEIGHTS), theta)
    assert abs(float(fresh) - float(value(obj, theta))) > 1e-6 * abs(float(fresh))
    assert float(value(stale, theta)) == float(fresh)
    # Q feeds P, and the observer speed K and P: their design stays on the gradient path
    # (their gradients: the finite-difference test above), and a given design is refused
    sc_q, tun_q = resolve_tunables(scenario(3.0), ["F", "Q"])
    obj_q = Objective(sc_q, tuple(tun_q), WEIGHTS)
    assert nj._tune._designed(obj_q).design is None
    with pytest.raises(nj.ScenarioError, match="design: is given, but 'Q' feeds the design"):
        dataclasses.replace(obj_q, design=nj.design_of(sc_q, checks=False))
    perts = (Perturbation("observer.speed", "uniform", relative=0.1),)
    robust = Objective(sc, tun, WEIGHTS, perturbations=perts, batch=2)
    assert nj._tune._designed(robust).design is None


def test_auto_blocks_divide_the_steps_at_about_the_least_memory():
    # b blocks keep b block starts plus one block's steps: b + ceil(K / b) carries, whose
    # least over every b is found by brute force
    mem = lambda K, b: b + -(-K // b)
    counts = (1, 2, 7, 300, 1000, 2700, 9000, 9001, 27000, 90000)
    least = {K: min(mem(K, n) for n in range(1, K + 1)) for K in counts}
    for K in counts:
        b = auto_blocks(K)
        assert 1 <= b <= K and mem(K, b) <= 1.1 * least[K], (K, b, least[K])
    # the example's horizons (3, 90, 270, 900 s): no shorter last block, at the least
    # memory or one carry more
    for K in (300, 9000, 27000, 90000):
        b = auto_blocks(K)
        assert K % b == 0 and mem(K, b) <= least[K] + 1, (K, b)
    # a prime count has no divisor near its root: ceil(sqrt(K)) blocks, a shorter last
    assert auto_blocks(9001) == 95 and 9001 % 95 != 0


def _compiled_gradient(t1, checkpoints, checkpointing="blocks"):
    sc, tun, theta = _fgk(t1)
    obj = Objective(sc, tun, WEIGHTS, checkpoints=checkpoints, checkpointing=checkpointing)
    return jax.jit(lambda th: gradient(obj, th)).lower(theta).compile(), theta


def _temp_bytes(compiled) -> int:
    return compiled.memory_analysis().temp_size_in_bytes


def test_checkpointed_gradients_equal_plain_reverse_and_memory_grows_as_sqrt():
    # 300 samples, all 300 steps in the inner scan: "auto" (15 blocks of 20 steps; a
    # count with a shorter last block is tested in test_simulate) and treeverse with 7
    # checkpoints, against plain reverse mode; then XLA's temporary buffers of the
    # compiled gradients (compiled only): at a 9x horizon "auto" blocks store 2
    # sqrt(steps) carries, which grow sqrt(9) = 3x, the rest not at all (measured 1.78x;
    # a constant would give 1x, a linear growth 9x). Plain reverse mode's linear growth
    # is the slow test below
    plain, theta = _compiled_gradient(3.0, None)
    loss0, g0 = plain(theta)
    auto = _compiled_gradient(3.0, "auto")[0]
    for c in (auto, _compiled_gradient(3.0, 7, "treeverse")[0]):
        loss, g = c(theta)
        np.testing.assert_allclose(float(loss), float(loss0), rtol=1e-13)
        for k in g:
            np.testing.assert_allclose(g[k], g0[k], rtol=1e-10, atol=1e-15)
    assert 1.5 < _temp_bytes(_compiled_gradient(27.0, "auto")[0]) / _temp_bytes(auto) < 3.2


@pytest.mark.slow
def test_plain_reverse_mode_stores_each_step_its_state_and_eta():
    # slow: three more gradient compiles. Plain reverse mode stores every step, so its
    # buffers grow linearly, by the same amount for each step (3 -> 9 -> 27 s:
    # increments in the ratio (2700 - 900) / (900 - 300) = 3; a growth as sqrt(steps)
    # would give 1.73, none 0/0)
    t3, t9, t27 = (_temp_bytes(_compiled_gradient(t1, None)[0]) for t1 in (3.0, 9.0, 27.0))
    assert 2.7 < (t27 - t9) / (t9 - t3) < 3.3, (t3, t9, t27)
    # what a step stores: its state, and eta (15) rather than the ring buffer eta is
    # read from (the buffer, 41 x 2 samples, is larger than the rest of the state)
    loop = nj.build(_fgk(3.0)[0])
    state = sum(a.nbytes for a in jax.tree_util.tree_leaves(loop.initial_state()))
    buffer = loop.initial_buffer().values.nbytes
    per_step = (t27 - t9) / (2700 - 900)
    assert state < per_step < state + buffer / 2, (per_step, state, buffer)


def test_diverging_configuration_gives_finite_loss_and_gradient(all_params):
    obj, theta, _, _ = all_params
    # a large command drives plant (27) into finite escape
    sc = eqx.tree_at(lambda s: s.command.amplitude, obj.scenario, jnp.asarray(30.0, float))
    obj = dataclasses.replace(obj, scenario=sc)
    r = nj.run(sc)
    assert r.status_name == "diverged"
    loss, g = gradient(obj, theta)
    assert np.isfinite(float(loss))
    # the penalty is there: at least divergence * (1 - t_div / t1)
    assert float(loss) >= WEIGHTS.divergence * (1 - float(r.t_diverged) / 10.0)
    for v in g.values():
        assert np.all(np.isfinite(np.asarray(v)))


def test_a_drawn_design_that_fails_counts_as_diverged_at_once():
    # until session 22 a run of a tuning batch whose drawn design failed a condition of
    # the method (here a Q that is not positive definite) counted with its ordinary loss
    rng = np.random.default_rng(0)
    B = rng.normal(size=(6, 6))
    sc = dataclasses.replace(scenario(1.0), Q=B @ B.T / 6 + 0.05 * np.eye(6))
    sc, tun = resolve_tunables(sc, ["F"])
    perts = (Perturbation("Q", "normal", std=0.05),)
    obj = Objective(sc, tuple(tun), perturbations=perts, batch=8, weights=WEIGHTS)
    theta = initial_theta(sc, tun)
    plan = nj._sweep.make_plan(sc, perts, 8)
    qs = [nj._sweep.perturbed(sc, plan, i, jax.random.PRNGKey(0))[0].Q for i in range(8)]
    definite = np.array([np.linalg.eigvalsh(np.asarray(q)).min() > 0 for q in qs])
    assert 0 < definite.sum() < 8  # both kinds of draw are there
    batch_losses = eqx.filter_jit(obj._batch_losses)
    losses = np.asarray(batch_losses(theta, jnp.arange(8)))
    np.testing.assert_array_equal(losses[~definite], WEIGHTS.divergence)
    for i in np.flatnonzero(definite):  # the others: their own runs' losses
        r = nj.run(dataclasses.replace(sc, Q=qs[i]))
        terms = nj._tune.loss_terms(r, sc.sample_period, 1.0)
        np.testing.assert_allclose(losses[i], nj._tune.weighted_loss(terms, WEIGHTS), rtol=1e-10)
    loss, g = gradient(obj, theta)
    np.testing.assert_allclose(float(loss), losses.mean(), rtol=1e-12)
    # differences of the batch's losses: their program is compiled already (`value`'s
    # would be one more compile)
    mean_loss = lambda th: batch_losses(th, jnp.arange(8)).mean()
    fd = richardson_fd(mean_loss, theta, "network.F", 0, h=1e-3)
    assert abs(float(g["network.F"]) - fd) <= 1e-5 * abs(fd)  # the issue's bound


def test_short_tuning_run_lowers_the_loss(tmp_path, all_params, monkeypatch):
    obj, _, _, _ = all_params
    real, calls = nj._tune._gradient, []
    monkeypatch.setattr(nj._tune, "_gradient", lambda *a: calls.append(a[2]) or real(*a))
    with compiled_programs() as compiled:
        res = tune(obj, steps=4, optimizer=OPT, out=tmp_path, progress=False)
    # each step ran `gradient`'s program, the one the fixture compiled: not compiled again
    assert calls == ["reverse"] * 4
    assert not any("_value_and_grad" in c for c in compiled), compiled
    first, last = res.history["loss"][0], float(value(obj, res.theta))
    assert last < first
    # the tuned scenario is the tuned theta, and writes a TOML that loads back
    back = nj.loads_scenario(nj.scenario_to_toml(res.scenario))
    np.testing.assert_allclose(
        float(back.observer.speed), float(jnp.exp(res.theta["observer.speed"])), rtol=1e-12
    )
    np.testing.assert_allclose(np.asarray(back.Q), np.asarray(res.scenario.Q), rtol=1e-12)


def test_interrupted_tuning_resumes_without_loss(tmp_path, all_params):
    obj, _, _, _ = all_params
    whole = tune(obj, steps=3, optimizer=OPT, patience=None, out=tmp_path / "whole", progress=False)
    tune(
        obj, steps=1, optimizer=OPT, patience=None, out=tmp_path / "part", progress=False
    )  # "killed"
    resumed = tune(
        obj, steps=3, optimizer=OPT, patience=None, out=tmp_path / "part", progress=False
    )
    assert resumed.history["loss"] == whole.history["loss"]
    for k in whole.theta:
        np.testing.assert_array_equal(resumed.theta[k], whole.theta[k])


def test_resumed_early_stopping_matches_unbroken(tmp_path, all_params):
    # min_delta above any change: no step counts as an improvement after the first,
    # so patience 2 stops after 3 steps; a run cut after 2 must stop at the same place
    obj, _, _, _ = all_params
    kw = dict(optimizer=OPT, patience=2, min_delta=1e9, progress=False)
    whole = tune(obj, steps=6, out=tmp_path / "whole", **kw)
    tune(obj, steps=2, out=tmp_path / "part", **kw)  # "killed" after step 2
    resumed = tune(obj, steps=6, out=tmp_path / "part", **kw)
    assert len(whole.history["loss"]) == 3
    assert resumed.history["loss"] == whole.history["loss"]
    assert resumed.best_step == whole.best_step


def test_resuming_with_other_parameters_names_the_folder(tmp_path, all_params):
    obj, _, _, _ = all_params
    tune(obj, steps=1, optimizer=OPT, patience=None, out=tmp_path, progress=False)
    fewer = dataclasses.replace(obj, tunables=obj.tunables[:1])
    with pytest.raises(nj.ScenarioError) as info:
        tune(fewer, steps=2, optimizer=OPT, patience=None, out=tmp_path, progress=False)
    assert info.value.key == "out" and "state.npz" in str(info.value)
    # another learning rate (found by a review in session 21: it continued silently, the
    # history mixing two rates); the same one resumes
    with pytest.raises(nj.ScenarioError, match="another optimizer") as info:
        tune(obj, steps=2, optimizer=optax.adam(5.0), patience=None, out=tmp_path, progress=False)
    assert info.value.key == "optimizer"
    # a schedule from the same rate, which differs from the second update on (the probe
    # of session 21 took the first update only, and let it resume)
    decaying = optax.adam(lambda count: jnp.where(count < 1, 0.05, 0.02))
    theta = nj._tune.initial_theta(obj.scenario, obj.tunables)
    size = sum(np.size(v) for v in theta.values())  # of one update
    first = [nj._tune._optimizer_probe(o, theta)[:size] for o in (OPT, decaying)]
    np.testing.assert_array_equal(*first)
    with pytest.raises(nj.ScenarioError, match="another optimizer"):
        tune(obj, steps=2, optimizer=decaying, patience=None, out=tmp_path, progress=False)
    res = tune(
        obj, steps=2, optimizer=optax.adam(0.05), patience=None, out=tmp_path, progress=False
    )
    assert len(res.history["loss"]) == 2


def test_the_optimizer_probe_of_a_schedule_is_that_of_folders_written_before():
    # the probe as sessions 21-22 computed it: optax's own update, called eagerly. A
    # first version of session 23 compiled it, which moved a float32 schedule by 2e-7
    # and refused to resume such folders (found by a review)
    theta = {"network.F": jnp.asarray(np.log(10.0)), "network.G": jnp.asarray(np.log(10.0))}
    sched = optax.adam(optax.exponential_decay(0.05, 10, 0.5))
    state, old = sched.init(theta), []
    for k in range(nj._tune.PROBE_UPDATES):
        g = jax.tree_util.tree_map(lambda a, k=k: jnp.full_like(a, 0.5 * np.cos(1.7 * k)), theta)
        updates, state = sched.update(g, state, theta)
        theta = optax.apply_updates(theta, updates)
        old += [np.ravel(np.asarray(u, float)) for u in jax.tree_util.tree_leaves(updates)]
    start = {k: jnp.asarray(np.log(10.0)) for k in theta}
    np.testing.assert_array_equal(nj._tune._optimizer_probe(sched, start), np.concatenate(old))


def _cvar_objective():
    """A CVaR over the worst 2 of 4 runs, tuning F, and its draws' scenarios."""
    perts = (Perturbation("command.amplitude", "uniform", low=0.5, high=1.5),)
    sc, tun = resolve_tunables(scenario(3.0), ["F"])
    obj = Objective(
        sc, tuple(tun), perturbations=perts, batch=4, robust="cvar", alpha=0.5, checkpoints=None
    )
    plan = nj._sweep.make_plan(sc, perts, 4)
    draws = [nj._sweep.perturbed(sc, plan, i, jax.random.PRNGKey(0)) for i in range(4)]
    return obj, initial_theta(sc, tun), draws


def test_robust_batch_and_heldout_are_disjoint():
    obj, theta, draws = _cvar_objective()
    sc, perts = obj.scenario, list(obj.perturbations)
    # the robust loss is the mean of the worst half of the four training draws
    singles = [float(nj.run(d[0]).metrics.sum_e2) * sc.sample_period for d in draws]
    np.testing.assert_allclose(float(value(obj, theta)), np.mean(sorted(singles)[-2:]), rtol=1e-10)
    # the gradient differentiates only the CVaR's tail (the worst 2 runs of 4), in both
    # modes: against finite differences of the robust loss (and against JAX's own
    # derivative in the slow test below)
    fd = richardson_fd(lambda th: value(obj, th), theta, "network.F", 0, h=1e-3)
    for mode in ("forward", "reverse"):
        loss, g = gradient(obj, theta, mode=mode)
        assert float(loss) == pytest.approx(float(value(obj, theta)), rel=1e-12)
        assert abs(float(g["network.F"]) - fd) <= 1e-6 * abs(fd), (mode, g, fd)
    tuned = eqx.tree_at(lambda s: s.network.F, sc, jnp.asarray(20.0, float))
    with pytest.raises(ValueError, match="overlap"):
        evaluate_heldout(sc, tuned, perts, 4, first_index=2, training_indices=range(4))
    with pytest.raises(TypeError, match="training_indices"):  # it checked nothing unnamed
        evaluate_heldout(sc, tuned, perts, 4, first_index=0)
    ev = evaluate_heldout(sc, tuned, perts, 4, first_index=4, training_indices=range(4))
    train_amps = np.array([float(d[1][0]) for d in draws])
    held = nj.sweep(sc, perts, 4, 0, first_index=4, progress=False).runs["params"][:, 0]
    assert not set(np.round(train_amps, 12)) & set(np.round(held, 12))
    assert ev["n"] == 4 and ev["draw_indices"] == [4, 7]


def test_heldout_pairs_runs_whose_draws_are_around_a_tuned_setting():
    # a draw relative to a tuned setting takes other values in the two scenarios, so the
    # comparison pairs the runs by index (it asserted equal drawn values, and failed)
    sc = nj.Scenario(simulation=nj.SimulationConfig(t1=0.5))
    tuned = eqx.tree_at(lambda s: s.network.F, sc, jnp.asarray(20.0, float))
    perts = [Perturbation("network.F", relative=0.1)]
    ev = evaluate_heldout(sc, tuned, perts, 2, first_index=10, training_indices=range(4))
    drawn = {
        name: nj.sweep(s, perts, 2, 0, first_index=10, progress=False).runs["params"][:, 0]
        for name, s in (("default", sc), ("tuned", tuned))
    }
    # the same draw scales both gains: run by run, the tuned F is twice the default's
    np.testing.assert_allclose(drawn["tuned"], 2 * drawn["default"], rtol=1e-12)
    # the statistics are those of single runs at the drawn gains
    for name, s in (("default", sc), ("tuned", tuned)):
        at = lambda F, s=s: eqx.tree_at(lambda x: x.network.F, s, jnp.asarray(F, float))
        rms = [float(nj.tracking_rms(nj.run(at(F)))) for F in drawn[name]]
        assert ev[name]["bounded"] == 2
        np.testing.assert_allclose(ev[name]["rms_error_median"], np.median(rms), rtol=1e-10)


def test_sensitivity_leaves_out_what_the_batch_draws():
    # `--sensitivity` tuned every parameter at once, so a batch drawing network.F afresh
    # in every run stopped a tune of G (found by a review in session 25)
    from nmp_jax._tune import sensitivity_objective

    sc, tun = resolve_tunables(nj.Scenario(simulation=nj.SimulationConfig(t1=0.2)), ["G"])
    draw_F = (Perturbation("network.F", low=5.0, high=15.0),)
    obj = Objective(sc, tuple(tun), perturbations=draw_F, batch=2)
    every, names = sensitivity_objective(obj)
    assert "F" not in names and {"G", "k", "speed", "Q", "lqr_R"} <= set(names)
    assert every.batch == 2 and every.perturbations == draw_F
    assert {t.path for t in every.tunables} >= {"network.G", "observer.speed", "Q"}


def test_heldout_leaves_out_improvements_relative_to_a_zero_error():
    # a zero command from rest: both errors are exactly 0, so the relative improvement
    # is undefined; it made the median and mean NaN (the sweep's summary leaves such
    # draws out, and now so does this)
    sc = nj.Scenario(simulation=nj.SimulationConfig(t1=0.2))
    tuned = eqx.tree_at(lambda s: s.network.F, sc, jnp.asarray(20.0, float))
    perts = [Perturbation("command.amplitude", low=0.0, high=0.0)]
    ev = evaluate_heldout(sc, tuned, perts, 2, first_index=10, training_indices=())
    assert ev["default"]["rms_error_median"] == 0.0 and ev["paired"]["both_bounded"] == 2
    assert ev["paired"]["relative_rms_improvement_median"] is None
    json.dumps(ev, allow_nan=False)


def test_tune_names_the_optimizer_when_theta_turns_non_finite(tmp_path):
    # a NaN learning rate made theta NaN, and the loss the finite divergence penalty with
    # a zero gradient: tuning went on silently
    sc, tun = resolve_tunables(nj.Scenario(simulation=nj.SimulationConfig(t1=0.2)), ["F"])
    objective = Objective(sc, tuple(tun))
    with pytest.raises(nj.ScenarioError) as info:
        tune(objective, steps=3, optimizer=optax.adam(float("nan")), out=tmp_path, progress=False)
    assert info.value.key == "optimizer" and "step 0" in str(info.value)
    assert not (tmp_path / "state.npz").exists()  # no step was taken, none is saved
    # a finite theta whose exp overflows (found by a review in session 23: the run went
    # on with F = inf, a zero gradient and a tuned scenario that `run` refuses): an
    # optimiser that steps theta by +800, so log F = log 10 + 800 > log(max float64)
    jump = optax.GradientTransformation(
        lambda p: optax.EmptyState(),
        lambda u, s, p=None: (jax.tree_util.tree_map(lambda a: jnp.full_like(a, 800.0), u), s),
    )
    assert np.log(10.0) + 800.0 > np.log(np.finfo(np.float64).max)
    with pytest.raises(nj.ScenarioError) as info:
        tune(objective, steps=3, optimizer=jump, out=tmp_path / "jump", progress=False)
    assert info.value.key == "optimizer" and "'network.F': inf" in str(info.value)
    # and gradient / value refuse such a theta by name (reverse mode gave NaN there,
    # forward mode 0)
    for f in (gradient, value):
        with pytest.raises(ValueError, match=r"`theta\['network.F'\]` = 710.0 makes network.F"):
            f(objective, {"network.F": jnp.asarray(710.0)})
    assert np.isfinite(float(value(objective, {"network.F": jnp.asarray(700.0)})))


@pytest.mark.slow
def test_cvar_tail_gradient_equals_jax_derivative_through_sort():
    # JAX's derivative of the whole batch's CVaR (through `jnp.sort`): two more compiles
    # of the batch's reverse pass, so slow; the fast test above checks finite differences
    obj, theta, _ = _cvar_objective()
    whole = jax.jit(jax.grad(lambda th: obj(th)))(theta)["network.F"]
    for mode in ("forward", "reverse"):
        np.testing.assert_allclose(
            gradient(obj, theta, mode=mode)[1]["network.F"], whole, rtol=1e-10, err_msg=mode
        )
    # a tail of the whole batch (alpha = 1, the mean) differentiates every run
    every = dataclasses.replace(obj, alpha=1.0)
    np.testing.assert_allclose(
        gradient(every, theta, mode="forward")[1]["network.F"],
        jax.jit(jax.grad(lambda th: jnp.mean(every._batch_losses(th, jnp.arange(4)))))(theta)[
            "network.F"
        ],
        rtol=1e-10,
    )


def test_cvar_closed_form():
    x = jnp.array([3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0])
    assert float(cvar(x, 0.25)) == pytest.approx((9 + 6) / 2)
    assert float(cvar(x, 1.0)) == pytest.approx(float(jnp.mean(x)))
    # alpha n = 7 exactly, though 0.07 * 100 is 7.000000000000001 in floating point
    y = jnp.arange(100.0)
    assert float(cvar(y, 0.07)) == pytest.approx(np.mean(np.arange(93.0, 100.0)))


@pytest.mark.parametrize(
    "overrides,name,match",
    [
        ({}, "network.init_seed", "integer seed"),
        ({}, "hidden", "no such parameter"),
        ({}, "network.hidden", "structural"),
        ({"observer_K": True}, "speed", "explicit observer.K"),
        ({"compensator_off": True}, "lqr_R", "compensator is off"),
        ({}, "command.kind", "no such parameter|not a numeric"),
        # settings that are off: their gradient is exactly zero
        ({}, "disturbance.saturation", "not finite"),
        ({}, "disturbance.input_step", "never comes"),
        ({}, "fault.value", "no fault"),
        ({"square": True}, "command.period", "piecewise constant"),
        # found by a review in session 21: each ran with a gradient of exactly 0
        ({"fault": True}, "fault.time", "switch time"),
        ({"input_step": True}, "disturbance.input_step_time", "switch time"),
        ({"network_off": True}, "speed", "network is off"),
        ({"network_off": True}, "Q", "network is off"),
    ],
)
def test_untunable_parameters_are_named(overrides, name, match):
    sc = scenario(2.0)
    if overrides.get("fault"):
        sc = dataclasses.replace(sc, fault=nj.FaultConfig("z1_z1", 2.0, 1.0))
    if overrides.get("input_step"):
        sc = dataclasses.replace(
            sc, disturbance=nj.DisturbanceConfig(input_step=0.5, input_step_time=1.0)
        )
    if overrides.get("network_off"):
        sc = dataclasses.replace(sc, network=dataclasses.replace(sc.network, enabled=False))
    if overrides.get("square"):
        sc = dataclasses.replace(sc, command=dataclasses.replace(sc.command, kind="square"))
    if overrides.get("observer_K"):
        loop = nj.build(sc)
        sc = dataclasses.replace(
            sc, observer=dataclasses.replace(sc.observer, K=np.asarray(loop.observer.K))
        )
    if overrides.get("compensator_off"):
        sc = dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator, enabled=False))
    with pytest.raises(nj.ScenarioError, match=match) as e:
        resolve_tunables(sc, [name])
    assert name in str(e.value)


def test_a_loss_that_cannot_see_the_tunables_is_refused():
    # with the network off, the observer and Q reach no loss term: the loss does not
    # move at all when they do (the reason speed and Q are refused then, above)
    sc = scenario(2.0)
    off = dataclasses.replace(sc, network=dataclasses.replace(sc.network, enabled=False))
    losses = []
    for speed in (2.0, 4.0):
        s2 = dataclasses.replace(off, observer=dataclasses.replace(off.observer, speed=speed))
        s2, tun = resolve_tunables(s2, ["lqr_R"])
        losses.append(float(value(Objective(s2, tuple(tun)), initial_theta(s2, tun))))
    assert losses[0] == losses[1]
    # init_scale (N0) with the network off is read by the weight-norm penalty alone
    s3, tun = resolve_tunables(off, ["init_scale"])
    with pytest.raises(nj.ScenarioError, match="weight-norm penalty") as e:
        Objective(s3, tuple(tun))
    assert e.value.key == "network.init_scale"
    Objective(s3, tuple(tun), LossWeights(weight_norm=1.0))  # read: accepted
    # ... and then nothing else moves that penalty (M, N stay at M0, N0)
    s5, tun = resolve_tunables(off, ["lqr_R"])
    with pytest.raises(nj.ScenarioError, match="weight-norm penalty") as e:
        Objective(s5, tuple(tun), LossWeights(ise=0.0, weight_norm=1.0))
    assert e.value.key == "compensator.lqr_R"
    # no term but the divergence penalty, which is piecewise constant
    s4, tun = resolve_tunables(sc, ["F"])
    with pytest.raises(nj.ScenarioError, match="all 0") as e:
        Objective(s4, tuple(tun), LossWeights(ise=0.0))
    assert e.value.key == "weights"


def test_tune_keeps_the_best_iterate(tmp_path, all_params):
    obj, theta, _, _ = all_params
    res = tune(obj, steps=3, optimizer=OPT, patience=None, progress=False)
    losses = res.history["loss"]
    assert res.best_step == int(np.argmin(losses))
    np.testing.assert_allclose(float(value(obj, res.best_theta)), min(losses), rtol=1e-12)


def test_batch_draws_that_would_zero_a_gradient_are_named():
    sc, tun = resolve_tunables(scenario(2.0), ["F", "amplitude"])
    absolute = Perturbation("command.amplitude", "uniform", low=0.5, high=2.0)
    with pytest.raises(nj.ScenarioError, match="draws it afresh") as e:
        Objective(sc, tuple(tun), perturbations=(absolute,), batch=2)
    assert e.value.key == "command.amplitude"
    fixed_mean = Perturbation("network.F", "normal", mean=10.0, std=1.0)
    with pytest.raises(nj.ScenarioError, match="draws it afresh"):
        Objective(sc, tuple(tun), perturbations=(fixed_mean,), batch=2)
    # a relative draw keeps the dependence on the tuned value: the gradient is that of
    # central differences (of the batch's mean loss, in both modes), and not zero
    relative = Perturbation("command.amplitude", "uniform", relative=0.2)
    sc1, tun1 = resolve_tunables(scenario(0.5), ["amplitude"])
    obj = Objective(sc1, tuple(tun1), perturbations=(relative,), batch=2, checkpoints=None)
    theta = initial_theta(sc1, tun1)
    h = 1e-4
    at = lambda d: float(value(obj, {"command.amplitude": theta["command.amplitude"] + d}))
    fd = (at(h) - at(-h)) / (2 * h)
    for mode in ("reverse", "forward"):
        g = float(gradient(obj, theta, mode=mode)[1]["command.amplitude"])
        assert abs(g) > 1e-12
        np.testing.assert_allclose(g, fd, rtol=1e-6, err_msg=mode)
    # a relative draw of a tuned setting that starts at zero varies once it moves
    sc0, tun0 = resolve_tunables(scenario(2.0), ["bias"])
    sc0 = eqx.tree_at(lambda s: s.network.bias, sc0, jnp.asarray(0.0))
    Objective(
        sc0, tuple(tun0), perturbations=(Perturbation("network.bias", relative=0.2),), batch=2
    )
    # grids and structural variants do not spread over a tuning batch as in `sweep`
    grid = Perturbation("plant.z1_z1", "grid", values=(1.0, 2.0))
    variants = Perturbation("observer.variant", "structural", values=("printed", "known_input"))
    for p in (grid, variants):
        with pytest.raises(nj.ScenarioError, match="random draws") as e:
            Objective(sc, tuple(tun), perturbations=(p,), batch=2)
        assert p.path in str(e.value)


AMP = "command.amplitude"


@pytest.mark.parametrize(
    "kwargs,key",
    [
        (dict(robust="cvar"), "robust"),
        (dict(key=-1), "key"),
        (dict(key=1.5), "key"),
        (dict(weights={"ise": 1.0}), "weights"),
        (dict(alpha="0.5", batch=2), "alpha"),
        # nothing drawn and no noise: the runs of the batch would all be the same
        (dict(batch=2), "batch"),
        # draws of zero spread draw nothing either
        (dict(batch=2, perturbations=(Perturbation("plant.*", relative=0.0),)), "batch"),
        (dict(batch=2, perturbations=(Perturbation(AMP, "normal", std=0.0),)), "batch"),
        (dict(batch=2, perturbations=(Perturbation(AMP, low=1.0, high=1.0),)), "batch"),
    ],
)
def test_bad_objective_arguments_are_named(kwargs, key):
    sc, tun = resolve_tunables(scenario(2.0), ["F"])
    with pytest.raises(nj.ScenarioError) as e:
        Objective(sc, tuple(tun), **kwargs)
    assert e.value.key == key


def test_a_batch_of_noise_realisations_alone_is_a_robust_loss():
    # no perturbation, but measurement noise: the runs differ in their noise
    sc, tun = resolve_tunables(scenario(2.0), ["F"])
    dist = dataclasses.replace(sc.disturbance, noise_std=jnp.asarray(0.01))
    noisy = dataclasses.replace(sc, disturbance=dist)
    theta = initial_theta(noisy, tun)
    quiet = dataclasses.replace(sc, disturbance=dataclasses.replace(dist, noise_std=0.0))
    with pytest.raises(nj.ScenarioError) as e:
        Objective(quiet, tuple(tun), batch=2)
    assert e.value.key == "batch"
    one = Objective(noisy, tuple(tun), batch=2)._batch_run()
    losses = np.asarray(jax.jit(jax.vmap(one, (None, 0)))(theta, jnp.arange(2)))
    assert np.all(np.isfinite(losses)) and abs(losses[0] - losses[1]) > 1e-9 * abs(losses[0])


def test_bad_theta_and_optimizer_are_named(all_params):
    obj, theta, _, _ = all_params
    with pytest.raises(ValueError, match="`theta`"):
        gradient(obj, {})
    with pytest.raises(ValueError, match="`optimizer`"):
        tune(obj, steps=1, optimizer="adam", progress=False)


@pytest.mark.parametrize(
    "make",
    [
        # a line search: takes value, grad and value_fn; slow (its compile holds the
        # reverse-mode gradient of the simulation: 75 s), the next case takes the loss
        pytest.param(optax.lbfgs, marks=pytest.mark.slow),
        lambda: optax.chain(optax.sgd(2.0), optax.contrib.reduce_on_plateau(patience=1)),
    ],
    ids=["lbfgs", "reduce_on_plateau"],
)
def test_optimizers_that_take_the_loss_take_the_steps_of_optax_own_loop(make):
    # optax transformations whose update takes the loss (found by a review in session
    # 23: a TypeError inside the compiled update); against optax's documented loop,
    # with JAX's own reverse-mode value and gradient of the objective
    sc, tun = resolve_tunables(nj.Scenario(simulation=nj.SimulationConfig(t1=0.5)), ["F", "G"])
    obj = Objective(sc, tuple(tun))
    res = tune(obj, steps=3, optimizer=make(), patience=None, progress=False)
    opt, theta = make(), initial_theta(sc, tun)
    state, losses = opt.init(theta), []
    value_and_grad = jax.jit(jax.value_and_grad(obj))
    for _ in range(3):
        v, g = value_and_grad(theta)
        updates, state = opt.update(g, state, theta, value=v, grad=g, value_fn=obj)
        theta, losses = optax.apply_updates(theta, updates), losses + [float(v)]
    np.testing.assert_allclose(res.history["loss"], losses, rtol=1e-10)
    assert losses[-1] < losses[0]
    for k in theta:
        np.testing.assert_allclose(res.theta[k], theta[k], rtol=1e-8, err_msg=k)


def test_resuming_another_objective_names_what_differs(tmp_path, all_params):
    obj, _, _, _ = all_params
    tune(obj, steps=1, optimizer=OPT, patience=None, out=tmp_path, progress=False)
    other = dataclasses.replace(obj, weights=LossWeights(ise=2.0))
    with pytest.raises(nj.ScenarioError) as e:
        tune(other, steps=2, optimizer=OPT, patience=None, out=tmp_path, progress=False)
    assert e.value.key == "weights" and "state.npz" in str(e.value)


def test_history_json_writes_non_finite_numbers_as_null():
    from nmp_jax._fields import finite_or_none

    h = {"loss": [0.5, float("inf")], "params": [{"F": float("nan"), "Q": [[1.0, -float("inf")]]}]}
    h["step"], h["mode"], h["g"] = 3, "forward", np.float64(2.5)
    h["N"], h["n"], h["ok"] = jnp.array([[1.0, jnp.nan]]), np.int64(7), np.bool_(True)
    text = json.dumps(finite_or_none(h), allow_nan=False)  # strict JSON, or this raises
    assert json.loads(text) == {
        "loss": [0.5, None],
        "params": [{"F": None, "Q": [[1.0, None]]}],
        **{"step": 3, "mode": "forward", "g": 2.5},
        **{"N": [[1.0, None]], "n": 7, "ok": True},
    }
    assert type(finite_or_none(np.int64(7))) is int
