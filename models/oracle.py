"""The oracle: perfect detection and isolation read off the simulator's truth labels, the
yardstick the thesis's chapter 7 measures recovery against ("100 % prediction accuracy for
both the detection and isolation").

It reads what no ground segment has, the truth channel's labels of which anomalies are active
and what they affect, so it exists only for in-process runs (`fdir simulate --fdir oracle`)
and is never offered to the live processes (it is not in fdir.models.DETECTORS). Everything
after it is the same as for any detector: the alert machine, the exclusion commands and their
fixed delay, the estimator's recovery.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fdir.telemetry import SENSORS

from .baseline import Decision

ORACLE_STATISTIC = 1e6  # far beyond any severity limit: an affected sensor is CRITICAL at once


@dataclass
class TruthLabels:
    """What each truth message says is affected, by the sample it describes."""

    affected: dict = field(default_factory=dict)
    keep: int = 64

    def observe(self, truth: dict):
        key = (truth["session"], truth["sequence"])
        self.affected[key] = {s for a in truth["anomalies"] for s in a["affects"] if s in SENSORS}
        while len(self.affected) > self.keep:
            self.affected.pop(next(iter(self.affected)))

    def of(self, source: dict) -> set:
        return self.affected.get((source["session"], source["sequence"]), set())


class TruthOracle:
    """Statistic ORACLE_STATISTIC for every sensor with a reading that an active anomaly
    affects, 0 for the others; threshold 1; isolates the most precise affected sensor.

    With `delay_steps` d, a sensor fails only from its (d + 1)-th affected reading in a row:
    perfect isolation with a detection delay, so that a training pass shows an anomaly's
    onset while the sensor is still in the filter, as a real diagnosis first sees it."""

    name = "oracle"
    threshold = 1.0

    def __init__(self, labels: TruthLabels, delay_steps: int = 0):
        self.labels = labels
        self.delay_steps = delay_steps
        self._affected_run = {sensor: 0 for sensor in SENSORS}

    @property
    def model_version(self) -> str:
        delay = f", {self.delay_steps} steps late" if self.delay_steps else ""
        return f"oracle/1(truth labels{delay}, in-process only)"

    def update(self, estimate: dict) -> Decision:
        affected = self.labels.of(estimate["source"])
        statistic, failing = {}, set()
        for sensor in SENSORS:
            entry = estimate["innovations"].get(sensor)
            if entry is None or not entry["valid"]:
                continue
            run = self._affected_run[sensor] = \
                self._affected_run[sensor] + 1 if sensor in affected else 0
            hit = run > self.delay_steps
            statistic[sensor] = ORACLE_STATISTIC if hit else 0.0
            if hit:
                failing.add(sensor)
        isolated = next((s for s in ("star_tracker", "sun_sensor", "horizon_sensor",
                                     "magnetometer") if s in failing), None)
        return Decision(statistic=statistic, failing=failing, isolated=isolated,
                        threshold=self.threshold)
