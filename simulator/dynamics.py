"""Rigid-body attitude dynamics with reaction wheels and its integration.

Euler's equation with wheel momentum (thesis eq 4.8 and 4.16, Wertz eq 16-49):
    J w_dot = N_m - N_w + N_d - w x (J w + h_w),   h_w_dot = N_w,
where N_w is the torque the motors apply to the wheels and N_m = m x B the magnetic torque.
Kinematics of the ECI->body quaternion: q_dot = 0.5 Omega(w) q (eq 4.10 with w relative to
inertial space). The full state (q, w, h_w) is integrated by classical RK4 (ERRATA for Alg 4.1):
every stage re-evaluates the attitude-dependent torques, and the quaternion is renormalised
after each sub-step. Orbit-dependent inputs (position, air velocity, field) are held over the
1 s step: the satellite moves 0.064 deg along its orbit in that time.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import mv
from .disturbances import aero_torque, gravity_gradient_torque, wheel_imbalance_torque
from .frames import omega_matrix, quat_to_dcm

Q, W, H, ANGLE = slice(0, 4), slice(4, 7), slice(7, 10), slice(10, 13)
STATE_SIZE = 13


@njit
def body_derivative(q, w, h, wheel_torque, const_torque_b, nadir_eci, radius_m,
                    v_rel_eci, density, b_eci, dipole_b, p):
    """(q_dot, w_dot, h_dot) of the body with wheels."""
    a = quat_to_dcm(q)
    torque = const_torque_b - wheel_torque + np.cross(dipole_b, mv(a, b_eci))
    if p.gravity_gradient_scale != 0.0:
        torque += p.gravity_gradient_scale * gravity_gradient_torque(
            mv(a, nadir_eci), radius_m, p.inertia)
    if p.aero_scale != 0.0:
        torque += p.aero_scale * aero_torque(
            mv(a, v_rel_eci), density, p.face_area_m2, p.face_normal, p.face_centre_m,
            p.sigma_n, p.sigma_t, p.exit_speed_ratio)
    w_dot = mv(p.inertia_inv, torque - np.cross(w, mv(p.inertia, w) + h))
    q_dot = 0.5 * mv(omega_matrix(w), q)
    return q_dot, w_dot, wheel_torque


@njit
def propagate(state, step_s, substeps, wheel_torque, dipole_b, extra_torque_b,
              r_eci, v_rel_eci, density, b_eci, p):
    """Advance the 13-element state [q_ECI->B, w_B, h_w, wheel angle] by `step_s` seconds with
    the wheel torque (already limited by the actuators), magnetic dipole and any extra torque
    held constant."""
    radius = np.sqrt(r_eci[0] ** 2 + r_eci[1] ** 2 + r_eci[2] ** 2)
    nadir = -r_eci / radius
    h_sub = step_s / substeps
    q = state[Q].copy()
    w = state[W].copy()
    h = state[H].copy()
    angle = state[ANGLE].copy()
    for _ in range(substeps):
        speed = h / p.wheel_inertia_kg_m2
        const = extra_torque_b.copy()
        if p.imbalance_scale != 0.0:
            const += p.imbalance_scale * wheel_imbalance_torque(
                speed, angle, h_sub, p.static_imbalance_kg_m, p.dynamic_imbalance_kg_m2,
                p.wheel_position_m)
        args = (wheel_torque, const, nadir, radius, v_rel_eci, density, b_eci, dipole_b, p)
        k1q, k1w, k1h = body_derivative(q, w, h, *args)
        k2q, k2w, k2h = body_derivative(q + 0.5 * h_sub * k1q, w + 0.5 * h_sub * k1w,
                                        h + 0.5 * h_sub * k1h, *args)
        k3q, k3w, k3h = body_derivative(q + 0.5 * h_sub * k2q, w + 0.5 * h_sub * k2w,
                                        h + 0.5 * h_sub * k2h, *args)
        k4q, k4w, k4h = body_derivative(q + h_sub * k3q, w + h_sub * k3w, h + h_sub * k3h, *args)
        q = q + (h_sub / 6.0) * (k1q + 2.0 * k2q + 2.0 * k3q + k4q)
        w = w + (h_sub / 6.0) * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
        h = h + (h_sub / 6.0) * (k1h + 2.0 * k2h + 2.0 * k3h + k4h)
        angle = np.mod(angle + speed * h_sub
                       + 0.5 * (wheel_torque / p.wheel_inertia_kg_m2) * h_sub * h_sub,
                       2.0 * np.pi)
        q = q / np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    out = np.empty(STATE_SIZE)
    out[Q] = q
    out[W] = w
    out[H] = h
    out[ANGLE] = angle
    return out
