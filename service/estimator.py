"""The estimator process's logic (`fdir estimator`, and in-process runs): the flight software
of one satellite or of a fleet behind a bus.

It takes every satellite's sensors; for the satellites it has a scenario for, it runs the
flight software on each sample and publishes the estimate and the actuator commands, both
naming the sample (`source`). Samples are taken by session and sequence (fdir.streams); a
repeat of the newest sample (a lock-step satellite asking again) gets the same estimate and
commands again; a new satellite session starts the flight software afresh (the pass began
again); a first sample later than the pass's first (this estimator started mid-pass) starts
the filter from TRIAD, and so does a filter whose estimate has become NaN or infinite
(simulator/flight_software.py), with a warning and the `filter_restarts` count.

The estimator is the single source of truth about exclusions: every estimate lists them with
their leases. Exclusion commands arrive on `fdir/@v1/<sat>/command/exclude` and always get a
reply, ack or refused with the reason; they are idempotent by command id. An exclusion is a
lease until the command's `expires_at` in message time (the samples' `time`, not the wall
clock): a later exclude of the same sensor renews it, and when it is not renewed it lapses
before the first sample at or past it. Refused: a command that has expired, one issued for
an earlier satellite session, a restore of a sensor that is not excluded, and an exclusion
that would leave fewer than two valid reference vectors at the latest sample (the sun sensor
has none in eclipse). For the same reason an exclusion is lifted before a sample whose valid
sensors, minus the excluded ones, would give fewer than two.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, OrderedDict

from fdir import telemetry
from fdir.simulator.environment import BLOCK_STEPS
from fdir.simulator.satellite import FlightSoftware
from fdir.streams import DUPLICATE, StreamGuard

from .exclusions import is_renewal, posix
from .health import RateLog, counts
from .messages import actuators_message, estimate_message, sample_array

log = logging.getLogger("fdir.estimator")
REPLIES_KEPT = 10_000


class _Onboard:
    """The estimator's state for one satellite."""

    def __init__(self, scenario, recovery: str, buffer_steps: int, environment=None,
                 lookahead_steps: int = BLOCK_STEPS // 2):
        self.scenario = scenario
        self.lookahead_steps = lookahead_steps
        self.recovery = recovery
        self.buffer_steps = buffer_steps
        self.fsw = FlightSoftware(scenario, environment, recovery, buffer_steps).load_kernels()
        self.guard = StreamGuard()
        self.leases: dict[str, tuple[float, str]] = {}  # sensor -> (POSIX s, ISO text)
        self.now: float | None = None
        self.time: str | None = None
        self.source: dict | None = None
        self.last: tuple[dict, dict] | None = None

    def restart(self):
        self.fsw = FlightSoftware(self.scenario, self.fsw.env, self.recovery,
                                  self.buffer_steps).load_kernels()
        self.leases.clear()
        self.last = None


class EstimatorService:
    def __init__(self, bus, scenarios: list, recovery: str = "ignore", buffer_steps: int = 30,
                 sender: telemetry.Sender | None = None, observer=None,
                 environments: dict | None = None, log_interval_s: float = 10.0):
        """`observer(satellite, step, flight_software)` is called after each step's estimate is
        made, before it is published (in-process runs record with it). `environments` may
        give a satellite's on-board environment tables (an in-process run shares the plant's,
        which are the same: both fly the uplinked element set)."""
        self.bus = bus
        self.sender = sender or telemetry.Sender()
        self.observer = observer
        environments = environments or {}
        # a fleet's boards compute their next environment block at staggered steps, not all
        # on the same sample
        lead = BLOCK_STEPS // 2
        self.boards = {s.satellite_id: _Onboard(s, recovery, buffer_steps,
                                                environments.get(s.satellite_id),
                                                lead + i * lead // len(scenarios))
                       for i, s in enumerate(scenarios)}
        self.lock = threading.Lock()
        self.replies: OrderedDict = OrderedDict()
        self.dropped: Counter = Counter()
        self.events: Counter = Counter()
        self.processed = 0
        self._rate_log = RateLog(log, log_interval_s, time.monotonic)
        bus.prepare([telemetry.key(sat, kind) for sat in self.boards
                     for kind in ("estimate", "actuators")])
        bus.expect([telemetry.key(sat, kind) for sat in self.boards
                    for kind in ("sensors", "command/exclude")])
        self._handles = [bus.declare_alive(telemetry.liveliness_key(sat, "estimator"))
                         for sat in self.boards]
        self._handles += [
            bus.subscribe(telemetry.all_satellites("sensors"), self.on_sensors),
            bus.serve(telemetry.all_satellites("command/exclude"), self.on_command)]

    def log_counters(self):
        """Every `log_interval_s` (called from the process's main loop): samples taken and
        what was dropped, by reason."""
        self._rate_log.maybe(self.processed, "dropped {}, bus dropped {}, {}".format(
            counts(self.dropped), counts(self.bus.dropped), counts(self.events)))

    def fsw(self, satellite: str) -> FlightSoftware:
        return self.boards[satellite].fsw

    def on_sensors(self, key: str, message: dict):
        parsed = telemetry.parse_key(key)
        board = self.boards.get(parsed[0]) if parsed else None
        if board is None:
            self.dropped["unknown_satellite"] += 1
            return
        satellite = parsed[0]
        if message["satellite"] != satellite:
            self.dropped["key_mismatch"] += 1
            return
        with self.lock:
            reason = board.guard.check(message["session"], message["sequence"], message["t_s"])
            if reason is not None:
                self.dropped[reason] += 1
                if reason != DUPLICATE or board.last is None:
                    return
                estimate, actuators = board.last  # asked again: answer again
            else:
                estimate, actuators = self._step(satellite, board, message)
        self.bus.publish(telemetry.key(satellite, "estimate"), estimate)
        self.bus.publish(telemetry.key(satellite, "actuators"), actuators)

    def _step(self, satellite: str, board: _Onboard, message: dict) -> tuple[dict, dict]:
        source = {"session": message["session"], "sequence": message["sequence"]}
        if board.source is not None and board.source["session"] != source["session"]:
            log.info("%s: new satellite session %s: the flight software starts again",
                     satellite, source["session"])
            self.events["satellite_sessions"] += 1
            board.restart()
        fsw = board.fsw
        k = int(round(message["t_s"] / fsw.step_s))
        sample = sample_array(message)
        if board.source is None or board.last is None:
            if k > 0 and fsw.start_mid_pass(k, sample):
                log.info("%s: started mid-pass at step %d from TRIAD", satellite, k)
                self.events["started_mid_pass"] += 1
        board.source, board.now, board.time = source, posix(message["time"]), message["time"]
        for sensor, (until, text) in list(board.leases.items()):
            if until <= board.now:
                fsw.set_excluded(sensor, False, rerun=False)
                del board.leases[sensor]
                self.events["leases_lapsed"] += 1
                log.warning("%s: the exclusion of %s lapsed at %s (not renewed)", satellite,
                            sensor, text)
        for sensor in fsw.lift_for_observability(sample):
            board.leases.pop(sensor, None)
            self.events["lifted_for_observability"] += 1
            log.warning("%s: %s back in, or the attitude would be unobservable", satellite,
                        sensor)
        restarts = fsw.state.misc[3]
        fsw.step(k, sample)
        if fsw.state.misc[3] != restarts:
            self.events["filter_restarts"] += 1
            log.warning("%s: the filter's estimate was lost (not finite) at step %d; it "
                        "starts again from this sample", satellite, k)
        fsw.env.prefetch(k + board.lookahead_steps)
        if self.observer is not None:
            self.observer(satellite, k, fsw)
        s, o = fsw.state, fsw.out
        estimate_key = telemetry.key(satellite, "estimate")
        actuators_key = telemetry.key(satellite, "actuators")
        head = {"satellite": satellite, "time": message["time"], "t_s": message["t_s"],
                "session": self.sender.session}
        estimate = estimate_message(
            {**head, "sequence": self.sender.stamp(estimate_key)}, source, s.x, s.p.diagonal(),
            o.innovation, o.innovation_cov, o.valid, o.applied, s.excluded, s.misc[1],
            {sensor: text for sensor, (_, text) in board.leases.items()})
        actuators = actuators_message({**head, "sequence": self.sender.stamp(actuators_key)},
                                      source, s.wheel_cmd, s.dipole_cmd)
        board.last = (estimate, actuators)
        self.processed += 1
        return estimate, actuators

    def _reply(self, command_id: str, status: str, reason: str,
               board: _Onboard | None = None) -> dict:
        return {"command_id": command_id, "session": self.sender.session, "status": status,
                "reason": reason, "excluded": board.fsw.excluded() if board else [],
                "leases": {s: text for s, (_, text) in board.leases.items()} if board else {},
                "recovery": board.recovery if board else ""}

    def on_command(self, key: str, command: dict | None, error: str | None = None) -> dict:
        """The reply to one exclusion command."""
        if command is None:
            return self._reply("", "refused", f"malformed command ({error})")
        cid = command["command_id"]
        with self.lock:
            if cid in self.replies:
                return self.replies[cid]
            reply = self._answer(key, command)
            self.replies[cid] = reply
            while len(self.replies) > REPLIES_KEPT:
                self.replies.popitem(last=False)
        routine = reply["status"] == "ack" and is_renewal(command)
        log.log(logging.DEBUG if routine else logging.INFO, "command %s %s %s: %s (%s)",
                command["action"], command["satellite"], command["sensor"], reply["status"],
                reply["reason"])
        return reply

    def _answer(self, key: str, command: dict) -> dict:
        cid, satellite, sensor = command["command_id"], command["satellite"], command["sensor"]
        parsed = telemetry.parse_key(key)
        if parsed is None or parsed[0] != satellite:
            return self._reply(cid, "refused", "key and payload satellite differ")
        board = self.boards.get(satellite)
        if board is None:
            return self._reply(cid, "refused", f"no flight software for {satellite}")
        if board.now is None:
            return self._reply(cid, "refused", f"no sample from {satellite} yet", board)
        expires = posix(command["expires_at"])
        if expires <= board.now:
            return self._reply(cid, "refused", f"expired at {command['expires_at']}, before "
                                               f"it arrived (message time {board.time})", board)
        if command["source"]["session"] != board.source["session"]:
            return self._reply(cid, "refused", "issued for an earlier satellite session", board)
        fsw = board.fsw
        excluded = sensor in fsw.excluded()
        if command["action"] == "exclude":
            if excluded:
                until = max(board.leases.get(sensor, (expires, ""))[0], expires)
                text = command["expires_at"] if until == expires else board.leases[sensor][1]
                board.leases[sensor] = (until, text)
                return self._reply(cid, "ack", f"{sensor} lease renewed to {text}", board)
            ok, why = fsw.observable_without(sensor)
            if not ok:
                return self._reply(cid, "refused", why, board)
            reset = fsw.set_excluded(sensor, True)
            board.leases[sensor] = (expires, command["expires_at"])
            return self._reply(cid, "ack", f"{sensor} excluded until {command['expires_at']}"
                               + (", EKF reset" if reset else ""), board)
        if not excluded:
            return self._reply(cid, "refused", f"{sensor} is not excluded", board)
        reset = fsw.set_excluded(sensor, False)
        board.leases.pop(sensor, None)
        return self._reply(cid, "ack", f"{sensor} restored" + (", EKF reset" if reset else ""),
                           board)

    def close(self):
        for handle in self._handles:
            handle.close()
