"""Alert state machine, one per (satellite, sensor).

    closed --(the detector isolates this sensor: k of n violations)--> open  [opened]
    open   --(severity class of the recent peak statistic changes)--> open   [updated]
    open   --(clear_steps valid readings in a row below clear_fraction x threshold)--> closed
                                                                                  [closed]

Severity is the class of the peak NIS over the detector's window against its threshold:
WATCH below 3x, WARNING below 10x, DISTRESS below 100x, CRITICAL above. An event is emitted
only on a transition or a severity change: nothing changed, nothing emitted. An exclusion
command goes out the first time an open alert reaches WARNING; the restore goes out when it
closes. Decisions never depend on command replies, so a recorded pass diagnosed offline gives
the same alerts as it did live.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from fdir.simulator.telemetry import SEVERITIES

SEVERITY_LIMITS = (3.0, 10.0, 100.0)


def severity_of(ratio: float) -> str:
    for name, limit in zip(SEVERITIES, SEVERITY_LIMITS):
        if ratio < limit:
            return name
    return SEVERITIES[-1]


@dataclass
class AlertPolicy:
    clear_steps: int = 30
    clear_fraction: float = 0.5
    exclude_from: str = "WARNING"
    window: int = 10


@dataclass
class _Open:
    alert_id: str
    severity: str
    excluded: bool
    calm: int = 0
    peak: deque = field(default_factory=lambda: deque(maxlen=10))


class AlertMachine:
    """Alerts of one satellite."""

    def __init__(self, satellite: str, detector_name: str, policy: AlertPolicy | None = None):
        self.satellite = satellite
        self.detector_name = detector_name
        self.policy = policy or AlertPolicy()
        self.open: dict[str, _Open] = {}

    def _event(self, kind, sensor, state, t_s, seq, statistic, threshold, reason):
        return {"satellite": self.satellite, "t_s": t_s, "sequence": seq,
                "alert_id": state.alert_id, "event": kind, "sensor": sensor,
                "severity": state.severity, "status": "closed" if kind == "closed" else "open",
                "statistic": float(statistic), "threshold": float(threshold),
                "detector": self.detector_name, "reason": reason}

    def step(self, t_s: float, seq: int, decision) -> tuple[list[dict], list[dict]]:
        """(alert events, commands) for one sample's detector decision."""
        events, commands = [], []
        threshold = decision.threshold
        exclude_rank = SEVERITIES.index(self.policy.exclude_from)
        for sensor, state in list(self.open.items()):
            value = decision.statistic.get(sensor)
            if value is None:
                continue  # no reading: no evidence either way
            state.peak.append(value)
            if value < self.policy.clear_fraction * threshold:
                state.calm += 1
            else:
                state.calm = 0
            if state.calm >= self.policy.clear_steps:
                del self.open[sensor]
                events.append(self._event("closed", sensor, state, t_s, seq, value, threshold,
                                          f"{state.calm} readings in a row below "
                                          f"{self.policy.clear_fraction:g} x threshold"))
                if state.excluded:
                    commands.append({"sensor": sensor, "action": "restore",
                                     "alert_id": state.alert_id, "reason": "alert closed"})
                continue
            severity = severity_of(max(state.peak) / threshold)
            if severity != state.severity:
                state.severity = severity
                events.append(self._event("updated", sensor, state, t_s, seq, value, threshold,
                                          "severity changed"))
            if not state.excluded and SEVERITIES.index(state.severity) >= exclude_rank:
                state.excluded = True
                commands.append({"sensor": sensor, "action": "exclude",
                                 "alert_id": state.alert_id,
                                 "reason": f"{state.severity}: NIS {value:.1f} > {threshold:.1f}"})
        sensor = decision.isolated
        if sensor is not None and sensor not in self.open:
            value = decision.statistic[sensor]
            state = _Open(alert_id=f"{self.satellite}-{sensor}-{seq}",
                          severity=severity_of(value / threshold), excluded=False,
                          peak=deque([value], maxlen=self.policy.window))
            self.open[sensor] = state
            events.append(self._event("opened", sensor, state, t_s, seq, value, threshold,
                                      f"{sensor} innovation test failing: NIS {value:.1f} > "
                                      f"{threshold:.1f}"))
            if SEVERITIES.index(state.severity) >= exclude_rank:
                state.excluded = True
                commands.append({"sensor": sensor, "action": "exclude",
                                 "alert_id": state.alert_id,
                                 "reason": f"{state.severity}: NIS {value:.1f} > {threshold:.1f}"})
        return events, commands
