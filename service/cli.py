"""The `fdir` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tqdm import tqdm


def _simulate(args) -> int:
    from fdir.simulator.scenario import ScenarioError, load
    from fdir.simulator.simulation import Simulation

    try:
        scenario = load(args.scenario)
        if args.seed is not None:
            scenario.run.seed = args.seed
        duration = scenario.duration_s(orbits=args.orbits, duration_s=args.duration_s)
        sim = Simulation(scenario, duration_s=duration)
    except ScenarioError as exc:
        print(f"fdir simulate: {exc}", file=sys.stderr)
        return 2
    with tqdm(total=sim.n_steps, unit="step", desc="simulate", disable=args.quiet) as bar:
        records = sim.run(progress=lambda done, total: bar.update(done - bar.n))
    summary = records.summary()
    if args.out:
        from .mcap_io import write_run

        with tqdm(total=len(records), unit="step", desc=f"write {args.out}",
                  disable=args.quiet) as bar:
            write_run(args.out, records, scenario.satellite_id, scenario.epoch, bar.update)
    if args.plot:
        from .plots import plot_run

        plot_run(records, args.plot, title=f"{scenario.satellite_id}: {scenario.source}")
    text = json.dumps(summary, indent=2)
    if args.summary_json:
        Path(args.summary_json).write_text(text + "\n")
    print(text)
    return 0


def _dataset(args) -> int:
    from fdir.simulator.scenario import ScenarioError

    from .dataset import build_dataset, plan

    total = len(plan(args.scenarios, args.seeds))
    try:
        with tqdm(total=total, unit="pass", desc="dataset", disable=args.quiet) as bar:
            index = build_dataset(args.scenarios, args.seeds, args.out, jobs=args.jobs,
                                  orbits=args.orbits, progress=lambda entry: bar.update(1))
    except ScenarioError as exc:
        print(f"fdir dataset: {exc}", file=sys.stderr)
        return 2
    print(f"{len(index['passes'])} passes in {args.out} (index: {Path(args.out) / 'index.json'})")
    return 0


def _report(args) -> int:
    from .report import anomaly_report

    path = anomaly_report(args.out, orbits=args.orbits, seed=args.seed, quiet=args.quiet)
    print(f"report written to {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fdir", description="Streaming FDIR for CubeSat ADCS")
    commands = parser.add_subparsers(dest="command", required=True)
    sim = commands.add_parser("simulate", help="run the closed-loop simulator")
    sim.add_argument("--scenario", help="scenario TOML file (default: the thesis satellite)")
    length = sim.add_mutually_exclusive_group()
    length.add_argument("--orbits", type=float, help="run length in orbits")
    length.add_argument("--duration-s", type=float, help="run length in seconds")
    sim.add_argument("--seed", type=int, help="overrides [run] seed")
    sim.add_argument("--out", help="write every step to this MCAP file")
    sim.add_argument("--summary-json", help="write the summary figures to this file")
    sim.add_argument("--plot", help="write a PNG of estimation and pointing error")
    sim.add_argument("--quiet", action="store_true", help="no progress bars")
    sim.set_defaults(handler=_simulate)

    data = commands.add_parser("dataset", help="simulate many labelled passes to MCAP files")
    data.add_argument("--scenarios", nargs="+", required=True, help="scenario TOML files")
    data.add_argument("--seeds", type=int, default=1, help="seeds 1..N per scenario")
    data.add_argument("--out", required=True, help="output directory")
    data.add_argument("--jobs", type=int, default=1, help="passes run in parallel")
    data.add_argument("--orbits", type=float, help="override each scenario's run length")
    data.add_argument("--quiet", action="store_true")
    data.set_defaults(handler=_dataset)

    report = commands.add_parser("report", help="experiment reports")
    which = report.add_subparsers(dest="report", required=True)
    anomalies = which.add_parser("anomalies", help="the thesis's chapter 5, rerun")
    anomalies.add_argument("--out", default="docs/reports/anomalies")
    anomalies.add_argument("--orbits", type=float, default=30.0)
    anomalies.add_argument("--seed", type=int, default=1)
    anomalies.add_argument("--quiet", action="store_true")
    anomalies.set_defaults(handler=_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
