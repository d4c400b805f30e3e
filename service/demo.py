"""`fdir demo`, the main job: satellite, estimator, diagnose and api as child processes over
Zenoh on loopback, live progress, and the run's figures at the end. The same scenario and seed
are also flown in-process without FDIR for comparison."""

from __future__ import annotations

import json
import signal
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
from .store import AlertStore

DEFAULT_SCENARIO = "sun_reflection"  # shipped with the package, resolved by scenario.load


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
        with self.lock:
            self.alerts += 1

    def close(self):
        for h in self.handles:
            h.close()


def _spawn(args, log):
    return subprocess.Popen([sys.executable, "-m", "fdir.service.cli", *args],
                            stdout=log, stderr=subprocess.STDOUT)


def _stats(values):
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {"mean": None, "p95": None}
    return {"mean": float(values.mean()), "p95": float(np.percentile(values, 95))}


def run_demo(scenario_path=None, orbits: float = 2.0, speed: str = "max", recovery: str = "reset",
             serve: bool = False, record: str | None = None,
             summary_json: str | None = None, workdir: str | None = None, api_port: int = 0,
             quiet: bool = False) -> dict:
    scenario_path = str(scenario_path or DEFAULT_SCENARIO)
    scenario = load(scenario_path)
    sat = scenario.satellite_id
    duration = scenario.duration_s(orbits=orbits)
    steps = int(round(duration / scenario.run.step_s))
    work = Path(workdir or tempfile.mkdtemp(prefix="fdir-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    db = work / "alerts.db"
    for suffix in ("", "-wal", "-shm"):
        Path(f"{db}{suffix}").unlink(missing_ok=True)
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    api_port = api_port or zenoh_io.free_port()
    log = open(work / "processes.log", "w")
    # The demo itself is the Zenoh router and every process its client: all traffic goes
    # through one routing table, so once a process's liveliness token is seen, the
    # subscriptions it declared before it are in place for every publisher.
    session = zenoh_io.open_session(listen=[hub], mode="router")
    common = ["--mode", "client", "--connect", hub]
    procs = {
        "diagnose": _spawn(["diagnose", "--db", str(db), *common], log),
        "estimator": _spawn(["estimator", "--scenario", scenario_path, "--recovery", recovery,
                             *common], log),
        "api": _spawn(["api", "--db", str(db), "--port", str(api_port)], log),
    }
    if record:
        procs["record"] = _spawn(["record", "--out", str(record), *common], log)
    bus = zenoh_io.ZenohBus(session)
    monitor = _Monitor(bus, sat)
    waits = ["--wait-for", "diagnose", "--wait-for", "monitor"]
    if record:
        waits += ["--wait-for", "record"]
    procs["satellite"] = _spawn(["satellite", "--scenario", scenario_path, "--duration-s",
                                 str(duration), "--speed", speed, *waits, *common], log)
    started = time.monotonic()
    try:
        with tqdm(total=steps, unit="step", desc="demo", disable=quiet) as bar:
            while procs["satellite"].poll() is None:
                time.sleep(0.5)
                with monitor.lock:
                    done = len(monitor.errors)
                    current = monitor.errors.get(max(monitor.errors)) if monitor.errors else None
                    alerts = monitor.alerts
                bar.update(done - bar.n)
                bar.set_postfix(alert_events=alerts,
                                error_deg=f"{current:.2f}" if current is not None else "-")
        if procs["satellite"].returncode != 0:
            raise RuntimeError(f"the satellite process failed; see {work / 'processes.log'}")
        time.sleep(2.0)  # let the last samples and command replies land
    finally:
        monitor.close()
        bus.close()
        stopping = [n for n in ("satellite", "record", "estimator", "diagnose") if n in procs]
        for name in stopping:
            p = procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for name in stopping:
            try:
                procs[name].wait(timeout=20)
            except subprocess.TimeoutExpired:
                procs[name].kill()
        session.close()
    wall = time.monotonic() - started

    store = AlertStore(db)
    alerts, _ = store.alerts(limit=1000)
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
    from .plots import plot_demo

    png = plot_demo(work / "demo.png", scenario.run.step_s, dict(monitor.errors), without,
                    alerts, title=f"{sat}: {Path(scenario_path).name}")
    print(f"(wall {wall:.1f} s; {len(with_fdir)} of {steps} steps paired with their truth; "
          f"alerts in {db}; plot {png}; logs in {work / 'processes.log'})", file=sys.stderr)
    if summary_json:
        Path(summary_json).write_text(text + "\n")
    if serve:
        print(f"API on http://127.0.0.1:{api_port}/docs — Ctrl-C to stop", file=sys.stderr)
        stop = zenoh_io.stop_event()
        while not stop.wait(0.5) and procs["api"].poll() is None:
            pass
    procs["api"].send_signal(signal.SIGTERM)
    try:
        procs["api"].wait(timeout=10)
    except subprocess.TimeoutExpired:
        procs["api"].kill()
    log.close()
    return summary



