"""Geomagnetic field: IGRF (the coefficients ppigrf ships, IGRF-14 at the time of writing; the
thesis used IGRF-13) evaluated with `ppigrf`, in ECEF, ECI (TEME), orbit and body frames.

ppigrf costs about 30 us a point, more than the whole closed-loop step is allowed, so the
field along the orbit is evaluated at nodes every `NODE_SPACING_S` seconds of absolute time
from the run epoch and interpolated in between with a cubic (Catmull-Rom) in ECEF. Along a LEO
orbit the field varies on the scale of the Earth radius; over 20 s (150 km) the interpolation
error is below 0.1 nT (tests/test_environment.py checks it against direct ppigrf calls).
Because the nodes sit at fixed absolute times, any split of a run into chunks gives the same
numbers.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from functools import lru_cache

import numpy as np
import ppigrf
from ppigrf import ppigrf as _ppigrf

from .frames import eci_to_ecef_dcm
from .orbit import Orbit
from .time import gmst_rad, julian_dates

NODE_SPACING_S = 20.0


@lru_cache(maxsize=16)
def _coefficients(date: datetime):
    """ppigrf's Gauss coefficients at `date`, as igrf_gc computes them (reading the
    coefficient file and interpolating in time with pandas: 40 ms, against 1 ms for the field
    at 100 points, so they are kept per date): (g and h side by side (1, K), the (n, m) keys,
    n and m as (1, K/2) rows)."""
    g, h = _ppigrf.read_shc(_ppigrf.shc_fn)
    dates = np.array([date])
    index = g.index.union(dates)
    g = g.reindex(index).groupby(index).first().interpolate(method="time").loc[dates, :]
    h = h.reindex(index).groupby(index).first().interpolate(method="time").loc[dates, :]
    n, m = np.array([k for k in g.columns]).T
    return np.hstack((g.values, h.values)), list(g.keys()), n.reshape((1, -1)), m.reshape((1, -1))


def _igrf_gc(r_km, theta_deg, phi_deg, date: datetime):
    """ppigrf.igrf_gc (degrees 1 to 13) on coefficients kept per date: the same operations
    in the same order, so the same bits (tests/test_orbit_and_field.py checks it)."""
    gh, keys, n, m = _coefficients(date)
    r, theta, phi = (np.asarray(x, dtype=float).reshape((-1, 1)) for x in (r_km, theta_deg, phi_deg))
    P, dP = _ppigrf.get_legendre(theta, keys)
    phi_rad = np.radians(phi)
    cosmphi, sinmphi = np.cos(phi_rad * m), np.sin(phi_rad * m)
    nn, mm = np.tile(n, 2), np.tile(m, 2)
    n_map = ((nn >= 1) & (nn <= 13)).astype(int)
    re = _ppigrf.RE
    G = n_map * (re / r) ** (nn + 2) * (nn + 1) * np.hstack((P * cosmphi, P * sinmphi))
    br = G.dot(gh.T).T
    G = - n_map * (re / r) ** (nn + 1) * np.hstack((dP * cosmphi, dP * sinmphi)) * re / r
    btheta = G.dot(gh.T).T
    G = (- n_map * (re / r) ** (nn + 1) * mm * np.hstack((-P * sinmphi, P * cosmphi))
         * re / r / np.sin(np.radians(theta)))
    bphi = G.dot(gh.T).T
    return br, btheta, bphi


def igrf_ecef_T(r_ecef_m: np.ndarray, date: datetime) -> np.ndarray:
    """IGRF field [T] at ECEF positions (N, 3), Cartesian ECEF components."""
    r_ecef_m = np.atleast_2d(r_ecef_m)
    x, y, z = r_ecef_m.T
    r_km = np.linalg.norm(r_ecef_m, axis=1) / 1e3
    colat = np.arccos(z / (r_km * 1e3))
    lon = np.arctan2(y, x)
    br, btheta, bphi = _igrf_gc(r_km, np.rad2deg(colat), np.rad2deg(lon), date.replace(tzinfo=None))
    br, btheta, bphi = br[0], btheta[0], bphi[0]
    st, ct, sp, cp = np.sin(colat), np.cos(colat), np.sin(lon), np.cos(lon)
    b_nt = np.stack(
        [
            br * st * cp + btheta * ct * cp - bphi * sp,
            br * st * sp + btheta * ct * sp + bphi * cp,
            br * ct - btheta * st,
        ],
        axis=1,
    )
    return b_nt * 1e-9


def field_eci_T(orbit: Orbit, epoch: datetime, elapsed_s: np.ndarray) -> np.ndarray:
    """IGRF field [T] in ECI at the satellite, at `elapsed_s` seconds after `epoch`."""
    elapsed_s = np.atleast_1d(np.asarray(elapsed_s, dtype=float))
    first = int(np.floor(elapsed_s.min() / NODE_SPACING_S)) - 1
    last = int(np.floor(elapsed_s.max() / NODE_SPACING_S)) + 2
    node_t = np.arange(first, last + 1) * NODE_SPACING_S
    jd, fr = julian_dates(epoch, node_t)
    r_eci, _ = orbit.propagate(jd, fr)
    to_ecef = eci_to_ecef_dcm(gmst_rad(jd, fr))
    r_ecef = np.einsum("nij,nj->ni", to_ecef, r_eci)
    b_nodes = np.empty_like(r_ecef)
    node_days = np.floor(jd + fr - 0.5)
    for day in np.unique(node_days):
        # Gauss coefficients at noon of each UTC day: they drift by ~0.1 nT a day.
        at = node_days == day
        noon = datetime(2000, 1, 1, 12) + timedelta(days=float(day - 2451544.0))
        b_nodes[at] = igrf_ecef_T(r_ecef[at], noon)

    index = np.floor(elapsed_s / NODE_SPACING_S).astype(int) - first
    u = (elapsed_s - node_t[index]) / NODE_SPACING_S
    p0, p1, p2, p3 = (b_nodes[index + k] for k in (-1, 0, 1, 2))
    u = u[:, None]
    b_ecef = 0.5 * (
        2.0 * p1
        + (p2 - p0) * u
        + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * u**2
        + (3.0 * p1 - p0 - 3.0 * p2 + p3) * u**3
    )
    jd_t, fr_t = julian_dates(epoch, elapsed_s)
    return np.einsum("nji,nj->ni", eci_to_ecef_dcm(gmst_rad(jd_t, fr_t)), b_ecef)
