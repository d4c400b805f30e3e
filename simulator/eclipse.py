"""Eclipse by the Earth's shadow, thesis 4.2.1 as an angle test (docs/model.md, C3): the
satellite is in eclipse when the centre of the sun is hidden behind the Earth's disc, i.e.
when the angle between nadir and the sun (both seen from the satellite) is smaller than the
Earth's angular radius asin(R_E / |r_sat|). The Earth is a sphere of equatorial radius
(WGS-84, 6 378.137 km); the penumbra is not modelled (the thesis's assumption: the sun's
0.27 deg radius is crossed in about 8 s).
"""

from __future__ import annotations

import numpy as np

EARTH_RADIUS_M = 6_378_137.0


def in_eclipse(r_sat_m: np.ndarray, sun_eci_m: np.ndarray) -> np.ndarray:
    """Boolean per row of (N, 3) satellite and sun positions."""
    r = np.atleast_2d(r_sat_m)
    to_sun = np.atleast_2d(sun_eci_m) - r
    r_norm = np.linalg.norm(r, axis=1)
    nadir = -r / r_norm[:, None]
    sun_dir = to_sun / np.linalg.norm(to_sun, axis=1, keepdims=True)
    angle = np.arccos(np.clip(np.sum(nadir * sun_dir, axis=1), -1.0, 1.0))
    earth_radius_angle = np.arcsin(np.clip(EARTH_RADIUS_M / r_norm, 0.0, 1.0))
    return angle < earth_radius_angle
