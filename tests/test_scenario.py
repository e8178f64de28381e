"""nmp_jax._scenario: TOML reading/writing, validation errors naming their key."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from helpers import (
    ABAR,
    BAD_CONTROLLERS,
    BAD_DICTS,
    BAD_K,
    CBAR,
    DESIGN_PRIMITIVES,
    MALFORMED_TOML,
    UNSTABLE_COMP,
    adaptive_scenario,
    compiled_programs,
    loop_parts,
    program_primitives,
    simulate_scenario,
)

import nmp_jax as nj


def _not_hurwitz(A) -> bool:
    return bool(np.max(np.linalg.eigvals(np.asarray(A, float)).real) >= 0)


def _abar_first_order(Ac, bc, cc, dc):
    """Abar of (4) for the paper's model (28) under a first-order controller, by hand."""
    return np.array([[-2.0 - dc, -1.0, cc], [2.0, 1.0, 0.0], [-bc, 0.0, Ac]])


@pytest.mark.parametrize("name,data,key,fragment", BAD_DICTS, ids=[c[0] for c in BAD_DICTS])
def test_bad_dict_raises_naming_the_key(name, data, key, fragment):
    with pytest.raises(nj.ScenarioError) as info:
        nj.scenario_from_dict(data)
    assert info.value.key == key
    assert str(info.value).startswith(key + ":")
    assert fragment in str(info.value)


def test_bad_observer_gain_is_really_bad():
    # the independent check behind "observer-K-unstable"
    assert _not_hurwitz(ABAR - np.asarray(BAD_K) @ CBAR)


@pytest.mark.parametrize("name,data,acbd", BAD_CONTROLLERS, ids=[c[0] for c in BAD_CONTROLLERS])
def test_destabilising_controller_raises(name, data, acbd):
    assert _not_hurwitz(_abar_first_order(*acbd))  # independent: the design is really bad
    with pytest.raises(nj.ScenarioError) as info:
        nj.scenario_from_dict(data)
    assert info.value.key == "controller" and "Hurwitz" in str(info.value)


def test_paper_controller_passes():
    assert not _not_hurwitz(_abar_first_order(-2.6, 1.0, 1.6, -1.0))
    s = nj.scenario_from_dict(
        {"controller": {"Ac": [[-2.6]], "bc": [1.0], "cc": [1.6], "dc": -1.0}}
    )
    np.testing.assert_allclose(np.asarray(s.controller.cc), [1.6])


def test_unstable_compensator_with_stabilising_explicit_K_names_compensator():
    # K acts on the x_dc measurement only: A - K C = diag(Abar, 1 - 5) is Hurwitz
    K = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 5.0]]
    L = np.block([[ABAR, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
    C = np.block([[CBAR, np.zeros((2, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
    assert _not_hurwitz(L) and not _not_hurwitz(L - np.asarray(K) @ C)
    with pytest.raises(nj.ScenarioError) as info:
        nj.scenario_from_dict({"compensator": UNSTABLE_COMP, "observer": {"K": K}})
    assert info.value.key.startswith("compensator") and "L of (26) is not Hurwitz" in str(
        info.value
    )


def test_unstable_compensator_names_compensator():
    with pytest.raises(nj.ScenarioError) as info:
        nj.scenario_from_dict({"compensator": UNSTABLE_COMP})
    assert info.value.key.startswith("compensator"), str(info.value)


@pytest.mark.parametrize("text", MALFORMED_TOML.values(), ids=MALFORMED_TOML.keys())
def test_malformed_toml(text):
    with pytest.raises(nj.ScenarioError) as info:
        nj.loads_scenario(text, source="bad.toml")
    assert info.value.key == "bad.toml" and "malformed TOML" in str(info.value)


@pytest.mark.parametrize(
    "text,key",
    [
        ("[network]\nG = inf\n", "network.G"),
        ("[network]\nk = nan\n", "network.k"),
        ("[simulation]\nt1 = 0.0\n", "simulation.t1"),
    ],
)
def test_toml_bad_values(text, key):
    with pytest.raises(nj.ScenarioError) as info:
        nj.loads_scenario(text)
    assert info.value.key == key


def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(nj.ScenarioError) as info:
        nj.load_scenario(path)
    assert info.value.key == str(path)


def test_empty_dict_is_the_paper_default():
    s = nj.scenario_from_dict({})
    d = nj.Scenario()
    assert nj.scenario_to_dict(s) == nj.scenario_to_dict(d)
    assert s.network.F == 10.0 and s.observer.variant == "known_input" and s.simulation.t1 == 90.0


def test_example_file_loads():
    import importlib.resources

    path = importlib.resources.files("nmp_jax") / "examples" / "cdc2002.toml"
    s = nj.load_scenario(path)
    assert nj.scenario_to_dict(s) == nj.scenario_to_dict(nj.Scenario())


# -- round trips -------------------------------------------------------------------------


def _non_default_adaptive():
    return adaptive_scenario(
        network={"F": 7.0, "G": 3.0, "k": 0.05, "init_scale": 0.3, "init_seed": 4},
        observer={"speed": 2.5},
        compensator={"lqr_R": 0.5, "ltr_q": 5.0},
        command=nj.Command("square", 0.8, 20.0),
        plant={"z1_z1z2sq": 0.2, "xi_z2": -0.4},
        plant_x0=np.array([0.1, -0.2, 0.05]),
    )


def test_toml_round_trip_same_simulation(tmp_path):
    s = _non_default_adaptive()
    text = nj.scenario_to_toml(s)
    s2 = nj.loads_scenario(text)
    assert nj.scenario_to_dict(s2) == nj.scenario_to_dict(s)
    path = tmp_path / "s.toml"
    path.write_text(text)
    s3 = nj.load_scenario(path)
    r, r2, r3 = (simulate_scenario(x) for x in (s, s2, s3))
    assert r.status_name == "finished"
    for name in nj.Result.ARRAYS + ("M_final", "N_final"):
        np.testing.assert_array_equal(
            np.asarray(getattr(r2, name)), np.asarray(getattr(r, name)), err_msg=name
        )
        np.testing.assert_array_equal(
            np.asarray(getattr(r3, name)), np.asarray(getattr(r, name)), err_msg=name
        )
    # and the non-default numbers did matter
    r_default = simulate_scenario(
        eqx.tree_at(lambda s: (s.network.F, s.network.G, s.network.k), s, (10.0, 10.0, 0.1))
    )
    assert np.max(np.abs(np.asarray(r.y) - np.asarray(r_default.y))) > 1e-2


def test_toml_round_trip_explicit_matrices():
    rng = np.random.default_rng(0)
    # a stabilising observer gain from scipy's pole placement
    K = scipy.signal.place_poles(ABAR.T, CBAR.T, [-2.0, -3.0, -4.0]).gain_matrix.T
    data = {
        "network": {
            "N0": rng.uniform(-1, 1, (6, 4)).tolist(),
            "M0": rng.uniform(-1, 1, 5).tolist(),
            "hidden": 4,
        },
        "observer": {"K": K.tolist(), "variant": "printed"},
        "lyapunov": {"Q": [[2.0, 0.1, 0.0], [0.1, 1.0, 0.0], [0.0, 0.0, 3.0]]},
        "compensator": {"enabled": False},
        "command": {"kind": "sine", "amplitude": 0.25, "period": 7.5},
        "simulation": {
            "t1": 12.5,
            "solver": "tsit5",
            "adaptive": True,
            "rtol": 1e-7,
            "save_every": 5,
        },
    }
    s = nj.scenario_from_dict(data)
    d = nj.scenario_to_dict(s)
    for section, table in data.items():
        for k, v in table.items():
            got = d[section][k]
            if isinstance(v, float):
                assert math.isclose(got, v, rel_tol=0, abs_tol=0), (section, k)
            else:
                np.testing.assert_array_equal(
                    np.asarray(got), np.asarray(v), err_msg=f"{section}.{k}"
                )
    s2 = nj.loads_scenario(nj.scenario_to_toml(s))
    assert nj.scenario_to_dict(s2) == d


def test_a_file_holds_the_simulation_settings_python_may_set():
    # rtol = 0 (a purely absolute test) was refused by the loader, and a divergence
    # bound of inf was dropped by scenario_to_toml (the file ran with 1e6)
    sim = nj.SimulationConfig(
        t1=0.2, solver="tsit5", adaptive=True, rtol=0.0, atol=1e-9, divergence_bound=math.inf
    )
    s = nj.Scenario(simulation=sim)
    text = nj.scenario_to_toml(s)
    assert "divergence_bound = inf" in text
    back = nj.loads_scenario(text)
    assert back.simulation == sim
    assert nj.scenario_to_dict(back) == nj.scenario_to_dict(s)


def test_dict_round_trip_of_default():
    d = nj.scenario_to_dict(nj.Scenario())
    assert nj.scenario_to_dict(nj.scenario_from_dict(d)) == d


def test_a_weakly_typed_value_runs_without_a_new_compile():
    # eqx.tree_at with jnp.asarray(2.0) puts a weakly typed leaf in the scenario; the
    # jitted entry points make it strongly typed first, so the compiled run is reused
    sc = nj.scenario_from_dict({"simulation": {"t1": 0.3}})
    nj.run(sc)
    F = 2 * float(sc.network.F)
    weak = eqx.tree_at(lambda s: s.network.F, sc, jnp.asarray(F))
    assert weak.network.F.weak_type
    with compiled_programs() as compiled:
        r_weak = nj.run(weak)
    assert not {"jit(_run)", "jit(_design_program)"} & set(compiled), compiled
    r = nj.run(eqx.tree_at(lambda s: s.network.F, sc, jnp.asarray(F, float)))
    assert float(r.metrics.sum_e2) != float(nj.run(sc).metrics.sum_e2)  # F is used
    for name in ("y", "u", "norm_M"):
        np.testing.assert_array_equal(getattr(r_weak, name), getattr(r, name), err_msg=name)


def test_run_designs_in_a_program_of_its_own():
    # `run` is two programs: the design, and the simulation, which runs none of the
    # design's steps; a new horizon or plant compiles the simulation anew, not the design
    sc = nj.scenario_from_dict({"simulation": {"t1": 0.3}})
    programs = program_primitives(lambda s: nj.run(s), sc)
    # and the design checks' eqx.error_if, on the design's P
    assert set(programs) == {"_design_program", "_run", "branched_error_if_impl"}, programs
    assert DESIGN_PRIMITIVES <= programs["_design_program"], programs["_design_program"]
    assert not DESIGN_PRIMITIVES & programs["_run"], programs["_run"]
    nj.run(sc)
    longer = nj.scenario_from_dict({"simulation": {"t1": 0.31}})
    other_plant = nj.scenario_from_dict({"simulation": {"t1": 0.3}, "plant": {"xi_power_z1": 3}})
    with compiled_programs() as compiled:
        runs = [nj.run(longer), nj.run(other_plant)]
    assert compiled.count("jit(_run)") == 2 and "jit(_design_program)" not in compiled, compiled
    # the same numbers as with the design traced into the simulation's own program
    inside = eqx.filter_jit(lambda s: nj.simulate(nj.build(s), s.simulation))
    for s, r in zip((longer, other_plant), runs, strict=True):
        r_inside = inside(s)
        (one,) = program_primitives(inside, s).values()
        assert DESIGN_PRIMITIVES <= one
        for name in ("y", "u", "u_nn", "norm_M"):
            np.testing.assert_allclose(getattr(r, name), getattr(r_inside, name), rtol=1e-12)


def test_assemble_refuses_a_design_of_another_size():
    sc = nj.Scenario()
    loop = nj.build(sc)
    second_order = nj.LinearController.from_transfer_function([1.0, 1.0], [1.0, 3.0, 2.0])
    other = nj.design(model=loop.model, controller=second_order, checks=False)
    parts = loop_parts(loop)
    with pytest.raises(ValueError, match="`design` is of a loop with 4 linear states.* have 3"):
        nj.assemble(**parts, sample_period=0.01, delay_steps=20, window=3, design=other)
    # the loop's own design fits (no error)
    nj.assemble(**parts, sample_period=0.01, delay_steps=20, window=3, design=loop.design)


def test_assemble_defaults_to_the_scenarios_observer():
    # the printed observer (21) diverges in the example, so neither entry point defaults to it
    loop = nj.build(nj.Scenario())
    parts = loop_parts(loop)
    own = nj.assemble(
        **parts, sample_period=0.01, delay_steps=20, window=3, compensator=loop.compensator
    )
    assert own.observer.variant == loop.observer.variant == "known_input"
    # eager design against build's compiled one: the pole placement agrees to ~1e-10
    np.testing.assert_allclose(own.observer.K, loop.observer.K, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(own.P, loop.P, rtol=1e-8, atol=1e-10)


def test_bools_are_refused_in_arrays_as_in_scalars():
    # NumPy takes a bool for 0 or 1; the loader refuses them in lists and arrays alike
    for value in ([True, False, False], np.array([True, False, False])):
        with pytest.raises(
            nj.ScenarioError, match="plant.initial_state: must be a vector of numbers"
        ):
            nj.scenario_from_dict({"plant": {"initial_state": value}})
    s = nj.scenario_from_dict({"plant": {"initial_state": np.array([1.0, 0.0, 0.0])}})
    np.testing.assert_array_equal(s.plant_x0, [1.0, 0.0, 0.0])
