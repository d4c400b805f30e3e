"""Sun and moon series and the eclipse model against independent references: astropy's
ephemerides (true equator and equinox of date, the frame TEME is closest to) and a direct
line-of-sight test."""

from datetime import timedelta

import astropy.coordinates as coords
import astropy.time as astropy_time
import numpy as np
from astropy.utils import iers

from fdir.simulator import eclipse, moon, orbit, sun
from fdir.simulator import time as ts

from conftest import angle_deg

iers.conf.auto_download = False

DATES = [ts.parse_utc("2026-01-01T00:00:00Z") + timedelta(days=17.3 * i, hours=5 * i)
         for i in range(22)]


def _astropy_tete_m(body):
    t = astropy_time.Time([d.replace(tzinfo=None) for d in DATES], scale="utc")
    with coords.solar_system_ephemeris.set("builtin"):
        position = coords.get_body(body, t)
    return position.transform_to(coords.TETE(obstime=t)).cartesian.xyz.to("m").value.T


def _ours(function):
    jd, fr = zip(*(ts.julian_date(d) for d in DATES))
    return function(np.array(jd), np.array(fr))


def test_sun_direction_within_0_02_deg_of_astropy():
    errors = angle_deg(_ours(sun.sun_position_eci_m), _astropy_tete_m("sun"))
    assert errors.max() < 0.02, errors.max()


def test_moon_direction_within_0_5_deg_of_astropy():
    ours = _ours(moon.moon_position_eci_m)
    theirs = _astropy_tete_m("moon")
    assert angle_deg(ours, theirs).max() < 0.5
    assert np.allclose(np.linalg.norm(ours, axis=1), np.linalg.norm(theirs, axis=1), rtol=0.01)


def _line_of_sight_blocked(r, sun_m):
    """Does the segment satellite -> sun centre pass through the Earth sphere?"""
    d = sun_m - r
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_closest = -np.sum(r * d, axis=1)
    closest = r + t_closest[:, None] * d
    return (t_closest > 0) & (np.linalg.norm(closest, axis=1) < eclipse.EARTH_RADIUS_M)


def test_eclipse_entry_and_exit_match_line_of_sight_within_10_s():
    epoch = ts.parse_utc("2026-06-21T00:00:00Z")
    o = orbit.Orbit.from_elements(orbit.MeanElements(epoch=epoch))
    t = np.arange(0.0, 3 * o.period_s, 0.5)
    jd, fr = ts.julian_dates(epoch, t)
    r, _ = o.propagate(jd, fr)
    sun_m = sun.sun_position_eci_m(jd, fr)
    ours = eclipse.in_eclipse(r, sun_m)
    reference = _line_of_sight_blocked(r, sun_m)
    edges_ours = t[np.nonzero(np.diff(ours.astype(int)))[0]]
    edges_ref = t[np.nonzero(np.diff(reference.astype(int)))[0]]
    assert len(edges_ref) >= 5  # three orbits: entries and exits
    assert len(edges_ours) == len(edges_ref)
    assert np.abs(edges_ours - edges_ref).max() <= 10.0
    fraction = ours.mean()
    assert 0.3 < fraction < 0.4  # a ~500 km orbit near beta = 0 spends about 36 % in shadow


def test_no_eclipse_season_at_the_march_equinox_for_raan_275():
    epoch = ts.parse_utc("2026-03-20T00:00:00Z")
    o = orbit.Orbit.from_elements(orbit.MeanElements(epoch=epoch))
    t = np.arange(0.0, o.period_s, 10.0)
    jd, fr = ts.julian_dates(epoch, t)
    r, _ = o.propagate(jd, fr)
    assert not eclipse.in_eclipse(r, sun.sun_position_eci_m(jd, fr)).any()
