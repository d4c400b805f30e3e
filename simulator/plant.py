"""The plant: true attitude dynamics, actuators and sensors of one satellite.

`sense` turns the true state and the environment row of a step into one telemetry sample
(layout in flight_software.py); `advance` applies the actuator commands over the step.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import environment as env
from ._jit import njit
from .linalg import mv, norm
from .actuators import limit_dipole, limit_wheel_torque
from .dynamics import ANGLE, H, Q, W, propagate
from .flight_software import (HOR, HOR_OK, MAG, MAG_OK, SAMPLE_SIZE, STAR_OK, SUN, SUN_OK,
                              WHEEL)
from .frames import dcm_to_quat, quat_conj, quat_mul, quat_to_dcm
from .horizon_sensor import horizon_sensor
from .sensors import angular_noise, magnetometer, sun_sensor
from .spacecraft import HORIZON_SENSOR, MAGNETOMETER, STAR_TRACKER, SUN_SENSOR
from .eclipse import EARTH_RADIUS_M

NOISE_WIDTH = 15  # normals per step: magnetometer, horizon, sun, 2 star vectors


class SensorParams(NamedTuple):
    sun_boresight: np.ndarray
    sun_cos_half_fov: float
    horizon_basis: np.ndarray  # rows s1, s2, boresight
    horizon_cos_half_fov: float
    horizon_azimuths: np.ndarray  # (2, N) cos and sin of the limb-point azimuths
    horizon_min_points: int
    sigma: np.ndarray  # (4,) rad
    star_enabled: bool
    star_ref_eci: np.ndarray  # (2, 3)
    wheel_inertia: float


@njit
def orbit_attitude(q_ib, row):
    """True ORC->body quaternion from the ECI->body one: q_OB = q_IO^-1 (x) q_IB."""
    q_io = dcm_to_quat(row[env.A_IO].reshape(3, 3))
    q = quat_mul(quat_conj(q_io), q_ib)
    if q[3] < 0.0:
        q = -q
    return q


@njit
def sense(state, row, noise, sp):
    """One telemetry sample from the true state at a step."""
    out = np.zeros(SAMPLE_SIZE)
    a = quat_to_dcm(state[Q])
    out[MAG] = magnetometer(mv(a, row[env.B]), sp.sigma[MAGNETOMETER], noise[0:3])
    out[MAG_OK] = 1.0
    sun_b = mv(a, row[env.SUN])
    vec, ok = sun_sensor(sun_b, row[env.ECLIPSE] != 0.0, sp.sun_boresight, sp.sun_cos_half_fov,
                         sp.sigma[SUN_SENSOR], noise[6:9])
    out[SUN] = vec
    out[SUN_OK] = 1.0 if ok else 0.0
    r = row[env.R]
    radius = norm(r)
    vec, ok = horizon_sensor(mv(a, -r / radius), np.arcsin(EARTH_RADIUS_M / radius),
                             sp.horizon_azimuths, sp.horizon_basis, sp.horizon_cos_half_fov,
                             sp.horizon_min_points, sp.sigma[HORIZON_SENSOR], noise[3:6])
    out[HOR] = vec
    out[HOR_OK] = 1.0 if ok else 0.0
    out[WHEEL] = state[H] / sp.wheel_inertia
    if sp.star_enabled:
        for j in range(2):
            out[15 + 3 * j: 18 + 3 * j] = angular_noise(
                mv(a, sp.star_ref_eci[j]), sp.sigma[STAR_TRACKER], noise[9 + 3 * j: 12 + 3 * j])
        out[STAR_OK] = 1.0
    return out


@njit
def advance(state, wheel_cmd, dipole_cmd, row, p, max_dipole, step_s, substeps):
    """Apply the commands over one step; returns (new state, wheel torque applied)."""
    wheel = limit_wheel_torque(wheel_cmd, state[H], step_s, p.wheel_max_torque_nm,
                               p.wheel_max_momentum_nms)
    dipole = limit_dipole(dipole_cmd, max_dipole)
    new = propagate(state, step_s, substeps, wheel, dipole, np.zeros(3), row[env.R],
                    row[env.VREL], row[env.RHO], row[env.B], p)
    return new, wheel


def initial_state(q_ib: np.ndarray, w_b: np.ndarray, h_w: np.ndarray | None = None) -> np.ndarray:
    state = np.zeros(13)
    state[Q] = q_ib
    state[W] = w_b
    state[H] = np.zeros(3) if h_w is None else h_w
    state[ANGLE] = 0.0
    return state
