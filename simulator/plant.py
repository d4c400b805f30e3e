"""The plant: true attitude dynamics, actuators and sensors of one satellite.

`sense` turns the true state and the environment row of a step into one telemetry sample
(layout in flight_software.py), with the step's anomalies (anomalies.py); `advance` applies the
actuator commands over the step.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import environment as env
from ._jit import StructType, njit, struct
from .linalg import dot, mv, norm
from .actuators import limit_dipole, limit_wheel_torque
from .dynamics import ANGLE, H, Q, W, propagate
from .flight_software import (HOR, HOR_OK, MAG, MAG_OK, SAMPLE_SIZE, STAR_OK, SUN, SUN_OK,
                              WHEEL)
from .frames import dcm_to_quat, quat_conj, quat_mul, quat_to_dcm
from .anomalies import FIRST_FAULT_SLOT
from .faults import apply_faults
from .horizon_sensor import horizon_sensor
from .moon import MOON_RADIUS_M
from .panel_dipole import dipole_field_T, panel_currents
from .reflection import panel_reflection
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
def _in(window, k):
    return window[0] <= k < window[1]


@njit
def sense(state, row, noise, sp, ap, k, step_s, frozen):
    """One telemetry sample from the true state at step k, with the anomalies of `ap`.
    Returns (sample, active flag per anomaly slot, panel dipole [A m^2] for the plant).
    `frozen` (3, 4) is the generic faults' memory of each sensor's last reading."""
    out = np.zeros(SAMPLE_SIZE)
    active = np.zeros(FIRST_FAULT_SLOT + ap.faults.shape[0], dtype=np.bool_)
    fault_active = active[FIRST_FAULT_SLOT:]
    a = quat_to_dcm(state[Q])
    eclipse = row[env.ECLIPSE] != 0.0
    sun_b = mv(a, row[env.SUN])

    panel_dipole = np.zeros(3)
    field_b = mv(a, row[env.B])
    if ap.dipole_on and _in(ap.dipole_window, k):
        currents = panel_currents(sun_b, eclipse, ap.panel_normals, ap.panel_grids,
                                  ap.body_half, ap.max_current_a)
        for i in range(currents.shape[0]):
            if currents[i] > 0.0:
                active[2] = True
                moment = ap.panel_areas[i] * currents[i] * ap.panel_normals[i]
                panel_dipole += moment
                field_b += dipole_field_T(ap.magnetometer_position - ap.panel_centres[i], moment)
    vec = magnetometer(field_b, sp.sigma[MAGNETOMETER], noise[0:3])
    vec, ok = apply_faults(MAGNETOMETER, vec, True, field_b, noise[0:3], sp.sigma[MAGNETOMETER],
                           ap.faults, ap.fault_axes, k, step_s, frozen[0], fault_active)
    out[MAG] = vec
    out[MAG_OK] = 1.0 if ok else 0.0

    seen = sun_b
    if ap.reflection_on and not eclipse and _in(ap.reflection_window, k):
        for i in range(ap.panel_normals.shape[0]):
            hit, apparent = panel_reflection(
                sun_b, ap.panel_corners[i], ap.panel_normals[i], ap.aperture_centre,
                ap.aperture_axes[0], ap.aperture_axes[1], ap.aperture_half[0],
                ap.aperture_half[1], ap.aperture_normal)
            if hit and dot(apparent, sp.sun_boresight) > sp.sun_cos_half_fov:
                active[0] = True
                seen = apparent
                break
    if active[0]:
        vec, ok = angular_noise(seen, sp.sigma[SUN_SENSOR], noise[6:9]), True
    else:
        vec, ok = sun_sensor(sun_b, eclipse, sp.sun_boresight, sp.sun_cos_half_fov,
                             sp.sigma[SUN_SENSOR], noise[6:9])
    vec, ok = apply_faults(SUN_SENSOR, vec, ok, seen, noise[6:9], sp.sigma[SUN_SENSOR], ap.faults,
                           ap.fault_axes, k, step_s, frozen[2], fault_active)
    out[SUN] = vec
    out[SUN_OK] = 1.0 if ok else 0.0

    r = row[env.R]
    radius = norm(r)
    to_moon = row[env.MOON] - r
    moon_distance = norm(to_moon)
    vec, fit, ok, moon_used = horizon_sensor(
        mv(a, -r / radius), np.arcsin(EARTH_RADIUS_M / radius), sp.horizon_azimuths,
        sp.horizon_basis, sp.horizon_cos_half_fov, sp.horizon_min_points,
        sp.sigma[HORIZON_SENSOR], noise[3:6], mv(a, to_moon / moon_distance),
        np.arcsin(MOON_RADIUS_M / moon_distance), ap.moon_on and _in(ap.moon_window, k))
    active[1] = moon_used
    vec, ok = apply_faults(HORIZON_SENSOR, vec, ok, fit, noise[3:6], sp.sigma[HORIZON_SENSOR],
                           ap.faults, ap.fault_axes, k, step_s, frozen[1], fault_active)
    out[HOR] = vec
    out[HOR_OK] = 1.0 if ok else 0.0
    out[WHEEL] = state[H] / sp.wheel_inertia
    if sp.star_enabled:
        for j in range(2):
            out[15 + 3 * j: 18 + 3 * j] = angular_noise(
                mv(a, sp.star_ref_eci[j]), sp.sigma[STAR_TRACKER], noise[9 + 3 * j: 12 + 3 * j])
        out[STAR_OK] = 1.0
    active[3] = ap.wheel_on and _in(ap.wheel_window, k)
    return out, active, panel_dipole


@njit
def advance(state, wheel_cmd, dipole_cmd, row, p, max_dipole, step_s, substeps, ap, k,
            panel_dipole):
    """Apply the commands over one step; returns (new state, wheel torque applied). A failed
    wheel applies no torque (it keeps its speed); the panel dipole adds to the magnetorquers'."""
    wheel = limit_wheel_torque(wheel_cmd, state[H], step_s, p.wheel_max_torque_nm,
                               p.wheel_max_momentum_nms)
    if ap.wheel_on and _in(ap.wheel_window, k):
        wheel[ap.wheel_index] = 0.0
    dipole = limit_dipole(dipole_cmd, max_dipole) + panel_dipole
    new = propagate(state, step_s, substeps, wheel, dipole, np.zeros(3), row[env.R],
                    row[env.VREL], row[env.RHO], row[env.B], p)
    return new, wheel


class PlantContextType(StructType):
    """What a live plant's kernels take on every call and never replace (`frozen` changes in
    place)."""


PlantContext = struct(PlantContextType,
                      ("sp", "ap", "pp", "frozen", "max_dipole", "step_s", "substeps"))


@njit
def plant_context(sp, ap, pp, frozen, max_dipole, step_s, substeps):
    """A PlantContext (built in a cached kernel: PlantContext(...) from Python compiles its
    constructor anew in every process, about a second)."""
    return PlantContext(sp, ap, pp, frozen, max_dipole, step_s, substeps)


# Layout of `observe`'s reading: the sample, the panel dipole the plant adds over the step,
# the true ORC->body quaternion, and the true state's q_ECI->B, w and h_w.
READ_SAMPLE, READ_DIPOLE, READ_Q = slice(0, SAMPLE_SIZE), slice(22, 25), slice(25, 29)
READ_Q_ECI, READ_W, READ_H = slice(29, 33), slice(33, 36), slice(36, 39)
READING_SIZE = 39


@njit
def observe(c, state, row, noise, k):
    """sense at step k for a live plant, with the truth it reports: (reading, active anomaly
    slots). One array, which Python hands out in views: cheaper than copying the truth out of
    the state in Python."""
    sample, active, panel_dipole = sense(state, row, noise, c.sp, c.ap, k, c.step_s, c.frozen)
    q = orbit_attitude(state[Q], row)
    reading = np.empty(READING_SIZE)
    # element loops: numba's slice assignment checks for aliasing, dearer than the copy
    for i in range(SAMPLE_SIZE):
        reading[i] = sample[i]
    for i in range(3):
        reading[22 + i] = panel_dipole[i]
    for i in range(4):
        reading[25 + i] = q[i]
    for i in range(10):
        reading[29 + i] = state[i]
    return reading, active


@njit
def actuate(c, state, wheel_cmd, dipole_cmd, row, k, panel_dipole):
    """advance for a live plant: (new state, wheel torque applied)."""
    return advance(state, wheel_cmd, dipole_cmd, row, c.pp, c.max_dipole, c.step_s, c.substeps,
                   c.ap, k, panel_dipole)


def initial_state(q_ib: np.ndarray, w_b: np.ndarray, h_w: np.ndarray | None = None) -> np.ndarray:
    state = np.zeros(13)
    state[Q] = q_ib
    state[W] = w_b
    state[H] = np.zeros(3) if h_w is None else h_w
    state[ANGLE] = 0.0
    return state
