"""Anomalies on hand-checkable geometry, and labels that are true exactly when the effect is
applied (the plant's sense kernel replayed on the recorded true states, with and without the
anomaly, from the same noise)."""

import numpy as np
import pytest

from fdir.simulator import horizon_sensor, panel_dipole, plant, reflection
from fdir.simulator import flight_software as fsw
from fdir.simulator.anomalies import build
from fdir.simulator.frames import sensor_basis
from fdir.simulator.scenario import from_dict
from fdir.simulator.simulation import Simulation, noise_rows

from conftest import angle_deg

# A mirror in the plane y = 0.1 (cell side facing -y), x 0..0.2, z -0.05..0.05, and a
# 2 cm x 2 cm aperture at the origin looking along +x.
MIRROR = np.array([[0.2, 0.1, 0.05], [0.2, 0.1, -0.05], [0.0, 0.1, -0.05], [0.0, 0.1, 0.05]])
MIRROR_NORMAL = np.array([0.0, -1.0, 0.0])
APERTURE = dict(centre=np.zeros(3), axis_u=np.array([0.0, 0.0, 1.0]),
                axis_v=np.array([0.0, 1.0, 0.0]), half_u=0.01, half_v=0.01,
                aperture_normal=np.array([1.0, 0.0, 0.0]))


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def test_a_sun_that_must_reflect_into_the_sensor():
    # s = (1, -1, 0)/sqrt2 mirrors to (1, 1, 0)/sqrt2: the ray from the mirror's middle
    # (0.1, 0.1, 0) travels along -(1, 1, 0) and lands on the aperture's centre.
    sun = _unit([1.0, -1.0, 0.0])
    hit, apparent = reflection.panel_reflection(sun, MIRROR, MIRROR_NORMAL, **APERTURE)
    assert hit
    assert np.allclose(apparent, _unit([1.0, 1.0, 0.0]))


@pytest.mark.parametrize("sun", [
    [1.0, -0.2, 0.0],  # mirrored rays land at y = 0.06..0.1, beside the aperture
    [1.0, 1.0, 0.0],  # the cell side is dark
    [-1.0, -1.0, 0.0],  # the mirrored beam runs away from the aperture
])
def test_suns_that_must_not_reflect_into_the_sensor(sun):
    hit, _ = reflection.panel_reflection(_unit(sun), MIRROR, MIRROR_NORMAL, **APERTURE)
    assert not hit


BASIS = sensor_basis([0.0, 0.0, 1.0])
AZ = horizon_sensor.pixel_angles(180)
EARTH = np.arcsin(6378137.0 / 6.87e6)
NADIR = np.array([0.0, 0.0, 1.0])


def _fit(moon_b, moon_radius, with_moon):
    _, fit, valid, used = horizon_sensor.horizon_sensor(
        NADIR, EARTH, AZ, BASIS, 0.0, 10, 0.0, np.zeros(3), moon_b, moon_radius, with_moon)
    assert valid
    return fit, used


def test_a_moon_on_the_limb_shifts_the_fitted_centre_one_off_it_does_not():
    on_limb = _unit([np.sin(EARTH + 0.005), 0.0, np.cos(EARTH + 0.005)])
    off_limb = _unit([np.sin(EARTH + 0.2), 0.0, np.cos(EARTH + 0.2)])
    fit, used = _fit(on_limb, 0.01, True)
    assert used and angle_deg(fit, NADIR)[0] > 1e-4
    fit, used = _fit(off_limb, 0.01, True)
    assert not used and angle_deg(fit, NADIR)[0] < 1e-9
    behind_earth = _unit([np.sin(EARTH - 0.2), 0.0, np.cos(EARTH - 0.2)])
    assert not _fit(behind_earth, 0.01, True)[1]


def test_dipole_field_equals_the_dipole_formula_on_axis_and_in_the_equator():
    m = np.array([0.0, 0.0, 0.09])  # A m^2
    d = 0.3
    on_axis = panel_dipole.dipole_field_T(np.array([0.0, 0.0, d]), m)
    equator = panel_dipole.dipole_field_T(np.array([d, 0.0, 0.0]), m)
    mu0 = 4e-7 * np.pi
    assert np.allclose(on_axis, [0, 0, mu0 * 2 * 0.09 / (4 * np.pi * d**3)], rtol=1e-12, atol=0)
    assert np.allclose(equator, [0, 0, -mu0 * 0.09 / (4 * np.pi * d**3)], rtol=1e-12, atol=0)


def test_panel_current_follows_incidence_shadow_and_eclipse():
    normals = np.array([[1.0, 0.0, 0.0]])
    half = np.array([0.15, 0.15, 0.2])
    # sample points beside the +y face: for a sun along -y the body hides the four at
    # |x| <= 0.1 and not the four at x >= 0.2, past the body's edge at x = 0.15
    grid = np.array([[x, 0.16, 0.0] for x in np.linspace(-0.1, 0.1, 4)] +
                    [[x, 0.3, 0.0] for x in np.linspace(0.2, 0.4, 4)])
    sun = _unit([1.0, 0.0, 0.0])
    assert panel_dipole.illuminated_fraction(np.array([0.0, -1.0, 0.0]), grid, half) == 0.5
    assert panel_dipole.illuminated_fraction(sun, grid, half) == 1.0
    currents = panel_dipole.panel_currents(_unit([1.0, 0.0, 1.0]), False, normals,
                                           np.array([grid[4:]]), half, 2.0)
    assert currents[0] == pytest.approx(2.0 * np.cos(np.pi / 4))
    assert panel_dipole.panel_currents(sun, True, normals, np.array([grid]), half, 2.0)[0] == 0
    assert panel_dipole.panel_currents(-sun, False, normals, np.array([grid]), half, 2.0)[0] == 0


def test_failed_wheel_keeps_its_speed_and_gets_no_torque():
    sim = Simulation(from_dict({"run": {"duration_s": 900},
                                "anomaly": [{"kind": "reaction_wheel_failure", "wheel": "y",
                                             "start_s": 300}]}))
    rec = sim.run()
    speed = rec.sample[:, fsw.WHEEL][:, 1]
    active = rec.active(rec.labels[0])
    assert not active[:300].any() and active[300:].all()
    assert np.all(speed[301:] == speed[300])
    assert np.all(rec.wheel_torque[300:, 1] == 0.0)
    assert np.abs(rec.wheel_cmd[300:, 1]).max() > 0  # the software still commands it
    assert np.abs(np.diff(speed[:300])).max() > 0


FIELDS = {"magnetometer": [fsw.MAG, fsw.MAG_OK], "horizon_sensor": [fsw.HOR, fsw.HOR_OK],
          "sun_sensor": [fsw.SUN, fsw.SUN_OK]}


def _replay_sense(table, orbits=1.0, epoch="2026-06-21T00:00:00Z"):
    """Run with the anomaly, then re-sense every recorded true state with and without it."""
    data = {"run": {"orbits": orbits}, "orbit": {"epoch": epoch}, "anomaly": [table]}
    sim = Simulation(from_dict(data))
    rec = sim.run()
    nominal, _, _ = build([], sim.scenario.spacecraft, sim.step_s, sim.orbit.period_s)
    rows = sim.truth_env.rows(0, len(rec))
    noise = noise_rows(sim.seed, 0, len(rec))
    frozen_a, frozen_n = np.zeros((3, 4)), np.zeros((3, 4))
    changed = np.zeros((len(rec), 3), dtype=bool)
    labelled = np.zeros(len(rec), dtype=bool)
    for k in range(len(rec)):
        state = plant.initial_state(rec.truth_q_eci[k], rec.truth_w[k], rec.truth_h[k])
        with_a, active, _ = plant.sense(state, rows[k], noise[k], sim.sensor_params,
                                        sim.anomaly_params, k, sim.step_s, frozen_a)
        without, _, _ = plant.sense(state, rows[k], noise[k], sim.sensor_params, nominal, k,
                                    sim.step_s, frozen_n)
        assert np.array_equal(with_a, rec.sample[k])  # the replay is the run
        labelled[k] = active[rec.labels[0].slot]
        for j, fields in enumerate(FIELDS.values()):
            changed[k, j] = any(np.any(with_a[f] != without[f]) for f in fields)
    return rec, labelled, changed


@pytest.mark.parametrize("table, epoch", [
    ({"kind": "sun_reflection"}, "2026-06-21T00:00:00Z"),
    ({"kind": "moon_in_horizon_fov"}, "2026-07-01T00:00:00Z"),
    ({"kind": "panel_dipole"}, "2026-06-21T00:00:00Z"),
    ({"kind": "bias", "sensor": "sun_sensor", "bias_deg": 2.0, "start_s": 1000, "duration_s": 2500},
     "2026-06-21T00:00:00Z"),
    ({"kind": "drift", "sensor": "magnetometer", "drift_deg_per_s": 0.01, "start_s": 500},
     "2026-06-21T00:00:00Z"),
    ({"kind": "noise", "sensor": "horizon_sensor", "noise_factor": 5.0, "start_s": 200,
      "duration_s": 1000}, "2026-06-21T00:00:00Z"),
    ({"kind": "stuck", "sensor": "sun_sensor", "start_s": 2500, "duration_s": 1500},
     "2026-06-21T00:00:00Z"),
    ({"kind": "dropout", "sensor": "horizon_sensor", "start_s": 100, "duration_s": 400},
     "2026-06-21T00:00:00Z"),
])
def test_labels_are_true_exactly_when_the_effect_is_applied(table, epoch):
    rec, labelled, changed = _replay_sense(table, epoch=epoch)
    sensor = rec.labels[0].affects[0]
    column = list(FIELDS).index(sensor)
    assert labelled.any(), "the anomaly never happened in this pass"
    assert np.array_equal(changed[:, column], labelled)
    others = [j for j in range(3) if j != column]
    assert not changed[:, others].any(), "an anomaly changed another sensor"
    assert np.array_equal(rec.active(rec.labels[0]), labelled)
