"""The dashboard. Its live feed over the in-memory bus: a point joined from the estimate, the
`diagnosed` watermark and the truth in whatever order they come, put out without a watermark
when none comes, and the event stream served over HTTP (snapshot first, then points and
alerts). Then in a real headless browser: Debian's chromium (/usr/bin/chromium) driven by
Playwright. Over a filled store, the page loads its three views with no console error and no
request to anywhere but the API; over a real `fdir demo --serve` (its child processes over
Zenoh, the API's live feed connected to the demo's router), an alert appears on the page
within 2 s of its publication on the bus (seen by a Zenoh subscriber of the test), the
plotted points are within 1 s of the diagnosis's watermarks, and the acknowledgement clicked
on the page reaches the SQLite store; and the page reconnects by itself when the API goes
away and comes back. Screenshots are saved to the
test's tmp folder (or $FDIR_TEST_ARTIFACTS) and their paths printed."""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
import uvicorn
from cli_helpers import FDIR
from playwright.sync_api import sync_playwright
from store_helpers import event, fill
from test_api import TOKEN, serving
from zenoh_helpers import until

import httpx
import numpy as np

from fdir import telemetry
from fdir.api.app import create_app
from fdir.api.dashboard import state_of
from fdir.api.live import LiveFeed
from fdir.service import messages, zenoh_io
from fdir.service.bus import InMemoryBus
from fdir.service.pipeline import DiagnosisPipeline
from fdir.service.store import AlertStore
from fdir.telemetry import SENSORS

CHROMIUM = "/usr/bin/chromium"
VIEWPORT = {"width": 1920, "height": 1080}
APPEARS_WITHIN_S = 2.0


EPOCH = "2026-06-21T00:00:00Z"
SAT = "sat-live"


def _head(t_s: float, session: str, sequence: int) -> dict:
    return {"satellite": SAT, "time": f"2026-06-21T00:00:{int(t_s):02d}Z", "t_s": t_s,
            "session": session, "sequence": sequence}


def _step(k: int, sun_residual: float = 0.01) -> dict:
    """The estimate, diagnosed watermark and truth of step k, valid against their schemas:
    every sensor's innovation covariance is 0.01 I, so a residual r along x has NIS 100 r²."""
    source = {"session": "space", "sequence": k}
    innovation = np.zeros((4, 3))
    innovation[SENSORS.index("sun_sensor"), 0] = sun_residual
    estimate = messages.estimate_message(
        _head(k, "ground", k), source, x=[0, 0, 0, 0, 0, 0, 1],
        p_diag=[1e-8, 1e-8, 1e-8, 1e-6, 4e-6, 9e-6, 1e-6], innovation=innovation,
        cov=np.tile(np.eye(3) * 0.01, (4, 1, 1)), valid=[True, True, True, False],
        applied=[True, True, True, False], excluded=[False, False, False, False], mode=0)
    diagnosed = {**_head(k, "diag", k), "source": source, "commands": 0,
                 "statistic": {"sun_sensor": 100 * sun_residual ** 2}, "threshold": 25.9}
    angle = np.radians(0.5)  # the truth is 0.5 deg off about x
    truth = messages.truth_message(_head(k, "space", k), [np.sin(angle / 2), 0, 0,
                                                           np.cos(angle / 2)],
                                   [0, 0, 0], [0, 0, 0], k % 2 == 0, [])
    out = {"estimate": estimate, "diagnosed": diagnosed, "truth": truth}
    for kind, message in out.items():  # what the bus would carry
        assert telemetry.decode(kind, telemetry.encode(message)) == message
    return out


def test_the_feed_joins_a_step_in_any_order_and_settles_one_without_a_watermark():
    bus = InMemoryBus()
    now = [1000.0]
    feed = LiveFeed(bus, settle_s=0.5, clock=lambda: now[0])
    first, second, third = _step(0), _step(1, sun_residual=2.0), _step(2)
    for kind in ("diagnosed", "truth", "estimate"):
        bus.publish(telemetry.key(SAT, kind), first[kind])
    for kind in ("estimate", "truth", "diagnosed"):
        bus.publish(telemetry.key(SAT, kind), second[kind])
    bus.publish(telemetry.key(SAT, "estimate"), third["estimate"])
    number, after = feed.since(0)
    assert [kind for kind, _ in after] == ["point", "point"]
    point = after[1][1]
    assert point["t_s"] == 1 and point["x"] == 1782000001.0
    assert point["nis"]["sun_sensor"] == pytest.approx(400.0)
    assert point["statistic"] == {"sun_sensor": 400.0} and point["threshold"] == 25.9
    assert point["error_deg"] == pytest.approx(0.5) and point["eclipse"] is False
    assert point["sigma_attitude_deg"] == pytest.approx(
        [np.degrees(2e-3), np.degrees(4e-3), np.degrees(6e-3)])
    assert "horizon_sensor" in point["nis"] and "star_tracker" not in point["nis"]

    assert feed.since(number) == (number, [])  # step 2 waits for its watermark
    now[0] += 0.6
    number, after = feed.since(number)
    assert [(kind, data["t_s"], data["statistic"]) for kind, data in after] == [
        ("point", 2, {})]
    alert = {**_head(2, "diag", 0), "source": {"session": "space", "sequence": 2},
             "alert_id": "a-1", "event": "opened", "sensor": "sun_sensor",
             "severity": "WARNING", "status": "open", "statistic": 400.0, "threshold": 25.9,
             "detector": "test", "reason": "test"}
    bus.publish(telemetry.key(SAT, "alerts"), alert)
    assert feed.since(number) == (number + 1, [("alert", alert)])
    assert [p["t_s"] for p in feed.snapshot()[1][SAT]] == [0, 1, 2]
    feed.close()


def test_the_baseline_diagnosis_watermark_carries_each_sensors_nis_and_the_threshold():
    pipeline = DiagnosisPipeline()
    out = pipeline.feed(telemetry.key(SAT, "estimate"), _step(0, sun_residual=0.3)["estimate"])
    diagnosed = telemetry.decode("diagnosed", telemetry.encode(out.diagnosed))
    assert diagnosed["statistic"] == pytest.approx(
        {"magnetometer": 0.0, "horizon_sensor": 0.0, "sun_sensor": 9.0})
    assert diagnosed["threshold"] == pytest.approx(25.9, abs=0.01)  # chi2(3) at 1 - 1e-5
    assert "features" not in diagnosed


def test_a_reader_fallen_behind_the_log_starts_again_from_a_snapshot():
    bus = InMemoryBus()
    feed = LiveFeed(bus)
    feed.log = type(feed.log)(maxlen=3)
    for k in range(5):
        step = _step(k)
        for kind in ("estimate", "diagnosed"):
            bus.publish(telemetry.key(SAT, kind), step[kind])
    assert feed.since(1) == (5, None)  # the log holds numbers 3 to 5 (steps 2 to 4)
    assert [data["t_s"] for _, data in feed.since(2)[1]] == [2, 3, 4]  # numbers 3 to 5
    feed.close()


def test_a_satellites_state_is_the_worst_of_its_alerts_and_its_silence():
    sensor = [{"kind": "sensor", "severity": "WARNING"}]
    assert state_of([], None) == "nominal"
    assert state_of(sensor, 1.0) == "warning"
    assert state_of(sensor, 6.0) == "telemetry gap"
    assert state_of(sensor + [{"kind": "telemetry_gap", "severity": "WARNING"}], 0.0) == \
        "telemetry gap"
    assert state_of([{"kind": "sensor", "severity": "DISTRESS"}], 60.0) == "distress"


def _events(lines, count: int) -> list[tuple[str, object]]:
    out, kind = [], None
    for line in lines:
        if line.startswith("event: "):
            kind = line[len("event: "):]
        elif line.startswith("data: "):
            out.append((kind, json.loads(line[len("data: "):])))
            if len(out) == count:
                return out
    raise AssertionError(f"the stream ended after {len(out)} of {count} events")


def test_the_event_stream_sends_a_snapshot_then_points_and_alerts(tmp_path):
    bus = InMemoryBus()
    step = _step(0)
    for kind in ("estimate", "diagnosed"):
        bus.publish(telemetry.key(SAT, kind), step[kind])  # before the app: not in its feed
    with serving(create_app(tmp_path / "alerts.db", token=TOKEN, create=True, bus=bus)) as base:
        with httpx.stream("GET", f"{base}/live", timeout=10) as response:
            assert response.headers["content-type"].startswith("text/event-stream")
            lines = response.iter_lines()
            assert _events(lines, 1) == [("snapshot", {})]
            for k in (1, 2):
                for kind in ("estimate", "diagnosed"):
                    bus.publish(telemetry.key(SAT, kind), _step(k)[kind])
            (kind, points), = _events(lines, 1)
            assert kind == "points" and [p["t_s"] for p in points] in ([1, 2], [1])
        with httpx.stream("GET", f"{base}/live", timeout=10) as response:
            (kind, snapshot), = _events(response.iter_lines(), 1)
            assert kind == "snapshot" and [p["t_s"] for p in snapshot[SAT]] == [1, 2]
        fleet = httpx.get(f"{base}/fleet").json()
        assert fleet["live"] is True
        assert [(s["satellite"], s["state"], s["excluded"], s["mode"])
                for s in fleet["satellites"]] == [(SAT, "nominal", [], "nadir")]


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=CHROMIUM)
        try:
            yield launched
        finally:
            launched.close()


class Watched:
    """A page with its console errors, uncaught exceptions and requests recorded."""

    def __init__(self, browser, base: str):
        self.base = base
        self.context = browser.new_context(viewport=VIEWPORT)
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.elsewhere: list[str] = []
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(f"uncaught: {e}"))
        self.page.on("request", lambda r: r.url.startswith(base + "/")
                     or r.url.startswith("data:") or self.elsewhere.append(r.url))

    def close(self):
        self.context.close()


def artifact(tmp_path: Path, name: str) -> Path:
    folder = Path(os.environ.get("FDIR_TEST_ARTIFACTS", tmp_path))
    folder.mkdir(parents=True, exist_ok=True)
    return folder / name


def registered(store: AlertStore) -> None:
    """The registry's index of three versions of `nis-tree`: production moved from 1 to 2,
    3 the shadow, which agreed with production on 990 of 1000 samples."""
    at = "2026-06-21T00:00:00Z"
    with store.transaction() as db:
        for version in (1, 2, 3):
            db.execute("INSERT INTO model_versions VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                       ("nis-tree", version, f"versions/nis-tree/{version}", "ab" * 32, "{}",
                        2048 * version, at, "alice"))
        for alias, source, target, reason in (("production", None, 1, "validated"),
                                              ("production", 1, 2, "faster"),
                                              ("shadow", None, 3, "trial")):
            db.execute("INSERT INTO alias_moves (name, alias, from_version, to_version,"
                       " moved_by, moved_at, reason) VALUES (?, ?, ?, ?, ?, ?, ?)",
                       ("nis-tree", alias, source, target, "alice", at, reason))
        db.execute("INSERT INTO model_aliases VALUES ('nis-tree', 'production', 2, 2),"
                   " ('nis-tree', 'shadow', 3, 3)")
        db.execute("INSERT INTO shadow_versions VALUES ('nis-tree', 3, 1000, 990, 10, 12, 4,"
                   " ?, ?)", (at, at))


def test_a_store_of_past_passes_shows_its_satellites_history_not_an_empty_store(tmp_path,
                                                                             browser):
    db = tmp_path / "alerts.db"
    store = AlertStore(db)
    # a demo kept with --workdir: its one alert closed, its diagnosis gone, nothing live
    store.record_event(event("refl-1", satellite="cubesat-refl", t_s=60.0))
    store.record_event(event("refl-1", kind="closed", satellite="cubesat-refl", t_s=120.0))
    store.close()
    with serving(create_app(db, token=TOKEN)) as base:
        watched = Watched(browser, base)
        page = watched.page
        try:
            page.goto(f"{base}/")
            page.wait_for_selector("#fleet-table .empty-row >> text=alert history of 1")
            assert "(cubesat-refl)" in page.inner_text("#fleet-table .empty-row")
            page.click('button[data-view="satellite"]')
            page.wait_for_selector('#timeline tr[data-alert-id="refl-1"]')
        finally:
            watched.close()
    assert watched.errors == []


def test_the_page_loads_its_views_with_no_console_error_nor_external_request(
        tmp_path, browser):
    db = tmp_path / "alerts.db"
    store = AlertStore(db)
    fill(store)
    # paged CRITICAL, lowered once its sensor was out, closed
    for kind, severity, t_s in (("opened", "CRITICAL", 400.0), ("updated", "WATCH", 410.0),
                                ("closed", "WATCH", 500.0)):
        store.record_event(event("sat-1-3", kind, severity, t_s))
    registered(store)
    store.close()
    with serving(create_app(db, token=TOKEN)) as base:
        watched = Watched(browser, base)
        page = watched.page
        try:
            response = page.goto(f"{base}/")
            assert response.headers["content-security-policy"].startswith("default-src 'self'")
            page.wait_for_selector("#fleet-table tr[data-satellite]")
            # worst first: sat-1 has a CRITICAL alert open, sat-2 a DISTRESS one
            order = page.locator("#fleet-table tr[data-satellite]").evaluate_all(
                "rows => rows.map(r => [r.dataset.satellite, r.cells[0].textContent])")
            assert order == [["sat-1", "critical"], ["sat-2", "distress"]]
            page.wait_for_function(
                "() => document.querySelectorAll('#open-table tr[data-alert-id]').length === 2")
            page.wait_for_selector('#link[data-state="unavailable"]')
            assert page.locator("button[data-ack]").first.is_disabled()  # no token given

            page.click('button[data-view="satellite"]')
            page.wait_for_function("""() => document.querySelector(
                '#timeline tr[data-alert-id="sat-1-2"]')?.cells[4].textContent.includes('ack')""")
            assert "exclude sun_sensor → ack · 42.0 ms" in page.inner_text(
                '#timeline tr[data-alert-id="sat-1-2"]')
            assert "closed after 240 s" in page.inner_text('#timeline tr[data-alert-id="sat-1-1"]')
            # the severity column: what an alert is now, and the worst it reached if worse,
            # each with its own label and mark
            lowered = page.locator('#timeline tr[data-alert-id="sat-1-3"] td').nth(1)
            assert lowered.inner_text() == "WATCH (peak CRITICAL)"
            assert lowered.locator(".sev.watch").count() == 1
            assert lowered.locator(".peak .sev.critical").count() == 1
            marks = lowered.locator(".sev").evaluate_all(
                "badges => badges.map(b => getComputedStyle(b, '::before').content)")
            assert marks == ['"◔"', '"■"']
            kept = page.locator('#timeline tr[data-alert-id="sat-1-2"] td').nth(1)
            assert kept.inner_text() == "CRITICAL" and kept.locator(".peak").count() == 0

            # a laptop's screen as well as a 1080p one: nothing wider than the window
            for viewport in ({"width": 1366, "height": 768}, VIEWPORT):
                page.set_viewport_size(viewport)
                assert page.evaluate("() => document.documentElement.scrollWidth") <= \
                    viewport["width"]

            page.click('button[data-view="models"]')
            card = page.wait_for_selector('[data-model="nis-tree"]').inner_text()
            for shown in ("production\nnis-tree@2", "shadow\nnis-tree@3", "@1 → @2",
                          "faster", "99.00 %", "10 / 12"):
                assert shown in card, shown
            shot = artifact(tmp_path, "dashboard-store.png")
            page.screenshot(path=str(shot), full_page=True)
            print(f"screenshot: {shot}")
        finally:
            watched.close()
    assert watched.errors == []
    assert watched.elsewhere == []


@contextmanager
def served_on(port: int, app):
    """`app` served on loopback `port` by uvicorn in a thread, stopped as `fdir api` stops:
    its event streams ended first (uvicorn closes the socket)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", port))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        until(lambda: server.started or not thread.is_alive(), 20, "the API server to start")
        yield
    finally:
        app.state.stop_streams()
        server.should_exit = True
        thread.join(timeout=10)
    assert not thread.is_alive(), "the API server did not stop"


def test_the_page_reconnects_when_the_api_goes_away_and_comes_back(tmp_path, browser):
    bus = InMemoryBus()
    db = tmp_path / "alerts.db"
    port = zenoh_io.free_port()
    base = f"http://127.0.0.1:{port}"
    watched = Watched(browser, base)
    page = watched.page
    try:
        with served_on(port, create_app(db, token=TOKEN, create=True, bus=bus)):
            page.goto(f"{base}/#satellite")
            page.wait_for_selector('#link[data-state="live"]')
            step = _step(0)
            for kind in ("estimate", "diagnosed"):
                bus.publish(telemetry.key(SAT, kind), step[kind])
            page.wait_for_function(f"() => S.points['{SAT}']?.length === 1")
        page.wait_for_selector('#link[data-state="reconnecting"]', timeout=10_000)
        snapshots = page.evaluate("() => S.snapshots")
        with served_on(port, create_app(db, token=TOKEN, bus=bus)):
            page.wait_for_selector('#link[data-state="live"]', timeout=10_000)
            page.wait_for_function(f"() => S.snapshots > {snapshots}")
            step = _step(1)
            for kind in ("estimate", "diagnosed"):
                bus.publish(telemetry.key(SAT, kind), step[kind])
            # the new API's feed started empty: its snapshot, then the new point
            page.wait_for_function(f"() => S.points['{SAT}']?.length === 1 && "
                                   f"S.points['{SAT}'][0].t_s === 1")
    finally:
        watched.close()


def _demo(workdir: Path, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [FDIR, "demo", "--serve", "--scenario", "bias_early", "--orbits", "0.02",
         "--speed", "4", "--quiet", "--workdir", str(workdir), "--port", str(port)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        start_new_session=True)


def _lines(stream, into: queue.Queue):
    for line in stream:
        into.put(line)


def test_a_demo_alert_appears_within_2_s_and_its_acknowledgement_reaches_the_store(
        tmp_path, browser):
    workdir, port = tmp_path / "demo", zenoh_io.free_port()
    demo = _demo(workdir, port)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_lines, args=(demo.stderr, lines), daemon=True).start()
    session = bus = watched = None
    try:
        router = url = None
        deadline = time.monotonic() + 120
        while url is None:
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            router = router or (re.search(r"router (tcp/\S+),", line) or [None, None])[1]
            found = re.search(r"Dashboard on (http://\S+/) ", line)
            url = found[1] if found else None
        assert router is not None and url == f"http://127.0.0.1:{port}/"
        session = zenoh_io.open_session(connect=[router], mode="client")
        bus = zenoh_io.ZenohBus(session)
        published: queue.Queue = queue.Queue()
        bus.subscribe(telemetry.all_satellites("alerts"), lambda key, m: m["event"] == "opened"
                      and published.put((m, time.monotonic())))
        diagnosed = []  # (sample time, when the test saw its watermark)
        bus.subscribe(telemetry.all_satellites("diagnosed"),
                      lambda key, m: diagnosed.append((m["t_s"], time.monotonic())))

        watched = Watched(browser, url.rstrip("/"))
        page = watched.page
        page.goto(f"{url}#satellite")
        page.wait_for_selector('#link[data-state="live"]')
        page.fill("#operator", "test-operator")
        page.fill("#token", Path(f"{workdir}/alerts.db.token").read_text().strip())
        page.click("#token-save")
        page.wait_for_selector('#sat-select option[value="cubesat-lat"]', state="attached",
                               timeout=30_000)
        page.wait_for_selector("#timeline .empty-row >> text=No alert for this satellite.")
        assert published.empty(), "the alert came before the page was ready: slow the demo"

        alert, seen = published.get(timeout=60)
        remaining_ms = (APPEARS_WITHIN_S - (time.monotonic() - seen)) * 1e3
        row = f'#timeline tr[data-alert-id="{alert["alert_id"]}"]'
        page.wait_for_selector(row, timeout=max(remaining_ms, 1))
        assert time.monotonic() - seen <= APPEARS_WITHIN_S
        assert alert["sensor"] in page.inner_text(row)
        # and the plotted points are at most 1 s behind the diagnosis
        t_s, seen = diagnosed[-1]
        page.wait_for_function(f"() => S.points['cubesat-lat'].at(-1).t_s >= {t_s}",
                               timeout=max((1.0 - (time.monotonic() - seen)) * 1e3, 1))
        page.wait_for_selector(f'#fleet-table [data-alert-id="{alert["alert_id"]}"]',
                               state="attached")

        page.click(f'#timeline button[data-ack="{alert["alert_id"]}"]')
        db = sqlite3.connect(f"file:{workdir}/alerts.db?mode=ro", uri=True)
        try:
            def acked():
                return db.execute("SELECT acked, acked_by FROM alerts WHERE id = ?",
                                  (alert["alert_id"],)).fetchone()
            until(lambda: acked() == (1, "test-operator"), 5, "the acknowledgement stored")
        finally:
            db.close()
        page.wait_for_selector(f'#timeline tr[data-alert-id="{alert["alert_id"]}"] '
                               '>> text=test-operator')
        # the plots have the live points: the pass's estimate error against the truth
        page.wait_for_function("() => document.querySelectorAll('#c-error canvas').length")
        shot = artifact(tmp_path, "dashboard-demo.png")
        page.screenshot(path=str(shot), full_page=True)
        print(f"screenshot: {shot}")
        assert watched.errors == []
        assert watched.elsewhere == []

    finally:
        if watched is not None:
            watched.close()
        if bus is not None:
            bus.close()
        if session is not None:
            session.close()
        if demo.poll() is None:
            demo.send_signal(signal.SIGTERM)
        try:
            demo.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(demo.pid, signal.SIGKILL)
            demo.wait()
    shutil.rmtree(workdir, ignore_errors=True)
