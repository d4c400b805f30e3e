"""Model-based baseline detector and isolator: the normalised innovation squared (NIS) of each
sensor's EKF update, tested against chi-square quantiles.

For a consistent filter the innovation e of a 3-vector measurement with covariance S gives
NIS = e^T S^-1 e ~ chi-square with 3 degrees of freedom, and the sum of N independent ones
(the time-averaged NIS test) chi-square with 3N (Bar-Shalom, Li & Kirubarajan, Estimation
with Applications to Tracking and Navigation, 5.4.2). A unit-vector residual has almost no
component along the vector, so the nominal NIS is closer to 2 degrees of freedom (measured
mean 1.9-2.0) and both tests err on the quiet side.

The rule, per sensor with a reading:
* gross: its NIS exceeds `gross_factor` times the threshold (at the default 10x, about 16
  sigma, which no noise produces; every sample it stays in the filter corrupts the estimate)
  and it had a reading at the previous sample too: the test fails on that very sample. A
  sensor that has just come back (the sun sensor leaving eclipse) is spared the gross rule
  on its first reading, since a large innovation then is more often the estimate's drift
  while it was away than the sensor's fault;
* persistent: at least k of its last n readings exceed the threshold (persistence only
  debounces the marginal ones);
* sustained: the sum of its last `window` NIS exceeds the chi-square quantile with
  3 x window degrees of freedom at `window_probability`, which sees a bias a few sigma large
  that no single reading shows (the panel dipole on the magnetometer). Its probability is
  stricter (1 - 1e-9: 195 for 30 readings, against a nominal maximum of 126 over 30 orbits)
  because an unmodelled torque, such as the dipole's, biases every sensor's innovations a
  little, and the most precise sensor, the sun sensor, then sums to 172 over 30 readings
  while it is right.
Both windows count readings since the sensor's last gap (a step without a reading).
The isolated sensor is the failing one whose test is failed by the largest factor (on a tie,
the first in SENSORS order).
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field

from fdir.telemetry import SENSORS


def _lower_gamma_regularized(a: float, x: float) -> float:
    """P(a, x), by its series below a + 1 and Lentz's continued fraction for Q above it
    (Press et al., Numerical Recipes, 6.2)."""
    if x <= 0.0:
        return 0.0
    log_front = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        while abs(term) > abs(total) * 1e-15:
            n += 1.0
            term *= x / n
            total += term
        return total * math.exp(log_front)
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    i = 1
    while True:
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        i += 1
        if abs(delta - 1.0) < 1e-15 or i > 10_000:
            break
    return 1.0 - math.exp(log_front) * h


@functools.lru_cache(maxsize=64)
def chi2_quantile(probability: float, dof: int) -> float:
    """Inverse of the chi-square CDF P(dof/2, x/2) by bisection. Remembered: every
    satellite's detector asks for the same few (about 5 ms each), and a fleet's first samples
    would wait for a thousand of them."""
    if not 0.0 < probability < 1.0:
        raise ValueError("probability must be in (0, 1)")
    lo, hi = 0.0, dof + 100.0 * math.sqrt(2.0 * dof) + 100.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _lower_gamma_regularized(dof / 2.0, mid / 2.0) < probability:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass
class Decision:
    """One sample's verdict: NIS per tested sensor, which tests fail, and the isolated sensor
    (None when no test fails); `implicated`, where a detector isolates several sensors at
    once, all of them (the isolated one first); `strength`, where a detector's evidence
    against a failing sensor is not its statistic over the threshold, that figure."""

    statistic: dict
    failing: set
    isolated: str | None
    threshold: float
    implicated: tuple = ()
    strength: dict | None = None


@dataclass
class InnovationChiSquare:
    """Streaming baseline: feed one estimate message per call to `update`."""

    probability: float = 0.99999
    k: int = 5
    n: int = 10
    gross_factor: float = 10.0
    window: int = 30
    window_probability: float = 0.999999999
    name: str = "innovation-chi2"
    version: str = "2"
    threshold: float = field(init=False)
    window_threshold: float = field(init=False)
    model_version: str = field(init=False)

    def __post_init__(self):
        if not 1 <= self.k <= self.n:
            raise ValueError("need 1 <= k <= n")
        if self.gross_factor < 1.0:
            raise ValueError("need gross_factor >= 1")
        if self.window < 1:
            raise ValueError("need window >= 1")
        self.threshold = chi2_quantile(self.probability, 3)
        self.window_threshold = chi2_quantile(self.window_probability, 3 * self.window)
        self._tracks = {s: _Track(self.n, self.window) for s in SENSORS}
        self.model_version = (f"{self.name}/{self.version}(p={self.probability},k={self.k},"
                              f"n={self.n},gross={self.gross_factor:g},window={self.window},"
                              f"p_window={self.window_probability})")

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
        statistic, failing, factor = {}, set(), {}
        threshold = self.threshold
        gross = self.gross_factor * threshold
        for sensor, track in self._tracks.items():
            entry = innovations.get(sensor)
            if entry is None or not entry["valid"]:
                if track.had_reading:  # a gap: the tests start again after it
                    track.clear()
                continue
            value = self.nis(entry["residual"], entry["covariance"])
            statistic[sensor] = value
            violations, total = track.add(value, value > threshold)
            sustained = len(track.recent) == self.window and total > self.window_threshold
            if (value > gross and track.had_reading) or violations >= self.k or sustained:
                failing.add(sensor)
                factor[sensor] = max(value / threshold, total / self.window_threshold)
            track.had_reading = True
        # over the dict, in the tracks' (SENSORS) order, not over the set, whose order follows
        # the strings' hashes and so changes from process to process: a tie (two infinite
        # NIS) then isolates the same sensor in-process and in lock-step over Zenoh
        isolated = max(factor, key=factor.__getitem__) if factor else None
        return Decision(statistic=statistic, failing=failing, isolated=isolated,
                        threshold=threshold, strength=factor)


class _Track:
    """One sensor's readings since its last gap: whether each of the last n exceeded the
    threshold, and the last `window` NIS with their running sum."""

    __slots__ = ("history", "recent", "violations", "total", "had_reading")

    def __init__(self, n: int, window: int):
        self.history: deque = deque(maxlen=n)
        self.recent: deque = deque(maxlen=window)
        self.clear()

    def clear(self):
        self.history.clear()
        self.recent.clear()
        self.violations = 0
        self.total = 0.0
        self.had_reading = False

    def add(self, value: float, over: bool) -> tuple[int, float]:
        history, recent = self.history, self.recent
        if len(history) == history.maxlen:
            self.violations -= history[0]
        history.append(over)
        self.violations += over
        if len(recent) == recent.maxlen:
            self.total -= recent[0]
        recent.append(value)
        self.total += value
        return self.violations, self.total
