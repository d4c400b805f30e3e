"""The dashboard's live feed: what the page plots, taken from the bus (the Zenoh session the
API is given) and kept for the last `max_points` samples of each satellite.

One point a sensor sample, joined on the sample (its satellite's session and sequence) from
the messages of three processes, which arrive in any order: the estimate (each sensor's NIS
e^T S^-1 e, the estimate's 1-sigma attitude about each axis, the excluded sensors, the
mode), the diagnosis's `diagnosed` watermark (the detector's statistic per sensor, its
threshold, the features a learned detector names) and, where the simulator publishes it, the
truth (eclipse, the anomalies injected, and the attitude estimation error: the angle between
the true and the estimated quaternion).
A point is out once its estimate and its watermark are in, or `settle_s` after its estimate
when no watermark comes (no diagnosis running). Alert events are passed on as they arrive.

Everything out is numbered in one sequence (`log`), so that a reader (an SSE stream) asks
for what came after the number it last saw, and starts again from a snapshot when it fell
behind what the log still holds.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque
from datetime import datetime

from fdir import telemetry
from fdir.models.baseline import InnovationChiSquare

POINTS_KEPT = 3600
LOG_KEPT = 5_000  # about 20 s of a lock-step run at full speed
PENDING_KEPT = 10_000
SETTLE_S = 0.5
QUATERNION_VECTOR = slice(3, 6)  # covariance_diagonal is over [w (3), q (4)], q scalar last


def _unix_s(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def _angle_deg(q1, q2) -> float:
    """The rotation angle between two unit quaternions, degrees."""
    dot = abs(sum(a * b for a, b in zip(q1, q2)))
    norm = math.sqrt(sum(a * a for a in q1) * sum(b * b for b in q2)) or 1.0
    return math.degrees(2.0 * math.acos(min(1.0, dot / norm)))


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


class LiveFeed:
    """Subscribes on `bus` to every satellite's estimate, truth, diagnosed and alerts; `close`
    undeclares."""

    def __init__(self, bus, max_points: int = POINTS_KEPT, settle_s: float = SETTLE_S,
                 clock=time.time):
        self.max_points = max_points
        self.settle_s = settle_s
        self.clock = clock
        self.lock = threading.Lock()
        self.points: dict[str, deque] = {}
        self.last_seen_unix_s: dict[str, float] = {}
        self.log: deque = deque(maxlen=LOG_KEPT)  # (number, kind, data)
        self.number = 0
        self._pending: OrderedDict = OrderedDict()  # (satellite, session, sequence) -> parts
        self._handles = [
            bus.subscribe(telemetry.all_satellites("estimate"), self._on_estimate),
            bus.subscribe(telemetry.all_satellites("diagnosed"), self._on_diagnosed),
            bus.subscribe(telemetry.all_satellites("truth"), self._on_truth),
            bus.subscribe(telemetry.all_satellites("alerts"), self._on_alert)]

    def _part(self, satellite: str, source: dict) -> dict:
        step = (satellite, source["session"], source["sequence"])
        part = self._pending.get(step)
        if part is None:
            part = self._pending[step] = {"arrived": self.clock()}
            while len(self._pending) > PENDING_KEPT:
                self._pending.popitem(last=False)
        return part

    def _on_estimate(self, key: str, m: dict):
        nis = {}
        for sensor, entry in m["innovations"].items():
            if entry["valid"]:
                nis[sensor] = _finite(InnovationChiSquare.nis(entry["residual"],
                                                              entry["covariance"]))
        p = m["covariance_diagonal"]
        with self.lock:
            part = self._part(m["satellite"], m["source"])
            part.update(
                estimate_at=self.clock(), t_s=m["t_s"], x=_unix_s(m["time"]), nis=nis,
                # small angles: a rotation by theta moves the quaternion's vector by theta/2
                sigma_attitude_deg=[math.degrees(2.0 * math.sqrt(max(v, 0.0)))
                                    for v in p[QUATERNION_VECTOR]],
                excluded=m["excluded"], mode=m["mode"], quaternion=m["quaternion"])
            self._settle(m["satellite"], m["source"], part)
            self.last_seen_unix_s[m["satellite"]] = self.clock()

    def _on_diagnosed(self, key: str, m: dict):
        with self.lock:
            part = self._part(m["satellite"], m["source"])
            part.update(diagnosed=True, statistic=m.get("statistic", {}),
                        threshold=m.get("threshold"), features=m.get("features", {}))
            self._settle(m["satellite"], m["source"], part)

    def _on_truth(self, key: str, m: dict):
        with self.lock:
            part = self._part(m["satellite"], {"session": m["session"],
                                               "sequence": m["sequence"]})
            part.update(eclipse=m["eclipse"], truth=m["quaternion"],
                        anomalies=[a["kind"] for a in m["anomalies"]])

    def _on_alert(self, key: str, m: dict):
        with self.lock:
            self._append("alert", m)

    def _settle(self, satellite: str, source: dict, part: dict):
        if "estimate_at" in part and part.get("diagnosed"):
            del self._pending[(satellite, source["session"], source["sequence"])]
            self._out(satellite, part)

    def flush(self):
        """Put out the points whose watermark did not come within `settle_s`, and forget the
        parts that never got an estimate."""
        now = self.clock()
        with self.lock:
            for step, part in list(self._pending.items()):
                if "estimate_at" in part and now - part["estimate_at"] > self.settle_s:
                    del self._pending[step]
                    self._out(step[0], part)
                elif "estimate_at" not in part and now - part["arrived"] > 10 * self.settle_s:
                    del self._pending[step]

    def _out(self, satellite: str, part: dict):
        truth, estimate = part.get("truth"), part["quaternion"]
        point = {"satellite": satellite, "t_s": part["t_s"], "x": part["x"],
                 "nis": part["nis"], "statistic": part.get("statistic", {}),
                 "threshold": part.get("threshold"), "features": part.get("features", {}),
                 "sigma_attitude_deg": part["sigma_attitude_deg"], "excluded": part["excluded"],
                 "mode": part["mode"], "eclipse": part.get("eclipse"),
                 "anomalies": part.get("anomalies"),
                 "error_deg": None if truth is None else _angle_deg(truth, estimate)}
        self.points.setdefault(satellite, deque(maxlen=self.max_points)).append(point)
        self._append("point", point)

    def _append(self, kind: str, data: dict):
        self.number += 1
        self.log.append((self.number, kind, data))

    def since(self, number: int) -> tuple[int, list | None]:
        """(the last number, what came after `number` as (kind, data) pairs); None instead of
        the list when the log no longer holds everything after `number` (start again from
        `snapshot`)."""
        self.flush()
        with self.lock:
            if self.log and number < self.log[0][0] - 1:
                return self.number, None
            after = []
            for n, kind, data in reversed(self.log):
                if n <= number:
                    break
                after.append((kind, data))
            after.reverse()
            return self.number, after

    def snapshot(self) -> tuple[int, dict]:
        """(the last number, every satellite's points kept)."""
        self.flush()
        with self.lock:
            return self.number, {sat: list(points) for sat, points in self.points.items()}

    def latest(self) -> dict[str, dict]:
        """Each satellite's last point, with the Unix time its last estimate arrived."""
        self.flush()
        with self.lock:
            return {sat: {**points[-1], "seen_unix_s": self.last_seen_unix_s.get(sat)}
                    for sat, points in self.points.items() if points}

    def close(self):
        for handle in self._handles:
            handle.close()
