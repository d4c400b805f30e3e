"""Rigid-body attitude dynamics with reaction wheels and its integration.

Euler's equation with wheel momentum (thesis eq 4.8 and 4.16, Wertz eq 16-49):
    J w_dot = N_m - N_w + N_d - w x (J w + h_w),   h_w_dot = N_w,
where N_w is the torque the motors apply to the wheels and N_m = m x B the magnetic torque.
Kinematics of the ECI->body quaternion: q_dot = 0.5 Omega(w) q (eq 4.10 with w relative to
inertial space). The full state y = (q, w, h_w) is integrated by classical RK4 (Alg 4.1
corrected: docs/model.md, C4): every stage re-evaluates the attitude-dependent torques, and
the quaternion is renormalised after each sub-step. Orbit-dependent inputs (position, air
velocity, field) are held over the 1 s step: the satellite moves 0.064 deg along its orbit in
that time.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .disturbances import aero_torque, gravity_gradient_torque, wheel_imbalance_torque
from .frames import quat_to_dcm
from .linalg import mv

Q, W, H, ANGLE = slice(0, 4), slice(4, 7), slice(7, 10), slice(10, 13)
STATE_SIZE = 13


@njit
def _rotated(a00, a01, a02, a10, a11, a12, a20, a21, a22, v):
    """A v for A given by its elements, summed in linalg.mv's order (the same bits) without
    the array mv returns: the derivative runs 40 times a step."""
    x = 0.0
    x += a00 * v[0]
    x += a01 * v[1]
    x += a02 * v[2]
    y = 0.0
    y += a10 * v[0]
    y += a11 * v[1]
    y += a12 * v[2]
    z = 0.0
    z += a20 * v[0]
    z += a21 * v[1]
    z += a22 * v[2]
    return x, y, z


@njit
def body_derivative(y, out, wheel_torque, const_torque_b, nadir_eci, radius_m, v_rel_eci,
                    density, b_eci, dipole_b, p):
    """Writes d/dt of y = [q (4), w (3), h_w (3)] into `out`."""
    q0, q1, q2, q3 = y[0], y[1], y[2], y[3]
    w0, w1, w2 = y[4], y[5], y[6]
    # frames.quat_to_dcm's elements, as scalars
    a00 = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3
    a01 = 2.0 * (q0 * q1 + q2 * q3)
    a02 = 2.0 * (q0 * q2 - q1 * q3)
    a10 = 2.0 * (q0 * q1 - q2 * q3)
    a11 = -q0 * q0 + q1 * q1 - q2 * q2 + q3 * q3
    a12 = 2.0 * (q1 * q2 + q0 * q3)
    a20 = 2.0 * (q0 * q2 + q1 * q3)
    a21 = 2.0 * (q1 * q2 - q0 * q3)
    a22 = -q0 * q0 - q1 * q1 + q2 * q2 + q3 * q3
    b = _rotated(a00, a01, a02, a10, a11, a12, a20, a21, a22, b_eci)
    t0 = const_torque_b[0] - wheel_torque[0] + dipole_b[1] * b[2] - dipole_b[2] * b[1]
    t1 = const_torque_b[1] - wheel_torque[1] + dipole_b[2] * b[0] - dipole_b[0] * b[2]
    t2 = const_torque_b[2] - wheel_torque[2] + dipole_b[0] * b[1] - dipole_b[1] * b[0]
    if p.gravity_gradient_scale != 0.0:
        g0, g1, g2 = gravity_gradient_torque(
            _rotated(a00, a01, a02, a10, a11, a12, a20, a21, a22, nadir_eci), radius_m,
            p.inertia)
        s = p.gravity_gradient_scale
        t0 += s * g0
        t1 += s * g1
        t2 += s * g2
    if p.aero_scale != 0.0:
        a0, a1, a2 = aero_torque(_rotated(a00, a01, a02, a10, a11, a12, a20, a21, a22,
                                          v_rel_eci),
                                 density, p.face_area_m2, p.face_normal, p.face_centre_m,
                                 p.sigma_n, p.sigma_t, p.exit_speed_ratio)
        s = p.aero_scale
        t0 += s * a0
        t1 += s * a1
        t2 += s * a2
    j = p.inertia
    # total angular momentum J w + h_w, for the gyroscopic term w x (J w + h_w)
    l0 = j[0, 0] * w0 + j[0, 1] * w1 + j[0, 2] * w2 + y[7]
    l1 = j[1, 0] * w0 + j[1, 1] * w1 + j[1, 2] * w2 + y[8]
    l2 = j[2, 0] * w0 + j[2, 1] * w1 + j[2, 2] * w2 + y[9]
    r0 = t0 - (w1 * l2 - w2 * l1)
    r1 = t1 - (w2 * l0 - w0 * l2)
    r2 = t2 - (w0 * l1 - w1 * l0)
    ji = p.inertia_inv
    out[4] = ji[0, 0] * r0 + ji[0, 1] * r1 + ji[0, 2] * r2
    out[5] = ji[1, 0] * r0 + ji[1, 1] * r1 + ji[1, 2] * r2
    out[6] = ji[2, 0] * r0 + ji[2, 1] * r1 + ji[2, 2] * r2
    out[0] = 0.5 * (w2 * q1 - w1 * q2 + w0 * q3)
    out[1] = 0.5 * (-w2 * q0 + w0 * q2 + w1 * q3)
    out[2] = 0.5 * (w1 * q0 - w0 * q1 + w2 * q3)
    out[3] = 0.5 * (-w0 * q0 - w1 * q1 - w2 * q2)
    out[7] = wheel_torque[0]
    out[8] = wheel_torque[1]
    out[9] = wheel_torque[2]


@njit
def propagate(state, step_s, substeps, wheel_torque, dipole_b, extra_torque_b,
              r_eci, v_rel_eci, density, b_eci, p):
    """Advance the 13-element state [q_ECI->B, w_B, h_w, wheel angle] by `step_s` seconds with
    the wheel torque (already limited by the actuators), magnetic dipole and any extra torque
    held constant."""
    radius = np.sqrt(r_eci[0] ** 2 + r_eci[1] ** 2 + r_eci[2] ** 2)
    nadir = -r_eci / radius
    h_sub = step_s / substeps
    y = state[0:10].copy()
    angle = state[ANGLE].copy()
    k1, k2, k3, k4 = np.empty(10), np.empty(10), np.empty(10), np.empty(10)
    stage = np.empty(10)
    speed = np.empty(3)
    const = np.empty(3)
    for _ in range(substeps):
        for i in range(3):
            speed[i] = y[7 + i] / p.wheel_inertia_kg_m2
            const[i] = extra_torque_b[i]
        if p.imbalance_scale != 0.0:
            t0, t1, t2 = wheel_imbalance_torque(
                speed, angle, h_sub, p.static_imbalance_kg_m, p.dynamic_imbalance_kg_m2,
                p.wheel_position_m)
            const[0] += p.imbalance_scale * t0
            const[1] += p.imbalance_scale * t1
            const[2] += p.imbalance_scale * t2
        body_derivative(y, k1, wheel_torque, const, nadir, radius, v_rel_eci, density, b_eci,
                        dipole_b, p)
        for i in range(10):
            stage[i] = y[i] + 0.5 * h_sub * k1[i]
        body_derivative(stage, k2, wheel_torque, const, nadir, radius, v_rel_eci, density,
                        b_eci, dipole_b, p)
        for i in range(10):
            stage[i] = y[i] + 0.5 * h_sub * k2[i]
        body_derivative(stage, k3, wheel_torque, const, nadir, radius, v_rel_eci, density,
                        b_eci, dipole_b, p)
        for i in range(10):
            stage[i] = y[i] + h_sub * k3[i]
        body_derivative(stage, k4, wheel_torque, const, nadir, radius, v_rel_eci, density,
                        b_eci, dipole_b, p)
        for i in range(10):
            y[i] += (h_sub / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        for i in range(3):
            angle[i] = np.mod(angle[i] + speed[i] * h_sub
                              + 0.5 * (wheel_torque[i] / p.wheel_inertia_kg_m2) * h_sub * h_sub,
                              2.0 * np.pi)
        norm = np.sqrt(y[0] ** 2 + y[1] ** 2 + y[2] ** 2 + y[3] ** 2)
        for i in range(4):
            y[i] /= norm
    out = np.empty(STATE_SIZE)
    out[0:10] = y
    out[ANGLE] = angle
    return out
