"""Everything along the orbit that does not depend on attitude, for all steps at once:
position and velocity (SGP4), air velocity and density, geomagnetic field, sun and moon,
eclipse, the orbit frame and orbital rate. The plant evaluates it on its true orbit; the flight
software evaluates the same models on the orbit of its uploaded TLE (its reference models).

Tables are built in blocks of `BLOCK_STEPS` steps aligned on the absolute step index, so a
step's row is the same whether a run computes it in one pass or a live process asks for it
on its own (the field's evaluation is exact per block, not across block sizes). Blocks are
short so that a process flying a fleet holds about 1 MB of tables a satellite and pays for
no more of the orbit than it flies. `CHUNK_STEPS` is the longer span the sensor noise is
seeded by (satellite.NoiseStream) and batch runs record in.
"""

from __future__ import annotations

from datetime import datetime
from functools import lru_cache

import numpy as np

from . import atmosphere, eclipse, magnetic_field, moon, sun
from .frames import EARTH_RATE_RAD_S, eci_to_orbit_dcm
from .orbit import Orbit
from .time import julian_dates

R, VREL, V, RHO, B, SUN, ECLIPSE, MOON, A_IO, OMEGA_O = (
    slice(0, 3), slice(3, 6), slice(6, 9), 9, slice(10, 13), slice(13, 16), 16,
    slice(17, 20), slice(20, 29), 29)
COLUMNS = 30
CHUNK_STEPS = 32768
BLOCK_STEPS = 2048


def environment_table(orbit: Orbit, epoch: datetime, elapsed_s: np.ndarray) -> np.ndarray:
    """(N, COLUMNS) table; column groups named by the slices above. SI units, ECI = TEME;
    SUN is the unit vector from the satellite to the sun, A_IO the ECI->ORC matrix row-major,
    OMEGA_O the orbital rate |r x v| / |r|^2."""
    elapsed_s = np.atleast_1d(np.asarray(elapsed_s, dtype=float))
    jd, fr = julian_dates(epoch, elapsed_s)
    r, v = orbit.propagate(jd, fr)
    sun_m = sun.sun_position_eci_m(jd, fr)
    radius = np.linalg.norm(r, axis=1)
    shadow = eclipse.in_eclipse(r, sun_m)
    table = np.empty((elapsed_s.size, COLUMNS))
    table[:, R] = r
    table[:, V] = v
    table[:, VREL] = np.cross([0.0, 0.0, EARTH_RATE_RAD_S], r) - v
    table[:, RHO] = atmosphere.density_kg_m3((radius - eclipse.EARTH_RADIUS_M) / 1e3, shadow)
    table[:, B] = magnetic_field.field_eci_T(orbit, epoch, elapsed_s)
    table[:, SUN] = sun.sun_direction_from_satellite(sun_m, r)
    table[:, ECLIPSE] = shadow
    table[:, MOON] = moon.moon_position_eci_m(jd, fr)
    table[:, A_IO] = eci_to_orbit_dcm(r, v).reshape(-1, 9)
    table[:, OMEGA_O] = np.linalg.norm(np.cross(r, v), axis=1) / radius**2
    return table


class Environment:
    """Environment of one orbit from a fixed epoch and step, computed and cached a block at a
    time."""

    def __init__(self, orbit: Orbit, epoch: datetime, step_s: float = 1.0):
        self.orbit = orbit
        self.epoch = epoch
        self.step_s = float(step_s)
        self._chunk = lru_cache(maxsize=2)(self._compute_chunk)
        self._current = (-1, None)  # (block index, table) of the last row asked for

    def _compute_chunk(self, index: int) -> np.ndarray:
        steps = np.arange(index * BLOCK_STEPS, (index + 1) * BLOCK_STEPS)
        return environment_table(self.orbit, self.epoch, steps * self.step_s)

    def row(self, step: int) -> np.ndarray:
        """The row of one step (a view into the cached block: read it, do not write it)."""
        index, offset = divmod(step, BLOCK_STEPS)
        if index != self._current[0]:
            self._current = (index, self._chunk(index))
        return self._current[1][offset]

    def rows(self, first_step: int, count: int) -> np.ndarray:
        """Rows for steps first_step .. first_step + count - 1."""
        out = np.empty((count, COLUMNS))
        step = first_step
        while step < first_step + count:
            index, offset = divmod(step, BLOCK_STEPS)
            take = min(BLOCK_STEPS - offset, first_step + count - step)
            out[step - first_step: step - first_step + take] = self._chunk(index)[offset: offset + take]
            step += take
        return out

    def prefetch(self, step: int) -> None:
        """Compute the block of `step` now, if it is not cached (a live fleet spreads the
        next blocks over the steps before they are needed, rather than stall on all of them
        at once)."""
        self._chunk(step // BLOCK_STEPS)
