"""The streaming loop over real Zenoh sessions on free loopback ports: the whole loop as
`fdir demo` runs it (child processes), exactly equal to the same pass flown in-process; the API
as a real HTTP server on its SQLite file; offline diagnosis of the recorded pass;
record -> replay -> record; hostile input; the exclusion commands' contract."""

import json
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
import zenoh

from fdir import telemetry
from fdir.service import zenoh_io
from fdir.service.diagnose import DiagnoseService
from fdir.service.estimator import EstimatorService
from fdir.service.loop import fly
from fdir.service.mcap_io import read_messages
from fdir.service.messages import step_messages
from fdir.service.pipeline import DiagnosisPipeline
from fdir.service.recorder import Recorder, replay
from fdir.service.satellite import SatelliteService
from fdir.service.store import AlertStore
from fdir.simulator.scenario import from_dict, load
from fdir.simulator.simulation import Simulation

from zenoh_helpers import buses, until, wait_alive

SUMMARY = {"samples", "alerts_opened", "alerts_closed", "commands_sent", "commands_acked",
           "attitude_error_deg", "latency_ms"}
DEMO_SCENARIO = "examples/scenarios/sun_reflection.toml"


def _sensor_events(store) -> list[dict]:
    """The sensor alerts' events (the operational ones, telemetry gaps and lost processes,
    follow the wall clock: a loaded machine may have one, the in-process loop never)."""
    return [e for e in store.events() if e.get("kind", "sensor") == "sensor"]


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "fdir.service.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    work = tmp_path_factory.mktemp("demo")
    done = _cli("demo", "--orbits", "2", "--quiet", "--workdir", str(work), "--summary-json",
                str(work / "summary.json"), "--record", str(work / "pass.mcap"))
    assert done.returncode == 0, done.stderr[-3000:]
    return work, json.loads((work / "summary.json").read_text())


def test_the_whole_loop_detects_excludes_recovers_and_restores(demo):
    work, summary = demo
    assert set(summary) == SUMMARY
    assert (work / "demo.png").read_bytes()[:4] == b"\x89PNG"
    assert summary["samples"] == round(2 * 86400 / 15.2355)
    store = AlertStore(work / "alerts.db")
    alerts, _ = store.alerts()
    commands = store.commands()
    store.close()
    sun = [a for a in alerts if a["sensor"] == "sun_sensor"]
    assert sun, alerts
    excludes = [c for c in commands if c["sensor"] == "sun_sensor" and c["action"] == "exclude"]
    restores = [c for c in commands if c["sensor"] == "sun_sensor" and c["action"] == "restore"]
    assert excludes and excludes[0]["reply_status"] == "ack"
    assert "sun_sensor excluded" in excludes[0]["reply_reason"]
    assert restores and all(c["reply_status"] == "ack" for c in restores)
    assert restores[0]["source_sequence"] > excludes[0]["source_sequence"]
    # the estimator excluded it from the very next step on, and said so in its estimates
    estimates = {}
    active = set()
    for topic, _, payload, _ in read_messages(work / "pass.mcap"):
        m = json.loads(payload)
        if topic.endswith("/estimate"):
            estimates[m["source"]["sequence"]] = m
        elif topic.endswith("/truth") and any(a["kind"] == "sun_reflection"
                                             for a in m["anomalies"]):
            active.add(m["sequence"])
    k = excludes[0]["source_sequence"]
    assert "sun_sensor" not in estimates[k]["excluded"]
    assert "sun_sensor" in estimates[k + 1]["excluded"]
    assert "sun_sensor" in estimates[k + 1]["leases"]
    # the reflection was on when the alert opened (the truth channel says so)
    opened = sun[0]["opened_sequence"]
    assert any(opened - 10 <= s <= opened for s in active)
    err = summary["attitude_error_deg"]
    assert err["with_fdir"]["mean"] < 0.2 * err["without_fdir"]["mean"]
    assert summary["commands_acked"] == summary["commands_sent"] >= 2
    assert summary["latency_ms"]["p99"] is not None


def test_lock_step_over_zenoh_equals_the_in_process_loop_exactly(demo):
    """Same scenario and seed: the same alerts, commands, and error figures to the bit."""
    work, summary = demo
    scenario = load(DEMO_SCENARIO)
    result = fly(scenario, "innovation-chi2", "reset", duration_s=scenario.duration_s(orbits=2))
    store = AlertStore(work / "alerts.db")
    live_events = [(e["source"]["sequence"], e["sensor"], e["event"], e["severity"],
                    e["statistic"]) for e in _sensor_events(store)]
    live_commands = [(c["source_sequence"], c["sensor"], c["action"], c["reply_status"])
                     for c in store.commands()]
    store.close()
    events = [(e["source"]["sequence"], e["sensor"], e["event"], e["severity"], e["statistic"])
              for e in result.events]
    assert live_events == events and len(events) >= 3
    commands = [(c["source"]["sequence"], c["sensor"], c["action"], status)
                for c, status in result.commands]
    assert live_commands == commands and len(commands) >= 2
    error = result.records.attitude_error_deg()
    assert summary["attitude_error_deg"]["with_fdir"]["mean"] == float(error.mean())
    assert summary["attitude_error_deg"]["with_fdir"]["p95"] == float(np.percentile(error, 95))
    # and the estimates themselves, step by step
    for topic, _, payload, _ in read_messages(work / "pass.mcap"):
        if topic.endswith("/estimate"):
            m = json.loads(payload)
            k = m["source"]["sequence"]
            assert m["quaternion"] == result.records.x[k, 3:7].tolist(), k
            assert m["excluded"] == [n for n, e in zip(telemetry.SENSORS,
                                                       result.records.excluded[k]) if e]


def test_offline_diagnosis_of_the_recorded_pass_gives_the_live_alerts(demo, tmp_path):
    work, _ = demo
    done = _cli("diagnose", "--from", str(work / "pass.mcap"), "--summary-json",
                str(tmp_path / "offline.json"))
    assert done.returncode == 0, done.stderr
    offline = json.loads((tmp_path / "offline.json").read_text())
    store = AlertStore(work / "alerts.db")
    live = _sensor_events(store)
    store.close()
    key = lambda e: (e["source"]["sequence"], e["sensor"], e["event"], e["severity"])  # noqa: E731
    assert [key(e) for e in offline["events"]] == [key(e) for e in live]
    # A watermark late under load makes the satellite publish the step again (lock-step
    # resend), the estimator repeat its estimate, and the recorder keep both: those repeats,
    # and nothing else, are dropped
    seen, repeats = set(), 0
    for topic, _, payload, _ in read_messages(work / "pass.mcap"):
        if topic.endswith("/estimate"):
            m = json.loads(payload)
            repeats += (m["session"], m["sequence"]) in seen
            seen.add((m["session"], m["sequence"]))
    assert offline["alerts_opened"] >= 1
    assert offline["dropped"] == ({"duplicate": repeats} if repeats else {})


def test_api_over_the_real_sqlite_file(demo):
    work, _ = demo
    port = zenoh_io.free_port()
    server = subprocess.Popen([sys.executable, "-m", "fdir.service.cli", "api", "--db",
                               str(work / "alerts.db"), "--port", str(port)])
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(100):
            try:
                health = httpx.get(f"{base}/health", timeout=1.0)
                break
            except httpx.TransportError:
                time.sleep(0.1)
        # the pass is over and its diagnosis gone: the store is fine, the snapshot stale
        assert health.status_code == 503 and health.json()["status"] == "degraded"
        assert health.json()["store"]["writable"] and not health.json()["diagnose"]["fresh"]
        assert health.json()["counters"]["samples"] > 0
        everything = httpx.get(f"{base}/alerts").json()
        assert everything["total"] >= 2
        page = httpx.get(f"{base}/alerts", params={"limit": 1, "offset": 1}).json()
        assert page["items"] == everything["items"][1:2]
        sun = httpx.get(f"{base}/alerts", params={"sensor": "sun_sensor"}).json()["items"]
        assert sun and all(a["sensor"] == "sun_sensor" for a in sun)
        closed = httpx.get(f"{base}/alerts", params={"status": "closed"}).json()["items"]
        assert all(a["status"] == "closed" for a in closed)
        late = httpx.get(f"{base}/alerts", params={"since_t_s": sun[0]["opened_t_s"] + 1}).json()
        assert all(a["opened_t_s"] >= sun[0]["opened_t_s"] + 1 for a in late["items"])
        one = httpx.get(f"{base}/alerts/{sun[0]['id']}").json()
        assert one["events"][0]["event"] == "opened" and one["commands"]
        ack = f"{base}/alerts/{sun[0]['id']}/ack"
        assert httpx.post(ack, json={"by": "test"}).status_code == 401
        token = (work / "alerts.db.token").read_text().strip()
        acked = httpx.post(ack, json={"by": "test"},
                           headers={"Authorization": f"Bearer {token}"}).json()
        assert acked["acked"] is True and acked["acked_by"] == "test"
        assert httpx.get(f"{base}/alerts/nope").status_code == 404
        assert httpx.get(f"{base}/alerts", params={"severity": "BAD"}).status_code == 422
        assert "/alerts/{alert_id}/ack" in httpx.get(f"{base}/openapi.json").json()["paths"]
    finally:
        server.terminate()
        server.wait(timeout=10)


def test_a_replayed_pass_adds_alerts_and_never_loses_an_ack(demo, tmp_path):
    """The same pass diagnosed again into the same store: new alert ids, old acks kept."""
    work, _ = demo
    db = tmp_path / "again.db"
    store = AlertStore(db)
    for e in AlertStore(work / "alerts.db").events():
        store.record_event(e)
    first = store.alerts(limit=1)[0][0]["id"]
    store.ack(first, "operator")
    before = store.alerts(limit=1000)[1]
    pipeline = DiagnosisPipeline()
    for topic, _, payload, _ in read_messages(work / "pass.mcap"):
        for event in pipeline.feed_bytes(topic, payload).events:
            store.record_event(event)
    alerts, total = store.alerts(limit=1000)
    assert total == 2 * before
    assert store.alert(first)["acked"] and store.alert(first)["acked_by"] == "operator"
    store.close()


def test_record_replay_record_gives_byte_identical_payloads(demo, tmp_path):
    work, _ = demo
    with buses(2) as (source, sink):
        recorder = Recorder(sink.session, tmp_path / "again.mcap")
        time.sleep(1.0)
        sent = replay(source.session, work / "pass.mcap", speed=None)
        until(lambda: recorder.count >= sent, 60, "all replayed messages recorded")
        recorder.close()

    def by_topic(path):
        out = {}
        for topic, _, payload, _ in read_messages(path):
            out.setdefault(topic, []).append(payload)
        return out

    original, again = by_topic(work / "pass.mcap"), by_topic(tmp_path / "again.mcap")
    assert set(original) == set(again)
    for topic in original:
        assert again[topic] == original[topic], topic


def _good(scenario, n=3):
    records = Simulation(scenario).run(n)
    return [step_messages(records, i, scenario.satellite_id, scenario.epoch) for i in range(n)]


def test_hostile_input_is_refused_counted_by_reason_and_survived(tmp_path):
    scenario = from_dict({"satellite": {"id": "sat-a"}, "run": {"duration_s": 20}})
    good = _good(scenario)
    store = AlertStore(tmp_path / "a.db")
    with buses(3) as (est_bus, diag_bus, evil):
        estimator = EstimatorService(est_bus, [scenario])
        diagnose = DiagnoseService(diag_bus, store)
        sensors = telemetry.key("sat-a", "sensors")
        session = evil.session

        def put(key, payload):
            # hostile, but waiting rather than dropping when the link is full (a put's
            # default drops under congestion): what the services count is what was sent
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        # a good sample first: once it is in, everything after it from here arrives too
        probes = []
        until(lambda: (probes.append(put(sensors, telemetry.encode(good[0]["sensors"])))
                       or estimator.processed == 1), 10, "first sample processed")
        until(lambda: diagnose.pipeline.samples == 1, 10, "first estimate diagnosed")
        s = good[0]["sensors"]
        put(sensors, b"\x00\xff not json")
        put(sensors, b'{"magnetometer_T": [NaN, 0, 0]}')
        put(sensors, json.dumps({"satellite": "sat-a"}).encode())
        put(sensors, b"[" * 100000)
        put(sensors, telemetry.encode(dict(s, sequence=2**63)))  # beyond any JSON integer
        put(sensors, telemetry.encode(dict(s, sequence=10**7, t_s=10.0**7)))  # far ahead
        put(sensors, telemetry.encode(dict(s, sequence=1, t_s=1e9)))  # time far ahead
        put(sensors, telemetry.encode(s))  # a repeat
        put(telemetry.key("sat-zz", "sensors"), telemetry.encode(s))
        put(sensors, telemetry.encode(good[1]["sensors"]))  # a good one still goes through
        until(lambda: estimator.processed == 2, 10, "second sample processed")
        # a new satellite session (a restarted satellite) is taken, the old one then refused
        put(sensors, telemetry.encode(dict(good[0]["sensors"], session="restarted")))
        put(sensors, telemetry.encode(good[2]["sensors"]))
        until(lambda: estimator.processed == 3 and estimator.dropped["stale_session"] == 1)
        assert dict(est_bus.dropped) == {"not_json": 1, "oversize": 1, "nan": 1, "schema": 2}
        estimator.dropped["duplicate"] -= len(probes) - 1  # the probe may have gone twice
        assert dict(estimator.dropped) == {"sequence_jump": 1, "time_jump": 1, "duplicate": 1,
                                           "unknown_satellite": 1, "stale_session": 1}
        assert estimator.events["satellite_sessions"] == 1
        until(lambda: diagnose.pipeline.samples == 3, 10, "the estimates of sat-a diagnosed")
        # forged estimates for a satellite only this publisher speaks for, so their order holds
        estimate = telemetry.key("sat-e", "estimate")
        forged = dict(good[0]["estimate"], satellite="sat-e")
        until(lambda: (put(estimate, telemetry.encode(dict(forged, sequence=5)))
                       or "sat-e" in diagnose.pipeline.satellites), 10, "forged stream seen")
        base = diagnose.pipeline.samples
        put(estimate, b"{}")
        put(estimate, telemetry.encode(dict(forged, sequence=5)))  # duplicate
        put(estimate, telemetry.encode(dict(forged, sequence=4)))  # older than the newest
        put(estimate, telemetry.encode(dict(forged, sequence=2**40)))  # far ahead
        put(estimate, telemetry.encode(dict(forged, satellite="sat-b", sequence=9)))
        put(estimate, telemetry.encode(dict(forged, sequence=6)))  # and it still works
        until(lambda: diagnose.pipeline.samples == base + 1, 10, "good forged estimate taken")
        until(lambda: diag_bus.idle())
        # the diagnosis reads the sensors too (for latency): their bad ones, and the bad estimate
        assert dict(diag_bus.dropped) == {"not_json": 1, "oversize": 1, "nan": 1, "schema": 3}
        assert {k: diagnose.pipeline.dropped[k] for k in ("out_of_order", "sequence_jump",
                                                          "key_mismatch")} == {
            "out_of_order": 1, "sequence_jump": 1, "key_mismatch": 1}
        assert diagnose.pipeline.dropped["duplicate"] >= 1
        estimator.close()
        diagnose.close()
    store.close()


def test_a_satellite_applies_only_the_command_for_its_own_session_and_step():
    scenario = from_dict({"satellite": {"id": "sat-f"}, "run": {"duration_s": 30}})
    with buses(2) as (sat_bus, evil):
        node = SatelliteService(sat_bus, [scenario], speed=30.0)
        flight = node.flights[0]
        key = telemetry.key("sat-f", "actuators")
        head = {"satellite": "sat-f", "time": "2026-06-21T00:00:00Z", "t_s": 0.0,
                "session": "evil", "sequence": 0}
        huge = {"wheel_torque_nm": [1.0, 1.0, 1.0], "magnetorquer_dipole_am2": [9.0, 9.0, 9.0]}
        wait_alive(evil, telemetry.liveliness_key("sat-f", "satellite"))
        node.start()
        until(lambda: flight.k >= 3, 10, "a few steps flown")
        for source in ({"session": "other", "sequence": flight.k},
                       {"session": node.sender.session, "sequence": 10**6}):
            evil.publish(key, {**head, "source": source, **huge})
        until(lambda: flight.dropped["other_session"] == 1 and flight.dropped["future_step"] == 1,
              10, "forged commands counted")
        node.join(timeout=10)
        assert node.finished and flight.latest is None  # nothing forged was ever held
        node.close()


def _command(cid, sensor, action="exclude", expires="2026-06-21T01:00:00Z", session=None,
             source_session="s"):
    return {"command_id": cid, "satellite": "sat-c", "session": "ground",
            "source": {"session": source_session, "sequence": 0}, "sensor": sensor,
            "action": action, "reason": "test", "alert_id": None, "model_version": "test",
            "issued_at": "2026-06-21T00:00:00Z", "expires_at": expires}


def test_exclusion_commands_idempotent_leased_in_message_time_and_guarded():
    scenario = from_dict({"satellite": {"id": "sat-c"}, "run": {"duration_s": 100}})
    records = Simulation(scenario).run(100)
    sensors = [step_messages(records, i, "sat-c", scenario.epoch)["sensors"] for i in range(100)]
    session = sensors[0]["session"]
    key = telemetry.key("sat-c", "command/exclude")
    with buses(2) as (est_bus, ground):
        estimator = EstimatorService(est_bus, [scenario])
        fsw = estimator.fsw("sat-c")
        wait_alive(ground, telemetry.liveliness_key("sat-c", "estimator"))

        def ask(command):
            reply = ground.request(key, command, 5.0)
            assert reply is not None
            return reply

        def feed(i):
            until(lambda: (ground.publish(telemetry.key("sat-c", "sensors"), sensors[i])
                           or estimator.processed >= i + 1), 10, f"sample {i} processed")

        refused = ask(_command("c0", "sun_sensor", source_session=session))
        assert refused["status"] == "refused" and "no sample" in refused["reason"]
        feed(0)
        first = ask(_command("c1", "sun_sensor", source_session=session))
        assert first["status"] == "ack" and first["excluded"] == ["sun_sensor"]
        assert first["leases"] == {"sun_sensor": "2026-06-21T01:00:00Z"}
        assert ask(_command("c1", "sun_sensor", source_session=session)) == first  # same id
        guard = ask(_command("c2", "magnetometer", source_session=session))
        assert guard["status"] == "refused" and "valid reference vector" in guard["reason"]
        assert "sun_sensor excluded" in guard["reason"]
        old = ask(_command("c3", "horizon_sensor", source_session="an-earlier-pass"))
        assert old["status"] == "refused" and "earlier satellite session" in old["reason"]
        expired = ask(_command("c4", "horizon_sensor", expires="2026-06-21T00:00:00Z",
                               source_session=session))
        assert expired["status"] == "refused" and "expired" in expired["reason"]
        replies = list(ground.session.get(key, payload=b"{not json", timeout=5.0))
        assert json.loads(replies[0].ok.payload.to_bytes())["status"] == "refused"
        restored = ask(_command("c5", "sun_sensor", "restore", source_session=session))
        assert restored["status"] == "ack" and restored["excluded"] == []
        again = ask(_command("c6", "sun_sensor", "restore", source_session=session))
        assert again["status"] == "refused" and "not excluded" in again["reason"]
        # a lease runs in message time: renewed, then lapsing at the first sample past it
        short = ask(_command("c7", "sun_sensor", expires="2026-06-21T00:00:10Z",
                             source_session=session))
        renewed = ask(_command("c8", "sun_sensor", expires="2026-06-21T00:00:20Z",
                               source_session=session))
        assert short["status"] == renewed["status"] == "ack"
        assert renewed["leases"] == {"sun_sensor": "2026-06-21T00:00:20Z"}
        for i in range(1, 20):
            feed(i)
        assert fsw.excluded() == ["sun_sensor"]  # the estimate of step 19 still excludes it
        feed(20)
        assert fsw.excluded() == [] and estimator.events["leases_lapsed"] == 1
        estimator.close()


def test_the_estimator_restarts_a_lost_filter_and_says_so(caplog):
    """A filter whose estimate has become NaN is started again on the next sample, counted
    and logged; no NaN reaches the estimate or the commands it publishes."""
    from fdir.service.bus import InMemoryBus

    scenario = from_dict({"satellite": {"id": "sat-l"}, "run": {"duration_s": 40}})
    records = Simulation(scenario).run(40)
    bus = InMemoryBus()
    estimator = EstimatorService(bus, [scenario])
    published = []
    bus.subscribe(telemetry.all_satellites("estimate"), lambda k, m: published.append(m))
    bus.subscribe(telemetry.all_satellites("actuators"), lambda k, m: published.append(m))
    for i in range(40):
        if i == 20:
            estimator.fsw("sat-l").state.p[0, 0] = np.nan
        bus.publish(telemetry.key("sat-l", "sensors"),
                    step_messages(records, i, "sat-l", scenario.epoch)["sensors"])
    assert estimator.processed == 40 and estimator.events["filter_restarts"] == 1
    assert "sat-l: the filter's estimate was lost (not finite) at step 20" in caplog.text
    for message in published:
        assert telemetry.decode("estimate" if "quaternion" in message else "actuators",
                                telemetry.encode(message))  # encode refuses NaN
    estimator.close()
