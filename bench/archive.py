"""Archive speed and size: one satellite, 30 orbits by default, simulated once, then written to
MCAP by the bulk writer (fdir.service.mcap_io.write_run) and by the per-message path it
replaced (step_messages, telemetry.encode and the mcap library's Writer, one call a message),
then simulated again with the bulk writer's file written while it is simulated
(RunWriterThread, on the second core), then `fdir simulate --orbits N --out FILE` end to end
as a process.

    python bench/archive.py [--orbits 30] [--seed 1] [--scenario FILE] [--workdir DIR]

Prints the simulation's wall time, then for each writer its wall time, messages per second
and file size, and their ratios (the machine is shared and noisy: the ratios, in one run, are
what compares), the bulk writer's JSON encoding timed apart, and the command's wall time.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fdir import telemetry
from fdir.service.mcap_io import CHUNK_STEPS, McapRecorder, RunWriterThread, write_run
from fdir.service.messages import block_payloads, step_messages
from fdir.simulator.scenario import from_dict, load
from fdir.simulator.simulation import Simulation


def per_message(path, records, satellite, epoch, seed) -> int:
    """The archive as write_run wrote it before the bulk writer: one message at a time."""
    epoch_ns = int(epoch.timestamp() * 1e9)
    count = 0
    with McapRecorder(path) as recorder:
        for i in range(len(records)):
            messages = step_messages(records, i, satellite, epoch, seed)
            log_ns = epoch_ns + int(round(messages["sensors"]["t_s"] * 1e9))
            for kind, message in messages.items():
                recorder.write(telemetry.key(satellite, kind), kind, telemetry.encode(message),
                               log_ns, message["sequence"])
                count += 1
    return count


def timed(fn, *args):
    started = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - started


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--orbits", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--scenario", help="default: the thesis satellite, no anomaly")
    parser.add_argument("--workdir", help="where the files go (default: a temporary folder)")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, load average {os.getloadavg()[0]:.2f}")

    scenario = load(args.scenario) if args.scenario else from_dict({})
    scenario.run.seed = args.seed
    _, warm = timed(Simulation(from_dict({"run": {"duration_s": 10}})).run)
    print(f"warm-up (loads or compiles the kernels): {warm:.1f} s")
    records, simulate_s = timed(
        Simulation(scenario, duration_s=scenario.duration_s(orbits=args.orbits)).run)
    print(f"simulate: {args.orbits:g} orbits = {len(records)} steps in {simulate_s:.2f} s")

    sat, epoch, seed = scenario.satellite_id, scenario.epoch, scenario.run.seed
    with tempfile.TemporaryDirectory() as scratch:
        work = Path(args.workdir or scratch)
        work.mkdir(parents=True, exist_ok=True)
        figures = {}
        for name, writer in (("bulk", write_run), ("per-message", per_message)):
            path = work / f"{name}.mcap"
            count, seconds = timed(writer, path, records, sat, epoch, seed)
            size_mb = path.stat().st_size / 1e6
            figures[name] = seconds, size_mb
            print(f"write, {name}: {count} messages in {seconds:.2f} s ({count / seconds:,.0f} "
                  f"msg/s), {size_mb:.1f} MB ({size_mb / args.orbits:.2f} MB an orbit); "
                  f"simulate + write {simulate_s + seconds:.2f} s")
        (bulk_s, bulk_mb), (old_s, old_mb) = figures["bulk"], figures["per-message"]
        print(f"bulk against per-message: {old_s / bulk_s:.1f} times faster, "
              f"{bulk_mb / old_mb:.2f} of the size")
        _, encode_s = timed(lambda: [
            block_payloads(records, a, min(a + CHUNK_STEPS, len(records)), sat, epoch, seed)
            for a in range(0, len(records), CHUNK_STEPS)])
        print(f"of the bulk write, JSON encoding alone: {encode_s:.2f} s; MCAP framing, "
              f"compression and writing: the other {bulk_s - encode_s:.2f} s")

        path = work / "while.mcap"
        writer = RunWriterThread(path, sat, epoch, seed)
        _, while_s = timed(lambda: (
            Simulation(scenario, duration_s=scenario.duration_s(orbits=args.orbits))
            .run(on_block=writer.advance), writer.close()))
        same = path.read_bytes() == (work / "bulk.mcap").read_bytes()
        print(f"simulate while writing (RunWriterThread, as fdir simulate --out): {while_s:.2f} s"
              f" against simulate then write {simulate_s + bulk_s:.2f} s, a ratio of "
              f"{while_s / (simulate_s + bulk_s):.2f}; the same file: {same}")

        fdir = Path(sys.executable).parent / "fdir"
        command = [str(fdir), "simulate", "--orbits", f"{args.orbits:g}", "--seed",
                   str(args.seed), "--out", str(work / "cli.mcap"), "--quiet"]
        if args.scenario:
            command += ["--scenario", args.scenario]
        _, cli_s = timed(lambda: subprocess.run(command, check=True, capture_output=True))
        print(f"{' '.join(['fdir'] + command[1:])}: {cli_s:.2f} s end to end, "
              f"{(work / 'cli.mcap').stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
