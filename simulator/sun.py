"""Sun position, Vallado's low-precision series (Fundamentals of Astrodynamics, Alg 29),
which is thesis eq 4.12 corrected (docs/model.md, C1-C2): centuries from J2000 =
JD 2 451 545.0 and the distance series in AU multiplied by 1 AU. The cos 2M coefficient is
Vallado's 0.000139589 (the thesis prints 0.00139589; it changes the distance by 0.1 % and the
direction not at all).

Accuracy about 0.01 deg. The vector is in the mean equator and equinox of date, used as TEME
(see orbit.py for why that is close enough).
"""

from __future__ import annotations

import numpy as np

from .time import julian_centuries

AU_M = 149_597_870_700.0


def sun_position_eci_m(jd: np.ndarray, fr: np.ndarray | float = 0.0) -> np.ndarray:
    """Geocentric sun position [m], shape (N, 3)."""
    t = np.atleast_1d(julian_centuries(jd, fr))
    mean_longitude = np.deg2rad(280.460618400 + 36000.770053610 * t)
    mean_anomaly = np.deg2rad(357.527723300 + 35999.050340 * t)
    ecliptic_longitude = (
        mean_longitude
        + np.deg2rad(1.914666471) * np.sin(mean_anomaly)
        + np.deg2rad(0.019994643) * np.sin(2.0 * mean_anomaly)
    )
    obliquity = np.deg2rad(23.439291 - 0.0130042 * t)
    distance_m = AU_M * (
        1.000140612
        - 0.016708617 * np.cos(mean_anomaly)
        - 0.000139589 * np.cos(2.0 * mean_anomaly)
    )
    return distance_m[:, None] * np.stack(
        [
            np.cos(ecliptic_longitude),
            np.cos(obliquity) * np.sin(ecliptic_longitude),
            np.sin(obliquity) * np.sin(ecliptic_longitude),
        ],
        axis=1,
    )


def sun_direction_from_satellite(sun_eci_m: np.ndarray, r_sat_m: np.ndarray) -> np.ndarray:
    """Unit vector from the satellite to the sun, thesis eq 4.13 normalised."""
    s = sun_eci_m - r_sat_m
    return s / np.linalg.norm(s, axis=1, keepdims=True)
