"""Sessions and sequences (fdir.streams), the in-memory bus, and the diagnosis process's
housekeeping on it: resumed alerts of a satellite that never comes back are closed with a
reason."""

import time
from datetime import datetime, timedelta, timezone

from fdir import telemetry
from fdir.service.bus import InMemoryBus, key_matches
from fdir.service.diagnose import DiagnoseService
from fdir.service.messages import utc
from fdir.service.store import AlertStore
from fdir.streams import StreamGuard

from zenoh_helpers import buses, until, wait_alive


def test_a_stream_takes_its_session_in_order_and_a_restarted_sender_anew():
    g = StreamGuard(max_sequence_gap=100, max_time_gap_s=1000.0)
    assert g.check("a", 5, 5.0) is None  # the first message is taken as it is
    assert g.check("a", 5, 5.0) == "duplicate"
    assert g.check("a", 4, 4.0) == "out_of_order"
    assert g.check("a", 500, 6.0) == "sequence_jump"
    assert g.check("a", 6, 5000.0) == "time_jump"
    assert g.check("a", 6, 4.0) == "time_back"
    assert g.check("a", 6, 4.0, time_base="new pass") is None  # a new time base may go back
    assert g.check("b", 0, 0.0, time_base="new pass") is None  # a restarted sender
    assert g.sessions_started == 2
    assert g.check("a", 7, 7.0) == "stale_session"  # the old one cannot come back
    assert g.check("c", 0, 1e6) == "time_jump"  # nor a new one far ahead
    assert g.is_newest("b", 0)


def test_key_expressions_match_as_zenoh_does():
    assert key_matches("fdir/@v1/*/estimate", "fdir/@v1/sat-1/estimate")
    assert not key_matches("fdir/@v1/*/estimate", "fdir/@v1/sat-1/command/exclude")
    assert key_matches("fdir/@v1/*/command/exclude", "fdir/@v1/sat-1/command/exclude")
    assert key_matches("fdir/@v1/**", "fdir/@v1/sat-1/command/exclude")
    assert key_matches("fdir/@v1/alive/diagnose/*", "fdir/@v1/alive/diagnose/abc")
    assert not key_matches("fdir/@v1/alive/diagnose/*", "fdir/@v1/alive/record/abc")


def test_the_in_memory_bus_delivers_depth_first_and_announces_tokens():
    bus = InMemoryBus()
    seen = []
    bus.subscribe("a/*", lambda k, m: (seen.append(("a", m["n"])),
                                        bus.publish("b/x", {"n": m["n"] + 1})))
    bus.subscribe("b/*", lambda k, m: seen.append(("b", m["n"])))
    bus.publish("a/x", {"n": 1})
    bus.publish("a/y", {"n": 10})
    assert seen == [("a", 1), ("b", 2), ("a", 10), ("b", 11)]
    alive = []
    token = bus.declare_alive("p/1")
    bus.watch_alive("p/*", lambda k, up: alive.append((k, up)))
    token.close()
    assert alive == [("p/1", True), ("p/1", False)]
    bus.serve("q/*", lambda k, m, err: {"echo": m["n"]})
    assert bus.request("q/1", {"n": 3}) == {"echo": 3}
    assert bus.request("nobody/1", {"n": 3}) is None


def test_a_subscription_takes_only_the_keys_its_filter_accepts_on_both_buses():
    """subscribe(..., accept): what the filter refuses never reaches the handler, nor is it
    decoded (a malformed message on a refused key is not counted as dropped); the rest
    arrives in order."""
    wanted = lambda key: key.split("/")[2] != "sat-b"  # noqa: E731
    message = {"satellite": "x", "session": "s", "sequence": 0}
    memory = InMemoryBus()
    got = []
    memory.subscribe("fdir/@v1/*/custom", lambda k, m: got.append(k), accept=wanted)
    for satellite in ("sat-a", "sat-b", "sat-c"):
        memory.publish(f"fdir/@v1/{satellite}/custom", message)
    assert got == ["fdir/@v1/sat-a/custom", "fdir/@v1/sat-c/custom"]
    with buses(2) as (sender, receiver):
        got = []
        receiver.subscribe(telemetry.all_satellites("sensors"), lambda k, m: got.append(k),
                           accept=wanted)
        token = receiver.declare_alive("fdir/@v1/test/alive/receiver")  # after subscribing
        wait_alive(sender, "fdir/@v1/test/alive/receiver")
        for satellite in ("sat-a", "sat-b", "sat-c"):
            sender.session.put(telemetry.key(satellite, "sensors"), b"not json")
        until(lambda: sum(receiver.dropped.values()) + len(got) >= 2, 10,
              "the accepted messages")
        token.close()
        assert got == [] and sum(receiver.dropped.values()) == 2, receiver.dropped


def test_keys_a_process_expects_arrive_once_each_on_its_wildcard_subscription():
    """bus.expect(keys) declares keys ahead (over Zenoh, for routing by id): their messages
    arrive as before, once each, beside those of keys not declared; declaring twice is
    harmless."""
    expected = [telemetry.key("sat-a", "sensors"), telemetry.key("sat-c", "sensors")]
    memory = InMemoryBus()
    memory.expect(expected)
    got = []
    memory.subscribe(telemetry.all_satellites("sensors"), lambda k, m: got.append(k))
    memory.publish(expected[0], {"n": 1})
    assert got == [expected[0]] and memory.expected == set(expected)
    with buses(2) as (sender, receiver):
        receiver.expect(expected)
        receiver.expect(expected[:1])
        assert receiver.expected == set(expected)
        receiver.subscribe(telemetry.all_satellites("sensors"), lambda k, m: None)
        token = receiver.declare_alive("fdir/@v1/test/alive/receiver")  # after subscribing
        wait_alive(sender, "fdir/@v1/test/alive/receiver")
        for satellite in ("sat-a", "sat-b", "sat-c", "sat-a"):
            sender.session.put(telemetry.key(satellite, "sensors"), b"not json")
        # last, and told apart (valid JSON, not a message): one publisher's messages keep
        # their order, so the four before it have all arrived once it has
        sender.session.put(telemetry.key("sat-z", "sensors"), b"[1]")
        until(lambda: receiver.dropped["schema"] >= 1, 10, "the last message")
        token.close()
        assert receiver.dropped == {"not_json": 4, "schema": 1}, receiver.dropped


def test_the_diagnosis_and_the_estimator_expect_the_keys_they_will_receive():
    """The estimator expects its satellites' sensors and commands from the start; a diagnosis
    expects a satellite's estimates (and, measuring latency, its samples) once the
    satellite's estimator comes alive, not before."""
    from fdir.service.estimator import EstimatorService
    from fdir.simulator.scenario import from_dict

    bus = InMemoryBus()
    diagnose = DiagnoseService(bus, measure_latency=True)
    assert bus.expected == set()
    EstimatorService(bus, [from_dict({"satellite": {"id": "sat-e"}, "run": {"duration_s": 5}})])
    assert bus.expected == {telemetry.key("sat-e", "sensors"),
                            telemetry.key("sat-e", "command/exclude"),
                            telemetry.key("sat-e", "estimate")}
    bus.declare_alive(telemetry.liveliness_key("sat-f", "satellite"))
    assert telemetry.key("sat-f", "estimate") not in bus.expected
    bus.declare_alive(telemetry.liveliness_key("sat-f", "estimator"))
    assert {telemetry.key("sat-f", "estimate"), telemetry.key("sat-f", "sensors")} <= \
        bus.expected
    diagnose.close()


def test_utc_matches_the_standard_library():
    epoch = datetime(2026, 6, 21, 0, 0, 7, tzinfo=timezone.utc)
    for t_s in (0.0, 53.0, 3599.0, 86400.0 * 40 + 17, 12.5):
        assert utc(epoch, t_s) == (epoch + timedelta(seconds=t_s)).isoformat().replace(
            "+00:00", "Z")


def test_resumed_alerts_of_a_satellite_that_never_returns_are_closed_with_a_reason(tmp_path):
    store = AlertStore(tmp_path / "a.db")
    store.record_event({"satellite": "sat-gone", "time": "2026-06-21T00:10:00Z", "t_s": 600.0,
                        "session": "old", "sequence": 0,
                        "source": {"session": "s", "sequence": 600}, "alert_id": "sat-gone-1",
                        "event": "opened", "sensor": "sun_sensor", "severity": "CRITICAL",
                        "status": "open", "statistic": 1e4, "threshold": 25.9,
                        "detector": "test", "reason": "test"})
    bus = InMemoryBus()
    published = []
    bus.subscribe(telemetry.all_satellites("alerts"), lambda k, m: published.append(m))
    node = DiagnoseService(bus, store, measure_latency=False, resume_timeout_s=0.0)
    node.tick()
    alert = store.alert("sat-gone-1")
    assert alert["status"] == "closed" and "no estimate from sat-gone" in alert["close_reason"]
    assert [m["event"] for m in published] == ["closed"]
    node.tick()  # closed once
    assert len(published) == 1
    node.close()
    store.close()


def test_a_busy_process_joins_every_step_of_a_burst_whatever_order_its_streams_arrive_in():
    """The diagnosis joins a step's sensors, actuators and estimate from three subscriptions.
    Over Zenoh each subscription's samples come on a Python thread of its own, and while the
    handlers keep the process busy (holding the GIL, as a model's Python does) one stream
    runs ahead of the others: a burst of 1 200 steps had a few hundred steps waiting for
    parts at once, more than the 64 the join used to wait for. The join takes them all."""
    from collections import Counter

    from fdir.service.join import StepJoin
    from fdir.service.messages import step_messages
    from fdir.simulator.scenario import from_dict
    from fdir.simulator.simulation import Simulation

    scenario = from_dict({"run": {"duration_s": 1200}})
    records = Simulation(scenario).run()
    kinds = ("sensors", "estimate", "actuators")
    dropped = Counter()
    join = StepJoin(kinds, dropped)
    joined, arrived, most_pending = [], [], [0]

    def busy(kind):
        def handler(key, message):
            arrived.append(kind)
            step = join.add(kind, message)
            if step is not None:
                joined.append(step["sensors"]["sequence"])
            most_pending[0] = max(most_pending[0], len(join._pending))
            deadline = time.perf_counter() + 0.001
            while time.perf_counter() < deadline:
                pass
        return handler

    with buses(2) as (sender, receiver):
        for kind in kinds:
            receiver.subscribe(telemetry.key(scenario.satellite_id, kind), busy(kind))
        token = receiver.declare_alive("fdir/@v1/test/alive/receiver")
        wait_alive(sender, "fdir/@v1/test/alive/receiver")
        for i in range(len(records)):
            messages = step_messages(records, i, scenario.satellite_id, scenario.epoch, 1)
            for kind in kinds:
                sender.publish(telemetry.key(scenario.satellite_id, kind), messages[kind])
        until(lambda: len(arrived) >= 3 * len(records), 60, "every message")
        token.close()
    assert sorted(joined) == list(range(len(records))) and not dropped, dropped
    assert most_pending[0] > 3  # the streams did arrive out of step


def test_the_join_waits_for_a_stream_hundreds_of_steps_behind_and_no_longer_than_its_bound():
    from collections import Counter

    from fdir.service.join import StepJoin

    def part(kind, k):
        return {"session": "s", "sequence": k} if kind == "sensors" else \
            {"source": {"session": "s", "sequence": k}}

    def burst(join, steps=500):
        done = []
        for kind in ("sensors", "actuators", "estimate"):  # each stream whole, one after another
            for k in range(steps):
                if join.add(kind, part(kind, k)) is not None:
                    done.append(k)
        return done

    dropped = Counter()
    assert burst(StepJoin(("sensors", "actuators", "estimate"), dropped)) == list(range(500))
    assert not dropped
    # with the bound the join had before, most of the burst is lost, and counted
    done = burst(StepJoin(("sensors", "actuators", "estimate"), dropped, max_pending=64))
    assert len(done) < 100 and dropped["join_missing_estimate"] > 400
