"""Alert state machine, one per (satellite, sensor).

    closed --(the detector isolates this sensor)--------------------------------> open [opened]
    open   --(severity class of the recent peak statistic changes)-------------> open [updated]
    open   --(clear_steps valid readings in a row below clear_fraction x threshold, the
              detector's test passing)---------------------------------------------> closed
                                                                                   [closed]
    (a restarted diagnosis finds it open in the store) -------------------------> open [resumed]

Severity is the class of the peak statistic over the last `window` readings against the
threshold: WATCH below 3x, WARNING below 10x, DISTRESS below 100x, CRITICAL above; it rises
at once and falls only when the peak is a fifth under the lower class's limit, so a statistic
that hovers at a limit does not flap. An event is
emitted only on a transition or a severity change: nothing changed, nothing emitted. From the
first time an open alert reaches `exclude_from` (by default WATCH: every alert, since an alert
is a failed test and a sensor that fails its test is better out of the filter) until it
closes, its sensor is wanted out of the estimator (`wanted`); the commands that get it there
are exclusions.py's, which rank the alerts that cannot all have their way by `strength`, the
strongest evidence against the sensor since the alert opened (a resumed alert starts at its
severity's lower limit), and `age`, the samples since. Severity ranks alerts for the operator.
Events never depend on command replies, so a recorded pass diagnosed offline gives the same
alerts as it did live.
"""

from __future__ import annotations

import sys
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from fdir.telemetry import SEVERITIES

SEVERITY_LIMITS = (3.0, 10.0, 100.0)
DOWNGRADE_MARGIN = 0.8  # a severity falls only once the peak is 20 % under its class's limit


def strength_of(decision, sensor: str) -> float:
    """How strongly a decision fails a sensor, against its threshold: the detector's own
    figure where it gives one (the χ² baseline's windowed test fails a sensor whose one-step
    statistic is under the threshold), else the statistic over the threshold."""
    given = decision.strength.get(sensor) if decision.strength else None
    return given if given is not None else decision.statistic[sensor] / decision.threshold


def severity_of(ratio: float) -> str:
    for name, limit in zip(SEVERITIES, SEVERITY_LIMITS):
        if ratio < limit:
            return name
    return SEVERITIES[-1]


@dataclass
class AlertPolicy:
    clear_steps: int = 30
    clear_fraction: float = 0.5
    exclude_from: str = "WATCH"
    window: int = 10


@dataclass
class _Open:
    alert_id: str
    severity: str
    exclude: bool
    reason: str
    calm: int = 0
    peak: deque = field(default_factory=lambda: deque(maxlen=10))
    strength: float = 1.0  # the strongest evidence since it opened (`strength_of`)
    age: int = 0  # samples decided since it opened


class AlertMachine:
    """Alerts of one satellite. `new_id(sensor)` names a new alert (unique across sessions and
    passes, so a replay never overwrites an alert, nor its acknowledgement)."""

    def __init__(self, detector_name: str, new_id: Callable[[str], str],
                 policy: AlertPolicy | None = None):
        self.detector_name = detector_name
        self.new_id = new_id
        self.policy = policy or AlertPolicy()
        self.open: dict[str, _Open] = {}

    def _event(self, kind, sensor, state, statistic, threshold, reason):
        # JSON has no infinity: a statistic beyond every double is reported as the largest
        statistic = min(float(statistic), sys.float_info.max)
        return {"alert_id": state.alert_id, "event": kind, "sensor": sensor,
                "severity": state.severity, "status": "closed" if kind == "closed" else "open",
                "statistic": statistic, "threshold": float(threshold),
                "detector": self.detector_name, "reason": reason, "kind": "sensor"}

    def _wants_out(self, state: _Open) -> bool:
        return SEVERITIES.index(state.severity) >= SEVERITIES.index(self.policy.exclude_from)

    def wanted(self) -> dict[str, _Open]:
        """The sensors this satellite's alerts want excluded, with their alert."""
        return {sensor: state for sensor, state in self.open.items() if state.exclude}

    def resume(self, sensor: str, alert_id: str, severity: str, threshold: float) -> dict:
        """Take over an alert a previous diagnosis left open; returns its `resumed` event."""
        state = _Open(alert_id=alert_id, severity=severity, exclude=False,
                      reason=f"{severity}: resumed", peak=deque(maxlen=self.policy.window),
                      strength=(1.0, *SEVERITY_LIMITS)[SEVERITIES.index(severity)])
        state.exclude = self._wants_out(state)
        self.open[sensor] = state
        return self._event("resumed", sensor, state, 0.0, threshold,
                           "the diagnosis restarted and took this open alert over")

    def close_all(self, reason: str, threshold: float) -> list[dict]:
        events = [self._event("closed", sensor, state, 0.0, threshold, reason)
                  for sensor, state in self.open.items()]
        self.open.clear()
        return events

    def idle(self, decision) -> bool:
        """Whether `decision` can change nothing: no alert is open and it implicates no
        sensor (most samples; `step` then returns at once, and a caller may skip it)."""
        return not self.open and not decision.implicated and decision.isolated is None

    def step(self, decision) -> list[dict]:
        """The alert events of one sample's detector decision."""
        if self.idle(decision):
            return []
        events = []
        threshold = decision.threshold
        for sensor, state in list(self.open.items()):
            state.age += 1
            value = decision.statistic.get(sensor)
            if value is None:
                continue  # no reading: no evidence either way
            state.peak.append(value)
            strength = strength_of(decision, sensor)
            if strength > state.strength:  # not NaN
                state.strength = strength
            if (value < self.policy.clear_fraction * threshold
                    and sensor not in decision.failing):
                state.calm += 1
            else:
                state.calm = 0
            if state.calm >= self.policy.clear_steps:
                del self.open[sensor]
                events.append(self._event("closed", sensor, state, value, threshold,
                                          f"{state.calm} readings in a row below "
                                          f"{self.policy.clear_fraction:g} x threshold"))
                continue
            ratio = max(state.peak) / threshold
            severity = severity_of(ratio)
            if (SEVERITIES.index(severity) < SEVERITIES.index(state.severity)
                    and severity_of(ratio / DOWNGRADE_MARGIN) == state.severity):
                severity = state.severity
            if severity != state.severity:
                state.severity = severity
                events.append(self._event("updated", sensor, state, value, threshold,
                                          "severity changed"))
            if not state.exclude and self._wants_out(state):
                state.exclude = True
                state.reason = f"{state.severity}: statistic {value:.1f} > {threshold:.1f}"
        for sensor in decision.implicated or (decision.isolated,):
            if sensor is None or sensor in self.open:
                continue
            value = decision.statistic[sensor]
            state = _Open(alert_id=self.new_id(sensor), severity=severity_of(value / threshold),
                          exclude=False, reason="",
                          peak=deque([value], maxlen=self.policy.window))
            strength = strength_of(decision, sensor)
            state.strength = strength if strength == strength else 1.0  # NaN: at threshold
            state.exclude = self._wants_out(state)
            state.reason = f"{state.severity}: statistic {value:.1f} > {threshold:.1f}"
            self.open[sensor] = state
            events.append(self._event("opened", sensor, state, value, threshold,
                                      f"{sensor} test failing: statistic {value:.1f} > "
                                      f"{threshold:.1f}"))
        return events
