"""Time scales: UTC parsing, Julian dates and Greenwich mean sidereal time.

UT1 is taken equal to UTC (|UT1-UTC| < 0.9 s moves the Earth by < 0.004 deg), and TT/TDB
equal to UTC for the low-precision sun and moon series, whose own error (0.01 deg and
0.3 deg) is far larger than the 69 s TT-UTC offset makes (0.0008 deg for the sun).
"""

from __future__ import annotations

from datetime import datetime, timezone

import numpy as np

J2000_JD = 2451545.0
SECONDS_PER_DAY = 86400.0


def parse_utc(text: str | datetime) -> datetime:
    """Parse an ISO-8601 UTC time ("2026-03-20T00:00:00Z"); naive times are taken as UTC."""
    if isinstance(text, datetime):
        moment = text
    else:
        moment = datetime.fromisoformat(str(text).strip().replace("Z", "+00:00"))
    if moment.tzinfo is None:
        return moment.replace(tzinfo=timezone.utc)
    return moment.astimezone(timezone.utc)


def julian_date(moment: datetime) -> tuple[float, float]:
    """Julian date of a UTC time as (whole day at 0h, fraction), Vallado Alg 14 (eq 3-4).

    The split keeps sub-millisecond resolution for sgp4, which takes (jd, fr) pairs.
    """
    moment = parse_utc(moment)
    year, month, day = moment.year, moment.month, moment.day
    jd = (
        367 * year
        - (7 * (year + (month + 9) // 12)) // 4
        + (275 * month) // 9
        + day
        + 1721013.5
    )
    fr = (
        moment.hour * 3600.0 + moment.minute * 60.0 + moment.second + moment.microsecond * 1e-6
    ) / SECONDS_PER_DAY
    return float(jd), fr


def julian_dates(epoch: datetime, elapsed_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Julian dates (whole, fraction) at `elapsed_s` seconds after `epoch`, normalised so
    that the fraction stays in [0, 1)."""
    jd0, fr0 = julian_date(epoch)
    fr = fr0 + np.asarray(elapsed_s, dtype=float) / SECONDS_PER_DAY
    whole = np.floor(fr)
    return jd0 + whole, fr - whole


def julian_centuries(jd: np.ndarray, fr: np.ndarray | float = 0.0) -> np.ndarray:
    """Julian centuries since J2000 (JD 2 451 545.0; docs/model.md, C1)."""
    return ((np.asarray(jd) - J2000_JD) + np.asarray(fr)) / 36525.0


def gmst_rad(jd: np.ndarray, fr: np.ndarray | float = 0.0) -> np.ndarray:
    """Greenwich mean sidereal time [rad], IAU-1982 model (Vallado eq 3-47), UT1 = UTC."""
    t = julian_centuries(jd, fr)
    seconds = (
        67310.54841
        + (876600.0 * 3600.0 + 8640184.812866) * t
        + 0.093104 * t**2
        - 6.2e-6 * t**3
    )
    return np.mod(np.deg2rad(seconds / 240.0), 2.0 * np.pi)
