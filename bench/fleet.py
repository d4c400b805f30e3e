"""A fleet at real time through a Zenoh router: `fdir satellite --fleet N`, `fdir estimator
--fleet N` and one or more `fdir diagnose` processes, all clients of one router.

    python bench/fleet.py --satellites 1000 --duration-s 600 [--shards 2] [--estimate-leg]
                          [--summary-json FILE]

This process subscribes to every satellite's `sensors` and `diagnosed` messages (also a client
of the router) and pairs them by sample: `latency_ms` is from a sample's arrival here to the
arrival here of the diagnosis's watermark for it (the diagnosis has decided on it and its
commands are answered), so both legs cross the router once, as the sample does on its way to
the diagnosis. With `--estimate-leg`, `estimate_latency_ms` likewise to the estimator's
estimate of it (the first leg). `samples_published` counts the distinct samples seen,
`samples_decided` those whose watermark came, `lost` the difference, `samples_flown` what the
satellite process says it flew (its log). `cpu_percent` is each process's CPU time (user +
system) over the flying time, in percent of one core, from /proc (`observer`: this process);
`ground_startup_s` the time from launch until the estimator and the diagnosis are up (the
satellite process is started then: in real time it waits for nobody), `satellite_startup_s`
from then to the first sample.

With `--shards N` the diagnosis runs as N processes `--shard I/N` when `fdir diagnose` has that
option (the summary's `shards` says which); otherwise as one process, and the summary says so.
The router is `fdir router` when the command line has it, else a router session in a child
process of this one.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import orjson
import zenoh

from fdir.service import zenoh_io

CLI = [sys.executable, "-m", "fdir.service.cli"]
ROUTER_CHILD = ("import signal, sys, threading; from fdir.service import zenoh_io; "
                "s = zenoh_io.open_session(listen=[sys.argv[1]], mode='router'); "
                "e = threading.Event(); signal.signal(signal.SIGTERM, lambda *a: e.set()); "
                "e.wait(); s.close()")
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _has(args: list[str], text: str) -> bool:
    done = subprocess.run(CLI + args + ["--help"], capture_output=True, text=True)
    return done.returncode == 0 and text in done.stdout


def _listening(endpoint: str) -> bool:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.socket() as s:
        return s.connect_ex((host, int(port))) == 0


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (its threads included) so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


class Observer:
    """Arrival times of every sample, of its estimate and of its diagnosis watermark, by
    sample. The Zenoh callbacks only stamp and keep what arrives; it is decoded once the run
    is over (`close`), so that this process's own work neither delays the stamps nor holds the
    fleet back (every publisher blocks on a congested subscriber: decoding in the callbacks,
    the estimates of 1 000 satellites came 13 s late)."""

    def __init__(self, session: zenoh.Session, estimates: bool = False):
        self.lock = threading.Lock()
        self.arrivals: dict[str, dict[tuple, float]] = {
            "sensors": {}, "estimate": {}, "diagnosed": {}}
        watched = [k for k in self.arrivals if estimates or k != "estimate"]
        self.session, self.watched = session, watched
        self.first = None
        self.alive: set[str] = set()
        self._declared: list = []
        self._kept: collections.deque = collections.deque()
        self._subs = [session.declare_subscriber(f"fdir/@v1/*/{kind}", self._stamper(kind))
                      for kind in watched]
        for expr in ("fdir/@v1/*/alive/estimator", "fdir/@v1/alive/diagnose/*"):
            self._subs.append(session.liveliness().declare_subscriber(
                expr, self._on_alive, history=True))

    def _on_alive(self, sample):
        with self.lock:
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(
                str(sample.key_expr))

    def ready(self, estimators: int, diagnoses: int) -> bool:
        with self.lock:
            keys = list(self.alive)
        return (sum(k.endswith("/alive/estimator") for k in keys) >= estimators
                and sum("/alive/diagnose/" in k for k in keys) >= diagnoses)

    def expect(self):
        """Declare the keys of the satellites alive now, as the fleet's processes do
        (`ZenohBus.expect`): undeclared, each message is matched against every key the
        session knows."""
        with self.lock:
            satellites = [k.split("/")[2] for k in self.alive if k.endswith("/alive/estimator")]
        self._declared += [self.session.declare_keyexpr(f"fdir/@v1/{sat}/{kind}")
                           for sat in satellites for kind in self.watched]

    def _stamper(self, kind: str):
        def on_sample(sample):
            self._kept.append((kind, time.perf_counter(), sample.payload.to_bytes()))
            if self.first is None:
                self.first = time.monotonic()
        return on_sample

    def arrived(self) -> int:
        """Messages arrived so far (repeats included)."""
        return len(self._kept)

    def close(self):
        for sub in self._subs:
            sub.undeclare()
        while self._kept:
            kind, now, payload = self._kept.popleft()
            m = orjson.loads(payload)
            sample = m if kind == "sensors" else m["source"]
            self.arrivals[kind].setdefault(
                (m["satellite"], sample["session"], sample["sequence"]), now)


def _wait_for(predicate, timeout_s: float, what: str, procs: dict):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        for name, p in procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited with {p.returncode} while waiting for {what}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"no {what} after {timeout_s:g} s")
        time.sleep(0.1)


def _percentiles(ms: np.ndarray) -> dict | None:
    return {"p50": round(float(np.percentile(ms, 50)), 2),
            "p99": round(float(np.percentile(ms, 99)), 2),
            "max": round(float(ms.max()), 2), "n": int(ms.size)} if ms.size else None


def run(satellites: int, duration_s: float, shards: int = 1, scenario: str = "nominal",
        estimates: bool = False,
        workdir: Path | None = None, startup_timeout_s: float = 600.0) -> dict:
    """Fly the fleet and return the summary (see the module's docstring)."""
    work = Path(workdir or tempfile.mkdtemp(prefix="fdir-fleet-"))
    work.mkdir(parents=True, exist_ok=True)
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    client = ["--mode", "client", "--connect", hub]
    sharded = shards > 1 and _has(["diagnose"], "--shard")
    procs: dict[str, subprocess.Popen] = {}
    logs = {}

    def start(name, command):
        logs[name] = open(work / f"{name}.log", "w")
        procs[name] = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=logs[name])

    session = observer = None
    try:
        if _has(["router"], "--listen"):
            start("router", CLI + ["router", "--listen", hub])
        else:
            start("router", [sys.executable, "-c", ROUTER_CHILD, hub])
        _wait_for(lambda: _listening(hub), 60.0, f"router listening on {hub}", procs)
        session = zenoh_io.open_session(connect=[hub], mode="client")
        observer = Observer(session, estimates)
        fleet = ["--scenario", scenario, "--fleet", str(satellites)]
        start("estimator", CLI + ["estimator", *fleet, *client])
        for i in range(shards if sharded else 1):
            name = f"diagnose-{i + 1}" if sharded else "diagnose"
            shard = ["--shard", f"{i + 1}/{shards}"] if sharded else []
            start(name, CLI + ["diagnose", "--db", str(work / f"{name}.db"), "--create-db",
                               *shard, *client])
        launched = time.monotonic()
        # in real time a satellite does not wait for the ground: start it once the ground is up
        diagnoses = shards if sharded else 1
        _wait_for(lambda: observer.ready(satellites, diagnoses), startup_timeout_s,
                  f"{satellites} estimator tokens and {diagnoses} diagnosis token(s)", procs)
        ground_ready = time.monotonic()
        observer.expect()
        start("satellite", CLI + ["satellite", *fleet, "--speed", "1",
                                  "--duration-s", str(duration_s), *client])
        watched = {n: p for n, p in procs.items() if n != "satellite"}
        _wait_for(lambda: observer.first is not None, startup_timeout_s, "first sample", watched)
        flying = time.monotonic()
        pids = {**{name: p.pid for name, p in procs.items()}, "observer": os.getpid()}
        cpu0 = {name: _cpu_s(pid) for name, pid in pids.items()}
        # read every 0.5 s while the satellite flies: it is gone once its pass is over
        cpu1, ended = dict(cpu0), time.monotonic()
        deadline = time.monotonic() + duration_s + startup_timeout_s
        while procs["satellite"].poll() is None and time.monotonic() < deadline:
            for name, pid in pids.items():
                try:
                    cpu1[name] = _cpu_s(pid)
                except (FileNotFoundError, ProcessLookupError):
                    pass
            ended = time.monotonic()
            time.sleep(0.5)
        # what is still on its way to a diagnosis gets there within a few seconds
        last, still = observer.arrived(), time.monotonic()
        while time.monotonic() - still < 3.0 and time.monotonic() - ended < 30.0:
            time.sleep(0.5)
            now = observer.arrived()
            if now != last:
                last, still = now, time.monotonic()
    finally:
        for name, p in procs.items():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for name, p in procs.items():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if observer is not None:
            observer.close()
        if session is not None:
            session.close()
        for f in logs.values():
            f.close()
    satellite_log = (work / "satellite.log").read_text()
    flown = re.search(r"(\d+) satellite\(s\): (\d+) steps flown in ([\d.]+) s", satellite_log)
    wall = ended - flying
    cpu_percent = {name: round(100.0 * (cpu1[name] - cpu0[name]) / wall, 1) for name in cpu1}
    published, estimated, decided = (observer.arrivals[kind]
                                     for kind in ("sensors", "estimate", "diagnosed"))
    latencies = np.array([(decided[k] - t) * 1e3 for k, t in published.items() if k in decided])
    estimate_latencies = np.array([(estimated[k] - t) * 1e3 for k, t in published.items()
                                   if k in estimated])
    return {
        "satellites": satellites, "duration_s": duration_s,
        "shards": shards if sharded else 1,
        "shards_note": "" if sharded or shards == 1 else
        f"fdir diagnose has no --shard option here: one diagnose process instead of {shards}",
        "samples_flown": int(flown.group(2)) if flown else None,
        "samples_published": len(published),
        "samples_decided": sum(1 for k in published if k in decided),
        "lost": sum(1 for k in published if k not in decided),
        "latency_ms": _percentiles(latencies),
        "estimate_latency_ms": _percentiles(estimate_latencies),
        "cpu_percent": cpu_percent,
        "ground_startup_s": round(ground_ready - launched, 1),
        "satellite_startup_s": round(flying - ground_ready, 1),
        "flying_s": round(wall, 1),
        "held_commands": len(re.findall(r"no command for step", satellite_log)),
        "workdir": str(work),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--satellites", type=int, default=1000)
    parser.add_argument("--duration-s", type=float, default=600.0)
    parser.add_argument("--shards", type=int, default=1)
    parser.add_argument("--scenario", default="nominal")
    parser.add_argument("--workdir", type=Path)
    parser.add_argument("--estimate-leg", action="store_true",
                        help="also time the estimates (estimate_latency_ms), at the cost of "
                             "decoding them here too")
    parser.add_argument("--summary-json", type=Path)
    args = parser.parse_args(argv)
    if args.satellites < 1 or args.duration_s <= 0 or args.shards < 1:
        parser.error("--satellites and --shards must be >= 1 and --duration-s > 0")
    summary = run(args.satellites, args.duration_s, args.shards, args.scenario,
                  args.estimate_leg, args.workdir)
    text = json.dumps(summary, indent=2)
    print(text)
    if args.summary_json:
        args.summary_json.write_text(text + "\n")
    if summary["shards_note"]:
        print(summary["shards_note"], file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
