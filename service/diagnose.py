"""The diagnosis process's logic (`fdir diagnose`, and in-process runs): the diagnosis
pipeline over a bus for every satellite (`fdir/@v1/*/estimate`).

Alerts are stored and published; exclusion commands go to the estimator (a query with one
reply) and their outcome is stored: ack, refused (with the estimator's reason) or no_reply;
then the sample's `diagnosed` watermark is published, so a lock-step satellite, which waits for
it, flies its next step with the command applied. At start it takes over the alerts a
previous diagnosis left open in the store (`resumed`), and closes, with the reason, those
whose satellite sends nothing for `resume_timeout_s`. The latency of a command is measured
from the arrival here of the sensor sample it answers to its reply. While a satellite has a
`replay` liveliness token (`fdir replay` of a recorded pass), its commands are stored and
never sent nor answered, as `fdir diagnose --from` leaves them, so the two reach the same
verdicts; the token comes and goes on the same dispatcher thread as the samples, in the
order they arrived.

Where the commands are sent (service/command_sender.py): with `command_threads=0` (the
default, for in-memory runs) in line, on the thread that fed the message, so that when the
in-memory bus's `publish` returns the commands are answered and `sent` holds them; with
`command_threads` > 0 (`fdir diagnose` over Zenoh) on that many worker threads, in order per
satellite, so that a command unanswered for `command_timeout_s` holds back its own
satellite's watermarks only: its later samples are decided meanwhile and their watermarks
published after the command's, while every other satellite's go out at once (a sample
decided while its satellite's command is unanswered does not send that command again: the
retry goes with the first sample decided after the timeout). Lock-step runs give the same
numbers either way: the satellite waits for the watermark, which follows the reply. `close`
stops the workers (what is queued gets `command_timeout_s` + 1 s to finish).

Beside the data, it watches the data's flow (health.TelemetryWatch: telemetry gaps and lost
satellite or estimator processes become operational alerts), logs the processes that appear
and go, logs its counters every `log_interval_s`, writes a health snapshot and its counters
to the store for the API's `/health` and `/metrics`, and, given `metrics`, feeds Prometheus. Both
go under its own component (service/shard.py's health_component: `diagnose`, or
`diagnose/<I>of<N>` for shard I of N), so N workers on one store do not overwrite each
other; the snapshot names its component, session and shard. `close` removes its snapshot
(a clean stop is no stale report) and keeps its counters; a killed process's snapshot stays
and ages.

Given a `shadow` (service/shadow.py), every message production is fed goes to the shadow
lane too, in the same order, after production's outputs are out; the lane's commands are
never sent and its alerts never emitted: they are counted and stored apart.

Given a `shard` (service/shard.py), it serves only the satellites its shard owns under the
current membership, and declares its shard token before anything else, so that a worker
whose share shrinks hears of the new member before that member's first message. It takes a
satellite over at the satellite's first message it serves, not at start: the alerts then open
in the store for that satellite are resumed (same ids, so another worker's alert is never
opened twice) and its operational alerts closed (the watch starts afresh); the detector and
the exclusions start fresh, and the reconciler sends the resumed alerts' exclusions again. A
satellite it no longer owns is released at once, its alerts left open for the new owner. The
open alerts of owned satellites that sent nothing for `resume_timeout_s` after the start are
closed, as without shards.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, OrderedDict

from fdir import telemetry

from .command_sender import CommandSender
from .exclusions import is_renewal
from .health import RateLog, TelemetryWatch, counts
from .logs import Throttle
from .pipeline import DiagnosisPipeline
from .shadow import Shadow
from .shard import Membership, Shard, health_component, token_key

log = logging.getLogger("fdir.diagnose")
ARRIVALS_KEPT = 100_000
REPLAY_ROLE = "replay"
"""The liveliness role `fdir replay` declares for each satellite of the file it replays."""


class DiagnoseService:
    def __init__(self, bus, store=None, pipeline: DiagnosisPipeline | None = None,
                 command_timeout_s: float = 1.0, measure_latency: bool = True,
                 resume_timeout_s: float = 60.0, gap_s: float = 3.0,
                 log_interval_s: float = 10.0, metrics=None, clock=time.monotonic,
                 shadow: Shadow | None = None, shard: Shard | None = None,
                 takeover_s: float = 3.0, command_threads: int = 0):
        self.bus = bus
        self.store = store
        self.pipeline = pipeline or DiagnosisPipeline()
        self.shadow = shadow
        self.command_timeout_s = command_timeout_s
        self.resume_timeout_s = resume_timeout_s
        self.metrics = metrics
        self.clock = clock
        self.lock = threading.Lock()
        self.command_sender = CommandSender(self._send, command_threads, command_timeout_s,
                                            drain_s=command_timeout_s + 1.0)
        self.arrivals: OrderedDict = OrderedDict()
        self.latencies_ms: list[float] = []
        self.events: list[dict] = []
        # (command, outcome) as answered: a satellite's in the order sent
        self.sent: list[tuple[dict, str]] = []
        self.replies: Counter = Counter()
        self.samples_by_satellite: Counter = Counter()
        self.watch = TelemetryWatch(self.pipeline.sender, gap_s)
        self.processes: dict[str, set] = {}  # process name -> sessions alive
        self.replaying: Counter = Counter()  # satellite -> replay tokens alive
        self._started = self._ticked = self.clock()
        self._counters_saved = 0.0
        self._rate_log = RateLog(log, log_interval_s, clock)
        self._unanswered = Throttle(log_interval_s, clock)  # a refused or unanswered command
        # what else /health should hear of (a model watcher's refusal), each a problem or None
        self.problem_sources: list = []
        if metrics is not None:
            metrics.bind(self)
        self.membership = None if shard is None else Membership(shard, takeover_s, self.clock())
        self.health_component = health_component(shard)
        self.held: set[str] = set()  # sharded: the satellites taken over and not released
        self._abandoned_closed = False
        self._handles = []
        if shard is not None:
            self._handles += [
                bus.declare_alive(token_key(shard.count, shard.index, self.session)),
                bus.watch_alive(token_key("*"), self._on_shard_token)]
        elif store is not None:
            self._take_over(store.open_alerts())
        # a shard skips the others' satellites before their messages are decoded; what it
        # takes is judged again under the lock (the members may change in between)
        accept = None if shard is None else self._serves
        self._handles += [bus.subscribe(telemetry.all_satellites("estimate"), self.on_estimate,
                                        accept)]
        self._handles += [bus.subscribe(telemetry.all_satellites(kind), self.on_message, accept)
                          for kind in self.pipeline.needs if kind != "estimate"]
        self._received = set(self.pipeline.needs) | {"estimate"}
        if measure_latency:
            self._received.add("sensors")
            self._handles.append(bus.subscribe(telemetry.all_satellites("sensors"),
                                               self._on_sensors, accept))
        self._handles += [
            bus.watch_alive(telemetry.liveliness_key("*", "*"), self._on_satellite_alive),
            bus.watch_alive(telemetry.process_liveliness_key("*", "*"), self._on_process_alive),
            bus.declare_alive(telemetry.process_liveliness_key("diagnose", self.session))]

    def _serves(self, key: str) -> bool:
        """Sharded: is the satellite of `key` this worker's under the members now?"""
        return self.membership.owns(key.split("/")[2])

    def _take_over(self, open_alerts: list[dict]):
        """Sensor alerts a previous diagnosis left open are resumed; its operational alerts
        are closed (the watch starts afresh and opens them again if they still hold)."""
        sensor = [a for a in open_alerts if a["sensor"] in telemetry.SENSORS]
        self.pipeline.resume(sensor)
        if sensor:
            log.info("taking over %d open alert(s) left by a previous diagnosis", len(sensor))
        with self.lock:
            self._emit([self.pipeline.closing_event(
                alert, "the diagnosis restarted; its telemetry watch starts afresh")
                for alert in open_alerts if alert["sensor"] not in telemetry.SENSORS])

    @property
    def session(self) -> str:
        return self.pipeline.sender.session

    def _on_sensors(self, key: str, message: dict):
        self.arrivals[(message["satellite"], message["session"], message["sequence"])] = \
            time.perf_counter()
        while len(self.arrivals) > ARRIVALS_KEPT:
            self.arrivals.popitem(last=False)

    def on_estimate(self, key: str, message: dict):
        self.on_message(key, message, estimate=True)

    def on_message(self, key: str, message: dict, estimate: bool = False):
        """An estimate, or a part of a step the detector joins (sensors, actuators)."""
        arrived = time.perf_counter()
        taken = []
        with self.lock:
            if self.membership is not None:
                satellite = key.split("/")[2]
                if not self.membership.owns(satellite):
                    return
                if satellite not in self.held:
                    taken = self._take_satellite(satellite)
            samples = self.pipeline.samples
            out = self.pipeline.feed(key, message)
            gap_events = self.watch.saw(message, self.clock()) if estimate else []
            if self.shadow is not None:
                self.shadow.saw(key, message, out, self.pipeline,
                                self.pipeline.samples > samples)
            # stored in the order they were made, as the housekeeping tick's are (`tick`)
            self._emit(taken + gap_events + out.events)
        if estimate:
            self.samples_by_satellite[message["satellite"]] += 1
        if out.diagnosed is not None:
            if out.commands and self.replaying[out.diagnosed["satellite"]] > 0:
                self._not_sent(out.commands)
                out.commands = []
            self.command_sender.submit(out.diagnosed["satellite"], out.commands,
                                       lambda: self._diagnosed(out.diagnosed, arrived))
        if self.shadow is not None and self.shadow.pending:
            with self.lock:
                self.shadow.drain(self.pipeline)
        if self.store is not None and self.clock() - self._counters_saved > 1.0:
            self.save_counters()

    def _on_satellite_alive(self, key: str, alive: bool):
        parts = key.split("/")
        satellite, role = parts[2], parts[4]
        log.info("%s %s %s", satellite, role, "alive" if alive else "gone")
        if role == REPLAY_ROLE:
            with self.lock:
                self.replaying[satellite] = max(0, self.replaying[satellite] + (1 if alive else -1))
            return
        if alive and role == "estimator":
            # declared now, before its samples: declared on a fleet's first samples, the
            # publishers held them back by seconds
            self.bus.prepare([telemetry.key(satellite, kind) for kind in ("diagnosed", "alerts")])
            self.bus.expect([telemetry.key(satellite, kind) for kind in self._received])
        with self.lock:
            self._emit(self.watch.liveliness(satellite, role, alive, self.clock()))

    def _take_satellite(self, satellite: str) -> list[dict]:
        """Under the lock, sharded: serve `satellite` from now on; the closing events of the
        operational alerts left open for it."""
        self.held.add(satellite)
        rows = [] if self.store is None else \
            self.store.alerts(satellite=satellite, status="open", limit=1_000_000)[0]
        sensor = [a for a in rows if a["sensor"] in telemetry.SENSORS]
        self.pipeline.resume(sensor)
        log.info("shard %s takes %s over (members %s; %d open alert(s) resumed)",
                 self.membership.shard, satellite, _listed(self.membership.members),
                 len(sensor))
        reason = (f"diagnosis shard {self.membership.shard} took the satellite over; its "
                  "telemetry watch starts afresh")
        return [self.pipeline.closing_event(alert, reason) for alert in rows
                if alert["sensor"] not in telemetry.SENSORS]

    def _on_shard_token(self, key: str, alive: bool):
        count = key.split("/")[-3]
        if count != str(self.membership.shard.count):
            if alive:
                log.warning("a diagnosis runs as one of %s shards (token %s) beside this one "
                            "of %d: give every worker the same N, or satellites are served "
                            "twice or missed", count, key, self.membership.shard.count)
            return
        now = self.clock()
        with self.lock:
            self.membership.token(key, alive, now)
            self._update_membership(now)

    def _update_membership(self, now: float):
        """Under the lock: apply a change of members; release what is no longer owned."""
        change = self.membership.update(now)
        if change is None:
            return
        before, after = change
        released = sorted(s for s in self.held if not self.membership.owns(s))
        for satellite in released:
            self.held.discard(satellite)
            self.pipeline.forget(satellite)
            self.watch.forget(satellite)
        log.info("shard %s: members %s (were %s)%s", self.membership.shard, _listed(after),
                 _listed(before), f"; released {', '.join(released)}" if released else "")

    def _abandoned(self) -> list[dict]:
        """Under the lock, sharded, once `resume_timeout_s` after the start: the closing
        events of the alerts open for owned satellites that sent nothing since."""
        self._abandoned_closed = True
        if self.store is None:
            return []
        return [self.pipeline.closing_event(
                    alert, f"no estimate from {alert['satellite']} within "
                           f"{self.resume_timeout_s:g} s of the diagnosis restarting")
                for alert in self.store.open_alerts()
                if alert["satellite"] not in self.held
                and self.membership.owns(alert["satellite"])]

    def _on_process_alive(self, key: str, alive: bool):
        name, session = key.split("/")[3:5]
        sessions = self.processes.setdefault(name, set())
        (sessions.add if alive else sessions.discard)(session)
        if session != self.session:
            log.info("process %s (session %s) %s", name, session, "alive" if alive else "gone")

    def _emit(self, events: list[dict]):
        """Under the lock: store, publish and log `events`. Every thread emits while holding
        the lock that made its events, so the store gets them in the order they were made:
        a gap the housekeeping tick opened, emitted after the lock, reached the store after
        the reading thread's closing of it, and stayed open there (a 5 s SIGSTOP did it)."""
        for event in events:
            self.events.append(event)
            if self.store is not None:
                self.store.record_event(event)
            self.bus.publish(telemetry.key(event["satellite"], "alerts"), event)
            (log.warning if event["event"] == "opened" else log.info)(
                "alert %s %s %s %s %s: %s", event["alert_id"], event["event"],
                event.get("kind", "sensor"), event["sensor"], event["severity"],
                event["reason"])
            if self.metrics is not None:
                self.metrics.alert_events.labels(event.get("kind", "sensor"), event["event"],
                                                 event["severity"]).inc()

    def _diagnosed(self, diagnosed: dict, arrived: float):
        """The watermark of a sample decided, once its commands are answered."""
        self.bus.publish(telemetry.key(diagnosed["satellite"], "diagnosed"), diagnosed)
        if self.metrics is not None:
            self.metrics.decision_latency.observe(time.perf_counter() - arrived)

    def _not_sent(self, commands: list[dict]):
        """Commands decided on replayed telemetry: stored, never sent nor answered, as
        `fdir diagnose --from` leaves them (the estimates are a recording; no estimator
        can apply them, and one asked again and again would only add commands)."""
        for command in commands:
            if self.store is not None:
                self.store.record_command(command, sent=False)
            with self.lock:
                self.replies["not_sent"] += 1
                self.sent.append((command, "not_sent"))
            if self.metrics is not None:
                self.metrics.commands.labels(command["action"], "not_sent").inc()
            log.info("command %s %s %s: not sent (replayed telemetry)", command["action"],
                     command["satellite"], command["sensor"])

    def _send(self, command: dict):
        """One command: the query, then its reply (or its absence) processed."""
        key = telemetry.key(command["satellite"], "command/exclude")
        try:
            if self.store is not None:
                self.store.record_command(command)
            asked = time.monotonic()
            reply = self.bus.request(key, command, self.command_timeout_s)
            waited_s = time.monotonic() - asked
        except Exception:
            # taken as unanswered, so that the reconciler sends it again: otherwise it would
            # wait for an answer that never comes, and the sensor would stay as it is
            with self.lock:
                self.pipeline.on_reply(command, None)
            raise
        status = "no_reply" if reply is None else reply["status"]
        if reply is not None:
            reason = reply["reason"]
        elif waited_s < 0.5 * self.command_timeout_s:  # the query ended with nobody to ask
            reason = f"no estimator answers {key} (none running for this satellite?)"
        else:
            reason = f"no reply within {self.command_timeout_s:g} s"
        source = command["source"]
        arrived = self.arrivals.get((command["satellite"], source["session"], source["sequence"]))
        latency = (time.perf_counter() - arrived) * 1e3 if arrived is not None else None
        with self.lock:  # the sender's threads and the reading thread share these
            self.pipeline.on_reply(command, reply)
            self.replies[status] += 1
            self.sent.append((command, status))
            if latency is not None and status == "ack":
                self.latencies_ms.append(latency)
        if self.metrics is not None:
            self.metrics.commands.labels(command["action"], status).inc()
            if latency is not None and status == "ack":
                self.metrics.command_latency.observe(latency / 1e3)
        if self.store is not None:
            self.store.record_reply(command["command_id"], status, reason, latency)
        if status == "ack":
            log.log(logging.DEBUG if is_renewal(command) else logging.INFO,
                    "command %s %s %s: ack (%s)", command["action"], command["satellite"],
                    command["sensor"], reason)
            return
        with self.lock:
            held = self._unanswered((command["action"], command["satellite"], command["sensor"],
                                     status))
        if held is not None:
            log.warning("command %s %s %s: %s (%s)%s", command["action"], command["satellite"],
                        command["sensor"], status, reason,
                        f"; {held} more since the last line" if held else "")

    def tick(self):
        """Housekeeping, from the process's main loop: the telemetry watch's alerts, closing
        the resumed alerts of satellites that did not come back, the counters (saved, and
        logged every `log_interval_s`) and the health snapshot."""
        now = self.clock()
        stall_s, self._ticked = now - self._ticked, now
        with self.lock:
            if self.membership is not None:
                self._update_membership(now)
            events = (self.watch.stalled(stall_s, now) if stall_s >= self.watch.gap_s else [])
            events += self.watch.check(now)
            if (self.membership is not None and not self._abandoned_closed
                    and now - self._started > self.resume_timeout_s):
                events += self._abandoned()
            if self.membership is None and now - self._started > self.resume_timeout_s:
                events += [e for sat in list(self.pipeline.satellites)
                           for e in self.pipeline.close_unresumed(
                               sat, f"no estimate from {sat} within {self.resume_timeout_s:g} "
                                    "s of the diagnosis restarting")]
            self._emit(events)
        self.log_counters()
        if self.store is not None:
            self.save_counters()
            self.store.write_health(self.health_component, self.health(now))

    def log_counters(self):
        dropped = Counter(dict(self.pipeline.dropped)) + Counter(dict(self.bus.dropped))
        self._rate_log.maybe(self.pipeline.samples, "dropped {}, commands {}, alerts open {}".format(
            counts(dropped), counts(dict(self.replies)),
            # snapshots: the dispatcher thread adds satellites while this (main) thread counts
            sum(len(s.machine.open) for s in list(self.pipeline.satellites.values()))
            + sum(len(s.open) for s in list(self.watch.streams.values()))))

    def health(self, now: float | None = None) -> dict:
        """What `/health` reports of this process: ok, or degraded with the problems."""
        now = self.clock() if now is None else now
        with self.lock:
            problems = self.watch.problems(now)
            problems += [p for p in (source() for source in self.problem_sources) if p]
            satellites = self.watch.snapshot(now)
            shadow = None if self.shadow is None else self.shadow.label
            shard = None if self.membership is None else {
                "shard": str(self.membership.shard),
                "members": sorted(self.membership.members), "satellites": sorted(self.held)}
        wall_s = time.time()
        for satellite in satellites.values():
            satellite["last_sample_unix_s"] = round(wall_s - satellite["last_sample_age_s"], 3)
        return {"status": "degraded" if problems else "ok", "problems": problems,
                "component": self.health_component, "session": self.session,
                "model_version": self.pipeline.model_version, "shadow_version": shadow,
                "shard": shard,
                "satellites": satellites,
                "processes": {name: {"alive": bool(sessions)}
                              for name, sessions in sorted(self.processes.items())},
                "counters": self.counters()}

    def counters(self) -> dict:
        # copies first (one C call each): the sender's and the bus's threads add keys
        out = {"samples": self.pipeline.samples}
        out.update({f"dropped_{k}": v for k, v in dict(self.pipeline.dropped).items()})
        out.update({f"dropped_{k}": v for k, v in dict(self.bus.dropped).items()})
        out.update({f"commands_{k}": v for k, v in dict(self.replies).items()})
        return out

    def save_counters(self):
        self._counters_saved = self.clock()
        self.store.set_counters(self.counters(), self.health_component)
        if self.shadow is not None:
            self.shadow.flush(self.lock)

    def shadow_start(self, factory, label: str) -> dict:
        """Under the lock (the shadow's watcher): shadow `label` from the next message on."""
        return self.shadow.start(factory, label, self.pipeline)

    def shadow_stop(self) -> str | None:
        """Under the lock (the shadow's watcher): stop the shadow lane."""
        return self.shadow.stop(self.pipeline)

    def close(self):
        for handle in self._handles:
            handle.close()
        self.command_sender.close()
        if self.shadow is not None:
            with self.lock:
                self.shadow.stop(self.pipeline)
        if self.store is not None:
            self.save_counters()
            self.store.remove_health(self.health_component, self.session)


def _listed(members) -> str:
    return "{" + ", ".join(map(str, sorted(members))) + "}"
