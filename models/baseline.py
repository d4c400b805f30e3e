"""Model-based baseline detector and isolator: the normalised innovation squared (NIS) of each
sensor's EKF update, tested against a chi-square quantile with k-of-n persistence.

For a consistent filter the innovation e of a 3-vector measurement with covariance S gives
NIS = e^T S^-1 e ~ chi-square with 3 degrees of freedom (Bar-Shalom, Li & Kirubarajan,
Estimation with Applications to Tracking and Navigation, 5.4). (A unit-vector residual has
almost no component along the vector, so nominal NIS is closer to 2 degrees of freedom and
the test errs on the quiet side.)

The rule: a sensor's test fails on the very sample whose NIS exceeds `gross_factor` times the
threshold (a gross innovation: at the default 10x, about 16 sigma, something no noise
produces, and every sample it stays in the filter corrupts the estimate), and otherwise when
at least k of its last n valid readings exceed the threshold (persistence only debounces the
marginal ones). The isolated sensor is the failing one with the largest NIS-to-threshold
ratio.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from fdir.telemetry import SENSORS


def chi2_3dof_quantile(probability: float) -> float:
    """Inverse of the chi-square CDF with 3 degrees of freedom,
    F(x) = erf(sqrt(x/2)) - sqrt(2x/pi) exp(-x/2), by bisection."""
    if not 0.0 < probability < 1.0:
        raise ValueError("probability must be in (0, 1)")
    lo, hi = 0.0, 1000.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        cdf = math.erf(math.sqrt(mid / 2)) - math.sqrt(2 * mid / math.pi) * math.exp(-mid / 2)
        lo, hi = (mid, hi) if cdf < probability else (lo, mid)
    return 0.5 * (lo + hi)


@dataclass
class Decision:
    """One sample's verdict: NIS per tested sensor, which tests fail after persistence, and
    the isolated sensor (None when no test fails)."""

    statistic: dict
    failing: set
    isolated: str | None
    threshold: float


@dataclass
class InnovationChiSquare:
    """Streaming baseline: feed one estimate message per call to `update`."""

    probability: float = 0.99999
    k: int = 5
    n: int = 10
    gross_factor: float = 10.0
    name: str = "innovation-chi2"
    version: str = "1"
    threshold: float = field(init=False)
    model_version: str = field(init=False)

    def __post_init__(self):
        if not 1 <= self.k <= self.n:
            raise ValueError("need 1 <= k <= n")
        if self.gross_factor < 1.0:
            raise ValueError("need gross_factor >= 1")
        self.threshold = chi2_3dof_quantile(self.probability)
        self._history = {s: deque(maxlen=self.n) for s in SENSORS}
        self.model_version = (f"{self.name}/{self.version}(p={self.probability},k={self.k},"
                              f"n={self.n},gross={self.gross_factor:g})")

    @staticmethod
    def nis(residual, covariance) -> float:
        """e^T S^-1 e for one 3-vector, by the adjugate (plain floats: a numpy call costs
        more than the arithmetic here)."""
        (a, b, c), (d, e, f), (g, h, i) = covariance
        x, y, z = residual
        co_a, co_b, co_c = e * i - f * h, f * g - d * i, d * h - e * g
        det = a * co_a + b * co_b + c * co_c
        if det <= 0.0:
            return float("inf")
        # adjugate rows: (co_a, c*h - b*i, b*f - c*e), (co_b, a*i - c*g, c*d - a*f),
        # (co_c, b*g - a*h, a*e - b*d)
        u = co_a * x + (c * h - b * i) * y + (b * f - c * e) * z
        v = co_b * x + (a * i - c * g) * y + (c * d - a * f) * z
        w = co_c * x + (b * g - a * h) * y + (a * e - b * d) * z
        return (x * u + y * v + z * w) / det

    def update(self, estimate: dict) -> Decision:
        """One estimate message's verdict (its `innovations` are what is tested)."""
        innovations = estimate["innovations"]
        statistic, failing = {}, set()
        gross = self.gross_factor * self.threshold
        for sensor in SENSORS:
            entry = innovations.get(sensor)
            if entry is None or not entry["valid"]:
                continue
            value = self.nis(entry["residual"], entry["covariance"])
            statistic[sensor] = value
            history = self._history[sensor]
            history.append(value > self.threshold)
            if value > gross or sum(history) >= self.k:
                failing.add(sensor)
        isolated = max(failing, key=lambda s: statistic[s]) if failing else None
        return Decision(statistic=statistic, failing=failing, isolated=isolated,
                        threshold=self.threshold)
