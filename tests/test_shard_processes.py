"""Sharded diagnosis with real processes: `fdir router` (from a config file, and with
docker/zenoh-router.json5 and its credentials), two `fdir diagnose --shard I/2` workers as its
clients on one SQLite store, and this test publishing estimates for eight satellites. Each
satellite is diagnosed by exactly one worker, each writes its own health snapshot and /health's
satellites are their union; after a SIGKILL of one, the other diagnoses its satellites within
10 s and resumes the open alert of one of them instead of opening another, and the killed one's
snapshot stays, goes stale and is named in /health; the survivor, stopped with SIGTERM,
removes its own."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import pytest

from fdir import telemetry
from fdir.api.health import check
from fdir.service import zenoh_io
from fdir.service.shard import owner, token_key
from fdir.service.store import AlertStore

from cli_helpers import FDIR, one_line_error
from shard_helpers import estimate
from zenoh_helpers import until

SATELLITES = [f"sat-{i}" for i in range(8)]
TAKEOVER_WITHIN_S = 10.0
RATE_HZ = 20.0


@contextmanager
def process(*args, log=None):
    """`fdir ARGS` running; SIGTERM at the end (SIGKILL if it does not stop in 15 s)."""
    proc = subprocess.Popen([FDIR, *map(str, args)], stdout=log or subprocess.DEVNULL,
                            stderr=subprocess.STDOUT if log else subprocess.DEVNULL)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


@contextmanager
def listening(proc, endpoint: str, timeout_s: float = 30.0):
    """Until `proc` (a router) accepts TCP connections on `endpoint`."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)

    def accepts() -> bool:
        assert proc.poll() is None, f"the router exited with {proc.returncode}"
        with socket.socket() as s:
            return s.connect_ex((host, int(port))) == 0
    until(accepts, timeout_s, f"the router listening on {endpoint}")
    yield


class _Fleet:
    """Estimates of SATELLITES at RATE_HZ from a client of the router, and what comes back:
    per satellite, the session of every `diagnosed` watermark, with its arrival."""

    def __init__(self, hub: str):
        self.session = zenoh_io.open_session(connect=[hub], mode="client")
        self.bus = zenoh_io.ZenohBus(self.session)
        self.lock = threading.Lock()
        self.diagnosed: list[tuple[float, str, str]] = []  # (arrival, satellite, session)
        self.shards: dict[str, int] = {}  # session -> shard index, from the shard tokens
        self.bus.subscribe(telemetry.all_satellites("diagnosed"), self._on_diagnosed)
        self.bus.watch_alive(token_key(2), self._on_shard)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._fly, daemon=True)

    def _on_diagnosed(self, key, m):
        with self.lock:
            self.diagnosed.append((time.monotonic(), m["satellite"], m["session"]))

    def _on_shard(self, key, alive):
        index, session = key.split("/")[-2:]
        if alive:
            self.shards[session] = int(index)

    def _fly(self):
        k = 0
        while not self.stop.wait(1.0 / RATE_HZ):
            for s in SATELLITES:
                self.bus.publish(telemetry.key(s, "estimate"), estimate(
                    s, k, "estimator0", "satellite0", "sun_sensor" if s == FAULTY else None))
            k += 1

    def served_by(self, since: float) -> dict[str, set[int]]:
        """Per satellite, the shards that diagnosed it since `since` (monotonic)."""
        with self.lock:
            rows = [r for r in self.diagnosed if r[0] >= since]
        out = {s: set() for s in SATELLITES}
        for _, satellite, session in rows:
            out[satellite].add(self.shards.get(session, 0))
        return out

    def close(self):
        self.stop.set()
        self.thread.join(timeout=5)
        self.bus.close()
        self.session.close()


COMPONENTS = ("diagnose/1of2", "diagnose/2of2")
SHARE = {i: [s for s in SATELLITES if owner(s, [1, 2]) == i] for i in (1, 2)}
FAULTY = SHARE[2][0]


def test_two_shards_split_the_fleet_and_the_survivor_of_a_sigkill_takes_over(tmp_path):
    assert SHARE[1] and SHARE[2]
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    db = tmp_path / "alerts.db"
    AlertStore(db).close()
    client = ["--mode", "client", "--connect", hub]
    logs = [open(tmp_path / f"shard-{i}.log", "w") for i in (1, 2)]
    with process("router", "--listen", hub) as router, \
            listening(router, hub), \
            process("diagnose", "--db", db, "--shard", "1/2", "--takeover-s", "1",
                    "--command-timeout-s", "0.2", *client, log=logs[0]) as first, \
            process("diagnose", "--db", db, "--shard", "2/2", "--takeover-s", "1",
                    "--command-timeout-s", "0.2", *client, log=logs[1]) as second:
        fleet = _Fleet(hub)
        try:
            until(lambda: sorted(fleet.shards.values()) == [1, 2], 60, "both shards alive")
            fleet.thread.start()
            start = time.monotonic()
            until(lambda: all(fleet.served_by(start).values()), 30,
                  "every satellite diagnosed")
            time.sleep(1.0)  # a second of steady state: nobody serves another's satellite
            served = fleet.served_by(start)
            for i in (1, 2):
                for s in SHARE[i]:
                    assert served[s] == {i}, (s, served[s])
            until(lambda: any(a["satellite"] == FAULTY for a in _open_alerts(db)), 10,
                  "the faulty satellite's alert opened")
            # each worker's snapshot under its own component; /health's view is their union
            until(lambda: {c for c, r in _health_rows(db).items() if r["payload"]["satellites"]}
                  == set(COMPONENTS), 5, "both shards' snapshots with their satellites")
            rows = _health_rows(db)
            for i, component in enumerate(COMPONENTS, 1):
                assert set(rows[component]["payload"]["satellites"]) <= set(SHARE[i])
            killed_session = rows[COMPONENTS[1]]["payload"]["session"]
            until(lambda: set(_health(db).satellites) == set(SATELLITES), 5,
                  "/health's satellites the union of the shards'")

            second.send_signal(signal.SIGKILL)
            second.wait(timeout=10)
            killed = time.monotonic()
            until(lambda: all(fleet.served_by(killed)[s] == {1} for s in SHARE[2]),
                  TAKEOVER_WITHIN_S, "the killed shard's satellites diagnosed by the survivor")
            taken_s = time.monotonic() - killed
            served = fleet.served_by(killed)
            assert all(served[s] == {1} for s in SHARE[1])
            until(lambda: any(e["event"] == "resumed" for e in _events(db, FAULTY)), 5,
                  "the survivor resumed the faulty satellite's alert")
            events = _events(db, FAULTY)
            assert [e["event"] for e in events].count("opened") == 1
            assert len({e["alert_id"] for e in events}) == 1
            assert first.poll() is None
            print(f"taken over {taken_s:.2f} s after the SIGKILL")
            # the killed worker's row stays and goes stale, named in /health
            assert _health_rows(db)[COMPONENTS[1]]["payload"]["session"] == killed_session
            until(lambda: any(p.startswith("diagnosis shard 2/2 last reported")
                              for p in _health(db, stale_after_s=1.0).problems), 5,
                  "/health naming the killed shard stale")
            assert _health(db, stale_after_s=1.0).diagnoses[COMPONENTS[0]].fresh
        finally:
            fleet.close()
            for log in logs:
                log.close()
    # the survivor stopped cleanly (SIGTERM) and removed its row; the killed one's is left
    assert set(_health_rows(db)) & set(COMPONENTS) == {COMPONENTS[1]}
    text = (tmp_path / "shard-1.log").read_text()
    assert f"takes {FAULTY} over" in text and "members {1} (were {1, 2})" in text


def _health_rows(db) -> dict[str, dict]:
    store = AlertStore(db, create=False)
    try:
        return store.read_health()
    finally:
        store.close()


def _health(db, stale_after_s: float = 5.0):
    store = AlertStore(db, create=False)
    try:
        return check(store, stale_after_s)
    finally:
        store.close()


def _open_alerts(db) -> list[dict]:
    store = AlertStore(db, create=False)
    try:
        return store.open_alerts()
    finally:
        store.close()


def _events(db, satellite) -> list[dict]:
    store = AlertStore(db, create=False)
    try:
        return [e for e in store.events() if e["satellite"] == satellite]
    finally:
        store.close()
