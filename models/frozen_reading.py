"""The frozen-value check of the raw sensor readings (not in the thesis): a sensor whose valid
reading has been the same, bit for bit, on `min_repeats` steps in a row (steps without a
reading in between are skipped) is stuck. A live sensor's reading carries its noise in every
bit and does not repeat exactly; a stuck one (simulator/faults.py's `stuck`) holds its last
value, which the learned detectors see only once the estimate has drifted from it, about
100 s later (docs/performance.md). It is the delta check of on-board parameter monitoring
(ECSS-E-ST-70-41C, service 12) with a zero delta.

Measured on the bench's held-out and anomaly-free passes (351 601 samples, docs/performance.md):
no run of 3 exact repeats outside a stuck-sensor anomaly, and every stuck sun sensor caught
1 s after it froze.

`update` is the streaming form (a sensors message at a time), `transform` the batch form over
a pass's arrays; row k of one equals row k of the other.
"""

from __future__ import annotations

import numpy as np

from fdir.telemetry import SENSORS

READINGS = {"magnetometer": "magnetometer_T", "horizon_sensor": "horizon_sensor",
            "sun_sensor": "sun_sensor", "star_tracker": "star_tracker"}
"""Each sensor's reading in a sensors message (fdir.telemetry)."""


def _valid(sensors: dict, sensor: str) -> bool:
    if sensor == "star_tracker":
        return len(sensors["star_tracker"]) == 2
    return bool(sensors[f"{sensor}_valid"])


def _flat(value: list) -> tuple:
    """A reading as one tuple of numbers (the star tracker's two vectors run on), in plain
    Python: this runs for every sensor of every served sample."""
    return tuple(x for v in value for x in v) if value and isinstance(value[0], list) \
        else tuple(value)


class FrozenReading:
    """Per sensor, the run of identical valid readings; `update` names the sensors whose run
    has reached `min_repeats`."""

    def __init__(self, min_repeats: int = 3):
        if isinstance(min_repeats, bool) or not isinstance(min_repeats, int) or min_repeats < 2:
            raise ValueError(f"min_repeats must be an integer >= 2, got {min_repeats!r}")
        self.min_repeats = min_repeats
        self.reset()

    def reset(self):
        self._last: dict[str, tuple | None] = {s: None for s in SENSORS}
        self._run = {s: 0 for s in SENSORS}

    def adopt(self, previous: "FrozenReading"):
        """Carry on the runs of `previous` (a hot swap between two bundles that check)."""
        self._last, self._run = dict(previous._last), dict(previous._run)

    def update(self, sensors: dict) -> tuple[str, ...]:
        """The sensors frozen at this sensors message (in SENSORS order)."""
        frozen = []
        for sensor in SENSORS:
            if not _valid(sensors, sensor):
                continue
            value = _flat(sensors[READINGS[sensor]])
            if value == self._last[sensor]:
                self._run[sensor] += 1
            else:
                self._last[sensor], self._run[sensor] = value, 1
            if self._run[sensor] >= self.min_repeats:
                frozen.append(sensor)
        return tuple(frozen)

    def transform_pass(self, p) -> np.ndarray:
        """`transform` over a pass's arrays (service/passes.py's Pass)."""
        return self.transform({s: getattr(p, field) for s, field in READINGS.items()},
                              p.sensor_valid)

    def transform(self, readings: dict[str, np.ndarray], valid: np.ndarray) -> np.ndarray:
        """(T, 4) bool, SENSORS order: `update` over a pass from a fresh start, given each
        sensor's readings (T, ...) by name and `valid` (T, 4), whether each had one."""
        valid = np.asarray(valid, dtype=bool)
        out = np.zeros(valid.shape, dtype=bool)
        for j, sensor in enumerate(SENSORS):
            rows = np.flatnonzero(valid[:, j])
            if not len(rows):
                continue
            values = np.asarray(readings[sensor], dtype=float)[rows].reshape(len(rows), -1)
            fresh = np.ones(len(rows), dtype=bool)
            fresh[1:] = ~(values[1:] == values[:-1]).all(axis=1)
            index = np.arange(len(rows))
            run = index - np.maximum.accumulate(np.where(fresh, index, 0)) + 1
            out[rows, j] = run >= self.min_repeats
        return out
