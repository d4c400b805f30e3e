"""What the diagnosis process knows of the data flowing to it, apart from the data itself:
per satellite, the age of its last estimate and whether its satellite and estimator
processes are alive (their liveliness tokens), and the operational alerts that follow.

    telemetry_gap   no estimate for `gap_s` while the satellite's pass is on; closes when
                    estimates flow again
    process_lost    the satellite's or the estimator's liveliness token went away while the
                    pass is on; closes when it comes back. The diagnosis itself stalled for
                    `gap_s` (stopped, starved): opened and closed at once when it runs again

A pass is on from a satellite's first estimate until its satellite process announces that
its scenario ended (the `ended` liveliness role, declared just before a clean exit): a
finished pass is no gap. Operational alerts travel with the sensor alerts (same message, same
store) with `kind` telling them apart and `sensor` naming what stopped (`telemetry`, or the
lost process's role). Time is the caller's monotonic clock in seconds, passed in, so the watch
is a pure object.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field

from fdir import telemetry

ROLES = ("satellite", "estimator")
ENDED_ROLE = "ended"
KINDS = ("telemetry_gap", "process_lost")


@dataclass
class _Stream:
    last_seen_s: float
    last_estimate: dict
    on: bool = True  # the pass is on (not ended)
    ended_session: str | None = None
    alive: dict = field(default_factory=dict)  # role -> bool, as the tokens last said
    lost_since_s: dict = field(default_factory=dict)  # role -> when its token went
    open: dict = field(default_factory=dict)  # subject -> (alert_id, opened_s)


class TelemetryWatch:
    def __init__(self, sender: telemetry.Sender, gap_s: float = 3.0,
                 detector: str = "telemetry-watch"):
        if gap_s <= 0:
            raise ValueError("gap_s must be > 0")
        self.sender = sender
        self.gap_s = gap_s
        self.detector = detector
        self.streams: dict[str, _Stream] = {}
        self._alive_early: dict[str, dict] = {}  # tokens seen before the satellite's data

    def saw(self, estimate: dict, now_s: float) -> list[dict]:
        """An estimate arrived (taken or not: it shows data flows)."""
        satellite = estimate["satellite"]
        stream = self.streams.get(satellite)
        if stream is None:
            stream = self.streams[satellite] = _Stream(now_s, estimate)
            stream.alive.update(self._alive_early.pop(satellite, {}))
        source_session = estimate["source"]["session"]
        if not stream.on and source_session != stream.ended_session:
            stream.on = True  # a new pass
        gap = now_s - stream.last_seen_s
        stream.last_seen_s, stream.last_estimate = now_s, estimate
        if "telemetry" in stream.open:
            return [self._close(satellite, stream, "telemetry",
                                f"estimates flow again after {gap:.1f} s")]
        return []

    def liveliness(self, satellite: str, role: str, alive: bool, now_s: float) -> list[dict]:
        """A satellite's liveliness token (role satellite, estimator or ended) came or went."""
        stream = self.streams.get(satellite)
        if stream is None:
            if role in ROLES:
                self._alive_early.setdefault(satellite, {})[role] = alive
            return []
        if role == ENDED_ROLE:
            if alive and stream.on:
                stream.on = False
                stream.ended_session = stream.last_estimate["source"]["session"]
                stream.lost_since_s.clear()
                return [self._close(satellite, stream, subject, "the pass ended")
                        for subject in list(stream.open)]
            return []
        if role not in ROLES:
            return []
        stream.alive[role] = alive
        if alive:
            stream.lost_since_s.pop(role, None)
            if role in stream.open:
                return [self._close(satellite, stream, role, f"the {role} is back")]
        elif stream.on:  # after the end of a pass, its processes may go
            stream.lost_since_s[role] = now_s
        return []

    def forget(self, satellite: str):
        """Stop watching a satellite (a diagnosis shard released it); what its tokens last
        said is kept for when it is watched again."""
        stream = self.streams.pop(satellite, None)
        if stream is not None:
            self._alive_early[satellite] = dict(stream.alive)

    def check(self, now_s: float) -> list[dict]:
        """The alerts due at `now_s`: a gap that lasted `gap_s`, a process gone for `gap_s`
        (a token can go for an instant while a router reconnects, so it is given the same
        grace as the data)."""
        events = []
        for satellite, stream in self.streams.items():
            if not stream.on:
                continue
            age = now_s - stream.last_seen_s
            if age >= self.gap_s and "telemetry" not in stream.open:
                events.append(self._open(satellite, stream, "telemetry_gap", "telemetry",
                                         f"no estimate for {age:.1f} s (gap limit "
                                         f"{self.gap_s:g} s)", now_s))
            for role, since in stream.lost_since_s.items():
                if now_s - since >= self.gap_s and role not in stream.open:
                    events.append(self._open(satellite, stream, "process_lost", role,
                                             f"the {role} process is gone (liveliness token "
                                             f"withdrawn {now_s - since:.1f} s ago)", now_s))
        return events

    def stalled(self, stall_s: float, now_s: float) -> list[dict]:
        """The watcher itself was stalled for `stall_s` (the diagnosis process was stopped or
        starved): an alert opened and closed at once on every satellite whose pass is on, so
        the history shows when its samples were not diagnosed in time."""
        events = []
        reason = f"the diagnosis was stalled for {stall_s:.1f} s"
        for satellite, stream in self.streams.items():
            if stream.on and "diagnose" not in stream.open:
                events.append(self._open(satellite, stream, "process_lost", "diagnose",
                                         reason, now_s))
                events.append(self._close(satellite, stream, "diagnose", reason))
        return events

    def snapshot(self, now_s: float) -> dict:
        """Per satellite: last estimate age, pass on or ended, processes alive, open
        operational alerts."""
        return {satellite: {"last_sample_age_s": round(now_s - s.last_seen_s, 3),
                            "pass": "on" if s.on else "ended",
                            "processes": {role: s.alive.get(role) for role in ROLES},
                            "open": sorted(s.open)}
                for satellite, s in self.streams.items()}

    def problems(self, now_s: float) -> list[str]:
        out = []
        for satellite, s in self.streams.items():
            if not s.on:
                continue
            age = now_s - s.last_seen_s
            if age >= self.gap_s:
                out.append(f"{satellite}: no estimate for {age:.1f} s")
            out += [f"{satellite}: {role} process lost" for role in s.lost_since_s]
        return out

    def _event(self, satellite, stream, kind, subject, event, alert_id, reason) -> dict:
        estimate = stream.last_estimate
        return {"satellite": satellite, "time": estimate["time"], "t_s": estimate["t_s"],
                "session": self.sender.session,
                "sequence": self.sender.stamp(telemetry.key(satellite, "alerts")),
                "source": estimate["source"], "alert_id": alert_id, "event": event,
                "kind": kind, "sensor": subject, "severity": "WARNING",
                "status": "closed" if event == "closed" else "open", "statistic": 0.0,
                "threshold": self.gap_s, "detector": self.detector, "reason": reason}

    def _open(self, satellite, stream, kind, subject, reason, now_s) -> dict:
        alert_id = f"{satellite}-{subject}-{uuid.uuid4().hex[:12]}"
        stream.open[subject] = (alert_id, kind)
        return self._event(satellite, stream, kind, subject, "opened", alert_id, reason)

    def _close(self, satellite, stream, subject, reason) -> dict:
        alert_id, kind = stream.open.pop(subject)
        return self._event(satellite, stream, kind, subject, "closed", alert_id, reason)


def counts(counter: dict) -> str:
    """`a 1, b 2` (sorted), or `none`: how the processes log their counters."""
    return ", ".join(f"{k} {v}" for k, v in sorted(counter.items()) if v) or "none"


class RateLog:
    """Logs a process's counters every `interval_s`: the total and its rate since the last
    line."""

    def __init__(self, logger, interval_s: float, clock):
        self.logger, self.interval_s, self.clock = logger, interval_s, clock
        self._last = (clock(), 0)

    def maybe(self, total: int, text: str):
        now = self.clock()
        since, before = self._last
        if now - since < self.interval_s:
            return
        self.logger.info("samples %d (%.0f/s), %s", total, (total - before) / (now - since),
                         text)
        self._last = (now, total)

