"""The diagnosis pipeline: a pure object fed one decoded message at a time (live from a bus,
offline from an MCAP file, in-process from the in-memory bus: the same code), with one
detector, alert machine and exclusion reconciler per satellite. The χ² baseline takes the
estimates alone; a detector that `needs` more (a trained bundle: sensors, actuators and
estimate) gets each step joined on its sensor sample (join.py), decided once its last part
is in.

Per satellite, estimates are taken by session and sequence (fdir.streams); what is refused is
counted by reason (duplicate, out_of_order, sequence_jump, time_jump, time_back,
stale_session, key_mismatch; `feed_bytes` adds the decode reasons not_json, nan, schema). A
new estimator session (the estimator restarted) starts the detector afresh and keeps the
alerts, whose exclusions the reconciler then sends again; a new satellite session (the
satellite restarted its pass) also closes the satellite's open alerts. Every estimate taken
or repeated gets a `diagnosed` watermark, which lock-step satellites wait for.
"""

from __future__ import annotations

import logging
import sys
import uuid
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

from fdir import telemetry
from fdir.models import DETECTORS
from fdir.streams import DUPLICATE, StreamGuard

from .alerts import AlertMachine, AlertPolicy
from .exclusions import Exclusions
from .join import StepJoin, step_key

log = logging.getLogger("fdir.diagnose")


@dataclass
class Output:
    events: list = field(default_factory=list)
    commands: list = field(default_factory=list)
    diagnosed: dict | None = None


class _Satellite:
    def __init__(self, satellite: str, pipeline: "DiagnosisPipeline"):
        self.detector = pipeline.detector_factory()
        self.machine = AlertMachine(self.detector.model_version,
                                    lambda sensor: f"{satellite}-{sensor}-{uuid.uuid4().hex[:12]}",
                                    pipeline.policy)
        self.exclusions = Exclusions(satellite, pipeline.sender.session,
                                     lambda: uuid.uuid4().hex, **pipeline.exclusion_options)
        self.guard = StreamGuard()
        self.join = StepJoin(pipeline.needs, pipeline.dropped) if pipeline.joined else None
        self.source_session: str | None = None
        self.estimator_session: str | None = None
        self.resumed: list[dict] = []


def _finite(value: float) -> float:
    """JSON has no infinity: a value beyond every double is written as the largest."""
    return max(-sys.float_info.max, min(float(value), sys.float_info.max))


def _scores(decision, detector) -> dict:
    """What a `diagnosed` watermark says of its decision, for the dashboard: the detector's
    statistic per sensor tested and the threshold, and the features a detector names
    (`features`, a learned bundle's LOF and SAVMA); a NaN is left out."""
    body = {"statistic": {s: _finite(v) for s, v in decision.statistic.items() if v == v},
            "threshold": _finite(decision.threshold)}
    features = getattr(detector, "features", None)
    if features:
        body["features"] = {name: _finite(v) for name, v in features.items() if v == v}
    return body


class DiagnosisPipeline:
    def __init__(self, detector_factory: Callable = DETECTORS["innovation-chi2"],
                 policy: AlertPolicy | None = None, sender: telemetry.Sender | None = None,
                 **exclusion_options):
        self.detector_factory = detector_factory
        self.policy = policy or AlertPolicy()
        self.sender = sender or telemetry.Sender()
        self.exclusion_options = exclusion_options
        self.satellites: dict[str, _Satellite] = {}
        self.dropped: Counter = Counter()
        self.samples = 0
        probe = detector_factory()
        self.model_version = probe.model_version
        self.needs = tuple(getattr(probe, "needs", ("estimate",)))
        self.joined = self.needs != ("estimate",)

    def swap(self, detector_factory: Callable) -> dict:
        """Serve another model from the next message on (a hot swap, between two samples:
        the caller holds the lock the messages are fed under). Each satellite's detector is
        replaced by a new one that adopts the old one's rolling state where it can (its
        `adopt`); alerts, exclusions and stream guards stay. Returns what happened:
        versions, and the satellites whose features carried over or started afresh. A model
        that needs other messages than the current one is refused (ValueError)."""
        probe = detector_factory()
        needs = tuple(getattr(probe, "needs", ("estimate",)))
        if needs != self.needs:
            raise ValueError(f"{probe.model_version} needs {', '.join(needs)}; the model "
                             f"served needs {', '.join(self.needs)}")
        report = {"from": self.model_version, "to": probe.model_version,
                  "carried": [], "rebuilt": []}
        for name, sat in self.satellites.items():
            detector = detector_factory()
            adopted = getattr(detector, "adopt", lambda previous: False)(sat.detector)
            report["carried" if adopted else "rebuilt"].append(name)
            sat.detector = detector
            sat.machine.detector_name = detector.model_version
        self.detector_factory = detector_factory
        self.model_version = probe.model_version
        return report

    def _satellite(self, satellite: str) -> _Satellite:
        sat = self.satellites.get(satellite)
        if sat is None:
            sat = self.satellites[satellite] = _Satellite(satellite, self)
        return sat

    def forget(self, satellite: str):
        """Drop a satellite's state (a diagnosis shard released it; its alerts stay open in
        the store for the worker that takes it over)."""
        self.satellites.pop(satellite, None)

    def resume(self, open_alerts: list[dict]):
        """Alerts a previous diagnosis left open (store rows); each is taken over when its
        satellite's next estimate arrives."""
        for alert in open_alerts:
            self._satellite(alert["satellite"]).resumed.append(alert)

    def _stamp(self, estimate: dict, kind: str, body: dict) -> dict:
        satellite = estimate["satellite"]
        key = telemetry.key(satellite, kind)
        return {"satellite": satellite, "time": estimate["time"], "t_s": estimate["t_s"],
                "session": self.sender.session, "sequence": self.sender.stamp(key),
                "source": estimate["source"], **body}

    def feed_bytes(self, key: str, payload: bytes) -> Output:
        """One raw message (offline, from a file): decoded and validated first."""
        parsed = telemetry.parse_key(key)
        if parsed is None or parsed[1] not in self.needs:
            return Output()
        try:
            message = telemetry.decode(parsed[1], payload)
        except telemetry.DecodeError as exc:
            self.dropped[exc.reason] += 1
            return Output()
        return self.feed(key, message)

    def feed(self, key: str, message: dict) -> Output:
        """One decoded message from `key`: an estimate, or with a detector that needs them,
        the step's sensors or actuators too."""
        out = Output()
        parsed = telemetry.parse_key(key)
        if parsed is None or parsed[1] not in self.needs:
            return out
        satellite, kind = parsed
        if message["satellite"] != satellite:
            self.dropped["key_mismatch"] += 1
            return out
        sat = self._satellite(satellite)
        if kind != "estimate":
            step = sat.join.add(kind, message)
            return out if step is None else self._decide(sat, satellite, step)
        reason = sat.guard.check(message["session"], message["sequence"], message["t_s"],
                                 message["source"]["session"])
        if reason is not None:
            self.dropped[reason] += 1
            if sat.join is not None and reason != DUPLICATE:
                sat.join.settle(step_key("estimate", message))
            if reason == DUPLICATE:  # a lock-step resend: its watermark may have been lost
                out.diagnosed = self._stamp(message, "diagnosed", {"commands": 0})
            return out
        threshold = getattr(sat.detector, "threshold", 0.0)
        source_session = message["source"]["session"]
        if sat.source_session is not None and source_session != sat.source_session:
            log.info("%s: new satellite session %s; its open alerts close", satellite,
                     source_session)
            out.events += sat.machine.close_all("the satellite restarted (new session)",
                                                threshold)
            sat.detector = self.detector_factory()
        elif sat.estimator_session is not None and message["session"] != sat.estimator_session:
            log.info("%s: new estimator session %s; the detector starts afresh", satellite,
                     message["session"])
            sat.detector = self.detector_factory()
        sat.source_session = source_session
        sat.estimator_session = message["session"]
        if sat.join is None:
            return self._decide(sat, satellite, message, out)
        step = sat.join.add("estimate", message)
        if step is not None:
            return self._decide(sat, satellite, step, out)
        out.events = [self._stamp(message, "alerts", e) for e in out.events]
        return out

    def _decide(self, sat: _Satellite, satellite: str, step: dict,
                out: Output | None = None) -> Output:
        """The detector, alerts and commands of one taken step (an estimate message, or the
        joined step {kind: message})."""
        out = out or Output()
        message = step["estimate"] if sat.join is not None else step
        for alert in sat.resumed:
            out.events.append(sat.machine.resume(alert["sensor"], alert["id"],
                                                 alert["severity"], alert["threshold"]))
        sat.resumed.clear()
        self.samples += 1
        decision = sat.detector.update(step)
        out.events += sat.machine.step(decision)
        out.events = [self._stamp(message, "alerts", e) for e in out.events]
        out.commands = sat.exclusions.reconcile(message, sat.machine.wanted(),
                                                sat.detector.model_version)
        out.diagnosed = self._stamp(message, "diagnosed", {"commands": len(out.commands),
                                                           **_scores(decision, sat.detector)})
        return out

    def on_reply(self, command: dict, reply: dict | None):
        sat = self.satellites.get(command["satellite"])
        if sat is not None:
            sat.exclusions.on_reply(command, reply)

    def close_unresumed(self, satellite: str, reason: str) -> list[dict]:
        """Close the alerts resumed for a satellite that has not come back; their events."""
        sat = self.satellites.get(satellite)
        if sat is None or not sat.resumed:
            return []
        events = [self.closing_event(alert, reason) for alert in sat.resumed]
        sat.resumed.clear()
        return events

    def closing_event(self, alert: dict, reason: str) -> dict:
        """The `closed` event of an alert known only from its store row."""
        satellite = alert["satellite"]
        source = alert["source"]
        if source["session"] is None:  # a row from a store older than sessions
            source = {"session": "unknown", "sequence": alert["opened_sequence"]}
        return {"satellite": satellite, "time": alert["updated_time"] or alert["created_at"],
                "t_s": alert["updated_t_s"], "session": self.sender.session,
                "sequence": self.sender.stamp(telemetry.key(satellite, "alerts")),
                "source": source, "alert_id": alert["id"], "event": "closed",
                "kind": alert.get("kind") or "sensor", "sensor": alert["sensor"],
                "severity": alert["severity"], "status": "closed", "statistic": 0.0,
                "threshold": alert["threshold"], "detector": alert["detector"],
                "reason": reason}
