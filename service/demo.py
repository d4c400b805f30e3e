"""`fdir demo`, the main job: satellite, estimator, diagnose and api as child processes over
Zenoh on loopback, live progress, and the run's figures at the end. With `serve`, the API's
live feed connects to the demo's router, the dashboard's URL is printed once the API takes
connections, before the satellite starts, and the API stays up after the run. The same
scenario and seed are also flown in-process without FDIR for comparison."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fdir import telemetry
from fdir.simulator.frames import quat_angle_deg
from fdir.simulator.scenario import load
from fdir.simulator.simulation import Simulation

from . import zenoh_io
from .logs import package_version
from .store import AlertStore

log = logging.getLogger("fdir.demo")

DEFAULT_SCENARIO = "sun_reflection"  # shipped with the package, resolved by scenario.load


class RunFailed(RuntimeError):
    """A child process of the demo failed; the message says which and its last log line."""


class _Monitor:
    """Pairs truth and estimate by sample for the live attitude error. Its liveliness token
    comes after its subscriptions, and the lock-step satellite waits for it, so it sees every
    step."""

    def __init__(self, bus, satellite):
        self.truth, self.estimates, self.errors = {}, {}, {}
        self.lock = threading.Lock()
        self.alerts = 0
        self.handles = [
            bus.subscribe(telemetry.key(satellite, "truth"), self._truth),
            bus.subscribe(telemetry.key(satellite, "estimate"), self._estimate),
            bus.subscribe(telemetry.key(satellite, "alerts"), self._alert)]
        self.handles.append(bus.declare_alive(
            telemetry.process_liveliness_key("monitor", telemetry.new_session())))

    def _pair(self, step, truth_q, estimate_q):
        self.errors[step[1]] = float(quat_angle_deg(np.array([truth_q]),
                                                    np.array([estimate_q]))[0])

    # truth and estimate come from different processes, so either may arrive first
    def _truth(self, key, m):
        step = (m["session"], m["sequence"])
        with self.lock:
            q = self.estimates.pop(step, None)
            if q is None:
                self.truth[step] = m["quaternion"]
            else:
                self._pair(step, m["quaternion"], q)

    def _estimate(self, key, m):
        step = (m["source"]["session"], m["source"]["sequence"])
        with self.lock:
            q = self.truth.pop(step, None)
            if q is None:
                self.estimates[step] = m["quaternion"]
            else:
                self._pair(step, q, m["quaternion"])

    def _alert(self, key, m):
        # the alerts opened, as the summary's alerts_opened counts them, not their every
        # update; operational alerts (telemetry gaps) are not counted there either
        if m.get("event") == "opened" and m.get("kind", "sensor") == "sensor":
            with self.lock:
                self.alerts += 1

    def close(self):
        for h in self.handles:
            h.close()


class _Children:
    """The demo's child processes, all in one process group of their own, so that a
    terminal's Ctrl-C reaches the demo alone and the demo stops them all on any exit: `close`
    sends the group SIGTERM, then SIGKILL to what is still alive after `grace_s`."""

    def __init__(self, log_path: Path, log_format: str):
        self.log_path = log_path
        self._log = open(log_path, "w")
        self._log_format = log_format
        self.procs: dict[str, subprocess.Popen] = {}
        self._group = 0

    def spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fdir.service.cli", *args, "--log-format", self._log_format],
            stdout=self._log, stderr=subprocess.STDOUT, process_group=self._group)
        self._group = self._group or proc.pid
        self.procs[name] = proc
        log.info("started %s (pid %d)", name, proc.pid, extra={"child": name, "pid": proc.pid})
        return proc

    def stop(self, names, timeout_s: float = 20.0) -> None:
        """SIGTERM to each of `names` that runs, then wait for them (SIGKILL after timeout_s)."""
        running = [self.procs[n] for n in names if n in self.procs]
        for p in running:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in running:
            try:
                p.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def check(self, finishing: str) -> None:
        """Raises RunFailed if a child other than `finishing` (which ends by itself) has
        exited: the others run until they are told to stop."""
        for name, p in self.procs.items():
            if name != finishing and p.poll() is not None:
                raise RunFailed(f"the {name} process stopped (exit {p.returncode}): "
                                f"{self.last_log_line(name)}")

    def last_log_line(self, name: str) -> str:
        """The last line the `name` process logged, or its one-line error."""
        self._log.flush()
        lines = [line for line in self.log_path.read_text(errors="replace").splitlines()
                 if f"fdir {name}" in line or f"fdir.{name}" in line]
        return lines[-1] if lines else "(nothing logged)"

    def close(self, grace_s: float = 10.0) -> None:
        # a second Ctrl-C must not cut the clean-up short and leave processes behind
        previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            if self._group:
                self._signal_group(signal.SIGTERM)
                deadline = time.monotonic() + grace_s
                for p in self.procs.values():
                    try:
                        p.wait(timeout=max(0.0, deadline - time.monotonic()))
                    except subprocess.TimeoutExpired:
                        pass
                if any(p.poll() is None for p in self.procs.values()):
                    self._signal_group(signal.SIGKILL)
                for p in self.procs.values():
                    p.wait()
            self._log.close()
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _signal_group(self, signum: int) -> None:
        try:
            os.killpg(self._group, signum)
        except ProcessLookupError:
            pass  # every member has exited already


def _wait_listening(port: int, proc: subprocess.Popen, children: _Children,
                    timeout_s: float = 60.0) -> None:
    """Until the API process takes connections on `port` (RunFailed if it stops first)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            return
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RunFailed(f"the API did not take connections on port {port}: "
                                f"{children.last_log_line('api')}") from None
            time.sleep(0.05)


def _stats(values):
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {"mean": None, "p95": None}
    return {"mean": float(values.mean()), "p95": float(np.percentile(values, 95))}


def run_demo(scenario_path=None, orbits: float = 2.0, speed="max", recovery: str = "reset",
             serve: bool = False, record: str | None = None,
             summary_json: str | None = None, workdir: str | None = None, api_port: int = 0,
             quiet: bool = False, log_format: str = "text") -> dict:
    """Fly the scenario through the processes; returns the run's figures (`samples`: the
    store's diagnosis counters, summed over every diagnosis process that saved some: here the
    one). Every child is stopped however this ends, and the work folder removed unless
    `workdir` was given."""
    scenario_path = str(scenario_path or DEFAULT_SCENARIO)
    scenario = load(scenario_path)
    duration = scenario.duration_s(orbits=orbits)
    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="fdir-demo-"))
    try:
        work.mkdir(parents=True, exist_ok=True)
        children = _Children(work / "processes.log", log_format)
        try:
            return _run(scenario, scenario_path, duration, speed, recovery, serve, record,
                        summary_json, work, bool(workdir), api_port, quiet, children)
        finally:
            children.close()
    finally:
        if not workdir:
            shutil.rmtree(work, ignore_errors=True)


def _run(scenario, scenario_path, duration, speed, recovery, serve, record, summary_json, work,
         keep, api_port, quiet, children) -> dict:
    sat = scenario.satellite_id
    steps = int(round(duration / scenario.run.step_s))
    db = work / "alerts.db"
    if db.exists():  # an earlier run's store, with whatever was acknowledged in it: kept
        kept = work / time.strftime("alerts-%Y%m%dT%H%M%S.db")
        n = 1
        while kept.exists():
            kept, n = work / time.strftime(f"alerts-%Y%m%dT%H%M%S-{n}.db"), n + 1
        for suffix in ("", "-wal", "-shm"):
            if Path(f"{db}{suffix}").exists():
                Path(f"{db}{suffix}").rename(f"{kept}{suffix}")
        log.info("the store an earlier run left in %s is kept as %s; this run starts a new one",
                 work, kept.name)
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    api_port = api_port or zenoh_io.free_port()
    url = f"http://127.0.0.1:{api_port}"
    log.info("fdir %s demo started: %s, %d steps; router %s, API %s, work folder %s",
             package_version(), scenario_path, steps, hub, url, work,
             extra={"version": package_version(), "router": hub, "url": url,
                    "workdir": str(work)})
    # The demo itself is the Zenoh router and every process its client: all traffic goes
    # through one routing table, so once a process's liveliness token is seen, the
    # subscriptions it declared before it are in place for every publisher.
    session = zenoh_io.open_session(listen=[hub], mode="router")
    common = ["--mode", "client", "--connect", hub]
    try:
        bus = zenoh_io.ZenohBus(session)
        try:
            monitor = _Monitor(bus, sat)
            try:
                children.spawn("diagnose", ["diagnose", "--db", str(db), "--create-db", *common])
                children.spawn("estimator", ["estimator", "--scenario", scenario_path,
                                             "--recovery", recovery, *common])
                # the live feed only when someone is to watch: it is one more subscriber
                # of every message, which a plain run need not pay for
                api = children.spawn("api", ["api", "--db", str(db), "--create-db",
                                             "--port", str(api_port),
                                             *(common if serve else [])])
                if serve:
                    _wait_listening(api_port, api, children)
                    print(f"Dashboard on {url}/ (API docs {url}/docs); it stays up after "
                          f"the run, until Ctrl-C; the API token: {db}.token", file=sys.stderr,
                          flush=True)
                waits = ["--wait-for", "diagnose", "--wait-for", "monitor"]
                if record:
                    children.spawn("record", ["record", "--out", str(record), *common])
                    waits += ["--wait-for", "record"]
                satellite = children.spawn(
                    "satellite", ["satellite", "--scenario", scenario_path, "--duration-s",
                                  str(duration), "--speed", str(speed), *waits, *common])
                started = time.monotonic()
                with tqdm(total=steps, unit="step", desc="demo", disable=quiet) as bar:
                    while satellite.poll() is None:
                        time.sleep(0.5)
                        children.check(finishing="satellite")
                        with monitor.lock:
                            done = len(monitor.errors)
                            current = (monitor.errors.get(max(monitor.errors))
                                       if monitor.errors else None)
                            alerts = monitor.alerts
                        bar.update(done - bar.n)
                        bar.set_postfix(alerts_opened=alerts, error_deg="-" if current is None
                                        else f"{current:.2f}")
                if satellite.returncode != 0:
                    raise RunFailed(f"the satellite process failed (exit {satellite.returncode}"
                                    f"): {children.last_log_line('satellite')}")
                time.sleep(2.0)  # let the last samples and command replies land
                # diagnose writes its store as it stops, before the store is read
                children.stop(["record", "estimator", "diagnose"])
                wall = time.monotonic() - started
            finally:
                monitor.close()
        finally:
            bus.close()
    finally:
        session.close()

    store = AlertStore(db)
    alerts, _ = store.alerts(limit=1000, kind="sensor")  # operational alerts are not counted
    commands = store.commands()
    counters = store.counters()
    store.close()
    latencies = [c["latency_ms"] for c in commands if c["latency_ms"] is not None
                 and c["reply_status"] == "ack"]
    without = Simulation(load(scenario_path), duration_s=duration).run().attitude_error_deg()
    with_fdir = [monitor.errors[k] for k in sorted(monitor.errors)]
    summary = {
        "samples": int(counters.get("samples", 0)),
        "alerts_opened": len(alerts),
        "alerts_closed": sum(1 for a in alerts if a["status"] == "closed"),
        "commands_sent": len(commands),
        "commands_acked": sum(1 for c in commands if c["reply_status"] == "ack"),
        "attitude_error_deg": {"with_fdir": _stats(with_fdir), "without_fdir": _stats(without)},
        "latency_ms": {"p50": float(np.percentile(latencies, 50)) if latencies else None,
                       "p99": float(np.percentile(latencies, 99)) if latencies else None},
    }
    text = json.dumps(summary, indent=2)
    print(text)
    if summary_json:
        try:
            Path(summary_json).write_text(text + "\n")
        except OSError as exc:  # the figures are printed above: the error names the file
            raise OSError(f"cannot write the summary to {summary_json}: "
                          f"{exc.strerror or exc}") from None
    paired = f"wall {wall:.1f} s; {len(with_fdir)} of {steps} steps paired with their truth"
    if keep:
        from .plots import plot_demo

        png = plot_demo(work / "demo.png", scenario.run.step_s, dict(monitor.errors), without,
                        alerts, title=f"{sat}: {Path(scenario_path).name}")
        print(f"({paired}; alerts in {db}; plot {png}; logs in {children.log_path})",
              file=sys.stderr)
    else:
        print(f"({paired}; give --workdir DIR to keep the alert store, a plot and the logs)",
              file=sys.stderr)
    if serve:
        print(f"Dashboard on {url}/ (API docs {url}/docs) — Ctrl-C to stop", file=sys.stderr,
              flush=True)
        api = children.procs["api"]
        while api.poll() is None:
            time.sleep(0.5)
        if api.returncode != 0:
            raise RunFailed(f"the API process failed (exit {api.returncode}): "
                            f"{children.last_log_line('api')}")
    return summary
