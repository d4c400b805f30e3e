"""Diagnosis throughput.

    python bench/throughput.py offline [--orbits 1]   # pipeline alone, samples/s
    python bench/throughput.py live --satellites 1 2 4 [--orbits 0.2]

offline: one pass of the reflection scenario is simulated, its estimate messages encoded as
they travel, and fed to the diagnosis pipeline (decode, validate, detect, alert) in one
process; prints samples/s (median of 3). live: `fdir satellite` (N satellites, lock-step),
`fdir estimator` and `fdir diagnose` as processes over Zenoh, clients of a router in this
process; the satellite waits for the diagnosis's watermark of each step; prints the samples/s
the diagnosis process took in over the flight (the satellite's own count of its flying time,
start-up excluded).
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fdir import telemetry
from fdir.service import zenoh_io
from fdir.service.messages import step_messages
from fdir.service.pipeline import DiagnosisPipeline
from fdir.service.store import AlertStore
from fdir.simulator.scenario import load
from fdir.simulator.simulation import Simulation

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "examples" / "scenarios" / "sun_reflection.toml"


def offline(orbits: float):
    scenario = load(SCENARIO)
    records = Simulation(scenario, duration_s=scenario.duration_s(orbits=orbits)).run()
    key = telemetry.key(scenario.satellite_id, "estimate")
    payloads = [telemetry.encode(step_messages(records, i, scenario.satellite_id,
                                               scenario.epoch)["estimate"])
                for i in range(len(records))]
    rates = []
    for _ in range(3):
        pipeline = DiagnosisPipeline()
        started = time.perf_counter()
        for payload in payloads:
            pipeline.feed_bytes(key, payload)
        rates.append(len(payloads) / (time.perf_counter() - started))
    print(f"offline diagnose: {len(payloads)} samples, median {statistics.median(rates):,.0f} "
          f"samples/s (runs: {', '.join(f'{r:,.0f}' for r in rates)}); goal >= 50,000")


def live(satellites: list[int], orbits: float):
    for n in satellites:
        work = Path(tempfile.mkdtemp(prefix="fdir-bench-"))
        text = SCENARIO.read_text()
        paths = []
        for i in range(n):
            path = work / f"sat{i}.toml"
            path.write_text(text.replace('id = "cubesat-refl"', f'id = "bench-{i}"'))
            paths.append(str(path))
        hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
        router = zenoh_io.open_session(listen=[hub], mode="router")
        db = work / "alerts.db"
        cli = [sys.executable, "-m", "fdir.service.cli"]
        client = ["--mode", "client", "--connect", hub]
        scen = [a for p in paths for a in ("--scenario", p)]
        procs = [subprocess.Popen(cli + ["diagnose", "--db", str(db), "--create-db", *client],
                                  stderr=subprocess.DEVNULL),
                 subprocess.Popen(cli + ["estimator", *scen, *client], stderr=subprocess.DEVNULL)]
        duration = load(paths[0]).duration_s(orbits=orbits)
        sat = subprocess.run(cli + ["satellite", *scen, "--duration-s", str(duration),
                                    "--wait-for", "diagnose", *client],
                             capture_output=True, text=True)
        flown = [float(m) for m in re.findall(r"steps flown in ([0-9.]+) s", sat.stderr)]
        wall = max(flown) if flown else float("nan")
        time.sleep(1.5)
        for p in procs:
            p.terminate()
            p.wait(timeout=20)
        router.close()
        samples = AlertStore(db).counters().get("samples", 0)
        print(f"live, {n} satellite(s), lock-step: {samples} samples in {wall:.1f} s = "
              f"{samples / wall:,.0f} samples/s ({samples / wall / n:,.0f} per satellite)"
              + ("" if sat.returncode == 0 else f" [satellite failed: {sat.stderr[-300:]}]"))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=("offline", "live"))
    parser.add_argument("--orbits", type=float)
    parser.add_argument("--satellites", type=int, nargs="+", default=[1, 2, 4])
    args = parser.parse_args()
    if args.mode == "offline":
        offline(args.orbits or 1.0)
    else:
        live(args.satellites, args.orbits or 0.2)


if __name__ == "__main__":
    main()
