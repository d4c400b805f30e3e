"""Reference frames and attitude algebra.

Quaternions are scalar-last, q = [q1, q2, q3, q4] = [e sin(phi/2), cos(phi/2)] (thesis eq 4.6).
`quat_to_dcm` is the passive attitude matrix of thesis eq 4.7: it maps components of a vector
in the reference frame to components in the rotated frame. `quat_mul(p, q)` is the Hamilton
product, for which A(p (x) q) = A(q) A(p): the rotation p is applied first, then q. With it the
error quaternion (eq 4.39; docs/model.md, C9), q_err = q_c^-1 (x) q, has
A(q_err) = A(q) A(q_c)^T, the rotation from the commanded to the actual body frame, in body
axes.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit

EARTH_RATE_RAD_S = 7.292115146706979e-5  # WGS-72 / Vallado, the rate SGP4's TEME->PEF uses


@njit
def quat_to_dcm(q):
    """Passive attitude matrix A(q), thesis eq 4.7 (Wertz eq 12-13a)."""
    q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
    a = np.empty((3, 3))
    a[0, 0] = q1 * q1 - q2 * q2 - q3 * q3 + q4 * q4
    a[0, 1] = 2.0 * (q1 * q2 + q3 * q4)
    a[0, 2] = 2.0 * (q1 * q3 - q2 * q4)
    a[1, 0] = 2.0 * (q1 * q2 - q3 * q4)
    a[1, 1] = -q1 * q1 + q2 * q2 - q3 * q3 + q4 * q4
    a[1, 2] = 2.0 * (q2 * q3 + q1 * q4)
    a[2, 0] = 2.0 * (q1 * q3 + q2 * q4)
    a[2, 1] = 2.0 * (q2 * q3 - q1 * q4)
    a[2, 2] = -q1 * q1 - q2 * q2 + q3 * q3 + q4 * q4
    return a


@njit
def quat_mul(p, q):
    """Hamilton product p (x) q, scalar last."""
    out = np.empty(4)
    out[0] = p[3] * q[0] + p[0] * q[3] + p[1] * q[2] - p[2] * q[1]
    out[1] = p[3] * q[1] - p[0] * q[2] + p[1] * q[3] + p[2] * q[0]
    out[2] = p[3] * q[2] + p[0] * q[1] - p[1] * q[0] + p[2] * q[3]
    out[3] = p[3] * q[3] - p[0] * q[0] - p[1] * q[1] - p[2] * q[2]
    return out


@njit
def quat_conj(q):
    out = np.empty(4)  # filled: an array literal is built through a list on every call
    out[0], out[1], out[2], out[3] = -q[0], -q[1], -q[2], q[3]
    return out


@njit
def quat_normalize(q):
    norm = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = 1.0 if q[3] >= 0.0 else -1.0
    return q * (sign / norm)


@njit
def dcm_to_quat(a):
    """Quaternion of a passive attitude matrix (Shepperd's method, Markley & Crassidis 2.9.4)."""
    trace = a[0, 0] + a[1, 1] + a[2, 2]
    diag = np.empty(4)
    diag[0], diag[1], diag[2], diag[3] = a[0, 0], a[1, 1], a[2, 2], trace
    i = int(np.argmax(diag))
    q = np.empty(4)
    if i == 3:
        q[3] = 1.0 + trace
        q[0] = a[1, 2] - a[2, 1]
        q[1] = a[2, 0] - a[0, 2]
        q[2] = a[0, 1] - a[1, 0]
    elif i == 0:
        q[0] = 1.0 + 2.0 * a[0, 0] - trace
        q[1] = a[0, 1] + a[1, 0]
        q[2] = a[0, 2] + a[2, 0]
        q[3] = a[1, 2] - a[2, 1]
    elif i == 1:
        q[0] = a[1, 0] + a[0, 1]
        q[1] = 1.0 + 2.0 * a[1, 1] - trace
        q[2] = a[1, 2] + a[2, 1]
        q[3] = a[2, 0] - a[0, 2]
    else:
        q[0] = a[2, 0] + a[0, 2]
        q[1] = a[2, 1] + a[1, 2]
        q[2] = 1.0 + 2.0 * a[2, 2] - trace
        q[3] = a[0, 1] - a[1, 0]
    return quat_normalize(q)


@njit
def omega_matrix(w):
    """Omega(w) of thesis eq 4.10: q_dot = 0.5 Omega(w) q for body rate w."""
    m = np.zeros((4, 4))
    m[0, 1] = w[2]
    m[0, 2] = -w[1]
    m[0, 3] = w[0]
    m[1, 0] = -w[2]
    m[1, 2] = w[0]
    m[1, 3] = w[1]
    m[2, 0] = w[1]
    m[2, 1] = -w[0]
    m[2, 3] = w[2]
    m[3, 0] = -w[0]
    m[3, 1] = -w[1]
    m[3, 2] = -w[2]
    return m


@njit
def xi_matrix(q):
    """Xi(q) with Omega(w) q = Xi(q) w (Markley & Crassidis eq 2.87, scalar last)."""
    m = np.empty((4, 3))
    m[0, 0] = q[3]
    m[0, 1] = -q[2]
    m[0, 2] = q[1]
    m[1, 0] = q[2]
    m[1, 1] = q[3]
    m[1, 2] = -q[0]
    m[2, 0] = -q[1]
    m[2, 1] = q[0]
    m[2, 2] = q[3]
    m[3, 0] = -q[0]
    m[3, 1] = -q[1]
    m[3, 2] = -q[2]
    return m


@njit
def rotate_jacobian(q, v):
    """d(A(q) v)/dq, 3x4: the measurement Jacobian block of thesis Appendix C, derived from
    A(q) v = (q4^2 - e.e) v + 2 e (e.v) - 2 q4 (e x v), e = q[0:3]."""
    e0, e1, e2, q4 = q[0], q[1], q[2], q[3]
    ev = e0 * v[0] + e1 * v[1] + e2 * v[2]
    e = (e0, e1, e2)  # a tuple: an array literal would be built as a list on every call
    jac = np.empty((3, 4))
    for i in range(3):
        for j in range(3):
            jac[i, j] = -2.0 * v[i] * e[j] + 2.0 * e[i] * v[j]
        jac[i, i] += 2.0 * ev
    # + 2 q4 [v x]: d(-2 q4 e x v)/de = 2 q4 [v x]
    jac[0, 1] += -2.0 * q4 * v[2]
    jac[0, 2] += 2.0 * q4 * v[1]
    jac[1, 0] += 2.0 * q4 * v[2]
    jac[1, 2] += -2.0 * q4 * v[0]
    jac[2, 0] += -2.0 * q4 * v[1]
    jac[2, 1] += 2.0 * q4 * v[0]
    jac[0, 3] = 2.0 * q4 * v[0] - 2.0 * (e1 * v[2] - e2 * v[1])
    jac[1, 3] = 2.0 * q4 * v[1] - 2.0 * (e2 * v[0] - e0 * v[2])
    jac[2, 3] = 2.0 * q4 * v[2] - 2.0 * (e0 * v[1] - e1 * v[0])
    return jac


def sensor_basis(boresight) -> np.ndarray:
    """Rows (s1, s2, b): a right-handed sensor frame whose third axis is the boresight."""
    b = np.asarray(boresight, dtype=float)
    b = b / np.linalg.norm(b)
    seed = np.array([1.0, 0.0, 0.0]) if abs(b[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    s1 = np.cross(seed, b)
    s1 /= np.linalg.norm(s1)
    return np.array([s1, np.cross(b, s1), b])


def quat_angle_deg(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Rotation angle between attitudes (N, 4) and (N, 4): 2 acos |q_a . q_b| in degrees."""
    dot = np.abs(np.sum(np.asarray(q_a) * np.asarray(q_b), axis=-1))
    return np.rad2deg(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


def eci_to_orbit_dcm(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """ECI -> orbit-referenced frame (ORC) matrices, thesis eq 4.3, for (N, 3) position and
    velocity: z to nadir, y along the orbit anti-normal, x completing the set (~ along track)."""
    r = np.atleast_2d(r)
    v = np.atleast_2d(v)
    w = -r / np.linalg.norm(r, axis=1, keepdims=True)
    h = np.cross(r, v)
    yv = -h / np.linalg.norm(h, axis=1, keepdims=True)
    u = np.cross(yv, w)
    return np.stack([u, yv, w], axis=1)


def eci_to_ecef_dcm(gmst: np.ndarray) -> np.ndarray:
    """TEME -> ECEF (pseudo-Earth-fixed) rotation by GMST about z, shape (N, 3, 3)."""
    gmst = np.atleast_1d(gmst)
    c, s = np.cos(gmst), np.sin(gmst)
    out = np.zeros((gmst.size, 3, 3))
    out[:, 0, 0] = c
    out[:, 0, 1] = s
    out[:, 1, 0] = -s
    out[:, 1, 1] = c
    out[:, 2, 2] = 1.0
    return out
