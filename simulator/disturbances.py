"""Disturbance torques on the body, in body axes [N m] (thesis 4.2.3).

The gyroscopic coupling (eq 4.16) is part of Euler's equation and lives in dynamics.py.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import mv

MU_EARTH_M3_S2 = 3.986008e14  # WGS-72, as SGP4


@njit
def gravity_gradient_torque(nadir_b, radius_m, inertia):
    """N_gg = 3 mu / |r|^3 (n x J n), n the nadir unit vector in body axes (Wertz eq 17-8).
    The thesis writes 3 w_o^2 (eq 4.17), which is the same for a circular orbit."""
    jn = mv(inertia, nadir_b)
    return (3.0 * MU_EARTH_M3_S2 / radius_m**3) * np.cross(nadir_b, jn)


@njit
def aero_torque(v_rel_b, density, area, normal, centre, sigma_n, sigma_t, exit_ratio):
    """Eq 4.19: sum over faces of rho |v|^2 A H(cos a) cos a (sigma_t (r_p x v) +
    [sigma_n S + (2 - sigma_n - sigma_t) cos a] (r_p x n_in)), with v the unit velocity of the
    air relative to the satellite, n_in the inward normal and cos a = n_in . v. Faces do not
    shade one another (the free-molecular flat-plate model)."""
    torque = np.zeros(3)
    speed = np.sqrt(v_rel_b[0] ** 2 + v_rel_b[1] ** 2 + v_rel_b[2] ** 2)
    if speed == 0.0 or density == 0.0:
        return torque
    v = v_rel_b / speed
    q = density * speed * speed
    for i in range(area.shape[0]):
        n_in = -normal[i]
        cos_a = n_in[0] * v[0] + n_in[1] * v[1] + n_in[2] * v[2]
        if cos_a <= 0.0:
            continue
        r = centre[i]
        k_normal = sigma_n * exit_ratio + (2.0 - sigma_n - sigma_t) * cos_a
        torque += q * area[i] * cos_a * (sigma_t * np.cross(r, v) + k_normal * np.cross(r, n_in))
    return torque


@njit
def wheel_imbalance_torque(wheel_speed, angle0, duration_s, static_kg_m, dynamic_kg_m2, position):
    """Static and dynamic wheel imbalance (eq 4.22-4.24), averaged over `duration_s` at
    constant wheel speed. A wheel at 1000 rad/s turns 16 times per 0.1 s integrator sub-step;
    sampling its 160 Hz torque at the sub-step would alias it into a large spurious torque,
    while its exact impulse over the sub-step is the average below.

    For the wheel along axis i, the rotating unit vector is e_(i+1) sin(theta) + e_(i+2)
    cos(theta) (eq 4.22 for x, cyclic for y and z), F_s = U_s w^2 that vector,
    N_s = r_wheel x F_s, N_d = U_d w^2 that vector.
    """
    torque = np.zeros(3)
    for i in range(3):
        w = wheel_speed[i]
        if w == 0.0:
            continue
        theta0 = angle0[i]
        turn = w * duration_s
        if abs(turn) < 1e-9:
            mean_sin, mean_cos = np.sin(theta0), np.cos(theta0)
        else:
            mean_sin = (np.cos(theta0) - np.cos(theta0 + turn)) / turn
            mean_cos = (np.sin(theta0 + turn) - np.sin(theta0)) / turn
        direction = np.zeros(3)
        direction[(i + 1) % 3] = mean_sin
        direction[(i + 2) % 3] = mean_cos
        w2 = w * w
        torque += np.cross(position[i], static_kg_m * w2 * direction)
        torque += dynamic_kg_m2 * w2 * direction
    return torque
