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
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from fdir import telemetry
from fdir.service import zenoh_io
from fdir.service.messages import step_messages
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
    sensors = [step_messages(records, i, sat, scenario.epoch)["sensors"] for i in range(n)]
    work = Path(tempfile.mkdtemp(prefix="fdir-latency-"))
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    router = zenoh_io.open_session(listen=[hub], mode="router")
    bus = zenoh_io.ZenohBus(router)
    cli = [sys.executable, "-m", "fdir.service.cli"]
    client = ["--mode", "client", "--connect", hub]
    procs = [subprocess.Popen(cli + ["diagnose", "--db", str(work / "a.db"), "--create-db", *client],
                              stderr=subprocess.DEVNULL),
             subprocess.Popen(cli + ["estimator", "--scenario", str(SCENARIO), *client],
                              stderr=subprocess.DEVNULL)]
    arrived = {}
    cond = threading.Condition()

    def on_estimate(key, message):
        with cond:
            arrived[message["source"]["sequence"]] = time.perf_counter()
            cond.notify_all()

    bus.subscribe(telemetry.key(sat, "estimate"), on_estimate)
    time.sleep(3.0)
    k = 0

    def one_sample():
        nonlocal k
        sent = time.perf_counter()
        bus.publish(telemetry.key(sat, "sensors"), sensors[k])
        with cond:
            cond.wait_for(lambda: k in arrived, timeout=5.0)
        got = arrived.get(k)
        k += 1
        return None if got is None else got - sent

    def one_command(i):
        last = sensors[k - 1]
        expires = (datetime.fromisoformat(last["time"]) + timedelta(hours=1)).isoformat()
        command = {
            "command_id": str(uuid.uuid4()), "satellite": sat, "session": "bench",
            "source": {"session": last["session"], "sequence": last["sequence"]},
            "sensor": "sun_sensor", "action": "exclude" if i % 2 == 0 else "restore",
            "reason": "bench", "alert_id": None, "model_version": "bench",
            "issued_at": last["time"], "expires_at": expires}
        sent = time.perf_counter()
        reply = bus.request(telemetry.key(sat, "command/exclude"), command, 5.0)
        return time.perf_counter() - sent if reply is not None else None

    try:
        while one_sample() is None:  # until the estimator is up
            pass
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
        bus.close()
        for p in procs:
            p.terminate()
            p.wait(timeout=20)
        router.close()


if __name__ == "__main__":
    main()
