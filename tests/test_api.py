"""The HTTP API served by a real uvicorn server on a free loopback port, over real SQLite
files and, for what reads and writes the store (acknowledgements, queries, /health, metrics,
schemathesis), over a real PostgreSQL server alike: bearer-token auth of the acknowledgement
(token from the caller, the environment or a 0600 token file), bounded query parameters,
every answered status declared in the OpenAPI document, Swagger UI with no external URL,
/health from the store and the diagnosis snapshot, Prometheus metrics matching the store,
and schemathesis over the whole document."""

from __future__ import annotations

import logging
import os
import re
import socket
import sqlite3
import stat
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
import uvicorn
from prometheus_client.parser import text_string_to_metric_families
from store_helpers import command, event, fill
from zenoh_helpers import until

from fdir.api.app import create_app
from fdir.api.auth import TOKEN_ENV, TokenError
from fdir.service.bundle_archive import MEDIA_TYPES
from fdir.service.store import AlertStore, StoreMissing, is_url

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@contextmanager
def serving(app):
    """`app` served by uvicorn in a thread on a free loopback port; yields the base URL."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        until(lambda: server.started or not thread.is_alive(), 20, "the API server to start")
        assert server.started, "the API server did not start"
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()
    assert not thread.is_alive(), "the API server did not stop"


def _filled(db):
    store = AlertStore(db)
    fill(store)
    store.close()
    return db


@pytest.fixture
def db(db):
    """A store with four alerts and four commands (closed again: the app opens it), once a
    SQLite file and once a PostgreSQL database."""
    return _filled(db)


@pytest.fixture
def sqlite_db(tmp_path):
    """The same store, a SQLite file only: for what is about files."""
    return _filled(tmp_path / "alerts.db")


@contextmanager
def another_writer(db):
    """Another connection holding the write lock of the store's health rows for the block;
    yields the words of the error a writer that gives up waiting gets."""
    if is_url(db):
        import psycopg

        blocker = psycopg.connect(str(db))
        try:
            # EXCLUSIVE lets readers through, as SQLite's lock does
            blocker.execute("LOCK TABLE health IN EXCLUSIVE MODE")
            yield "canceling statement due to lock timeout"
        finally:
            blocker.rollback()
            blocker.close()
    else:
        blocker = sqlite3.connect(db, isolation_level=None)
        blocker.execute("BEGIN EXCLUSIVE")
        try:
            yield "database is locked"
        finally:
            blocker.execute("ROLLBACK")
            blocker.close()


def snapshot(status="ok", problems=(), age_s=0.5, alive=True) -> dict:
    now = time.time()
    return {"status": status, "problems": list(problems),
            "satellites": {"sat-1": {"last_sample_age_s": age_s,
                                     "last_sample_unix_s": now - age_s}},
            "processes": {"satellite": {"alive": alive}, "estimator": {"alive": True}},
            "counters": {"samples": 10}}


def test_the_fleet_names_the_satellites_known_only_from_their_alert_history(db):
    with serving(create_app(db, token=TOKEN)) as base:
        before = httpx.get(f"{base}/fleet").json()
    # the filled store's two satellites have alerts open
    assert [s["satellite"] for s in before["satellites"]] == ["sat-1", "sat-2"]
    assert before["history_only"] == []
    store = AlertStore(db)
    # a pass diagnosed and over: its alerts closed, no diagnosis reporting, nothing live
    for satellite in ("sat-b", "sat-a", "sat-c"):
        store.record_event(event(f"{satellite}-1", satellite=satellite, t_s=10.0))
        store.record_event(event(f"{satellite}-1", kind="closed", satellite=satellite,
                                 t_s=50.0))
    store.record_event(event("sat-c-2", satellite="sat-c", severity="CRITICAL", t_s=60.0))
    assert store.satellites() == ["sat-1", "sat-2", "sat-a", "sat-b", "sat-c"]
    store.close()
    with serving(create_app(db, token=TOKEN)) as base:
        fleet = httpx.get(f"{base}/fleet").json()
    # sat-c has an alert open: it is in the fleet; sat-a and sat-b in the history only
    assert sorted(s["satellite"] for s in fleet["satellites"]) == ["sat-1", "sat-2", "sat-c"]
    assert fleet["history_only"] == ["sat-a", "sat-b"]


def test_acknowledging_needs_the_bearer_token_and_refuses_form_posts(db):
    with serving(create_app(db, token=TOKEN)) as base:
        ack = f"{base}/alerts/sat-1-1/ack"
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN},
                        {"Authorization": f"Basic {TOKEN}"},
                        {"Authorization": "Bearer t\u00e9st".encode()},
                        {"Cookie": f"token={TOKEN}"}):
            refused = httpx.post(ack, json={"by": "mallory"}, headers=headers)
            assert refused.status_code == 401, headers
            assert refused.headers["www-authenticate"] == "Bearer"
            assert "Authorization: Bearer" in refused.json()["detail"]
        assert httpx.post(ack, data={"by": "mallory"}).status_code == 401
        for body in ({"data": {"by": "mallory"}}, {"content": b"", "headers": {
                "Content-Type": "application/x-www-form-urlencoded"}},
                {"content": b'{"by": "mallory"}', "headers": {"Content-Type": "text/plain"}}):
            headers = {**AUTH, **body.pop("headers", {})}
            assert httpx.post(ack, headers=headers, **body).status_code == 415, body
        not_utf8 = httpx.post(ack, content=b'{"by": "\xff"}',
                              headers={**AUTH, "Content-Type": "application/json"})
        assert not_utf8.status_code == 400 and "parsing the body" in not_utf8.json()["detail"]
        assert httpx.get(f"{base}/alerts/sat-1-1").json()["acked"] is False

        done = httpx.post(ack, json={"by": "alice"}, headers=AUTH)
        assert done.status_code == 200
        assert done.json()["acked"] is True and done.json()["acked_by"] == "alice"
        assert httpx.post(ack, json={"by": "bob"}, headers=AUTH).json()["acked_by"] == "alice"
        plain = httpx.post(f"{base}/alerts/sat-2-2/ack", headers=AUTH)
        assert plain.status_code == 200 and plain.json()["acked_by"] == "operator"
        missing = httpx.post(f"{base}/alerts/nope/ack", json={"by": "alice"}, headers=AUTH)
        assert missing.status_code == 404 and missing.json() == {"detail": "no alert nope"}
        spec = httpx.get(f"{base}/openapi.json").json()
        assert spec["paths"]["/alerts/{alert_id}/ack"]["post"]["security"] == [{"HTTPBearer": []}]
    store = AlertStore(db, create=False)
    assert store.alert("sat-1-1")["acked_by"] == "alice"
    store.close()


def test_the_token_file_is_created_once_with_mode_0600_and_the_environment_wins(
        tmp_path, sqlite_db, monkeypatch, caplog):
    db = sqlite_db
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    token_file = tmp_path / "alerts.db.token"
    with caplog.at_level(logging.INFO, logger="fdir.api"):
        first = create_app(db)
    assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
    token = token_file.read_text().strip()
    assert len(token) >= 32 and str(token_file) in caplog.text
    create_app(db)  # a second start reads the same file
    assert token_file.read_text().strip() == token
    with serving(first) as base:
        ack = f"{base}/alerts/sat-1-2/ack"
        assert httpx.post(ack, headers={"Authorization": f"Bearer {token}"}).status_code == 200

    other = tmp_path / "elsewhere.token"
    monkeypatch.setenv(TOKEN_ENV, "from-the-environment")
    with serving(create_app(db, token_file=other)) as base:
        ack = f"{base}/alerts/sat-1-2/ack"
        assert httpx.post(ack, headers={"Authorization": f"Bearer {token}"}).status_code == 401
        granted = httpx.post(ack, headers={"Authorization": "Bearer from-the-environment"})
        assert granted.status_code == 200
    assert not other.exists()

    monkeypatch.setenv(TOKEN_ENV, " ")
    with pytest.raises(TokenError, match=TOKEN_ENV):
        create_app(db)


def test_a_missing_store_is_refused_unless_created(tmp_path):
    with pytest.raises(StoreMissing, match="--create-db"):
        create_app(tmp_path / "typo.db", token=TOKEN)
    assert list(tmp_path.iterdir()) == []
    create_app(tmp_path / "new.db", token=TOKEN, create=True)
    assert (tmp_path / "new.db").is_file()


def test_query_bounds_answer_422_never_500(db):
    with serving(create_app(db, token=TOKEN)) as base:
        def status(**params):
            return httpx.get(f"{base}/alerts", params=params).status_code

        for bad in ({"offset": 2**63}, {"offset": 10**30}, {"offset": -1}, {"limit": 0},
                    {"limit": 1001}, {"since_t_s": "nan"}, {"until_t_s": "inf"},
                    {"severity": "BAD"}, {"sensor": "x" * 201}, {"satellite": "sat\x00-1"},
                    {"model": "\x00"}):
            assert status(**bad) == 422, bad
        last = httpx.get(f"{base}/alerts", params={"offset": 2**63 - 1}).json()
        assert last["items"] == [] and last["total"] == 4
        page = httpx.get(f"{base}/alerts", params={"limit": 2, "offset": 1}).json()
        assert [a["id"] for a in page["items"]] == ["sat-1-2", "sat-2-1"]
        assert httpx.get(f"{base}/alerts/{'x' * 201}").status_code == 422
        assert httpx.get(f"{base}/alerts/sat-1-1%00").status_code == 422
        nul_by = httpx.post(f"{base}/alerts/sat-1-1/ack", json={"by": "a\x00"}, headers=AUTH)
        assert nul_by.status_code == 422
        # every stored alert was raised by the detector "test"
        assert httpx.get(f"{base}/alerts", params={"model": "test"}).json()["total"] == 4
        assert httpx.get(f"{base}/alerts", params={"model": "rf@1"}).json()["total"] == 0
        assert status(model="x" * 201) == 422
        typo = httpx.get(f"{base}/alerts", params={"satelite": "sat-1", "status": "open"})
        assert typo.status_code == 422
        assert typo.json()["detail"][0]["loc"] == ["query", "satelite"]
        assert "satellite" in typo.json()["detail"][0]["msg"]
        backwards = httpx.get(f"{base}/alerts", params={"since_t_s": 900, "until_t_s": 100})
        assert backwards.status_code == 422 and "after until_t_s" in backwards.text
        assert status(since_t_s=100, until_t_s=100) == 200


def test_every_error_status_is_declared_with_its_model(sqlite_db):
    with serving(create_app(sqlite_db, token=TOKEN)) as base:
        spec = httpx.get(f"{base}/openapi.json").json()
    declared = {(path, method): set(op["responses"])
                for path, ops in spec["paths"].items() for method, op in ops.items()}
    assert declared == {("/health", "get"): {"200", "503"},
                        ("/alerts", "get"): {"200", "422"},
                        ("/alerts/{alert_id}", "get"): {"200", "404", "422"},
                        ("/alerts/{alert_id}/ack", "post"): {"200", "400", "401", "404",
                                                             "415", "422"},
                        ("/metrics", "get"): {"200"},
                        ("/models", "get"): {"200"},
                        ("/models/{name}", "get"): {"200", "404", "422"},
                        ("/models/{name}/versions/{version}", "get"): {"200", "404", "422"},
                        ("/models/{name}/versions", "post"): {"201", "400", "401", "413",
                                                              "415", "422"},
                        ("/models/{name}/aliases/{alias}", "put"): {"200", "400", "401", "404",
                                                                    "415", "422"},
                        ("/models/{name}/aliases/{alias}/rollback", "post"): {
                            "200", "400", "401", "404", "409", "415", "422"},
                        ("/models/{name}/aliases/{alias}/history", "get"): {"200", "404",
                                                                            "422"},
                        ("/models/{name}/aliases/shadow", "delete"): {"200", "400", "401",
                                                                      "404", "409", "422"},
                        ("/models/{name}/shadow", "get"): {"200", "404", "422"},
                        ("/models/{name}/swaps", "get"): {"200", "404", "422"},
                        ("/fleet", "get"): {"200"}}
    ack = spec["paths"]["/alerts/{alert_id}/ack"]["post"]["responses"]
    for code in ("400", "401", "404", "415"):
        schema = ack[code]["content"]["application/json"]["schema"]
        assert schema == {"$ref": "#/components/schemas/Problem"}
    assert spec["components"]["schemas"]["Problem"]["required"] == ["detail"]
    register = spec["paths"]["/models/{name}/versions"]["post"]["responses"]
    for code in ("400", "401", "413", "415"):
        schema = register[code]["content"]["application/json"]["schema"]
        assert schema == {"$ref": "#/components/schemas/Refused"}
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"


def test_swagger_ui_loads_from_local_files_only(sqlite_db):
    with serving(create_app(sqlite_db, token=TOKEN)) as base:
        page = httpx.get(f"{base}/docs")
        assert page.status_code == 200
        urls = set(re.findall(r"""(?:src|href)=["']([^"']+)["']""", page.text))
        urls |= set(re.findall(r"""url: ?["']([^"']+)["']""", page.text))
        assert "//" not in page.text.replace("://", "") and "http" not in page.text.lower()
        assert any(u.endswith(".js") for u in urls) and any(u.endswith(".css") for u in urls)
        assert "/openapi.json" in urls
        for url in urls:
            assert url.startswith("/"), url
            served = httpx.get(f"{base}{url}")
            assert served.status_code == 200 and len(served.content) > 100, url
        assert "validatorUrl" in page.text and '"validatorUrl": null' in page.text


def test_health_without_a_diagnosis_report_is_degraded(db):
    with serving(create_app(db, token=TOKEN)) as base:
        answer = httpx.get(f"{base}/health")
    body = answer.json()
    assert answer.status_code == 503 and body["status"] == "degraded"
    assert body["store"] == {"path": str(db), "reachable": True, "writable": True,
                             "open_alerts": 2}
    assert body["diagnose"]["present"] is False
    assert body["problems"] == ["no health report from the diagnosis process in the store"
                                " (is `fdir diagnose` running on this --db?)"]
    assert body["counters"]["samples"] == 1234


def test_health_follows_the_diagnosis_snapshot(db):
    writer = AlertStore(db, create=False)
    with serving(create_app(db, token=TOKEN, stale_after_s=5.0)) as base:
        writer.write_health("diagnose", {**snapshot(age_s=0.5), "model_version": "rf@2",
                                         "shadow_version": None})
        ok = httpx.get(f"{base}/health")
        body = ok.json()
        assert ok.status_code == 200 and body["status"] == "ok" and body["problems"] == []
        assert body["diagnose"]["model_version"] == "rf@2"
        assert body["diagnoses"]["diagnose"]["model_version"] == "rf@2"
        assert body["diagnose"]["shadow_version"] is None
        assert body["diagnose"]["present"] and body["diagnose"]["fresh"]
        assert 0.0 <= body["diagnose"]["age_s"] < 5.0
        assert 0.5 <= body["satellites"]["sat-1"]["last_sample_age_s"] < 5.5
        assert body["processes"] == {"satellite": {"alive": True}, "estimator": {"alive": True}}

        with writer.transaction() as aged:
            aged.execute("UPDATE health SET updated_at = updated_at - 60"
                         " WHERE component = 'diagnose'")
        stale = httpx.get(f"{base}/health")
        assert stale.status_code == 503 and not stale.json()["diagnose"]["fresh"]
        assert [p for p in stale.json()["problems"] if "last reported" in p
                and "stale after 5 s" in p]

        writer.write_health("diagnose", snapshot("degraded", ["telemetry gap: sat-1 sent"
                                                             " nothing for 7.0 s"], age_s=7.0))
        gap = httpx.get(f"{base}/health")
        assert gap.status_code == 503
        assert gap.json()["problems"] == ["diagnose: telemetry gap: sat-1 sent nothing for 7.0 s"]

        writer.write_health("diagnose", snapshot("degraded", alive=False))
        lost = httpx.get(f"{base}/health")
        assert lost.status_code == 503 and lost.json()["problems"] == [
            "process satellite is not alive"]

        not_a_number = snapshot()
        not_a_number["satellites"]["sat-1"]["last_sample_age_s"] = float("nan")
        for unreadable in ({"status": "fine", "satellites": []}, not_a_number):
            writer.write_health("diagnose", unreadable)
            answer = httpx.get(f"{base}/health")
            assert answer.status_code == 503
            assert answer.json()["problems"][0].startswith(
                "the diagnosis health report cannot be read")
    writer.close()


def test_health_is_degraded_while_another_writer_holds_the_store(db):
    writer = AlertStore(db, create=False)
    with serving(create_app(db, token=TOKEN)) as base:
        writer.write_health("diagnose", snapshot())
        assert httpx.get(f"{base}/health").status_code == 200
        with another_writer(db) as refusal:
            started = time.monotonic()
            blocked = httpx.get(f"{base}/health", timeout=10.0)
            waited_s = time.monotonic() - started
        assert blocked.status_code == 503 and blocked.json()["store"]["writable"] is False
        assert f"cannot be written: {refusal}" in " ".join(blocked.json()["problems"])
        assert waited_s < 5.0
        assert httpx.get(f"{base}/health").status_code == 200
    writer.close()


SERVE = """
import sys, uvicorn
from fdir.api.app import create_app
uvicorn.run(create_app(sys.argv[1], token="t"), host="127.0.0.1", port=int(sys.argv[2]),
            log_level="warning")
"""


def test_health_of_a_read_only_store_file_is_degraded(tmp_path, sqlite_db):
    db = sqlite_db
    store = AlertStore(db, create=False)
    store.write_health("diagnose", snapshot())
    store.close()
    os.chmod(db, 0o444)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    # root writes whatever the mode says unless it gives up overriding file permissions
    unprivileged = ([] if os.geteuid() != 0 else
                    ["setpriv", "--inh-caps=-dac_override,-dac_read_search",
                     "--bounding-set=-dac_override,-dac_read_search"])
    server = subprocess.Popen([*unprivileged, sys.executable, "-c", SERVE, str(db), str(port)])
    try:
        def answered():
            try:
                return httpx.get(f"http://127.0.0.1:{port}/health", timeout=2.0)
            except httpx.TransportError:
                assert server.poll() is None, "the API process exited"
                return None
        until(lambda: answered() is not None, 30, "the API process to answer")
        answer = answered()
    finally:
        server.terminate()
        server.wait(timeout=10)
    body = answer.json()
    assert answer.status_code == 503 and body["store"]["reachable"] is True
    assert body["store"]["writable"] is False
    assert any("readonly database" in p for p in body["problems"]), body["problems"]


def test_health_of_a_store_file_moved_away_is_degraded(tmp_path, sqlite_db):
    store = AlertStore(sqlite_db, create=False)
    store.write_health("diagnose", snapshot())
    store.close()
    with serving(create_app(sqlite_db, token=TOKEN, stale_after_s=600.0)) as base:
        assert httpx.get(f"{base}/health").status_code == 200
        for suffix in ("", "-wal", "-shm"):
            if Path(f"{sqlite_db}{suffix}").exists():
                os.rename(f"{sqlite_db}{suffix}", tmp_path / f"moved.db{suffix}")
        moved = httpx.get(f"{base}/health")
        assert moved.status_code == 503 and moved.json()["store"]["writable"] is False
        assert any("no longer the file opened" in p for p in moved.json()["problems"])


def _metrics(base: str) -> dict:
    """{(sample name, sorted labels): value} of one scrape."""
    text = httpx.get(f"{base}/metrics").text
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def test_metrics_match_the_store_and_count_requests(db, tmp_path):
    store = AlertStore(db, create=False)
    # decided on a replayed pass: stored, never sent
    store.record_command(command("c5", "sat-2-2"), sent=False)
    empty = tmp_path / "empty.db"
    AlertStore(empty).close()
    with serving(create_app(db, token=TOKEN)) as base, \
            serving(create_app(empty, token=TOKEN)) as other:
        for _ in range(3):
            httpx.get(f"{base}/alerts/nope")
        httpx.get(f"{base}/alerts/sat-1-1")
        m = _metrics(base)
        counts = store.alert_counts()
        for severity in ("WATCH", "WARNING", "DISTRESS", "CRITICAL"):
            for status in ("open", "closed"):
                key = ("fdir_alerts", (("severity", severity), ("status", status)))
                assert m[key] == counts.get((severity, status), 0)
        assert sum(v for (name, _), v in m.items() if name == "fdir_alerts") == 4
        commands = {s or "pending": n for s, n in store.command_counts().items()}
        assert commands["not_sent"] == 1 and commands["pending"] == 1
        for status in ("ack", "refused", "no_reply", "pending", "not_sent"):
            assert m[("fdir_commands", (("reply_status", status),))] == commands.get(status, 0)
        counters = store.counters()
        assert m[("fdir_samples_total", ())] == counters["samples"]
        for reason in ("schema", "stale"):
            assert m[("fdir_dropped_total", (("reason", reason),))] == \
                counters[f"dropped_{reason}"]
        assert m[("fdir_diagnose_counter", (("name", "commands_ack"),))] == 2
        latencies = store.command_latencies_ms()
        acked_s = [ms / 1e3 for s, ms in latencies if s == "ack"]
        ack = (("reply_status", "ack"),)
        assert m[("fdir_command_latency_seconds_count", ack)] == len(acked_s) == 2
        assert m[("fdir_command_latency_seconds_sum", ack)] == pytest.approx(sum(acked_s))
        assert m[("fdir_command_latency_seconds_bucket", (("le", "0.005"),) + ack)] == 1
        assert m[("fdir_command_latency_seconds_bucket", (("le", "0.05"),) + ack)] == 2
        assert m[("fdir_store_up", ())] == 1

        requests = {labels: v for (name, labels), v in m.items()
                    if name == "fdir_api_requests_total"}
        route = ("route", "/alerts/{alert_id}")
        assert requests[(("method", "GET"), route, ("status", "404"))] == 3
        assert requests[(("method", "GET"), route, ("status", "200"))] == 1

        # a second app in the same process has its own registry and store
        m2 = _metrics(other)
        assert sum(v for (name, _), v in m2.items() if name == "fdir_alerts") == 0
        assert not [k for k in m2 if k[0] == "fdir_api_requests_total"
                    and ("route", "/alerts/{alert_id}") in k[1]]
    store.close()


def test_an_alert_paged_critical_then_lowered_is_found_and_counted_by_its_peak(db):
    """fill's sat-1-2 opened CRITICAL; lowered to WATCH and closed, as the demo's sun
    reflection is, it is no longer CRITICAL but reached it: the peak filter finds it, the
    current-severity filter does not, and /metrics counts it as CRITICAL."""
    store = AlertStore(db, create=False)
    before = store.alert_counts()
    for kind, severity, t_s in (("updated", "WATCH", 400.0), ("closed", "WATCH", 500.0)):
        store.record_event(event("sat-1-2", kind, severity, t_s, sensor="magnetometer"))
    store.close()
    with serving(create_app(db, token=TOKEN)) as base:
        def found(**params):
            page = httpx.get(f"{base}/alerts", params=params)
            assert page.status_code == 200, page.text
            return page.json()["total"], [(a["id"], a["severity"], a["peak_severity"])
                                          for a in page.json()["items"]]

        lowered = ("sat-1-2", "WATCH", "CRITICAL")
        assert found(peak_severity="CRITICAL") == (1, [lowered])
        assert found(peak_severity="CRITICAL", status="closed", since_t_s=0.0) == \
            (1, [lowered])
        assert found(severity="CRITICAL") == (0, [])
        assert found(severity="WATCH", satellite="sat-1") == (1, [lowered])
        # the others never fell: their peak is what they are
        assert all(a[1] == a[2] for a in found()[1] if a[0] != "sat-1-2")
        assert httpx.get(f"{base}/alerts/sat-1-2").json()["peak_severity"] == "CRITICAL"
        assert httpx.get(f"{base}/alerts", params={"peak_severity": "BAD"}).status_code == 422

        m = _metrics(base)
        alerts = {dict(labels)["severity"] + " " + dict(labels)["status"]: v
                  for (name, labels), v in m.items() if name == "fdir_alerts" and v}
        assert alerts == {"CRITICAL closed": 1, "WARNING closed": 1, "WATCH closed": 1,
                          "DISTRESS open": 1}
        assert before[("CRITICAL", "open")] == 1 and ("CRITICAL", "closed") not in before
        text = httpx.get(f"{base}/metrics").text
        assert "# HELP fdir_alerts Alerts in the store by status and by the worst severity" \
            in text
        spec = httpx.get(f"{base}/openapi.json").json()
    parameters = {p["name"]: p for p in spec["paths"]["/alerts"]["get"]["parameters"]}
    assert "worst severity" in parameters["peak_severity"]["description"]
    assert "current severity" in parameters["severity"]["description"]
    alert = spec["components"]["schemas"]["Alert"]
    assert {"severity", "peak_severity"} <= set(alert["required"])


def test_schemathesis_finds_no_server_error_and_no_undeclared_status(db):
    import schemathesis
    from hypothesis import HealthCheck, given, settings
    from schemathesis.checks import not_a_server_error
    from schemathesis.specs.openapi.checks import status_code_conformance

    # a healthy system, so that /health answers 200 (a 503 would count as a server error)
    store = AlertStore(db, create=False)
    store.write_health("diagnose", snapshot())
    store.close()
    @schemathesis.serializer(*MEDIA_TYPES)
    def archive_bytes(ctx, value):  # the bundle upload's body is sent as it is generated
        return value if isinstance(value, bytes) else str(value).encode()

    with serving(create_app(db, token=TOKEN, stale_after_s=600.0)) as base:
        schema = schemathesis.openapi.from_url(f"{base}/openapi.json")
        operations = [result.ok() for result in schema.get_all_operations()]
        assert {op.label for op in operations} == {
            "GET /health", "GET /alerts", "GET /alerts/{alert_id}",
            "POST /alerts/{alert_id}/ack", "GET /metrics", "GET /models", "GET /models/{name}",
            "GET /models/{name}/versions/{version}", "POST /models/{name}/versions",
            "PUT /models/{name}/aliases/{alias}", "POST /models/{name}/aliases/{alias}/rollback",
            "GET /models/{name}/aliases/{alias}/history", "DELETE /models/{name}/aliases/shadow",
            "GET /models/{name}/shadow", "GET /models/{name}/swaps", "GET /fleet"}
        statuses = set()
        positive, negative = (schemathesis.GenerationMode.POSITIVE,
                              schemathesis.GenerationMode.NEGATIVE)
        for op in operations:
            runs = [(positive, {})]
            if any(len(params) for params in (op.path_parameters, op.query, op.body)):
                runs.append((negative, {}))  # negative cases need an input to break
            if "alert_id" in [p.name for p in op.path_parameters]:
                # random ids are all unknown: also the ids of stored alerts
                runs.append((positive, {"path_parameters": {"alert_id": "sat-2-2"}}))
            for mode, fixed in runs:
                @settings(max_examples=40, deadline=None, database=None, derandomize=True,
                          suppress_health_check=list(HealthCheck))
                @given(case=op.as_strategy(generation_mode=mode, **fixed))
                def exercise(case):
                    response = case.call_and_validate(
                        base_url=base, headers=AUTH, timeout=10,
                        checks=[not_a_server_error, status_code_conformance])
                    statuses.add((case.operation.label, response.status_code))

                exercise()
        assert {("POST /alerts/{alert_id}/ack", 200), ("POST /alerts/{alert_id}/ack", 404),
                ("GET /alerts/{alert_id}", 200), ("GET /alerts/{alert_id}", 404)} <= statuses
        assert ("GET /alerts", 200) in statuses and ("GET /alerts", 422) in statuses
        # the registry's code is reached, past the token and the parameters' checks
        assert {("GET /models/{name}", 404), ("POST /models/{name}/versions", 400),
                ("PUT /models/{name}/aliases/{alias}", 404), ("GET /models", 200)} <= statuses
