"""SGP4 against the sgp4 package's own verification vectors (Vallado's tcppver.out) and the
interpolated IGRF field against direct ppigrf calls."""

from datetime import datetime
from importlib import resources

import numpy as np
import ppigrf

from fdir.simulator import environment, magnetic_field, orbit
from fdir.simulator import time as ts
from fdir.simulator.frames import eci_to_ecef_dcm


def _verification_cases():
    tles = {}
    lines = resources.files("sgp4").joinpath("SGP4-VER.TLE").read_text().splitlines()
    lines = [line for line in lines if line[:2] in ("1 ", "2 ")]
    for l1, l2 in zip(lines[0::2], lines[1::2]):
        tles[int(l2[2:7])] = (l1[:69], l2[:69])
    cases = {}
    current = None
    for line in resources.files("sgp4").joinpath("tcppver.out").read_text().splitlines():
        fields = line.split()
        if len(fields) == 2 and fields[1] == "xx":
            current = int(fields[0])
            cases[current] = []
        elif current is not None and len(fields) >= 7:
            cases[current].append([float(f) for f in fields[:7]])
    return tles, cases


def test_sgp4_reproduces_the_verification_vectors():
    tles, cases = _verification_cases()
    checked = failed = 0
    for satnum, rows in cases.items():
        o = orbit.Orbit.from_tle(*tles[satnum])
        rows = np.array(rows)
        jd = np.full(len(rows), o.satrec.jdsatepoch)
        fr = o.satrec.jdsatepochF + rows[:, 0] / 1440.0
        error, _, _ = o.satrec.sgp4_array(jd, fr)
        ok = error == 0
        failed += int((~ok).sum())
        if not ok.any():
            continue
        r, v = o.propagate(jd[ok], fr[ok])
        # the file prints km to 1e-8; the Julian-date path loses ~1e-7 s of time resolution
        assert np.abs(r / 1e3 - rows[ok, 1:4]).max() < 1e-3, satnum  # 1 m
        assert np.abs(v / 1e3 - rows[ok, 4:7]).max() < 1e-6, satnum  # 1 mm/s
        checked += int(ok.sum())
    assert checked > 500
    # the file lists the last state of the decaying and the pathological test satellites,
    # where SGP4 reports an error (the sgp4 package's own test expects seven such cases)
    assert failed <= 7


def test_mean_elements_round_trip_through_a_tle():
    epoch = ts.parse_utc("2026-06-21T00:00:00Z")
    o = orbit.Orbit.from_elements(orbit.MeanElements(epoch=epoch))
    again = orbit.Orbit.from_tle(*o.tle())
    assert abs(o.period_s - 86400.0 / 15.2355) < 1e-6
    jd, fr = ts.julian_dates(epoch, np.arange(0.0, 6000.0, 60.0))
    r1, _ = o.propagate(jd, fr)
    r2, _ = again.propagate(jd, fr)
    assert np.linalg.norm(r1 - r2, axis=1).max() < 50.0  # TLE rounding: metres, not km
    altitude_km = np.linalg.norm(r1, axis=1).mean() / 1e3 - 6378.137
    assert 480.0 < altitude_km < 510.0


def test_interpolated_field_matches_direct_ppigrf_within_1_nT():
    epoch = ts.parse_utc("2026-06-21T00:00:00Z")
    o = orbit.Orbit.from_elements(orbit.MeanElements(epoch=epoch))
    t = np.arange(3.0, 2 * o.period_s, 37.7)
    b_eci = magnetic_field.field_eci_T(o, epoch, t)

    jd, fr = ts.julian_dates(epoch, t)
    r, _ = o.propagate(jd, fr)
    to_ecef = eci_to_ecef_dcm(ts.gmst_rad(jd, fr))
    r_ecef = np.einsum("nij,nj->ni", to_ecef, r)
    radius = np.linalg.norm(r_ecef, axis=1)
    colat = np.degrees(np.arccos(r_ecef[:, 2] / radius))
    lon = np.degrees(np.arctan2(r_ecef[:, 1], r_ecef[:, 0]))
    br, btheta, bphi = ppigrf.igrf_gc(radius / 1e3, colat, lon, datetime(2026, 6, 21, 12))
    reference_nt = np.stack([br[0], btheta[0], bphi[0]], axis=1)

    # ours in spherical components at the same points
    b_ecef = np.einsum("nij,nj->ni", to_ecef, b_eci) * 1e9
    th, ph = np.radians(colat), np.radians(lon)
    r_hat = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    th_hat = np.stack([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th)], 1)
    ph_hat = np.stack([-np.sin(ph), np.cos(ph), np.zeros_like(ph)], 1)
    ours_nt = np.stack([np.sum(b_ecef * r_hat, 1), np.sum(b_ecef * th_hat, 1),
                        np.sum(b_ecef * ph_hat, 1)], axis=1)
    # the day's coefficients are evaluated at noon; within one day they drift < 0.1 nT
    assert np.abs(ours_nt - reference_nt).max() < 1.0
    assert 15000 < np.linalg.norm(reference_nt, axis=1).min()  # a real field, not zeros


def test_environment_rows_are_the_same_however_they_are_asked_for():
    epoch = ts.parse_utc("2026-06-21T00:00:00Z")
    o = orbit.Orbit.from_elements(orbit.MeanElements(epoch=epoch))
    first = environment.Environment(o, epoch)
    second = environment.Environment(o, epoch)
    start = environment.BLOCK_STEPS - 50  # across a block boundary
    whole = first.rows(start, 100)
    one_by_one = np.concatenate([second.rows(start + i, 1) for i in range(100)])
    assert np.array_equal(whole, one_by_one)
    # and chunking a field evaluation differently changes it only at the rounding level
    b = magnetic_field.field_eci_T(o, epoch, np.arange(0.0, 600.0))
    parts = np.concatenate([magnetic_field.field_eci_T(o, epoch, np.arange(a, a + 100.0))
                            for a in range(0, 600, 100)])
    assert np.abs(b - parts).max() < 1e-15  # tesla: 1e-6 nT
