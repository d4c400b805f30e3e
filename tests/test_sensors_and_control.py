import numpy as np
import pytest

from fdir.simulator import control, ekf, horizon_sensor, sensors
from fdir.simulator.eclipse import EARTH_RADIUS_M
from fdir.simulator.frames import quat_to_dcm, sensor_basis

from conftest import angle_deg

BASIS = sensor_basis([0.0, 0.0, 1.0])
RHO = np.arcsin(EARTH_RADIUS_M / 6.87e6)
AZ = horizon_sensor.pixel_angles(180)
NO_MOON = np.array([1.0, 0.0, 0.0])


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("tilt_deg", [0.0, 5.0, 30.0, 60.0, 100.0])
def test_horizon_circle_fit_recovers_nadir_exactly_without_noise(tilt_deg):
    t = np.radians(tilt_deg)
    nadir = _unit([np.sin(t) * np.cos(0.7), np.sin(t) * np.sin(0.7), np.cos(t)])
    measured, fit, valid, moon = horizon_sensor.horizon_sensor(
        nadir, RHO, AZ, BASIS, 0.0, 10, 0.0, np.zeros(3), NO_MOON, 0.0045, False)
    assert valid and not moon
    assert angle_deg(measured, nadir)[0] < 1e-6  # partial limbs too (tilt > 24 deg)


def test_horizon_sensor_is_not_valid_when_the_earth_is_behind_it():
    measured, fit, valid, moon = horizon_sensor.horizon_sensor(
        np.array([0.0, 0.0, -1.0]), RHO, AZ, BASIS, 0.0, 10, 0.0, np.zeros(3), NO_MOON, 0.0045, False)
    assert not valid and not measured.any()


def test_extra_limb_points_bias_the_fit():
    nadir = np.array([0.0, 0.0, 1.0])
    points = horizon_sensor.limb_points(nadir, RHO, AZ)
    blob = horizon_sensor.limb_points(_unit([np.sin(RHO), 0.0, np.cos(RHO)]), 0.05,
                                        horizon_sensor.pixel_angles(60))
    both = np.vstack([points, blob])
    fitted, valid = horizon_sensor.fit_nadir(both, np.ones(len(both), dtype=bool), BASIS, 10)
    assert valid and angle_deg(fitted, nadir)[0] > 0.01  # against < 1e-6 deg without them


def test_sun_sensor_field_of_view_and_eclipse():
    boresight = np.array([1.0, 0.0, 0.0])
    noise = np.zeros(3)
    assert sensors.sun_sensor(_unit([1, 1, 0]), False, boresight, 0.0, 0.0, noise)[1]
    assert not sensors.sun_sensor(_unit([-1, 1, 0]), False, boresight, 0.0, 0.0, noise)[1]
    assert not sensors.sun_sensor(_unit([1, 0, 0]), True, boresight, 0.0, 0.0, noise)[1]


def test_angular_noise_has_the_table_3_2_sigma():
    rng = np.random.default_rng(3)
    sigma = np.radians(0.75)
    u = _unit([0.2, -0.5, 0.8])
    field = 3e-5 * u
    out = np.array([sensors.magnetometer(field, sigma, rng.standard_normal(3)) for _ in range(4000)])
    assert np.allclose(np.linalg.norm(out, axis=1), 3e-5, rtol=1e-12)
    angles = np.radians(angle_deg(out, np.tile(field, (len(out), 1))))
    # two independent components across u: E[angle^2] = 2 sigma^2
    assert np.sqrt(np.mean(angles**2)) == pytest.approx(np.sqrt(2) * sigma, rel=0.05)


def test_sun_pointing_command_puts_the_sun_on_the_panel_normal():
    panel = np.array([1.0, 0.0, 0.0])
    for sun in (_unit([0.3, -0.4, 0.8]), _unit([-1.0, 0.0, 0.0]), panel):
        q_c = control.sun_pointing_command(sun, panel)
        assert angle_deg(quat_to_dcm(q_c) @ sun, panel)[0] < 1e-9


def test_quaternion_feedback_pushes_towards_the_command():
    inertia = np.diag([0.4, 0.45, 0.3])
    angle = np.radians(10.0)
    q_hat = np.array([np.sin(angle / 2), 0.0, 0.0, np.cos(angle / 2)])
    wheel, q_err = control.quaternion_feedback(q_hat, np.zeros(3), np.zeros(3),
                                               np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3),
                                               inertia, 0.05, 0.9)
    assert q_err[0] > 0
    body_torque = -wheel  # N_c = N_m - N_w
    assert body_torque[0] < 0 and np.allclose(body_torque[1:], 0.0)


def test_momentum_dumping_torque_removes_wheel_momentum_across_the_field():
    h = np.array([0.01, -0.02, 0.005])
    b = np.array([2e-5, 1e-5, -3e-5])
    m = control.momentum_dumping_dipole(h, np.zeros(3), b, 0.002)
    torque = np.cross(m, b)
    h_perp = h - b * (h @ b) / (b @ b)
    assert np.allclose(torque, -0.002 * h_perp, rtol=1e-12)


def test_ekf_jacobian_matches_finite_differences():
    inertia = np.diag([0.4, 0.45, 0.3])
    inv = np.linalg.inv(inertia)
    x = np.array([0.002, -0.0013, 0.0007, 0.1, -0.2, 0.05, 0.0])
    x[6] = np.sqrt(1 - np.sum(x[3:6] ** 2))
    h_w = np.array([0.01, 0.003, -0.02])
    f = ekf.jacobian(x, h_w, 0.0011, inertia, inv)

    def deriv(state):
        out = np.empty(7)
        ekf.model_derivative(state, out, np.zeros(3), h_w, 0.0011, inertia, inv)
        return out

    for j in range(7):
        dx = np.zeros(7)
        dx[j] = 1e-7
        numeric = (deriv(x + dx) - deriv(x - dx)) / 2e-7
        assert np.allclose(f[:, j], numeric, atol=1e-9)
