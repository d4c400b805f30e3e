"""The EKF's normalised innovation squared per sensor, NIS = e^T S^-1 e, from the innovation e
and its covariance S = H P H^T + R that each estimate message carries (not in the thesis;
Bar-Shalom, Li & Kirubarajan, Estimation with Applications to Tracking and Navigation,
5.4.2). The closed form is the χ² baseline's (`InnovationChiSquare.nis`): infinite when S is
not positive definite.

Columns follow fdir.telemetry.SENSORS. A sensor without a reading at the step (or not carried
by the satellite) has NaN; whether the EKF used the reading (`applied`: not excluded) is
returned beside, since an excluded sensor's innovation is still computed and is what tells
whether it has recovered.
"""

from __future__ import annotations

import numpy as np

from fdir.telemetry import SENSORS

from .baseline import InnovationChiSquare

_nis = InnovationChiSquare.nis


class SensorNIS:
    """Stateless: each estimate message gives its own NIS. `update` is the streaming form,
    `transform` the batch form over a pass's arrays (service.passes.Pass fields)."""

    sensors = SENSORS

    @staticmethod
    def readings(estimate: dict) -> list:
        """Per sensor, (NIS, its innovation entry) for a valid reading, or None: the one place
        an estimate message's innovations are read a step at a time."""
        innovations = estimate["innovations"]
        out = []
        for sensor in SENSORS:
            entry = innovations.get(sensor)
            out.append((_nis(entry["residual"], entry["covariance"]), entry)
                       if entry is not None and entry["valid"] else None)
        return out

    def update(self, estimate: dict) -> tuple[np.ndarray, np.ndarray]:
        """(NIS (4,), applied (4,) bool) of one estimate message."""
        nis = np.full(len(SENSORS), np.nan)
        applied = np.zeros(len(SENSORS), dtype=bool)
        for j, reading in enumerate(self.readings(estimate)):
            if reading is not None:
                nis[j], applied[j] = reading[0], reading[1]["applied"]
        return nis, applied

    def transform(self, residual, covariance, valid, applied) -> tuple[np.ndarray, np.ndarray]:
        """(NIS (T, 4), applied (T, 4) bool) from residuals (T, 4, 3), covariances
        (T, 4, 3, 3) and the valid and applied flags (T, 4)."""
        valid = np.asarray(valid, bool)
        nis = np.full(valid.shape, np.nan)
        for t, j in zip(*np.nonzero(valid)):
            nis[t, j] = _nis(residual[t, j].tolist(), covariance[t, j].tolist())
        return nis, np.asarray(applied, bool) & valid
