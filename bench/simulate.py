"""Closed-loop simulator speed and nominal accuracy: one satellite, 30 orbits by default.

    python bench/simulate.py [--orbits 30] [--repeat 3]

Prints the compile-and-first-run time, then per repeat the wall time of the whole run
(environment tables, sensor noise and the compiled step loop) and steps/s, and the median.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

from fdir.simulator.scenario import from_dict
from fdir.simulator.simulation import Simulation


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--orbits", type=float, default=30.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()

    started = time.perf_counter()
    Simulation(from_dict({"run": {"duration_s": 10}})).run()
    print(f"warm-up (loads or compiles the kernels): {time.perf_counter() - started:.1f} s")

    walls = []
    summary = None
    for i in range(args.repeat):
        started = time.perf_counter()
        sim = Simulation(from_dict({"run": {"orbits": args.orbits, "seed": args.seed}}))
        records = sim.run()
        wall = time.perf_counter() - started
        walls.append(wall)
        summary = records.summary()
        print(f"run {i + 1}: {args.orbits:g} orbits = {len(records)} steps in {wall:.2f} s "
              f"({len(records) / wall:,.0f} steps/s)")
    median = statistics.median(walls)
    print(f"median: {median:.2f} s for {args.orbits:g} orbits, "
          f"{summary['steps'] / median:,.0f} steps/s "
          f"[{platform.processor() or platform.machine()}, {platform.python_version()}]")
    print("attitude_error_deg:", json.dumps(summary["attitude_error_deg"]))
    print("pointing_error_deg:", json.dumps(summary["pointing_error_deg"]))


if __name__ == "__main__":
    main()
