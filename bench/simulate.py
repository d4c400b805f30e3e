"""Closed-loop simulator speed and nominal accuracy: one satellite, 30 orbits by default; and
the same pass with the diagnosis in the loop, in process.

    python bench/simulate.py [--orbits 30] [--repeat 3] [--fdir innovation-chi2]
                             [--recovery reset] [--scenario FILE]

Prints the compile-and-first-run time, then per repeat the wall time of the compiled batch
loop (environment tables, sensor noise and the step loop) and, with --fdir, of the in-process
FDIR loop (the processes' services over the in-memory bus, fdir.service.loop) on the same
scenario, and their ratio (the machine is shared and noisy: the ratio, in one run, is what
compares), then the medians.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

from fdir.simulator.scenario import from_dict, load
from fdir.simulator.simulation import Simulation


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--orbits", type=float, default=30.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--scenario", help="default: the thesis satellite, no anomaly")
    parser.add_argument("--fdir", help="also fly it with this detector in the loop")
    parser.add_argument("--recovery", default="reset")
    args = parser.parse_args()

    def scenario():
        made = load(args.scenario) if args.scenario else from_dict({})
        made.run.seed = args.seed
        return made

    started = time.perf_counter()
    Simulation(from_dict({"run": {"duration_s": 10}})).run()
    if args.fdir:
        from fdir.service.loop import fly

        fly(scenario(), args.fdir, args.recovery, duration_s=10)
    print(f"warm-up (loads or compiles the kernels): {time.perf_counter() - started:.1f} s")

    walls, fdir_walls = [], []
    summary = fdir_summary = None
    for i in range(args.repeat):
        made = scenario()
        duration = made.duration_s(orbits=args.orbits)
        started = time.perf_counter()
        records = Simulation(made, duration_s=duration).run()
        wall = time.perf_counter() - started
        walls.append(wall)
        summary = records.summary()
        line = (f"run {i + 1}: {args.orbits:g} orbits = {len(records)} steps in {wall:.2f} s "
                f"({len(records) / wall:,.0f} steps/s)")
        if args.fdir:
            started = time.perf_counter()
            result = fly(scenario(), args.fdir, args.recovery, duration_s=duration)
            fdir_wall = time.perf_counter() - started
            fdir_walls.append(fdir_wall)
            fdir_summary = result.summary
            line += (f"; with {args.fdir}/{args.recovery} in the loop {fdir_wall:.2f} s "
                     f"({fdir_wall / wall:.2f} x)")
        print(line)
    median = statistics.median(walls)
    print(f"median: {median:.2f} s for {args.orbits:g} orbits, "
          f"{summary['steps'] / median:,.0f} steps/s "
          f"[{platform.processor() or platform.machine()}, {platform.python_version()}]")
    print("attitude_error_deg:", json.dumps(summary["attitude_error_deg"]))
    print("pointing_error_deg:", json.dumps(summary["pointing_error_deg"]))
    if args.fdir:
        fdir_median = statistics.median(fdir_walls)
        ratios = [f / w for f, w in zip(fdir_walls, walls)]
        print(f"with FDIR in the loop: median {fdir_median:.2f} s for {args.orbits:g} orbits "
              f"({summary['steps'] / fdir_median:,.0f} steps/s), median ratio to the batch "
              f"loop {statistics.median(ratios):.2f}; goal <= 20 s: "
              f"{'met' if fdir_median <= 20.0 else 'NOT met'}")
        print("with FDIR, attitude_error_deg:", json.dumps(fdir_summary["attitude_error_deg"]),
              "alerts_opened:", fdir_summary["alerts_opened"],
              "commands_acked:", fdir_summary["commands_acked"])


if __name__ == "__main__":
    main()
