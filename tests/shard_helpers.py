"""Synthetic estimate messages for the sharding tests: schema-valid, with every sensor's
innovation zero (nothing to alert on) or, for each `faulty` sensor, far beyond any threshold
(the χ² baseline's gross rule opens an alert on the second such reading)."""

from __future__ import annotations

from datetime import datetime, timezone

import numpy as np

from fdir.service.messages import estimate_message, header
from fdir.telemetry import SENSORS

EPOCH = datetime(2026, 6, 21, tzinfo=timezone.utc)


def estimate(satellite: str, k: int, session: str, source_session: str,
             faulty: str | tuple[str, ...] | None = None) -> dict:
    innovation = np.zeros((len(SENSORS), 3))
    for sensor in (faulty,) if isinstance(faulty, str) else faulty or ():
        innovation[SENSORS.index(sensor)] = [0.5, 0.0, 0.0]
    cov = np.tile(np.eye(3) * 1e-4, (len(SENSORS), 1, 1))
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    return estimate_message(header(satellite, EPOCH, float(k), session, k),
                            {"session": source_session, "sequence": k}, x, np.full(7, 1e-6),
                            innovation, cov, np.ones(len(SENSORS), bool),
                            np.ones(len(SENSORS), bool), np.zeros(len(SENSORS), bool), 0)
