"""kill -9 of the estimator, the diagnosis or the satellite, then a restart: the loop is back
with the right sensor set within 5 s of the restart, and what happened is on record (logs,
counters, the alert history), not silently lost. Real processes, real-time mode (20 times
real time), clients of a router on a free loopback port."""

import signal
import subprocess
import sys
import threading
import time

import pytest

from fdir import telemetry
from fdir.service import zenoh_io
from fdir.service.store import AlertStore

from zenoh_helpers import until

SATELLITE = "cubesat-restart"
SCENARIO = f"""
[satellite]
id = "{SATELLITE}"

[orbit]
epoch = "2026-06-21T00:00:00Z"
mean_anomaly_deg = 120.0   # a sunlit start: the sun sensor has readings for an hour

[run]
duration_s = 2000

[[anomaly]]
kind = "bias"
sensor = "sun_sensor"
bias_deg = 5.0
start_s = 30
"""
SPEED = "20"
BACK_WITHIN_S = 5.0


class _Loop:
    """The three processes, a router, and a watch on the estimates."""

    def __init__(self, tmp_path):
        self.tmp = tmp_path
        self.scenario = tmp_path / "restart.toml"
        self.scenario.write_text(SCENARIO)
        self.db = tmp_path / "alerts.db"
        self.hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
        self.router = zenoh_io.open_session(listen=[self.hub], mode="router")
        self.bus = zenoh_io.ZenohBus(self.router)
        self.lock = threading.Lock()
        self.estimates = []  # (arrival, estimator session, satellite session, t_s, excluded)
        self.bus.subscribe(telemetry.key(SATELLITE, "estimate"), self._on_estimate)
        self.procs = {}
        self.logs = {}

    def _on_estimate(self, key, m):
        with self.lock:
            self.estimates.append((time.monotonic(), m["session"], m["source"]["session"],
                                   m["t_s"], m["excluded"]))

    def start(self, name):
        args = {"diagnose": ["diagnose", "--db", str(self.db), "--create-db"],
                "estimator": ["estimator", "--scenario", str(self.scenario), "--recovery",
                              "reset"],
                "satellite": ["satellite", "--scenario", str(self.scenario), "--speed", SPEED]}
        log = open(self.tmp / f"{name}-{len(self.logs)}.log", "w")
        self.logs.setdefault(name, []).append(log.name)
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "fdir.service.cli", *args[name], "--mode", "client",
             "--connect", self.hub], stdout=log, stderr=subprocess.STDOUT)
        return time.monotonic()

    def kill(self, name):
        self.procs[name].send_signal(signal.SIGKILL)
        self.procs[name].wait(timeout=10)

    def latest(self):
        with self.lock:
            return self.estimates[-1] if self.estimates else None

    def since(self, moment):
        with self.lock:
            return [e for e in self.estimates if e[0] >= moment]

    def log_text(self, name):
        return "".join(open(path).read() for path in self.logs[name])

    def close(self):
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        self.bus.close()
        self.router.close()


@pytest.fixture
def loop(tmp_path):
    made = _Loop(tmp_path)
    made.start("diagnose")
    made.start("estimator")
    time.sleep(1.0)
    made.start("satellite")
    try:
        until(lambda: made.latest() is not None and "sun_sensor" in made.latest()[4], 60,
              "the biased sun sensor excluded")
        yield made
    finally:
        made.close()


def _back(loop, restarted, wanted, what):
    until(lambda: any(e[4] == wanted for e in loop.since(restarted)), 30, what)
    first = next(e for e in loop.since(restarted) if e[4] == wanted)
    return first[0] - restarted


def test_a_killed_estimator_restarts_and_gets_its_exclusion_back(loop):
    before = loop.latest()[1]
    loop.kill("estimator")
    time.sleep(1.0)
    restarted = loop.start("estimator")
    took = _back(loop, restarted, ["sun_sensor"], "the sun sensor excluded again")
    print(f"estimator restart: sun sensor excluded again {took:.2f} s after the restart")
    assert took < BACK_WITHIN_S, took
    new = [e for e in loop.since(restarted) if e[1] != before]
    assert new and new[0][4] == []  # the new estimator started with nothing excluded...
    assert ["sun_sensor"] in [e[4] for e in new[:20]]  # ...and was told again at once
    assert "started mid-pass" in loop.log_text("estimator")
    assert "no command for step" in loop.log_text("satellite")  # the outage is on record
    assert "new estimator session" in loop.log_text("diagnose")


def test_a_killed_diagnosis_restarts_and_takes_its_open_alert_over(loop):
    killed = time.monotonic()
    loop.kill("diagnose")
    # nobody renews the lease (60 s of message time, 3 s here): the exclusion lapses
    lapsed = _back(loop, killed, [], "the unrenewed exclusion lapsed")
    assert lapsed < 60 / float(SPEED) + 1.0, lapsed
    restarted = loop.start("diagnose")
    took = _back(loop, restarted, ["sun_sensor"], "the sun sensor excluded after the restart")
    print(f"diagnosis restart: sun sensor excluded {took:.2f} s after the restart")
    assert took < BACK_WITHIN_S, took
    until(lambda: any(e["event"] == "resumed" for e in AlertStore(loop.db).events()), 10,
          "the open alert resumed")
    store = AlertStore(loop.db)
    sun = [a for a in store.alerts(sensor="sun_sensor", limit=100)[0]]
    events = [e["event"] for e in store.events() if e["sensor"] == "sun_sensor"]
    store.close()
    assert len(sun) == 1 and sun[0]["status"] == "open"  # taken over: no second alert
    assert events[0] == "opened" and "resumed" in events
    assert "taking over 1 open alert" in loop.log_text("diagnose")
    assert "lapsed at" in loop.log_text("estimator")


def test_a_killed_satellite_restarts_its_pass_and_the_loop_follows(loop):
    old_session = loop.latest()[2]
    loop.kill("satellite")
    time.sleep(1.0)
    restarted = loop.start("satellite")
    until(lambda: any(e[2] != old_session for e in loop.since(restarted)), 30,
          "estimates of the new pass")
    new = [e for e in loop.since(restarted) if e[2] != old_session]
    assert new[0][3] < 5.0 and new[0][4] == []  # t = 0 again, nothing excluded before the bias
    assert new[0][0] - restarted < BACK_WITHIN_S
    took = _back(loop, restarted, ["sun_sensor"], "the sun sensor excluded in the new pass")
    assert took < BACK_WITHIN_S + 30 / float(SPEED), took  # the bias starts at t = 30 s
    assert "new satellite session" in loop.log_text("estimator")
    store = AlertStore(loop.db)
    closed = [a for a in store.alerts(sensor="sun_sensor", limit=100)[0]
              if a["status"] == "closed"]
    store.close()
    assert closed and "restarted" in closed[0]["close_reason"]
