"""Latency of the loop's two Zenoh legs against real `fdir estimator` and `fdir diagnose`
processes on loopback, at 1 Hz and in bursts.

    python bench/latency.py [--samples 30] [--burst 1000]

sensors -> estimate: this process publishes a sensors sample (as the satellite would) and
times the estimate the estimator publishes for it. command -> reply: it sends an exclusion
command to the estimator's queryable and times the reply (exclude/restore alternately).
Both legs together are the path from a sensor sample to the reply to the command it
triggers, less the diagnosis pipeline's own time (bench/throughput.py: about 13 us a sample)
— `fdir demo` measures that whole path live, as latency_ms in its summary.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from fdir.service import zenoh_io
from fdir.simulator import telemetry
from fdir.simulator.scenario import load
from fdir.simulator.simulation import Simulation

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "examples" / "scenarios" / "nominal.toml"


def _pct(values):
    v = np.asarray(values) * 1e3
    return f"p50 {np.percentile(v, 50):.2f} ms, p99 {np.percentile(v, 99):.2f} ms (n={len(v)})"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--samples", type=int, default=30, help="samples at 1 Hz per leg")
    parser.add_argument("--burst", type=int, default=1000, help="back-to-back samples per leg")
    args = parser.parse_args()
    scenario = load(SCENARIO)
    sat = scenario.satellite_id
    n = args.samples + args.burst + 10
    records = Simulation(scenario, duration_s=n).run()
    sensors = [telemetry.encode(telemetry.step_messages(records, i, sat, scenario.epoch)["sensors"])
               for i in range(n)]
    work = Path(tempfile.mkdtemp(prefix="fdir-latency-"))
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    cli = [sys.executable, "-m", "fdir.service.cli"]
    procs = [subprocess.Popen(cli + ["diagnose", "--db", str(work / "a.db"), "--listen", hub]),
             subprocess.Popen(cli + ["estimator", "--scenario", str(SCENARIO), "--connect", hub])]
    session = zenoh_io.open_session(connect=[hub])
    arrived = {}
    cond = threading.Condition()

    def on_estimate(sample):
        seq = json.loads(sample.payload.to_bytes())["sequence"]
        with cond:
            arrived[seq] = time.perf_counter()
            cond.notify_all()

    sub = session.declare_subscriber(telemetry.key(sat, "estimate"), on_estimate)
    pub = session.declare_publisher(telemetry.key(sat, "sensors"))
    time.sleep(3.0)
    k = 0

    def one_sample():
        nonlocal k
        sent = time.perf_counter()
        pub.put(sensors[k])
        with cond:
            cond.wait_for(lambda: k in arrived, timeout=5.0)
        got = arrived.get(k)
        k += 1
        return None if got is None else got - sent

    def one_command(i):
        now = datetime.now(timezone.utc)
        payload = telemetry.encode({
            "command_id": str(uuid.uuid4()), "satellite": sat, "sensor": "sun_sensor",
            "action": "exclude" if i % 2 == 0 else "restore", "reason": "bench",
            "alert_id": None, "model_version": "bench", "issued_at": now.isoformat(),
            "expires_at": (now + timedelta(hours=1)).isoformat()})
        sent = time.perf_counter()
        replies = list(session.get(telemetry.key(sat, "command/exclude"), payload=payload,
                                   timeout=5.0))
        return time.perf_counter() - sent if replies and replies[0].ok is not None else None

    try:
        for _ in range(5):
            one_sample()  # warm-up
        slow = []
        for _ in range(args.samples):
            slow.append(one_sample())
            time.sleep(1.0)
        fast = [one_sample() for _ in range(args.burst)]
        print("sensors -> estimate at 1 Hz:", _pct([v for v in slow if v is not None]))
        print("sensors -> estimate, burst :", _pct([v for v in fast if v is not None]))
        slow_cmd = []
        for i in range(args.samples):
            slow_cmd.append(one_command(i))
            time.sleep(1.0)
        fast_cmd = [one_command(i) for i in range(args.burst)]
        print("command -> reply at 1 Hz   :", _pct([v for v in slow_cmd if v is not None]))
        print("command -> reply, burst    :", _pct([v for v in fast_cmd if v is not None]))
        lost = sum(v is None for v in slow + fast + slow_cmd + fast_cmd)
        print(f"lost or timed out: {lost}")
    finally:
        sub.undeclare()
        session.close()
        for p in procs:
            p.terminate()
            p.wait(timeout=20)


if __name__ == "__main__":
    main()
