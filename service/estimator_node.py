"""`fdir estimator`: the flight software of one or more satellites behind Zenoh.

Subscribes to every satellite's sensors; for the satellites it has a scenario for, runs the
flight software on each sample and publishes the estimate and the actuator commands. Exclusion
commands arrive on the queryable `fdir/@v1/<sat>/command/exclude` and always get a reply:
ack, or refused with the reason. Commands are idempotent by command id (a repeated id gets
its first reply again), carry an expiry (refused when already expired; an exclusion lapses
when it expires), and are refused when they would leave the attitude unobservable.
"""

from __future__ import annotations

import json
import queue
import threading
from datetime import datetime, timezone

import zenoh

from fdir.simulator import telemetry
from fdir.simulator.satellite import FlightSoftware
from fdir.simulator.spacecraft import SENSORS

from .satellite_node import liveliness_key
from .workers import serve


def _utc(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


class EstimatorNode:
    def __init__(self, session: zenoh.Session, scenarios: list, recovery: str = "ignore",
                 buffer_steps: int = 30):
        self.session = session
        self.fsw = {s.satellite_id: FlightSoftware(s, recovery=recovery, buffer_steps=buffer_steps)
                    for s in scenarios}
        self.lock = threading.Lock()
        self.replies: dict[str, bytes] = {}
        self.expiries: dict[tuple[str, str], datetime] = {}
        self.dropped: dict[str, int] = {}
        self.processed = 0
        self._queue: queue.Queue = queue.Queue()
        self._publishers = {}
        for sat in self.fsw:
            self._publishers[sat] = {
                kind: session.declare_publisher(telemetry.key(sat, kind), congestion_control=zenoh.CongestionControl.BLOCK)
                for kind in ("estimate", "actuators")}
        self._last_actuators: dict[str, bytes] = {}
        self._tokens = [session.liveliness().declare_token(liveliness_key(sat, "estimator"))
                        for sat in self.fsw]
        self._stop = threading.Event()
        self._worker = threading.Thread(
            target=serve, args=(self._queue, self._stop, self.handle_sensors,
                                lambda exc: self._drop("internal_error")),
            name="estimator", daemon=True)
        self._worker.start()
        self._sub = session.declare_subscriber(
            telemetry.all_satellites("sensors"),
            lambda s: self._queue.put((str(s.key_expr), s.payload.to_bytes())))
        self._queryable = session.declare_queryable(
            telemetry.all_satellites("command/exclude"), self._on_command)

    def _drop(self, reason):
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def handle_sensors(self, key: str, payload: bytes):
        parsed = telemetry.parse_key(key)
        if parsed is None or parsed[0] not in self.fsw:
            self._drop("unknown_satellite")
            return
        try:
            message = telemetry.decode("sensors", payload)
        except telemetry.DecodeError as exc:
            self._drop(exc.reason)
            return
        sat = parsed[0]
        fsw = self.fsw[sat]
        k = message["sequence"]
        if message["satellite"] != sat:
            self._drop("key_mismatch")
            return
        if k < fsw.k:
            if k == fsw.k - 1 and sat in self._last_actuators:
                # the satellite asks again in lock-step: its command was lost on the way
                self._publishers[sat]["actuators"].put(self._last_actuators[sat])
            self._drop("duplicate" if k == fsw.k - 1 else "out_of_order")
            return
        with self.lock:
            self._expire(sat)
            fsw.step(k, telemetry.sample_array(message))
            s, o = fsw.state, fsw.out
            p_diag = s.p.diagonal().copy()
            head = telemetry.header(sat, fsw.epoch, fsw.step_s, k)
            estimate = telemetry.estimate_message(head, s.x, p_diag, o.innovation,
                                                  o.innovation_cov, o.valid, o.applied,
                                                  s.excluded, s.misc[1])
            actuators = telemetry.actuators_message(head, s.wheel_cmd, s.dipole_cmd)
            self.processed += 1
        self._last_actuators[sat] = telemetry.encode(actuators)
        self._publishers[sat]["estimate"].put(telemetry.encode(estimate))
        self._publishers[sat]["actuators"].put(self._last_actuators[sat])

    def _expire(self, sat: str):
        now = datetime.now(timezone.utc)
        fsw = self.fsw[sat]
        for (s, sensor), expiry in list(self.expiries.items()):
            if s == sat and now >= expiry:
                fsw.set_excluded(sensor, False)
                del self.expiries[(s, sensor)]

    def _on_command(self, query: zenoh.Query):
        payload = query.payload.to_bytes() if query.payload is not None else b""
        query.reply(query.key_expr, self.handle_command(str(query.key_expr), payload))

    def handle_command(self, key: str, payload: bytes) -> bytes:
        """The reply bytes to one exclusion command."""
        def reply(command_id, status, reason, sat=None):
            excluded = []
            recovery = ""
            if sat in self.fsw:
                f = self.fsw[sat]
                excluded = [n for i, n in enumerate(SENSORS) if f.state.excluded[i]]
                recovery = f.recovery
            return json.dumps({"command_id": command_id, "status": status, "reason": reason,
                               "excluded": excluded, "recovery": recovery}).encode()

        try:
            command = telemetry.decode("command/exclude", payload)
        except telemetry.DecodeError as exc:
            return reply("", "refused", f"malformed command ({exc.reason})")
        parsed = telemetry.parse_key(key)
        sat = command["satellite"]
        with self.lock:
            if command["command_id"] in self.replies:
                return self.replies[command["command_id"]]
            if parsed is None or parsed[0] != sat:
                out = reply(command["command_id"], "refused", "key and payload satellite differ")
            elif sat not in self.fsw:
                out = reply(command["command_id"], "refused", f"no flight software for {sat}")
            elif _utc(command["expires_at"]) <= datetime.now(timezone.utc):
                out = reply(command["command_id"], "refused", "expired before it arrived", sat)
            else:
                fsw = self.fsw[sat]
                sensor = command["sensor"]
                if command["action"] == "exclude":
                    if not fsw.observable_without(sensor):
                        out = reply(command["command_id"], "refused",
                                    f"excluding {sensor} would leave the attitude unobservable",
                                    sat)
                    else:
                        reset = fsw.set_excluded(sensor, True)
                        self.expiries[(sat, sensor)] = _utc(command["expires_at"])
                        out = reply(command["command_id"], "ack",
                                    f"{sensor} excluded" + (", EKF reset" if reset else ""), sat)
                else:
                    fsw.set_excluded(sensor, False)
                    self.expiries.pop((sat, sensor), None)
                    out = reply(command["command_id"], "ack", f"{sensor} restored", sat)
            self.replies[command["command_id"]] = out
        return out

    def close(self):
        self._stop.set()
        self._worker.join(timeout=2)
        self._sub.undeclare()
        self._queryable.undeclare()
        for token in self._tokens:
            token.undeclare()
