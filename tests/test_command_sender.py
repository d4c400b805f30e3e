"""The diagnosis's exclusion commands sent off the thread that reads the samples
(service/command_sender.py), over real Zenoh sessions through a router on a free loopback
port: a command its estimator leaves unanswered holds back its own satellite's watermarks
until its timeout is recorded, while another satellite's samples are decided and their
watermarks published; a satellite's commands go out one at a time in the order decided, and
its watermarks in order, each after the replies of the commands decided up to it; closing
drains what is queued and leaves no thread behind. The estimators here are raw Zenoh
queryables that hold a query unanswered or answer it from a timer, so that Zenoh's thread is
never blocked and overlapping queries would be seen overlapping."""

from __future__ import annotations

import logging
import threading
import time

from fdir import telemetry
from fdir.service.diagnose import DiagnoseService
from fdir.service.logs import Throttle
from fdir.service.pipeline import DiagnosisPipeline
from fdir.service.store import AlertStore

from cli_helpers import fdir, one_line_error
from shard_helpers import estimate
from zenoh_helpers import buses, until, wait_alive

TIMEOUT_S = 4.0
THREADS = 4


class Queries:
    """A satellite's `command/exclude` queryable standing in for its estimator: each query
    is recorded as it arrives, then held unanswered (reply_after_s None) or acknowledged
    `reply_after_s` later from a timer thread."""

    def __init__(self, session, satellite: str, reply_after_s: float | None = None):
        self.reply_after_s = reply_after_s
        self.arrived: list[tuple[float, dict]] = []  # (perf_counter s, command)
        self.replying: list[float] = []  # perf_counter s just before each reply went out
        self._held, self._timers = [], []
        self._lock = threading.Lock()
        self._queryable = session.declare_queryable(
            telemetry.key(satellite, "command/exclude"), self._on_query)

    def _on_query(self, query):
        command = telemetry.decode("command/exclude", query.payload.to_bytes())
        with self._lock:
            self.arrived.append((time.perf_counter(), command))
            if self.reply_after_s is None:
                self._held.append(query)  # kept, so that the query stays open until its timeout
                return
            timer = threading.Timer(self.reply_after_s, self._reply, (query, command))
            self._timers.append(timer)
        timer.start()

    def _reply(self, query, command):
        with self._lock:
            self.replying.append(time.perf_counter())
        query.reply(query.key_expr, telemetry.encode(
            {"command_id": command["command_id"], "session": "test-estimator",
             "status": "ack", "reason": "test", "excluded": [], "leases": {},
             "recovery": ""}))
        query.drop()

    def close(self):
        for timer in list(self._timers):
            timer.join(10)
        self._queryable.undeclare()
        for query in self._held:
            query.drop()


class Watermarks:
    """The `diagnosed` watermarks as they arrive on `bus`, each with when it came and the
    commands `service` had processed by then (a copy of its `sent`)."""

    def __init__(self, bus, service: DiagnoseService):
        self.service = service
        self.seen: list[tuple[float, dict, list]] = []
        bus.subscribe(telemetry.all_satellites("diagnosed"), self._on_diagnosed)

    def _on_diagnosed(self, key, message):
        self.seen.append((time.perf_counter(), message, list(self.service.sent)))

    def of(self, satellite: str) -> list[tuple[float, dict, list]]:
        return [s for s in list(self.seen) if s[1]["satellite"] == satellite]


def _served(*buses_, satellites):
    """Until the diagnosis is up and every satellite's queryable is known through the router
    (its liveliness token is declared after it)."""
    ground, diag = buses_
    wait_alive(ground, telemetry.process_liveliness_key("diagnose"))
    for satellite in satellites:
        wait_alive(diag, telemetry.liveliness_key(satellite, "estimator"))


def _sender_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("commands-")]


def test_an_unanswered_command_holds_back_its_own_satellite_only(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="fdir.diagnose")
    store = AlertStore(tmp_path / "alerts.db")
    with buses(3) as (est, diag, ground):
        silent = Queries(est.session, "sat-a")
        prompt = Queries(est.session, "sat-b", reply_after_s=0.0)
        tokens = [est.declare_alive(telemetry.liveliness_key(s, "estimator"))
                  for s in ("sat-a", "sat-b")]
        diagnose = DiagnoseService(diag, store, command_timeout_s=TIMEOUT_S,
                                   measure_latency=False, command_threads=THREADS)
        marks = Watermarks(ground, diagnose)
        try:
            _served(ground, diag, satellites=("sat-a", "sat-b"))
            # sat-a's sun sensor is faulty: its alert opens at sample 1, whose command its
            # estimator never answers; sample 2 is decided while that command is pending
            for k in range(3):
                ground.publish(telemetry.key("sat-a", "estimate"),
                               estimate("sat-a", k, "est", "sat", "sun_sensor"))
            until(lambda: silent.arrived, 10, "sat-a's command at its estimator")
            asked = silent.arrived[0][0]
            for k in range(4):
                ground.publish(telemetry.key("sat-b", "estimate"),
                               estimate("sat-b", k, "est", "sat", "sun_sensor"))
            until(lambda: len(marks.of("sat-b")) == 4, 30, "sat-b's four watermarks")
            until(lambda: len(marks.of("sat-a")) == 3, 30, "sat-a's three watermarks")

            b_marks, a_marks = marks.of("sat-b"), marks.of("sat-a")
            assert [m["source"]["sequence"] for _, m, _ in b_marks] == [0, 1, 2, 3]
            assert [m["commands"] for _, m, _ in b_marks] == [0, 1, 0, 0]
            b_done, _, sent_then = b_marks[-1]
            # sat-b was decided, its command acknowledged and its watermarks published while
            # sat-a's command was still pending, well before its timeout
            assert b_done - asked < TIMEOUT_S / 2, (b_done - asked, TIMEOUT_S)
            assert [(c["satellite"], s) for c, s in sent_then] == [("sat-b", "ack")]
            assert len(prompt.arrived) == 1 and prompt.arrived[0][1]["source"]["sequence"] == 1
            # sat-a's watermark of the commanding sample, and of the one after it, came once
            # the timeout was recorded, in order
            assert [m["source"]["sequence"] for _, m, _ in a_marks] == [0, 1, 2]
            assert [m["commands"] for _, m, _ in a_marks] == [0, 1, 0]
            for came, _, sent in a_marks[1:]:
                assert ("sat-a", "no_reply") in [(c["satellite"], s) for c, s in sent]
                assert came - asked >= TIMEOUT_S - 0.5, came - asked
            replies = {(c["satellite"], c["source_sequence"]): (c["reply_status"],
                                                                c["reply_reason"])
                       for c in store.commands()}
            assert replies == {("sat-a", 1): ("no_reply", f"no reply within {TIMEOUT_S:g} s"),
                               ("sat-b", 1): ("ack", "test")}

            # a fourth sample sends the unanswered command again; closing lets it finish
            # (its timeout), publishes the watermark queued behind it and stops the threads
            ground.publish(telemetry.key("sat-a", "estimate"),
                           estimate("sat-a", 3, "est", "sat", "sun_sensor"))
            until(lambda: len(silent.arrived) == 2, 10, "sat-a's command sent again")
            assert silent.arrived[1][1]["command_id"] == silent.arrived[0][1]["command_id"]
            assert len(_sender_threads()) == THREADS
            closing = time.perf_counter()
            diagnose.close()
            assert time.perf_counter() - closing < TIMEOUT_S + 1.0
            assert _sender_threads() == []
            until(lambda: len(marks.of("sat-a")) == 4, 10, "the watermark drained at close")
            assert [s for c, s in diagnose.sent if c["satellite"] == "sat-a"] == \
                ["no_reply", "no_reply"]
            # the second within the log interval is held back, not logged again
            unanswered = [r.getMessage() for r in caplog.records
                          if "command exclude sat-a sun_sensor: no_reply" in r.getMessage()]
            assert len(unanswered) == 1, unanswered
        finally:
            diagnose.close()
            for token in tokens:
                token.close()
            silent.close()
            prompt.close()
    store.close()


def _faulty(k: int) -> str | None:
    """A fault moving from sensor to sensor every two samples: an alert and a command at each
    of samples 1, 2 and 4 (one failing sensor at a time, so the isolation is unambiguous)."""
    return ("sun_sensor", "magnetometer", "horizon_sensor")[k // 2] if k < 6 else None


def test_a_satellites_commands_go_one_at_a_time_in_order_and_its_watermarks_after_them():
    reply_after_s = 0.5
    messages = [estimate("sat-c", k, "est", "sat", _faulty(k)) for k in range(20)]
    # the commands as decided before any could be answered: the first is answered 0.5 s
    # after it is sent, and only an answered one is sent again (5 s of message time later)
    pipeline = DiagnosisPipeline()
    decided = [(c["source"]["sequence"], c["sensor"]) for m in messages[:6]
               for c in pipeline.feed(telemetry.key("sat-c", "estimate"), m).commands]
    assert len(decided) == 3
    with buses(3) as (est, diag, ground):
        slow = Queries(est.session, "sat-c", reply_after_s=reply_after_s)
        token = est.declare_alive(telemetry.liveliness_key("sat-c", "estimator"))
        diagnose = DiagnoseService(diag, None, command_timeout_s=TIMEOUT_S,
                                   measure_latency=False, command_threads=THREADS)
        marks = Watermarks(ground, diagnose)
        try:
            _served(ground, diag, satellites=("sat-c",))
            for message in messages:
                ground.publish(telemetry.key("sat-c", "estimate"), message)
            until(lambda: len(marks.of("sat-c")) == 20, 30, "sat-c's twenty watermarks")
        finally:
            diagnose.close()
            token.close()
            slow.close()
        commands = [(c["source"]["sequence"], c["sensor"]) for _, c in slow.arrived]
        assert [c for c in commands if c[0] < 6] == decided
        assert commands == sorted(commands, key=lambda c: (c[0], telemetry.SENSORS.index(c[1])))
        # one at a time: each query came after the reply to the one before was on its way
        for (came, _), replied in zip(slow.arrived[1:], slow.replying):
            assert came > replied
        c_marks = marks.of("sat-c")
        assert [m["source"]["sequence"] for _, m, _ in c_marks] == list(range(20))
        for _, m, sent in c_marks:
            k = m["source"]["sequence"]
            assert m["commands"] == sum(1 for s, _ in commands if s == k)
            assert sorted((c["source"]["sequence"], c["sensor"]) for c, _ in sent
                          if c["source"]["sequence"] <= k) == \
                sorted(c for c in commands if c[0] <= k), k
        assert {s for _, s in diagnose.sent} == {"ack"}


def test_fdir_diagnose_refuses_a_negative_number_of_command_threads():
    one_line_error(fdir("diagnose", "--command-threads", "-1"), "--command-threads")


def test_a_command_nobody_serves_says_so_rather_than_a_timeout(tmp_path):
    """With no estimator for the satellite, the query ends at once: the stored reason names
    the key nobody serves instead of claiming the full timeout was waited."""
    store = AlertStore(tmp_path / "alerts.db")
    with buses(2) as (diag, ground):
        diagnose = DiagnoseService(diag, store, command_timeout_s=TIMEOUT_S,
                                   measure_latency=False, command_threads=THREADS)
        marks = Watermarks(ground, diagnose)
        try:
            wait_alive(ground, telemetry.process_liveliness_key("diagnose"))
            started = time.perf_counter()
            for k in range(2):
                ground.publish(telemetry.key("sat-c", "estimate"),
                               estimate("sat-c", k, "est", "sat", "sun_sensor"))
            until(lambda: len(marks.of("sat-c")) == 2, 30, "sat-c's two watermarks")
            assert time.perf_counter() - started < TIMEOUT_S / 2
        finally:
            diagnose.close()
    ((status, reason),) = [(c["reply_status"], c["reply_reason"]) for c in store.commands()]
    store.close()
    assert status == "no_reply"
    assert reason.startswith("no estimator answers " + telemetry.key("sat-c", "command/exclude"))


def test_a_command_that_could_not_be_sent_is_sent_again(tmp_path):
    """A query that fails (here the in-memory estimator's handler raises, once) is taken as
    no reply, so the next sample sends the exclusion again instead of waiting for an answer
    to a query that never went through."""
    from fdir.service.bus import InMemoryBus

    bus = InMemoryBus()
    asked = []

    def estimator(key, command, _):
        asked.append(command["command_id"])
        if len(asked) == 1:
            raise RuntimeError("the estimator's handler failed")
        return {"command_id": command["command_id"], "session": "est", "status": "ack",
                "reason": "test", "excluded": [command["sensor"]], "leases": {},
                "recovery": ""}

    bus.serve(telemetry.key("sat-d", "command/exclude"), estimator)
    store = AlertStore(tmp_path / "alerts.db")
    diagnose = DiagnoseService(bus, store, measure_latency=False)
    try:
        for k in range(3):  # the alert opens at sample 1, whose command fails
            bus.publish(telemetry.key("sat-d", "estimate"),
                        estimate("sat-d", k, "est", "sat", "sun_sensor"))
        pending = diagnose.pipeline.satellites["sat-d"].exclusions.pending["sun_sensor"]
        assert len(asked) == 2 and asked[0] == asked[1] == pending.command["command_id"]
        assert [(c["reply_status"]) for c in store.commands()] == ["ack"]
        assert pending.status == "ack"
    finally:
        diagnose.close()
        store.close()


def test_the_throttle_lets_one_line_a_key_through_each_interval_and_counts_the_rest():
    now = [0.0]
    throttle = Throttle(10.0, clock=lambda: now[0])
    assert throttle("a") == 0 and throttle("b") == 0
    for t in (1.0, 2.0, 9.9):
        now[0] = t
        assert throttle("a") is None
    now[0] = 10.0
    assert throttle("a") == 3  # the three held back since its last line
    assert throttle("b") == 0
    now[0] = 15.0
    assert throttle("a") is None
