"""`fdir diagnose`: the diagnosis pipeline over Zenoh for every satellite
(`fdir/@v1/*/...`): alerts are stored and published, exclusion and restore commands go to
the estimator's queryable and their replies are stored, with the latency from the sensor
sample that triggered them (its arrival here) to the reply."""

from __future__ import annotations

import json
import queue
import threading
import time
import uuid
from collections import OrderedDict
from datetime import datetime, timedelta, timezone

import zenoh

from fdir.simulator import telemetry

from .pipeline import DiagnosisPipeline
from .store import AlertStore
from .workers import serve


def _utc(moment: datetime) -> str:
    return moment.isoformat().replace("+00:00", "Z")


class DiagnoseNode:
    def __init__(self, session: zenoh.Session, store: AlertStore,
                 pipeline: DiagnosisPipeline | None = None, command_expiry_s: float = 3600.0,
                 command_timeout_s: float = 5.0):
        self.session = session
        self.store = store
        self.pipeline = pipeline or DiagnosisPipeline()
        self.command_expiry_s = command_expiry_s
        self.command_timeout_s = command_timeout_s
        self.arrivals: OrderedDict = OrderedDict()
        self.latencies_ms: list[float] = []
        self.replies: list[dict] = []
        self._inbox: queue.Queue = queue.Queue()
        self._outbox: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._alert_pubs: dict = {}
        self.token = session.liveliness().declare_token(f"fdir/@{telemetry.VERSION}/alive/diagnose")
        self._counters_saved = 0.0
        self._workers = [
            threading.Thread(target=serve, args=(self._inbox, self._stop, self.process,
                                                 self._count_error), daemon=True, name="diagnose"),
            threading.Thread(target=serve, args=(self._outbox, self._stop, self.send,
                                                 self._count_error), daemon=True, name="commands")]
        for w in self._workers:
            w.start()
        self._subs = [
            session.declare_subscriber(telemetry.all_satellites("estimate"),
                                       lambda s: self._inbox.put((str(s.key_expr),
                                                                  s.payload.to_bytes()))),
            session.declare_subscriber(telemetry.all_satellites("sensors"), self._on_sensors),
        ]

    def _on_sensors(self, sample: zenoh.Sample):
        parsed = telemetry.parse_key(str(sample.key_expr))
        if parsed is None:
            return
        try:
            sequence = int(json.loads(sample.payload.to_bytes())["sequence"])
        except (ValueError, KeyError, TypeError, RecursionError):
            return  # the estimator counts and drops it; here it only lacks a timestamp
        self.arrivals[(parsed[0], sequence)] = time.perf_counter()
        while len(self.arrivals) > 100_000:
            self.arrivals.popitem(last=False)

    def drained(self) -> bool:
        return self._inbox.unfinished_tasks == 0 and self._outbox.unfinished_tasks == 0

    def _count_error(self, exc: Exception):
        self.pipeline.dropped["internal_error"] += 1

    def save_counters(self):
        self._counters_saved = time.monotonic()
        counters = {"samples": self.pipeline.samples}
        counters.update({f"dropped_{k}": v for k, v in self.pipeline.dropped.items()})
        self.store.set_counters(counters)

    def process(self, key: str, payload: bytes):
        out = self.pipeline.feed(key, payload)
        if time.monotonic() - self._counters_saved > 1.0:
            self.save_counters()
        for event in out.events:
            self.store.record_event(event)
            sat = event["satellite"]
            if sat not in self._alert_pubs:
                self._alert_pubs[sat] = self.session.declare_publisher(telemetry.key(sat, "alerts"), congestion_control=zenoh.CongestionControl.BLOCK)
            self._alert_pubs[sat].put(telemetry.encode(event))
        now = datetime.now(timezone.utc)
        for c in out.commands:
            command = {"command_id": str(uuid.uuid4()), "satellite": c["satellite"],
                       "sensor": c["sensor"], "action": c["action"], "reason": c["reason"],
                       "alert_id": c["alert_id"], "model_version": c["model_version"],
                       "issued_at": _utc(now),
                       "expires_at": _utc(now + timedelta(seconds=self.command_expiry_s))}
            self.store.record_command(command)
            self._outbox.put((command, c["sequence"]))

    def send(self, command: dict, sequence: int):
        key = telemetry.key(command["satellite"], "command/exclude")
        status, reason = "refused", "no reply from the estimator"
        try:
            replies = self.session.get(key, payload=telemetry.encode(command),
                                       timeout=self.command_timeout_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                answer = telemetry.decode("command/reply", reply.ok.payload.to_bytes())
                status, reason = answer["status"], answer["reason"]
                break
        except (zenoh.ZError, telemetry.DecodeError) as exc:
            reason = f"reply unusable: {exc}"
        arrived = self.arrivals.get((command["satellite"], sequence))
        latency = (time.perf_counter() - arrived) * 1e3 if arrived is not None else None
        if latency is not None and status == "ack":
            self.latencies_ms.append(latency)
        self.store.record_reply(command["command_id"], status, reason, latency)
        self.replies.append({"command_id": command["command_id"], "status": status,
                             "reason": reason, "latency_ms": latency})

    def close(self):
        self._stop.set()
        for w in self._workers:
            w.join(timeout=2)
        for s in self._subs:
            s.undeclare()
        self.save_counters()
        self.token.undeclare()
