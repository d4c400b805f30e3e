"""The thesis's 7-state extended Kalman filter (4.3.2, Appendices B-E, as docs/model.md
corrects them).

State x = [w_B^I (3), q (4)]: the body rate relative to inertial space and the ORC->body
quaternion (scalar last). The model update integrates the full state by RK4 (Alg 4.2
corrected: docs/model.md, C4) under the commanded torque N_c = N_m - N_w and the only
disturbance modelled on board, gravity gradient (Appendix B: N_d ~ N_gg), with
    w_dot = J^-1 (N_c + N_gg(q) - w x (J w + h_w)),
    q_dot = 0.5 Omega(w - A(q) [0, -w_o, 0]) q                      (eq 4.9-4.10).
P- = Phi P+ Phi^T + Q (eq 4.31; docs/model.md, C6) with Phi = I + F T + F^2 T^2 / 2 (eq 4.36)
and
Q = T Q_t + T^2/2 (Q_t F^T + F Q_t) + T^3/3 F Q_t F^T (Appendix D, before its F11 << F21 cut).
F is derived here from the equations above rather than copied from Appendix B, whose printed
blocks are garbled in places.

Each vector sensor is one sequential update (eq 4.32-4.35): e = v_B - A(q-) v_O,
H = [0_3x3, d(A(q) v_O)/dq] (Appendix C), R = sigma^2 I (Appendix E with the reference-model
noise folded in), the Joseph form with the transpose (eq 4.35; docs/model.md, C7), and the
quaternion renormalised afterwards. The innovation and its covariance S = H P H^T + R are returned
for every sensor, whether or not the update was applied, so that ground diagnosis sees them.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import inv3, mm, mmt, mv
from .frames import omega_matrix, quat_normalize, quat_to_dcm, rotate_jacobian, xi_matrix

STATE_SIZE = 7
# constants of the compiled code (an array literal is built anew on every call)
_Y_AXIS = np.array([0.0, 1.0, 0.0])
_Z_AXIS = np.array([0.0, 0.0, 1.0])


@njit
def _skew(v):
    """[v x]; filled in place: a nested np.array literal is a list built and converted, several
    times dearer in the compiled code."""
    m = np.empty((3, 3))
    m[0, 0], m[0, 1], m[0, 2] = 0.0, -v[2], v[1]
    m[1, 0], m[1, 1], m[1, 2] = v[2], 0.0, -v[0]
    m[2, 0], m[2, 1], m[2, 2] = -v[1], v[0], 0.0
    return m


@njit
def model_derivative(x, out, torque_c, h_w, omega_o, inertia, inertia_inv):
    """Writes f(x) into `out`; scalar arithmetic, as it runs 40 times a step."""
    w0, w1, w2 = x[0], x[1], x[2]
    q0, q1, q2, q3 = x[3], x[4], x[5], x[6]
    j = inertia
    # third and second columns of A(q) (eq 4.7): nadir and orbit-normal axes in body
    z0 = 2.0 * (q0 * q2 - q1 * q3)
    z1 = 2.0 * (q1 * q2 + q0 * q3)
    z2 = -q0 * q0 - q1 * q1 + q2 * q2 + q3 * q3
    y0 = 2.0 * (q0 * q1 + q2 * q3)
    y1 = -q0 * q0 + q1 * q1 - q2 * q2 + q3 * q3
    y2 = 2.0 * (q1 * q2 - q0 * q3)
    jz0 = j[0, 0] * z0 + j[0, 1] * z1 + j[0, 2] * z2
    jz1 = j[1, 0] * z0 + j[1, 1] * z1 + j[1, 2] * z2
    jz2 = j[2, 0] * z0 + j[2, 1] * z1 + j[2, 2] * z2
    k = 3.0 * omega_o * omega_o
    l0 = j[0, 0] * w0 + j[0, 1] * w1 + j[0, 2] * w2 + h_w[0]
    l1 = j[1, 0] * w0 + j[1, 1] * w1 + j[1, 2] * w2 + h_w[1]
    l2 = j[2, 0] * w0 + j[2, 1] * w1 + j[2, 2] * w2 + h_w[2]
    r0 = torque_c[0] + k * (z1 * jz2 - z2 * jz1) - (w1 * l2 - w2 * l1)
    r1 = torque_c[1] + k * (z2 * jz0 - z0 * jz2) - (w2 * l0 - w0 * l2)
    r2 = torque_c[2] + k * (z0 * jz1 - z1 * jz0) - (w0 * l1 - w1 * l0)
    ji = inertia_inv
    out[0] = ji[0, 0] * r0 + ji[0, 1] * r1 + ji[0, 2] * r2
    out[1] = ji[1, 0] * r0 + ji[1, 1] * r1 + ji[1, 2] * r2
    out[2] = ji[2, 0] * r0 + ji[2, 1] * r1 + ji[2, 2] * r2
    v0 = w0 + omega_o * y0
    v1 = w1 + omega_o * y1
    v2 = w2 + omega_o * y2
    out[3] = 0.5 * (v2 * q1 - v1 * q2 + v0 * q3)
    out[4] = 0.5 * (-v2 * q0 + v0 * q2 + v1 * q3)
    out[5] = 0.5 * (v1 * q0 - v0 * q1 + v2 * q3)
    out[6] = 0.5 * (-v0 * q0 - v1 * q1 - v2 * q2)


@njit
def jacobian(x, h_w, omega_o, inertia, inertia_inv):
    """Continuous-time F = df/dx at x (Appendix B's blocks, derived afresh)."""
    w = x[0:3]
    q = x[3:7]
    a = quat_to_dcm(q)
    f = np.zeros((7, 7))
    f[0:3, 0:3] = mm(inertia_inv, _skew(mv(inertia, w) + h_w) - mm(_skew(w), inertia))
    z_b = a[:, 2]
    dz_dq = rotate_jacobian(q, _Z_AXIS)
    dngg_dz = 3.0 * omega_o * omega_o * (mm(_skew(z_b), inertia) - _skew(mv(inertia, z_b)))
    f[0:3, 3:7] = mm(mm(inertia_inv, dngg_dz), dz_dq)
    xi = xi_matrix(q)
    f[3:7, 0:3] = 0.5 * xi
    w_orbit = w + omega_o * a[:, 1]
    dwo_dq = omega_o * rotate_jacobian(q, _Y_AXIS)
    f[3:7, 3:7] = 0.5 * omega_matrix(w_orbit) + 0.5 * mm(xi, dwo_dq)
    return f


@njit
def predict(x, p, torque_c, h_w, omega_o, inertia, inertia_inv, sigma_w, step_s, substeps):
    """Model update over one step: RK4 of the state, then covariance propagation."""
    f = jacobian(x, h_w, omega_o, inertia, inertia_inv)
    h = step_s / substeps
    x = x.copy()
    k1, k2, k3, k4, stage = np.empty(7), np.empty(7), np.empty(7), np.empty(7), np.empty(7)
    for _ in range(substeps):
        model_derivative(x, k1, torque_c, h_w, omega_o, inertia, inertia_inv)
        for i in range(7):
            stage[i] = x[i] + 0.5 * h * k1[i]
        model_derivative(stage, k2, torque_c, h_w, omega_o, inertia, inertia_inv)
        for i in range(7):
            stage[i] = x[i] + 0.5 * h * k2[i]
        model_derivative(stage, k3, torque_c, h_w, omega_o, inertia, inertia_inv)
        for i in range(7):
            stage[i] = x[i] + h * k3[i]
        model_derivative(stage, k4, torque_c, h_w, omega_o, inertia, inertia_inv)
        for i in range(7):
            x[i] += (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    x[3:7] = quat_normalize(x[3:7])
    t = step_s
    phi = np.eye(7) + t * f + 0.5 * t * t * mm(f, f)
    q_t = np.zeros((7, 7))
    for i in range(3):
        q_t[i, i] = sigma_w * sigma_w
    fq = mm(f, q_t)
    q_k = t * q_t + 0.5 * t * t * (fq.T + fq) + (t**3 / 3.0) * mmt(fq, f)
    p = mmt(mm(phi, p), phi) + q_k
    return x, 0.5 * (p + p.T)


@njit
def vector_update(x, p, v_b, v_o, sigma_rad, apply):
    """One vector measurement. Returns (x, P, innovation, S); x and P change only if `apply`."""
    q = x[3:7]
    innovation = v_b - mv(quat_to_dcm(q), v_o)
    h = np.zeros((3, 7))
    h[:, 3:7] = rotate_jacobian(q, v_o)
    r = sigma_rad * sigma_rad * np.eye(3)
    ph_t = mmt(p, h)
    s = mm(h, ph_t) + r
    if not apply:
        return x, p, innovation, s
    k = mm(ph_t, inv3(s))
    x = x + mv(k, innovation)
    x[3:7] = quat_normalize(x[3:7])
    i_kh = np.eye(7) - mm(k, h)
    p = mmt(mm(i_kh, p), i_kh) + mmt(mm(k, r), k)
    return x, 0.5 * (p + p.T), innovation, s
