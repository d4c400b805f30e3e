"""Vector sensors (thesis 4.3.1, eq 4.25): magnetometer, fine sun sensor and an optional star
tracker. Noise is Gaussian angular noise (Table 3.2 read as 1-sigma per axis, in degrees,
docs/model.md, C17): the true unit vector u becomes normalise(u + sigma n), n ~ N(0, I3), a
small random rotation whose two components across u have standard deviation sigma. Drift and other
low-frequency errors are not modelled, as in the thesis.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import dot


@njit
def angular_noise(u, sigma_rad, normal3):
    """Unit vector u turned by Gaussian angular noise of `sigma_rad` per axis."""
    v = u + sigma_rad * normal3
    return v / np.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)


@njit
def magnetometer(field_b_t, sigma_rad, normal3):
    """Measured field [T]: the true field in body axes with angular noise, magnitude kept."""
    magnitude = np.sqrt(field_b_t[0] ** 2 + field_b_t[1] ** 2 + field_b_t[2] ** 2)
    return magnitude * angular_noise(field_b_t / magnitude, sigma_rad, normal3)


@njit
def sun_sensor(sun_b, eclipse, boresight, cos_half_fov, sigma_rad, normal3):
    """(measured unit sun vector, valid). No valid reading in eclipse or when the sun is outside
    the field of view (a cone of half-angle fov/2 about the boresight)."""
    if eclipse or dot(sun_b, boresight) <= cos_half_fov:
        return np.zeros(3), False
    return angular_noise(sun_b, sigma_rad, normal3), True
