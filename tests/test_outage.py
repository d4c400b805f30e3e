"""A 5 s outage of the router, the estimator, the satellite or the diagnosis (SIGSTOP, then
SIGCONT) shows up within 5 s of its start: as an open operational alert in the store and as
a 503 from `/health`, both read over HTTP from a running `fdir api`; once the process runs
again the alert closes and `/health` is back to 200. Real processes, clients of a router
process on a free loopback port, the satellite at 10 times real time."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest

from fdir.service import zenoh_io

from zenoh_helpers import until

SATELLITE = "cubesat-outage"
SCENARIO = f"""
[satellite]
id = "{SATELLITE}"

[run]
duration_s = 3000
"""
COMPILE_S = 300.0  # a cold numba cache (a fresh clone) compiles the kernels first
OUTAGE_S = 5.0
SEEN_WITHIN_S = 5.0
ROUTER = ("import sys; from fdir.service import zenoh_io; "
          "s = zenoh_io.open_session(listen=[sys.argv[1]], mode='router'); sys.stdin.read()")


def _get(url: str) -> tuple[int, dict]:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("outage")
    scenario = tmp / "outage.toml"
    scenario.write_text(SCENARIO)
    db = tmp / "alerts.db"
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    port = zenoh_io.free_port()
    client = ["--mode", "client", "--connect", hub]
    commands = {
        "router": [sys.executable, "-c", ROUTER, hub],
        "diagnose": ["diagnose", "--db", str(db), "--create-db", "--gap-s", "3", *client],
        "estimator": ["estimator", "--scenario", str(scenario), *client],
        "satellite": ["satellite", "--scenario", str(scenario), "--speed", "10", *client],
    }
    procs = {}
    try:
        for name, args in commands.items():
            if name != "router":
                args = [sys.executable, "-m", "fdir.service.cli", *args]
            procs[name] = subprocess.Popen(args, stdin=subprocess.PIPE,
                                           stdout=open(tmp / f"{name}.log", "w"),
                                           stderr=subprocess.STDOUT)
            if name == "estimator":  # so that the pass does not start without its estimates
                until(lambda: "estimator started" in (tmp / "estimator.log").read_text(),
                      COMPILE_S, "the estimator up")
            if name == "diagnose":  # the api opens the store the diagnosis created
                until(db.exists, 30, "the store created")
                procs["api"] = subprocess.Popen(
                    [sys.executable, "-m", "fdir.service.cli", "api", "--db", str(db), "--port",
                     str(port)], stdin=subprocess.PIPE, stdout=open(tmp / "api.log", "w"),
                    stderr=subprocess.STDOUT)
        base = f"http://127.0.0.1:{port}"
        until(lambda: _healthy(base), COMPILE_S, "the loop up and /health 200")
        yield base, procs, tmp
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


def _healthy(base: str) -> bool:
    try:
        status, body = _get(f"{base}/health")
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        return False
    return status == 200 and SATELLITE in body["satellites"]


def _open_operational(base: str) -> list[dict]:
    _, body = _get(f"{base}/alerts?status=open&satellite={SATELLITE}")
    return [a for a in body["items"] if a["sensor"] in ("telemetry", "satellite", "estimator")]


@pytest.mark.parametrize("name", ["router", "estimator", "satellite", "diagnose"])
def test_a_5_s_outage_shows_up_within_5_s_and_clears(loop, name):
    base, procs, tmp = loop
    until(lambda: _healthy(base) and not _open_operational(base), 20, "a healthy loop")
    before = {a["id"] for a in _get(f"{base}/alerts?satellite={SATELLITE}&limit=1000")[1]["items"]}
    procs[name].send_signal(signal.SIGSTOP)
    stopped = time.monotonic()
    try:
        until(lambda: _get(f"{base}/health")[0] == 503, SEEN_WITHIN_S, "/health 503")
        seen_health = time.monotonic() - stopped
        if name != "diagnose":  # a stopped diagnosis writes nothing until it runs again
            until(lambda: _open_operational(base), SEEN_WITHIN_S - seen_health,
                  "an open operational alert")
        seen = time.monotonic() - stopped
        print(f"{name} stopped: /health 503 after {seen_health:.2f} s, seen in full after "
              f"{seen:.2f} s")
        assert seen <= SEEN_WITHIN_S
        time.sleep(max(0.0, OUTAGE_S - seen))
    finally:
        procs[name].send_signal(signal.SIGCONT)
    try:
        until(lambda: _healthy(base) and not _open_operational(base), 15, "recovered")
    except AssertionError as failed:  # what kept it from recovering, for the next look
        status, body = _get(f"{base}/health")
        raise AssertionError(f"{failed}: /health {status}, problems {body.get('problems')}, "
                             f"satellites {sorted(body.get('satellites', {}))}; open "
                             f"operational alerts {_open_operational(base)}") from None
    _, body = _get(f"{base}/alerts?satellite={SATELLITE}&limit=1000")
    new = [a for a in body["items"] if a["id"] not in before]
    expected = "diagnose" if name == "diagnose" else "telemetry"
    assert any(a["sensor"] == expected and a["status"] == "closed" for a in new), new
    assert all(p.poll() is None for p in procs.values()), "a process died"
