"""Disturbance torques on the body, in body axes [N m] (thesis 4.2.3).

The gyroscopic coupling (eq 4.16) is part of Euler's equation and lives in dynamics.py. The
functions return (x, y, z) tuples and read their vector inputs element by element because
they run 40 times per simulated second inside the integrator, where array temporaries cost
more than the arithmetic.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit

MU_EARTH_M3_S2 = 3.986008e14  # WGS-72, as SGP4


@njit
def gravity_gradient_torque(n, radius_m, inertia):
    """N_gg = 3 mu / |r|^3 (n x J n), n the nadir unit vector in body axes (Wertz eq 17-8).
    The thesis writes 3 w_o^2 (eq 4.17), which is the same for a circular orbit."""
    j = inertia
    jn0 = j[0, 0] * n[0] + j[0, 1] * n[1] + j[0, 2] * n[2]
    jn1 = j[1, 0] * n[0] + j[1, 1] * n[1] + j[1, 2] * n[2]
    jn2 = j[2, 0] * n[0] + j[2, 1] * n[1] + j[2, 2] * n[2]
    k = 3.0 * MU_EARTH_M3_S2 / radius_m**3
    return (k * (n[1] * jn2 - n[2] * jn1), k * (n[2] * jn0 - n[0] * jn2),
            k * (n[0] * jn1 - n[1] * jn0))


@njit
def aero_torque(v_rel_b, density, area, normal, centre, sigma_n, sigma_t, exit_ratio):
    """Eq 4.19: sum over faces of rho |v|^2 A H(cos a) cos a (sigma_t (r_p x v) +
    [sigma_n S + (2 - sigma_n - sigma_t) cos a] (r_p x n_in)), with v the unit velocity of the
    air relative to the satellite, n_in the inward normal and cos a = n_in . v. Faces do not
    shade one another (the free-molecular flat-plate model)."""
    tx = ty = tz = 0.0
    speed = np.sqrt(v_rel_b[0] ** 2 + v_rel_b[1] ** 2 + v_rel_b[2] ** 2)
    if speed == 0.0 or density == 0.0:
        return tx, ty, tz
    vx, vy, vz = v_rel_b[0] / speed, v_rel_b[1] / speed, v_rel_b[2] / speed
    dynamic = density * speed * speed
    for i in range(area.shape[0]):
        nx, ny, nz = -normal[i, 0], -normal[i, 1], -normal[i, 2]
        cos_a = nx * vx + ny * vy + nz * vz
        if cos_a <= 0.0:
            continue
        rx, ry, rz = centre[i, 0], centre[i, 1], centre[i, 2]
        k = dynamic * area[i] * cos_a
        kt = k * sigma_t
        kn = k * (sigma_n * exit_ratio + (2.0 - sigma_n - sigma_t) * cos_a)
        tx += kt * (ry * vz - rz * vy) + kn * (ry * nz - rz * ny)
        ty += kt * (rz * vx - rx * vz) + kn * (rz * nx - rx * nz)
        tz += kt * (rx * vy - ry * vx) + kn * (rx * ny - ry * nx)
    return tx, ty, tz


@njit
def wheel_imbalance_torque(wheel_speed, angle0, duration_s, static_kg_m, dynamic_kg_m2, position):
    """Static and dynamic wheel imbalance (eq 4.22-4.24), averaged over `duration_s` at
    constant wheel speed. A wheel at 1000 rad/s turns 16 times per 0.1 s integrator sub-step;
    sampling its 160 Hz torque at the sub-step would alias it into a large spurious torque,
    while its exact impulse over the sub-step is the average below.

    For the wheel along axis i, the rotating unit vector u is e_(i+1) sin(theta) + e_(i+2)
    cos(theta) (eq 4.22 for x, cyclic for y and z), F_s = U_s w^2 u, N_s = r_wheel x F_s,
    N_d = U_d w^2 u.
    """
    tx = ty = tz = 0.0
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
        # scalars, not a list, which the compiled code would allocate 30 times a step
        if i == 0:
            u0, u1, u2 = 0.0, mean_sin, mean_cos
        elif i == 1:
            u0, u1, u2 = mean_cos, 0.0, mean_sin
        else:
            u0, u1, u2 = mean_sin, mean_cos, 0.0
        w2 = w * w
        fs = static_kg_m * w2
        fd = dynamic_kg_m2 * w2
        r = position[i]
        tx += fs * (r[1] * u2 - r[2] * u1) + fd * u0
        ty += fs * (r[2] * u0 - r[0] * u2) + fd * u1
        tz += fs * (r[0] * u1 - r[1] * u0) + fd * u2
    return tx, ty, tz
