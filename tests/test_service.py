"""The streaming loop over real Zenoh sessions on free loopback ports: the whole loop as
`fdir demo` runs it (child processes), the API as a real HTTP server on its SQLite file,
offline diagnosis of the recorded pass, record -> replay -> record, hostile input, and the
exclusion commands' contract."""

import json
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone

import httpx
import numpy as np
import pytest

from fdir.service import zenoh_io
from fdir.service.diagnose_node import DiagnoseNode
from fdir.service.estimator_node import EstimatorNode
from fdir.service.mcap_io import read_messages
from fdir.service.recorder import Recorder, replay
from fdir.service.store import AlertStore
from fdir.simulator import telemetry
from fdir.simulator.scenario import from_dict
from fdir.simulator.simulation import Simulation

SUMMARY = {"samples", "alerts_opened", "alerts_closed", "commands_sent", "commands_acked",
           "attitude_error_deg", "latency_ms"}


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
    assert restores and restores[0]["reply_status"] == "ack"
    assert restores[0]["issued_at"] > excludes[0]["issued_at"]
    # the estimator really excluded it: the estimates after the ack say so
    excluded_seen = False
    for topic, _, payload, _ in read_messages(work / "pass.mcap"):
        if topic.endswith("/estimate") and "sun_sensor" in json.loads(payload)["excluded"]:
            excluded_seen = True
            break
    assert excluded_seen
    # the reflection was on when the alert opened (the truth channel says so)
    opened = sun[0]["opened_sequence"]
    active = set()
    for topic, _, payload, _ in read_messages(work / "pass.mcap"):
        if topic.endswith("/truth"):
            m = json.loads(payload)
            if any(a["kind"] == "sun_reflection" for a in m["anomalies"]):
                active.add(m["sequence"])
    assert any(opened - 10 <= s <= opened for s in active)
    err = summary["attitude_error_deg"]
    assert err["with_fdir"]["mean"] < 0.2 * err["without_fdir"]["mean"]
    assert summary["commands_acked"] >= 2 and summary["latency_ms"]["p99"] is not None


def test_offline_diagnosis_of_the_recorded_pass_gives_the_live_alerts(demo, tmp_path):
    work, _ = demo
    done = _cli("diagnose", "--from", str(work / "pass.mcap"), "--summary-json",
                str(tmp_path / "offline.json"))
    assert done.returncode == 0, done.stderr
    offline = json.loads((tmp_path / "offline.json").read_text())
    store = AlertStore(work / "alerts.db")
    live = [e for a in store.alerts(limit=1000)[0] for e in store.alert(a["id"])["events"]]
    store.close()
    key = lambda e: (e["sequence"], e["alert_id"], e["event"], e["severity"])  # noqa: E731
    assert sorted(map(key, offline["events"])) == sorted(map(key, live))
    assert offline["alerts_opened"] >= 1 and offline["dropped"] == {}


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
        assert health.status_code == 200 and health.json()["status"] == "ok"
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
        acked = httpx.post(f"{base}/alerts/{sun[0]['id']}/ack", json={"by": "test"}).json()
        assert acked["acked"] is True and acked["acked_by"] == "test"
        assert httpx.get(f"{base}/alerts/nope").status_code == 404
        assert httpx.get(f"{base}/alerts", params={"severity": "BAD"}).status_code == 422
        assert "/alerts/{alert_id}/ack" in httpx.get(f"{base}/openapi.json").json()["paths"]
    finally:
        server.terminate()
        server.wait(timeout=10)


def _sessions(n):
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    first = zenoh_io.open_session(listen=[hub])
    return [first] + [zenoh_io.open_session(connect=[hub]) for _ in range(n - 1)]


def test_record_replay_record_gives_byte_identical_payloads(demo, tmp_path):
    work, _ = demo
    source, sink = _sessions(2)
    try:
        recorder = Recorder(sink, tmp_path / "again.mcap")
        time.sleep(1.0)
        sent = replay(source, work / "pass.mcap", speed=None)
        deadline = time.time() + 30
        while recorder.count < sent and time.time() < deadline:
            time.sleep(0.2)
        recorder.close()
    finally:
        source.close()
        sink.close()

    def by_topic(path):
        out = {}
        for topic, _, payload, _ in read_messages(path):
            out.setdefault(topic, []).append(payload)
        return out

    original, again = by_topic(work / "pass.mcap"), by_topic(tmp_path / "again.mcap")
    assert set(original) == set(again)
    for topic in original:
        assert again[topic] == original[topic], topic


def test_hostile_input_is_counted_by_reason_and_survived(tmp_path):
    scenario = from_dict({"satellite": {"id": "sat-a"}, "run": {"duration_s": 20}})
    est_s, diag_s, evil = _sessions(3)
    store = AlertStore(tmp_path / "a.db")
    try:
        estimator = EstimatorNode(est_s, [scenario])
        diagnose = DiagnoseNode(diag_s, store)
        time.sleep(1.0)
        sensors = telemetry.key("sat-a", "sensors")
        good = telemetry.step_messages(Simulation(scenario).run(3), 0, "sat-a", scenario.epoch)
        evil.put(sensors, b"\x00\xff not json")
        evil.put(sensors, b'{"magnetometer_T": [NaN, 0, 0]}')
        evil.put(sensors, json.dumps({"satellite": "sat-a"}).encode())
        evil.put(sensors, b"[" * 100000)
        evil.put(telemetry.key("sat-zz", "sensors"), telemetry.encode(good["sensors"]))
        evil.put(sensors, telemetry.encode(good["sensors"]))  # a good one still goes through
        # forged estimates for a satellite only this publisher speaks for, so their order holds
        estimate = telemetry.key("sat-e", "estimate")
        forged = dict(good["estimate"], satellite="sat-e")
        evil.put(estimate, b"{}")
        evil.put(estimate, telemetry.encode(dict(forged, sequence=5)))
        evil.put(estimate, telemetry.encode(dict(forged, sequence=5)))  # duplicate
        evil.put(estimate, telemetry.encode(dict(forged, sequence=0)))  # older than the newest
        evil.put(estimate, telemetry.encode(dict(forged, satellite="sat-b", sequence=9)))
        deadline = time.time() + 10
        while time.time() < deadline and not (
                estimator.processed == 1 and "sat-a" in diagnose.pipeline.satellites
                and sum(diagnose.pipeline.dropped.values()) >= 4):
            time.sleep(0.1)
        time.sleep(0.3)
        assert estimator.processed == 1
        assert estimator.dropped == {"not_json": 2, "nan": 1, "schema": 1,
                                     "unknown_satellite": 1}
        assert dict(diagnose.pipeline.dropped) == {"schema": 1, "duplicate": 1,
                                                   "out_of_order": 1, "key_mismatch": 1}
        assert diagnose.pipeline.samples == 2  # sat-e at 5 and the estimator's sat-a at 0
        evil.put(estimate, telemetry.encode(dict(forged, sequence=6)))
        deadline = time.time() + 5
        while diagnose.pipeline.samples < 3 and time.time() < deadline:
            time.sleep(0.1)
        assert diagnose.pipeline.samples == 3  # and it still works
    finally:
        estimator.close()
        diagnose.close()
        store.close()
        for s in (est_s, diag_s, evil):
            s.close()


def test_exclusion_commands_idempotent_expiring_and_guarded():
    scenario = from_dict({"satellite": {"id": "sat-c"}, "run": {"duration_s": 20}})
    est_s, ground = _sessions(2)
    try:
        estimator = EstimatorNode(est_s, [scenario])
        time.sleep(1.0)
        key = telemetry.key("sat-c", "command/exclude")
        now = datetime.now(timezone.utc)

        def command(cid, sensor, action="exclude", expires=timedelta(hours=1)):
            return telemetry.encode({
                "command_id": cid, "satellite": "sat-c", "sensor": sensor, "action": action,
                "reason": "test", "alert_id": None, "model_version": "test",
                "issued_at": now.isoformat(), "expires_at": (now + expires).isoformat()})

        def ask(payload):
            replies = list(ground.get(key, payload=payload, timeout=5.0))
            assert len(replies) == 1 and replies[0].ok is not None
            return replies[0].ok.payload.to_bytes()

        first = ask(command("c1", "sun_sensor"))
        assert json.loads(first)["status"] == "ack"
        assert ask(command("c1", "sun_sensor")) == first  # same id, same answer
        assert estimator.fsw["sat-c"].state.excluded[2]
        refused = json.loads(ask(command("c2", "magnetometer")))
        assert refused["status"] == "refused" and "unobservable" in refused["reason"]
        expired = json.loads(ask(command("c3", "horizon_sensor", expires=timedelta(seconds=-1))))
        assert expired["status"] == "refused" and "expired" in expired["reason"]
        bad = json.loads(ask(b"{not json"))
        assert bad["status"] == "refused" and "malformed" in bad["reason"]
        restored = json.loads(ask(command("c4", "sun_sensor", "restore")))
        assert restored["status"] == "ack" and restored["excluded"] == []
        # an exclusion lapses when it expires
        short = json.loads(ask(command("c5", "sun_sensor", expires=timedelta(seconds=1))))
        assert short["status"] == "ack"
        time.sleep(1.2)
        sample = Simulation(scenario).run(1)
        est_s.put(telemetry.key("sat-c", "sensors"), telemetry.encode(
            telemetry.step_messages(sample, 0, "sat-c", scenario.epoch)["sensors"]))
        deadline = time.time() + 5
        while estimator.processed < 1 and time.time() < deadline:
            time.sleep(0.1)
        assert not estimator.fsw["sat-c"].state.excluded[2]
        assert np.all(~estimator.fsw["sat-c"].state.excluded)
    finally:
        estimator.close()
        est_s.close()
        ground.close()


def test_real_time_satellite_holds_the_last_command_and_keeps_the_pace():
    from fdir.service.satellite_node import SatelliteNode

    scenario = from_dict({"satellite": {"id": "sat-rt"}, "run": {"duration_s": 20}})
    est_s, sat_s = _sessions(2)
    try:
        estimator = EstimatorNode(est_s, [scenario])
        node = SatelliteNode(sat_s, [scenario], speed=20.0)  # 20 steps of 1 s in ~1 s
        time.sleep(1.0)
        started = time.monotonic()
        node.start()
        node.join(timeout=30)
        wall = time.monotonic() - started
        assert node.finished and node.steps_done["sat-rt"] == 20
        assert 0.9 <= wall < 5.0
        deadline = time.time() + 5
        while estimator.processed < 20 and time.time() < deadline:
            time.sleep(0.1)
        assert estimator.processed == 20
    finally:
        estimator.close()
        est_s.close()
        sat_s.close()


def test_router_mode_by_configuration_relays_between_clients():
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    router = zenoh_io.open_session(listen=[hub], mode="router")
    a = zenoh_io.open_session(connect=[hub], mode="client")
    b = zenoh_io.open_session(connect=[hub], mode="client")
    try:
        got = []
        sub = b.declare_subscriber(telemetry.all_satellites("alerts"),
                                   lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.5)
        a.put(telemetry.key("sat-r", "alerts"), b"via the router")
        deadline = time.time() + 5
        while not got and time.time() < deadline:
            time.sleep(0.05)
        assert got == [b"via the router"]
        sub.undeclare()
    finally:
        for s in (a, b, router):
            s.close()
