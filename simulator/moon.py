"""Moon position, Vallado's low-precision series (Fundamentals of Astrodynamics, Alg 31):
about 0.3 deg in ecliptic longitude and 0.2 deg in latitude. Mean equator and equinox of
date, used as TEME (see orbit.py). The horizon-sensor moon anomaly uses it.
"""

from __future__ import annotations

import numpy as np

from .time import julian_centuries

EARTH_RADIUS_VALLADO_M = 6_378_136.3
MOON_RADIUS_M = 1_737_400.0


def _sin_deg(x):
    return np.sin(np.deg2rad(x))


def _cos_deg(x):
    return np.cos(np.deg2rad(x))


def moon_position_eci_m(jd: np.ndarray, fr: np.ndarray | float = 0.0) -> np.ndarray:
    """Geocentric moon position [m], shape (N, 3)."""
    t = np.atleast_1d(julian_centuries(jd, fr))
    longitude = (
        218.32
        + 481267.8813 * t
        + 6.29 * _sin_deg(134.9 + 477198.85 * t)
        - 1.27 * _sin_deg(259.2 - 413335.38 * t)
        + 0.66 * _sin_deg(235.7 + 890534.23 * t)
        + 0.21 * _sin_deg(269.9 + 954397.70 * t)
        - 0.19 * _sin_deg(357.5 + 35999.05 * t)
        - 0.11 * _sin_deg(186.6 + 966404.05 * t)
    )
    latitude = (
        5.13 * _sin_deg(93.3 + 483202.03 * t)
        + 0.28 * _sin_deg(228.2 + 960400.87 * t)
        - 0.28 * _sin_deg(318.3 + 6003.18 * t)
        - 0.17 * _sin_deg(217.6 - 407332.20 * t)
    )
    parallax = (
        0.9508
        + 0.0518 * _cos_deg(134.9 + 477198.85 * t)
        + 0.0095 * _cos_deg(259.2 - 413335.38 * t)
        + 0.0078 * _cos_deg(235.7 + 890534.23 * t)
        + 0.0028 * _cos_deg(269.9 + 954397.70 * t)
    )
    obliquity = 23.439291 - 0.0130042 * t
    distance_m = EARTH_RADIUS_VALLADO_M / _sin_deg(parallax)
    cl, sl = _cos_deg(longitude), _sin_deg(longitude)
    cb, sb = _cos_deg(latitude), _sin_deg(latitude)
    ce, se = _cos_deg(obliquity), _sin_deg(obliquity)
    return distance_m[:, None] * np.stack(
        [cb * cl, ce * cb * sl - se * sb, se * cb * sl + ce * sb], axis=1
    )
