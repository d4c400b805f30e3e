"""Conservation laws of the integrator, and the disturbance and actuator models."""


import numpy as np
import pytest

from fdir.simulator import actuators, disturbances, dynamics
from fdir.simulator.frames import quat_to_dcm
from fdir.simulator.spacecraft import Spacecraft

ORBIT_S = 5671


def _quiet_params(**overrides):
    sc = Spacecraft(disturbances={"gravity_gradient": False, "aero": False,
                                  "wheel_imbalance": False})
    return sc.plant_params()._replace(**overrides)


def _fly(state, p, seconds, wheel_torque=np.zeros(3)):
    zero = np.zeros(3)
    r = np.array([6.9e6, 0.0, 0.0])
    history = [state]
    for _ in range(seconds):
        state = dynamics.propagate(state, 1.0, 10, wheel_torque, zero, zero, r, zero, 0.0, zero, p)
        history.append(state)
    return np.array(history)


def _inertial_momentum(states, inertia):
    out = []
    for s in states:
        body = inertia @ s[dynamics.W] + s[dynamics.H]
        out.append(quat_to_dcm(s[dynamics.Q]).T @ body)
    return np.array(out)


def test_torque_free_body_conserves_momentum_and_energy_over_an_orbit():
    p = _quiet_params()
    state = np.zeros(13)
    state[dynamics.Q] = [0.1, -0.2, 0.3, 0.9] / np.linalg.norm([0.1, -0.2, 0.3, 0.9])
    state[dynamics.W] = [0.01, -0.02, 0.015]
    states = _fly(state, p, ORBIT_S)
    h = _inertial_momentum(states, p.inertia)
    drift = np.linalg.norm(h - h[0], axis=1).max() / np.linalg.norm(h[0])
    assert drift < 1e-9, drift
    energy = 0.5 * np.einsum("ni,ij,nj->n", states[:, 4:7], p.inertia, states[:, 4:7])
    assert np.abs(energy / energy[0] - 1.0).max() < 1e-9
    assert np.abs(np.linalg.norm(states[:, 0:4], axis=1) - 1.0).max() < 1e-12
    # and the body really tumbled: the rate changed direction in body axes
    assert np.degrees(np.arccos(np.dot(states[0, 4:7], states[-1, 4:7])
                                / np.linalg.norm(states[0, 4:7])
                                / np.linalg.norm(states[-1, 4:7]))) > 5.0


def test_wheel_torque_moves_momentum_between_wheels_and_body_only():
    p = _quiet_params()
    state = np.zeros(13)
    state[dynamics.Q] = [0.0, 0.0, 0.0, 1.0]
    state[dynamics.W] = [0.001, 0.002, -0.001]
    states = _fly(state, p, 600, wheel_torque=np.array([1e-5, -2e-5, 5e-6]))
    h = _inertial_momentum(states, p.inertia)
    moved = np.linalg.norm(states[-1, dynamics.H])
    assert np.linalg.norm(h - h[0], axis=1).max() / moved < 1e-9
    assert np.allclose(states[-1, dynamics.H], [0.006, -0.012, 0.003], rtol=1e-12)


def test_gravity_gradient_restores_a_small_roll():
    inertia = np.diag([0.4, 0.45, 0.3])
    roll = np.radians(2.0)
    # nadir seen from a body rolled by +2 deg about x
    nadir_b = np.array([0.0, np.sin(roll), np.cos(roll)])
    torque = np.array(disturbances.gravity_gradient_torque(nadir_b, 6.87e6, inertia))
    n2 = 3.986008e14 / 6.87e6**3
    # Wertz eq 17-9 linearised: N_x = -3 n^2 (J_y - J_z) roll for a nadir-aligned body
    assert torque[0] == pytest.approx(-3 * n2 * (0.45 - 0.3) * np.sin(roll) * np.cos(roll), rel=1e-12)
    assert torque[1] == pytest.approx(0.0, abs=1e-20)


def test_aero_torque_on_a_symmetric_plate_pair_vanishes_and_drag_points_downstream():
    area = np.array([0.1, 0.1])
    normal = np.array([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])  # both facing the flow from -x
    centre = np.array([[0.0, 0.2, 0.0], [0.0, -0.2, 0.0]])
    v = np.array([7500.0, 0.0, 0.0])
    t = np.array(disturbances.aero_torque(v, 1e-12, area, normal, centre, 0.8, 0.8, 0.8))
    assert np.abs(t).max() < 1e-20
    one = np.array(disturbances.aero_torque(v, 1e-12, area[:1], normal[:1], centre[:1], 0.8, 0.8, 0.8))
    force = 1e-12 * 7500.0**2 * 0.1 * (0.8 + 0.8 * 0.8 + 0.4)  # all along +x here
    assert np.allclose(one, np.cross(centre[0], [force, 0.0, 0.0]), rtol=1e-12)


def test_wheel_imbalance_average_equals_the_mean_of_the_instantaneous_torque():
    position = np.array([[0.05, 0.0, -0.1], [0.0, 0.05, -0.1], [0.0, 0.0, -0.05]])
    speed = np.array([310.0, -120.0, 45.0])
    angle = np.array([0.3, 1.0, -2.0])
    average = np.array(disturbances.wheel_imbalance_torque(speed, angle, 0.1, 2.08e-7, 2.08e-9, position))
    fine = np.linspace(0.0, 0.1, 200001)
    samples = np.array([disturbances.wheel_imbalance_torque(speed, angle + speed * t, 0.0,
                                                            2.08e-7, 2.08e-9, position)
                        for t in fine[::100]])
    assert np.allclose(average, samples.mean(axis=0), atol=2e-3 * np.abs(samples).max())
    # eq 4.22: the x wheel's static force at theta = 0 points along +z
    single = np.array(disturbances.wheel_imbalance_torque(
        np.array([100.0, 0.0, 0.0]), np.zeros(3), 0.0, 1e-6, 0.0, np.array([[0.0, 0.1, 0.0]] * 3)))
    assert np.allclose(single, np.cross([0.0, 0.1, 0.0], [0.0, 0.0, 1e-6 * 100.0**2]))


def test_wheel_limits():
    torque = actuators.limit_wheel_torque(np.array([0.05, -0.001, 0.01]),
                                          np.array([0.0, 0.0, 0.175]), 1.0, 0.02, 0.18)
    assert np.allclose(torque, [0.02, -0.001, 0.005])
    # a saturated wheel can still be slowed down
    assert actuators.limit_wheel_torque(np.array([-0.01, 0, 0]), np.array([0.18, 0, 0]),
                                        1.0, 0.02, 0.18)[0] == -0.01
    dipole = actuators.limit_dipole(np.array([1.32, 0.33, -0.66]), 0.66)
    assert np.allclose(dipole, [0.66, 0.165, -0.33])
