"""Orbit propagation with SGP4 (Vallado et al. 2006, "Revisiting Spacetrack Report #3") through
the `sgp4` package, from a two-line element set or from mean elements (`sgp4init`).

Frame: SGP4 returns positions in TEME (true equator, mean equinox of date). The simulator uses
TEME as its Earth-inertial frame (the thesis's EIC). TEME differs from the true-of-date frame
by the equation of the equinoxes (< 0.005 deg) and from the mean-of-date frame of the sun and
moon series by nutation (< 0.005 deg), both far below the sensor noise of Table 3.2, so no
further rotation is applied. ECEF is reached from TEME by GMST about z (polar motion ignored).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

import numpy as np
from sgp4.api import SGP4_ERRORS, WGS72, Satrec
from sgp4.exporter import export_tle

from . import time as timescale

EPOCH_1949_JD = 2433281.5  # sgp4init counts its epoch in days from 1949 Dec 31 00:00 UT


@dataclass(frozen=True)
class MeanElements:
    """Mean (Kozai) elements of the thesis orbit (Table 4.1) unless given otherwise."""

    epoch: datetime
    mean_motion_rev_per_day: float = 15.2355
    inclination_deg: float = 97.4
    raan_deg: float = 275.0
    eccentricity: float = 0.0001
    arg_perigee_deg: float = 0.0
    mean_anomaly_deg: float = 0.0
    bstar: float = 0.0
    satnum: int = 99999


class OrbitLost(ValueError):
    """SGP4 cannot propagate an orbit to a time a run needs (decayed, or out of its range)."""


class Orbit:
    """An SGP4 orbit. `propagate` gives TEME position [m] and velocity [m/s] at given times."""

    def __init__(self, satrec: Satrec):
        self.satrec = satrec

    def flyable(self) -> "Orbit":
        """This orbit, or ValueError when SGP4 cannot fly it from its epoch on (its
        initialisation failed, or the mean motion is not positive). Not checked on
        construction: a reference element set may fail there by design (the SGP4
        verification cases)."""
        error = self.satrec.error
        if error:
            raise ValueError(f"SGP4 refuses it ({SGP4_ERRORS.get(error, error)})")
        if not self.satrec.no_kozai > 0:
            raise ValueError(f"SGP4 refuses it (mean motion {self.satrec.no_kozai!r} is not > 0)")
        return self

    @classmethod
    def from_tle(cls, line1: str, line2: str) -> "Orbit":
        """ValueError for lines that are not a TLE's (sgp4's C parser reads any text)."""
        for number, line, columns in ((1, line1, 64), (2, line2, 68)):
            text = line.rstrip()
            if not (text.startswith(f"{number} ") and len(text) >= columns and text.isascii()
                    and text.isprintable()):
                raise ValueError(f"line {number} is not a TLE line {number} (printable ASCII, "
                                 f"69 columns, starting '{number} '): {line!r}")
        return cls(Satrec.twoline2rv(line1.rstrip(), line2.rstrip(), WGS72))

    @classmethod
    def from_elements(cls, elements: MeanElements) -> "Orbit":
        epoch = timescale.parse_utc(elements.epoch)
        jd, fr = timescale.julian_date(epoch)
        satrec = Satrec()
        satrec.sgp4init(
            WGS72,
            "i",
            elements.satnum,
            (jd - EPOCH_1949_JD) + fr,
            elements.bstar,
            0.0,
            0.0,
            elements.eccentricity,
            np.deg2rad(elements.arg_perigee_deg),
            np.deg2rad(elements.inclination_deg),
            np.deg2rad(elements.mean_anomaly_deg),
            elements.mean_motion_rev_per_day * 2.0 * np.pi / 1440.0,
            np.deg2rad(elements.raan_deg),
        )
        return cls(satrec)

    @property
    def epoch(self) -> datetime:
        """The element-set epoch as a UTC datetime."""
        days = (self.satrec.jdsatepoch - EPOCH_1949_JD) + self.satrec.jdsatepochF
        base = timescale.parse_utc("1949-12-31T00:00:00Z")
        return base + timedelta(days=days)

    @property
    def period_s(self) -> float:
        """Anomalistic period from the mean motion (satrec.no_kozai is in rad/min)."""
        return 2.0 * np.pi / self.satrec.no_kozai * 60.0

    def tle(self) -> tuple[str, str]:
        """The element set as a TLE, as the on-board software would receive it."""
        return export_tle(self.satrec)

    def propagate(self, jd: np.ndarray, fr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TEME position [m] and velocity [m/s], shape (N, 3), at Julian dates (jd + fr)."""
        jd = np.atleast_1d(np.asarray(jd, dtype=float))
        fr = np.atleast_1d(np.asarray(fr, dtype=float))
        error, r_km, v_km_s = self.satrec.sgp4_array(jd, fr)
        if np.any(error):
            first = np.nonzero(error)[0][0]
            code = int(error[first])
            after_s = ((jd[first] - self.satrec.jdsatepoch)
                       + (fr[first] - self.satrec.jdsatepochF)) * 86400.0
            raise OrbitLost(f"SGP4 cannot propagate the orbit {after_s:.0f} s after its epoch "
                            f"({SGP4_ERRORS.get(code, code)}): the satellite has decayed, or "
                            f"its elements (bstar, eccentricity) are beyond SGP4's range")
        return r_km * 1e3, v_km_s * 1e3
