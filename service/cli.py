"""The `fdir` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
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
    desc = "simulate" if args.fdir is None else f"simulate, FDIR {args.fdir}/{args.recovery}"
    with tqdm(total=sim.n_steps, unit="step", desc=desc, disable=args.quiet) as bar:
        def progress(done, total):
            bar.update(done - bar.n)

        if args.fdir is None:
            records = sim.run(progress=progress)
            summary = records.summary()
        else:
            from .loop import fly

            result = fly(scenario, args.fdir, args.recovery, duration_s=duration,
                         progress=progress)
            records, summary = result.records, result.summary
    if args.out:
        from .mcap_io import write_run

        with tqdm(total=len(records), unit="step", desc=f"write {args.out}",
                  disable=args.quiet) as bar:
            write_run(args.out, records, scenario.satellite_id, scenario.epoch,
                      scenario.run.seed, bar.update)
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


def _scenarios(paths):
    from fdir.simulator.scenario import load

    return [load(p) for p in (paths or [None])]


def _logging():
    import logging

    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _satellite(args) -> int:
    from . import zenoh_io
    from .satellite import SatelliteService

    _logging()
    stop = zenoh_io.stop_event()
    session = zenoh_io.open_session(args.listen, args.connect, args.mode)
    bus = zenoh_io.ZenohBus(session)
    try:
        scenarios = _scenarios(args.scenario)
        duration = None
        if args.duration_s is not None or args.orbits is not None:
            duration = scenarios[0].duration_s(orbits=args.orbits, duration_s=args.duration_s)
        speed = "max" if args.speed == "max" else float(args.speed)
        node = SatelliteService(bus, scenarios, speed=speed, duration_s=duration,
                                wait_for=tuple(args.wait_for))
        node.start()
        while not node.finished and not stop.wait(0.2):
            pass
        node.close()
        failed = node.events["failed"]
    finally:
        bus.close()
        session.close()
    return 1 if failed else 0


def _estimator(args) -> int:
    from . import zenoh_io
    from .estimator import EstimatorService

    _logging()
    stop = zenoh_io.stop_event()
    session = zenoh_io.open_session(args.listen, args.connect, args.mode)
    bus = zenoh_io.ZenohBus(session)
    try:
        node = EstimatorService(bus, _scenarios(args.scenario), recovery=args.recovery,
                                buffer_steps=args.buffer_steps)
        stop.wait()
        node.close()
    finally:
        bus.close()
        session.close()
    return 0


def _diagnose(args) -> int:
    from .pipeline import DiagnosisPipeline

    options = {"lease_s": args.lease_s}
    if args.from_mcap:
        from .mcap_io import read_messages

        pipeline = DiagnosisPipeline(**options)
        events, commands = [], []
        started = time.perf_counter()
        for topic, _, payload, _ in read_messages(args.from_mcap):
            out = pipeline.feed_bytes(topic, payload)
            events += out.events
            commands += out.commands
        summary = _diagnose_summary(pipeline, events, commands)
        summary["wall_seconds"] = time.perf_counter() - started
    else:
        from . import zenoh_io
        from .diagnose import DiagnoseService
        from .store import AlertStore

        _logging()
        stop = zenoh_io.stop_event()
        store = AlertStore(args.db)
        session = zenoh_io.open_session(args.listen, args.connect, args.mode)
        bus = zenoh_io.ZenohBus(session)
        try:
            node = DiagnoseService(bus, store, DiagnosisPipeline(**options),
                                   command_timeout_s=args.command_timeout_s)
            while not stop.wait(0.5):
                node.tick()
            node.close()
            summary = _diagnose_summary(node.pipeline, store.events(), store.commands())
        finally:
            bus.close()
            session.close()
            store.close()
    text = json.dumps(summary, indent=2)
    if args.summary_json:
        Path(args.summary_json).write_text(text + "\n")
    if args.from_mcap:
        print(text)
    return 0


def _diagnose_summary(pipeline, events, commands) -> dict:
    return {"samples": pipeline.samples, "dropped": dict(pipeline.dropped),
            "alerts_opened": sum(e["event"] == "opened" for e in events),
            "alerts_closed": sum(e["event"] == "closed" for e in events),
            "events": events, "commands": len(commands)}


def _api(args) -> int:
    import uvicorn

    from fdir.api.app import create_app

    uvicorn.run(create_app(args.db), host="127.0.0.1", port=args.port, log_level="warning")
    return 0


def _record(args) -> int:
    from . import zenoh_io
    from .recorder import Recorder

    stop = zenoh_io.stop_event()
    session = zenoh_io.open_session(args.listen, args.connect, args.mode)
    try:
        recorder = Recorder(session, args.out)
        stop.wait(args.duration_s)
        recorder.close()
    finally:
        session.close()
    print(f"{recorder.count} messages in {args.out}")
    return 0


def _replay(args) -> int:
    from . import zenoh_io
    from .recorder import replay

    stop = zenoh_io.stop_event()
    session = zenoh_io.open_session(args.listen, args.connect, args.mode)
    try:
        time.sleep(args.delay_s)
        count = replay(session, args.file, None if args.speed == "max" else float(args.speed),
                       stop)
    finally:
        session.close()
    print(f"{count} messages replayed")
    return 0


def _demo(args) -> int:
    from .demo import run_demo

    run_demo(args.scenario, orbits=args.orbits, speed=args.speed, recovery=args.recovery,
             serve=args.serve, record=args.record,
             summary_json=args.summary_json, workdir=args.workdir, api_port=args.port,
             quiet=args.quiet)
    return 0


def _train(args) -> int:
    from fdir.models.bundle import BundleError

    from .passes import PassError
    from .train import TrainError, train

    started = time.perf_counter()
    try:
        card = train(args.dataset, args.detector, args.isolator, args.out,
                     features=[f.strip() for f in args.features.split(",") if f.strip()],
                     validation_seeds=args.validation_seeds, quiet=args.quiet)
    except (PassError, TrainError, BundleError) as exc:
        print(f"fdir train: {exc}", file=sys.stderr)
        return 2
    figures = ", ".join(f"{k} {'n/a' if v is None else f'{v:.4f}'}"
                        for k, v in card["validation"]["detector"].items() if k != "samples")
    print(f"{card['name']} {card['version']} written to {args.out} in "
          f"{time.perf_counter() - started:.1f} s; validation {figures}")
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
    from .loop import DETECTOR_CHOICES

    sim.add_argument("--fdir", choices=DETECTOR_CHOICES,
                     help="fly with the diagnosis in the loop (in process, the processes' own "
                          "code over an in-memory bus); oracle = perfect detection from the "
                          "truth labels, in-process only")
    sim.add_argument("--recovery", default="ignore", choices=("ignore", "reset", "combination"),
                     help="the estimator's recovery with --fdir (thesis chapter 7)")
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

    from .zenoh_io import add_arguments

    node = commands.add_parser("satellite", help="plant, sensors and anomalies over Zenoh")
    node.add_argument("--scenario", action="append", help="scenario file (repeat per satellite)")
    length = node.add_mutually_exclusive_group()
    length.add_argument("--orbits", type=float)
    length.add_argument("--duration-s", type=float)
    node.add_argument("--speed", default="max", help="factor of real time, or max (lock-step)")
    node.add_argument("--wait-for", action="append", default=[], metavar="PROCESS",
                      help="lock-step: also wait until a PROCESS (diagnose, record, ...) is "
                           "alive before the first step (repeatable)")
    add_arguments(node)
    node.set_defaults(handler=_satellite)

    node = commands.add_parser("estimator", help="flight software (EKF, control) over Zenoh")
    node.add_argument("--scenario", action="append", help="scenario file (repeat per satellite)")
    node.add_argument("--recovery", default="ignore", choices=("ignore", "reset", "combination"))
    node.add_argument("--buffer-steps", type=int, default=30, help="EKF-reset buffer length")
    add_arguments(node)
    node.set_defaults(handler=_estimator)

    node = commands.add_parser("diagnose", help="diagnosis pipeline, alerts and commands")
    node.add_argument("--db", default="alerts.db", help="SQLite alert store")
    node.add_argument("--from", dest="from_mcap", help="diagnose a recorded pass offline")
    node.add_argument("--summary-json", help="write the run's alerts and counters here")
    node.add_argument("--lease-s", type=float, default=60.0,
                      help="exclusion lease in message time, renewed while the alert is open")
    node.add_argument("--command-timeout-s", type=float, default=1.0,
                      help="wait this long for the estimator's reply (then no_reply, retried)")
    add_arguments(node)
    node.set_defaults(handler=_diagnose)

    node = commands.add_parser("api", help="HTTP API over the alert store (127.0.0.1)")
    node.add_argument("--db", default="alerts.db")
    node.add_argument("--port", type=int, default=8000)
    node.set_defaults(handler=_api)

    node = commands.add_parser("record", help="record every fdir/@v1/** message to MCAP")
    node.add_argument("--out", required=True)
    node.add_argument("--duration-s", type=float, help="stop after this long (default: signal)")
    add_arguments(node)
    node.set_defaults(handler=_record)

    node = commands.add_parser("replay", help="republish a recorded MCAP file")
    node.add_argument("file")
    node.add_argument("--speed", default="1", help="factor of the recorded timing, or max")
    node.add_argument("--delay-s", type=float, default=1.0, help="wait for subscribers first")
    add_arguments(node)
    node.set_defaults(handler=_replay)

    node = commands.add_parser("demo", help="the whole loop over Zenoh, one command")
    node.add_argument("--scenario", help="default: examples/scenarios/sun_reflection.toml")
    node.add_argument("--orbits", type=float, default=2.0)
    node.add_argument("--speed", default="max")
    node.add_argument("--recovery", default="reset", choices=("ignore", "reset", "combination"),
                      help="the estimator's recovery mode (thesis chapter 7)")
    node.add_argument("--serve", action="store_true", help="keep the API up afterwards")
    node.add_argument("--record", help="also record every message to this MCAP file")
    node.add_argument("--summary-json")
    node.add_argument("--workdir", help="where the alert store and logs go (default: a temp dir)")
    node.add_argument("--port", type=int, default=0, help="API port (default: a free one)")
    node.add_argument("--quiet", action="store_true")
    node.set_defaults(handler=_demo)

    report = commands.add_parser("report", help="experiment reports")
    which = report.add_subparsers(dest="report", required=True)
    anomalies = which.add_parser("anomalies", help="the thesis's chapter 5, rerun")
    anomalies.add_argument("--out", default="docs/reports/anomalies")
    anomalies.add_argument("--orbits", type=float, default=30.0)
    anomalies.add_argument("--seed", type=int, default=1)
    anomalies.add_argument("--quiet", action="store_true")
    anomalies.set_defaults(handler=_report)

    node = commands.add_parser("train", help="train a detector and an isolator into a bundle")
    node.add_argument("--dataset", required=True, help="a dataset written by `fdir dataset`")
    node.add_argument("--detector", required=True, help="decision-tree, random-forest, svm, "
                      "isolation-forest, extended-isolation-forest, lof or innovation-chi2")
    node.add_argument("--isolator", required=True, help="decision-tree, random-forest or svm")
    node.add_argument("--features", default="lof,regression,nis",
                      help="comma-separated feature groups: lof, regression, nis, raw")
    node.add_argument("--validation-seeds", type=int, nargs="+",
                      help="seeds held out for validation (default: the largest)")
    node.add_argument("--out", required=True, help="bundle directory to write")
    node.add_argument("--quiet", action="store_true")
    node.set_defaults(handler=_train)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
