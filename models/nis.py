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
        nis[valid] = nis_rows(np.asarray(residual)[valid], np.asarray(covariance)[valid])
        return nis, np.asarray(applied, bool) & valid


def nis_rows(residual: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """`InnovationChiSquare.nis` over rows, (M, 3) residuals and (M, 3, 3) covariances: the
    same operations in the same order, so each row's value is the scalar form's to the bit."""
    (a, b, c), (d, e, f), (g, h, i) = np.moveaxis(covariance, (-2, -1), (0, 1))
    x, y, z = np.moveaxis(residual, -1, 0)
    # the scalar form overflows to inf and NaN quietly, as Python floats do
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        co_a, co_b, co_c = e * i - f * h, f * g - d * i, d * h - e * g
        det = a * co_a + b * co_b + c * co_c
        u = co_a * x + (c * h - b * i) * y + (b * f - c * e) * z
        v = co_b * x + (a * i - c * g) * y + (c * d - a * f) * z
        w = co_c * x + (b * g - a * h) * y + (a * e - b * d) * z
        return np.where(det <= 0.0, np.inf, (x * u + y * v + z * w) / det)
