"""The diagnosis process's logic (`fdir diagnose`, and in-process runs): the diagnosis
pipeline over a bus for every satellite (`fdir/@v1/*/estimate`).

Alerts are stored and published; exclusion commands go to the estimator (a query with one
reply) and their outcome is stored: ack, refused (with the estimator's reason) or no_reply;
then the sample's `diagnosed` watermark is published. At start it takes over the alerts a
previous diagnosis left open in the store (`resumed`), and closes, with the reason, those
whose satellite sends nothing for `resume_timeout_s`. The latency of a command is measured
from the arrival here of the sensor sample it answers to its reply.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, OrderedDict

from fdir import telemetry

from .pipeline import DiagnosisPipeline

log = logging.getLogger("fdir.diagnose")
ARRIVALS_KEPT = 100_000


class DiagnoseService:
    def __init__(self, bus, store=None, pipeline: DiagnosisPipeline | None = None,
                 command_timeout_s: float = 1.0, measure_latency: bool = True,
                 resume_timeout_s: float = 60.0):
        self.bus = bus
        self.store = store
        self.pipeline = pipeline or DiagnosisPipeline()
        self.command_timeout_s = command_timeout_s
        self.resume_timeout_s = resume_timeout_s
        self.lock = threading.Lock()
        self.arrivals: OrderedDict = OrderedDict()
        self.latencies_ms: list[float] = []
        self.events: list[dict] = []
        self.sent: list[tuple[dict, str]] = []  # (command, outcome), in the order sent
        self.replies: Counter = Counter()
        self._started = time.monotonic()
        self._counters_saved = 0.0
        if store is not None:
            resumed = store.open_alerts()
            self.pipeline.resume(resumed)
            if resumed:
                log.info("taking over %d open alert(s) left by a previous diagnosis",
                         len(resumed))
        self._handles = [bus.subscribe(telemetry.all_satellites("estimate"), self.on_estimate)]
        if measure_latency:
            self._handles.append(bus.subscribe(telemetry.all_satellites("sensors"),
                                               self._on_sensors))
        self._handles.append(bus.declare_alive(
            telemetry.process_liveliness_key("diagnose", self.pipeline.sender.session)))

    @property
    def session(self) -> str:
        return self.pipeline.sender.session

    def _on_sensors(self, key: str, message: dict):
        self.arrivals[(message["satellite"], message["session"], message["sequence"])] = \
            time.perf_counter()
        while len(self.arrivals) > ARRIVALS_KEPT:
            self.arrivals.popitem(last=False)

    def on_estimate(self, key: str, message: dict):
        with self.lock:
            out = self.pipeline.feed(key, message)
        self._emit(out.events)
        for command in out.commands:
            self._send(command)
        if out.diagnosed is not None:
            self.bus.publish(telemetry.key(out.diagnosed["satellite"], "diagnosed"),
                             out.diagnosed)
        if self.store is not None and time.monotonic() - self._counters_saved > 1.0:
            self.save_counters()

    def _emit(self, events: list[dict]):
        for event in events:
            self.events.append(event)
            if self.store is not None:
                self.store.record_event(event)
            self.bus.publish(telemetry.key(event["satellite"], "alerts"), event)
            log.info("alert %s %s %s %s: %s", event["alert_id"], event["event"],
                     event["sensor"], event["severity"], event["reason"])

    def _send(self, command: dict):
        if self.store is not None:
            self.store.record_command(command)
        reply = self.bus.request(telemetry.key(command["satellite"], "command/exclude"),
                                 command, self.command_timeout_s)
        with self.lock:
            self.pipeline.on_reply(command, reply)
        status = "no_reply" if reply is None else reply["status"]
        reason = (f"no reply within {self.command_timeout_s:g} s" if reply is None
                  else reply["reason"])
        self.replies[status] += 1
        self.sent.append((command, status))
        source = command["source"]
        arrived = self.arrivals.get((command["satellite"], source["session"], source["sequence"]))
        latency = (time.perf_counter() - arrived) * 1e3 if arrived is not None else None
        if latency is not None and status == "ack":
            self.latencies_ms.append(latency)
        if self.store is not None:
            self.store.record_reply(command["command_id"], status, reason, latency)
        (log.info if status == "ack" else log.warning)(
            "command %s %s %s: %s (%s)", command["action"], command["satellite"],
            command["sensor"], status, reason)

    def tick(self):
        """Housekeeping, from the process's main loop: close the resumed alerts of satellites
        that did not come back, save the counters."""
        if time.monotonic() - self._started > self.resume_timeout_s:
            with self.lock:
                events = [e for sat in list(self.pipeline.satellites)
                          for e in self.pipeline.close_unresumed(
                              sat, f"no estimate from {sat} within {self.resume_timeout_s:g} s"
                                   " of the diagnosis restarting")]
            self._emit(events)
        if self.store is not None:
            self.save_counters()

    def counters(self) -> dict:
        out = {"samples": self.pipeline.samples}
        out.update({f"dropped_{k}": v for k, v in self.pipeline.dropped.items()})
        out.update({f"dropped_{k}": v for k, v in self.bus.dropped.items()})
        out.update({f"commands_{k}": v for k, v in self.replies.items()})
        return out

    def save_counters(self):
        self._counters_saved = time.monotonic()
        self.store.set_counters(self.counters())

    def close(self):
        for handle in self._handles:
            handle.close()
        if self.store is not None:
            self.save_counters()
