"""Attitude control (thesis 4.3.3): quaternion feedback on the reaction wheels and
cross-product momentum dumping with the magnetorquers.

Quaternion feedback after Wie, Weiss & Arapostathis (1989), "Quaternion feedback regulator for
spacecraft eigenaxis rotations": the body torque is
    u = -K_p J q_err,v - K_d J w_err + w x (J w + h_w),   K_p = 2 w_n^2, K_d = 2 zeta w_n,
and the wheels are asked for N_w = -u (thesis N_c = N_m - N_w, so eq 4.37 with its sign
kept consistent). q_err = q_c^-1 (x) q (docs/model.md, C9), taken with q4 >= 0 for the short way.
The rate error is the rate relative to the orbit frame when pointing at nadir and the
inertial rate when pointing at the sun (the reference rate of 4.3.3 is zero).

Commands: nadir (q_c = [0, 0, 0, 1]) in eclipse; in sunlight the eigen-axis rotation that
turns the main panel normal u_sp onto the sun (eq 4.40-4.41).

Momentum dumping: the dipole m = k_w (h_w - h_ref) x B / |B|^2 gives the torque
m x B = -k_w (h_w - h_ref) perpendicular to B, which the wheels then absorb with their
momentum falling. (Eq 4.42-4.43 as printed have the opposite sign, which would pump momentum
into the wheels.)
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import dot, mv
from .frames import quat_conj, quat_mul, quat_to_dcm


@njit
def sun_pointing_command(sun_o, panel_normal_b):
    """q_c (ORC->commanded body) that puts the sun along the panel normal, eq 4.40-4.41."""
    axis = np.cross(panel_normal_b, sun_o)
    norm = np.sqrt(dot(axis, axis))
    cos_delta = min(max(dot(panel_normal_b, sun_o), -1.0), 1.0)
    if norm < 1e-9:
        if cos_delta > 0.0:
            return np.array([0.0, 0.0, 0.0, 1.0])
        seed = np.array([0.0, 0.0, 1.0]) if abs(panel_normal_b[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(panel_normal_b, seed)
        norm = np.sqrt(dot(axis, axis))
    delta = np.arccos(cos_delta)
    out = np.empty(4)
    out[0:3] = axis / norm * np.sin(0.5 * delta)
    out[3] = np.cos(0.5 * delta)
    return out


@njit
def quaternion_feedback(q_hat, w_hat, h_w, q_c, w_ref_b, inertia, natural_freq, damping):
    """Wheel torque command N_w [N m] and the error quaternion."""
    q_err = quat_mul(quat_conj(q_c), q_hat)
    if q_err[3] < 0.0:
        q_err = -q_err
    kp = 2.0 * natural_freq * natural_freq
    kd = 2.0 * damping * natural_freq
    u = (-kp * mv(inertia, q_err[0:3]) - kd * mv(inertia, w_hat - w_ref_b)
         + np.cross(w_hat, mv(inertia, w_hat) + h_w))
    return -u, q_err


@njit
def orbit_rate_in_body(q_hat, omega_o):
    """Inertial rate of the orbit frame in body axes, A(q) [0, -w_o, 0] (eq 4.9)."""
    orbit_rate = np.zeros(3)  # filled: an array literal is built through a list every call
    orbit_rate[1] = -omega_o
    return mv(quat_to_dcm(q_hat), orbit_rate)


@njit
def momentum_dumping_dipole(h_w, h_ref, field_b_t, gain):
    """Cross-product dipole [A m^2] that removes wheel momentum across the field."""
    b2 = dot(field_b_t, field_b_t)
    if b2 == 0.0:
        return np.zeros(3)
    return gain * np.cross(h_w - h_ref, field_b_t) / b2
