"""Disturbances and faults: measurement noise, input disturbance, saturation, plant
coefficient step. Checked against closed forms and statistics."""

import dataclasses

import jax
import numpy as np
import pytest
from helpers import compiled_programs

import nmp_jax as nj
from nmp_jax._scenario import BOUNDS
from nmp_jax._sweep import Perturbation, sweep
from nmp_jax._tune import POSITIVE


def base(t1=40.0, **sections):
    """Plant (27) made equal to the design model (28), nominal loop, zero command."""
    sc = nj.Scenario(
        plant=nj.CDC2002Plant(
            xi_z1=-1.0, xi_z2=0.0, z1_z1=1.0, z1_z1z2sq=0.0, z1_xi=2.0, z2_z1=0.0, z2_xi=0.0
        ),
        command=nj.Command(kind="step", amplitude=0.0),
    )
    sc = dataclasses.replace(
        sc,
        network=dataclasses.replace(sc.network, enabled=False),
        compensator=dataclasses.replace(sc.compensator, enabled=False),
        simulation=dataclasses.replace(sc.simulation, t1=t1),
    )
    for name, kw in sections.items():
        sc = dataclasses.replace(sc, **{name: dataclasses.replace(getattr(sc, name), **kw)})
    return sc


def test_constant_input_disturbance_offset_matches_dc_gain():
    # y = G (u + d), u = C (0 - y), G = (s-1)/(s(s+1)), C = -(s+1)/(s+2.6):
    # y/d = G / (1 + G C) -> 1 / C(0) = -2.6 at s = 0 (G has a pole there).
    d = 0.1
    r = nj.run(base(disturbance={"input_constant": d}))
    assert r.status_name == "finished"
    np.testing.assert_allclose(float(r.y[-1]), -2.6 * d, rtol=1e-6)


def test_input_step_starts_at_its_time():
    r0 = nj.run(base(t1=10.0))
    r = nj.run(base(t1=10.0, disturbance={"input_step": 0.5, "input_step_time": 4.0}))
    t = np.asarray(r.t)
    # right-continuous: the sample at t = 4 sees the step, and the last stage of the
    # step [3.99, 4] takes its left limit, so nothing before t = 4 moves
    before, after = t < 4.0, t >= 4.0
    np.testing.assert_array_equal(np.asarray(r.y)[before], np.asarray(r0.y)[before])
    offset = np.asarray(r.u_plant) - np.asarray(r.u)
    assert np.all(np.abs(offset[after] - 0.5) < 1e-12) and np.all(offset[before] == 0)


def test_saturation_limits_the_plant_input_only_when_active():
    sc = nj.Scenario()
    sc = dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, t1=20.0))
    free = nj.run(sc)
    umax = float(np.max(np.abs(np.asarray(free.u_plant))))
    loose = nj.run(
        dataclasses.replace(
            sc, disturbance=dataclasses.replace(sc.disturbance, saturation=umax * 1.01)
        )
    )
    np.testing.assert_array_equal(np.asarray(loose.y), np.asarray(free.y))
    tight = nj.run(
        dataclasses.replace(
            sc, disturbance=dataclasses.replace(sc.disturbance, saturation=0.5 * umax)
        )
    )
    up = np.asarray(tight.u_plant)
    assert np.max(np.abs(up)) <= 0.5 * umax + 1e-12
    np.testing.assert_allclose(
        up, np.clip(np.asarray(tight.u), -0.5 * umax, 0.5 * umax), atol=1e-12
    )
    assert np.max(np.abs(np.asarray(tight.y) - np.asarray(free.y))) > 1e-3


def test_fault_at_zero_equals_the_changed_plant_and_later_fault_splits_in_time():
    sc = nj.Scenario()
    sc = dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, t1=12.0))
    changed = nj.run(dataclasses.replace(sc, plant=nj.CDC2002Plant(z1_z1=1.1)))
    at0 = nj.run(
        dataclasses.replace(sc, fault=nj.FaultConfig(coefficient="z1_z1", value=1.1, time=0.0))
    )
    # two compiled programs (the fault selects the coefficients at every stage): the
    # same trajectory to roundoff, not bit for bit
    np.testing.assert_allclose(np.asarray(at0.y), np.asarray(changed.y), rtol=0, atol=1e-12)
    nominal = nj.run(sc)
    later = nj.run(
        dataclasses.replace(sc, fault=nj.FaultConfig(coefficient="z1_z1", value=1.1, time=6.0))
    )
    t = np.asarray(later.t)
    np.testing.assert_allclose(
        np.asarray(later.y)[t < 6.0], np.asarray(nominal.y)[t < 6.0], rtol=0, atol=1e-12
    )
    assert np.max(np.abs(np.asarray(later.y)[t > 7.0] - np.asarray(nominal.y)[t > 7.0])) > 1e-4
    # Delta1 / Delta2 follow the plant in force: Delta2 = 0.1 z1 z2^2 + (z1_z1 - 1) z1 - 0.3 xi
    assert np.all(np.isfinite(np.asarray(later.delta2)))


def test_measurement_noise_statistics_and_seeding():
    sigma = 0.05
    sc = base(t1=20.0, disturbance={"noise_std": np.asarray(sigma), "noise_seed": 7})
    r = nj.run(sc)
    n = np.asarray(r.y_meas) - np.asarray(r.y)
    # i.i.d. N(0, sigma^2) per sample: mean within 5 standard errors, std within 5 %
    assert abs(n.mean()) < 5 * sigma / np.sqrt(n.size)
    assert abs(n.std() / sigma - 1) < 0.05
    # samples are held over each interval, so consecutive samples are independent
    assert abs(np.corrcoef(n[:-1], n[1:])[0, 1]) < 5 / np.sqrt(n.size)
    again = nj.run(sc)
    np.testing.assert_array_equal(np.asarray(again.y_meas), np.asarray(r.y_meas))
    other = nj.run(
        dataclasses.replace(
            sc, disturbance=dataclasses.replace(sc.disturbance, noise_seed=np.asarray(8, np.int32))
        )
    )
    assert np.max(np.abs(np.asarray(other.y_meas) - np.asarray(r.y_meas))) > 1e-3
    # the noise reaches the loop: the plant output moves although the command is zero
    assert np.max(np.abs(np.asarray(r.y))) > 1e-4


def test_disturbance_and_fault_from_toml():
    sc = nj.loads_scenario(
        """
        [disturbance]
        noise_std = 0.01
        noise_seed = 3
        input_constant = 0.2
        saturation = 5.0
        [fault]
        coefficient = "z2_z2"
        value = -2.0
        time = 30.0
        """
    )
    assert float(sc.disturbance.noise_std) == 0.01 and sc.fault.coefficient == "z2_z2"
    back = nj.loads_scenario(nj.scenario_to_toml(sc))
    assert nj.scenario_to_dict(back) == nj.scenario_to_dict(sc)
    for bad, key in [
        ("[fault]\ncoefficient = 'nope'\n", "fault.coefficient"),
        ("[fault]\nvalue = 1.0\n", "fault"),
        ("[disturbance]\nsaturation = 0.0\n", "disturbance.saturation"),
        ("[disturbance]\nnoise_std = -1.0\n", "disturbance.noise_std"),
    ]:
        with pytest.raises(nj.ScenarioError) as e:
            nj.loads_scenario(bad)
        assert e.value.key == key


def test_a_noise_level_from_a_file_is_data_and_sweeps():
    # as a Python float (what the loader gave) it was a static constant: each level
    # compiled anew, and a sweep of it was refused as "not a numeric setting"
    sc = nj.loads_scenario("[simulation]\nt1 = 0.3\n[disturbance]\nnoise_std = 0.05\n")
    assert isinstance(sc.disturbance.noise_std, jax.Array)
    quiet = nj.run(sc)
    louder = dataclasses.replace(sc, disturbance=dataclasses.replace(sc.disturbance, noise_std=0.1))
    with compiled_programs() as compiled:
        loud = nj.run(louder)
    assert "jit(_run)" not in compiled, compiled
    # the noise samples are the level times the same normal draws: twice the level,
    # twice the noise, whatever the loop does with it
    n_quiet = np.asarray(quiet.y_meas) - np.asarray(quiet.y)
    n_loud = np.asarray(loud.y_meas) - np.asarray(loud.y)
    assert np.max(np.abs(n_quiet)) > 1e-3
    np.testing.assert_allclose(n_loud, 2 * n_quiet, rtol=1e-9, atol=1e-15)
    res = sweep(sc, [Perturbation("disturbance.noise_std", "grid", values=[0.0, 0.1])], n=1,
                key=0, progress=False)  # fmt: skip
    assert res.plan.param_names == ("disturbance.noise_std",)
    silent = dataclasses.replace(sc, disturbance=dataclasses.replace(sc.disturbance, noise_std=0.0))
    i0 = int(np.flatnonzero(res.runs["params"][:, 0] == 0.0)[0])
    np.testing.assert_allclose(
        res.runs["nn_rms_error"][i0], float(nj.tracking_rms(nj.run(silent))), rtol=1e-12
    )
    assert res.runs["nn_rms_error"][1 - i0] != res.runs["nn_rms_error"][i0]


def test_settings_bounded_below_by_zero_are_tuned_on_a_log_scale():
    # a tuned setting whose bounds refuse negative values must not step there: the
    # saturation, on an unconstrained scale, reached clip(u, s, -s) = -|s| (a constant
    # input; nj.run refuses it) with a spurious valley of the loss
    static = {"network.hidden", "network.window", "network.delay"}
    seeds = {"network.init_seed", "disturbance.noise_seed"}
    bounded_below = {p for p, (test, _) in BOUNDS.items() if not test(-1.0)} - static - seeds
    assert "disturbance.saturation" in bounded_below
    assert bounded_below <= POSITIVE, bounded_below - POSITIVE
    sc = base(t1=0.2, disturbance={"saturation": 0.5})
    _, (t,) = nj.resolve_tunables(sc, ["disturbance.saturation"])
    assert t.transform == "log"
    assert float(t.from_theta(t.to_theta(np.asarray(0.5)))) == pytest.approx(0.5, rel=1e-15)
