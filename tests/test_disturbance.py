"""Disturbances and faults: measurement noise, input disturbance, saturation, plant
coefficient step. Checked against closed forms and statistics."""

import dataclasses

import numpy as np
import pytest

import nmp_jax as nj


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
    before, after = t < 4.0, t >= 4.5  # the last RK stage of [3.99, 4] sees t = 4
    np.testing.assert_array_equal(np.asarray(r.y)[before], np.asarray(r0.y)[before])
    assert np.all(np.abs(np.asarray(r.u_plant)[after] - np.asarray(r.u)[after] - 0.5) < 1e-12)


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
