"""The `fdir` command line.

Exit status: 0 done; 1 the run failed; 2 bad input (one line on stderr saying what is wrong);
130 or 143 stopped by SIGINT or SIGTERM, after a clean stop (sessions closed, files finished,
the alert store written). A second signal during that stop exits at once.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from . import logs

EXIT_STATUS = ("exit status: 0 done, 1 the run failed, 2 bad input, 130/143 stopped by "
               "SIGINT/SIGTERM after a clean stop")
COMPILING = "compiling kernels (first run, one to three minutes)…"
TICK_S = 0.25
FLEET_SWITCH_INTERVAL_S = 0.0005
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
# a worker waits on one query at a time (idle meanwhile): eight satellites can have a command
# unanswered at once before a ninth's commands queue behind them
COMMAND_THREADS = 8


class UsageError(Exception):
    """Bad input the command found itself (argparse finds the rest): one line, exit 2."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM, raised in the main thread so that every `finally` cleans up."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _force_exit(signum, frame):
    os._exit(128 + signum)


def _interrupt(signum, frame):
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _force_exit)
    raise Interrupted(signum)


class _Stop:
    """Set by the first SIGINT or SIGTERM, for a service whose main loop must finish its
    current step before it stops; `code()` is then 128 + the signal."""

    def __init__(self, *then):
        self._event = threading.Event()
        self._then = then
        self.signum: int | None = None
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._handler)

    def _handler(self, signum, frame):
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, _force_exit)
        self.signum = signum
        self._event.set()
        for callback in self._then:
            callback()

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(timeout)

    def code(self, otherwise: int = 0) -> int:
        return otherwise if self.signum is None else 128 + self.signum


def _log(args) -> logging.Logger:
    return logging.getLogger(f"fdir.{args.command}")


def _started(args, what: str, **fields) -> None:
    """The start line of a process: its version and its Zenoh endpoints."""
    endpoints = {"zenoh_mode": args.mode, "listen": args.listen, "connect": args.connect}
    listen = ", ".join(args.listen) or ("an ephemeral loopback port" if args.mode == "peer"
                                        else "nothing")
    where = f"zenoh {args.mode}, listen {listen}, connect {', '.join(args.connect) or 'nothing'}"
    version = logs.package_version()
    _log(args).info("fdir %s %s started: %s; %s", version, args.command, what, where,
                    extra={"version": version, **endpoints, **fields})


def _require_db(args) -> None:
    """A SQLite store that does not exist is refused here; a PostgreSQL one is checked when
    it is opened (the server tells)."""
    from .store_backends import check_url, is_url

    if is_url(args.db):
        check_url(args.db)
    elif not args.create_db and not Path(args.db).exists():
        raise UsageError(f"alert store {args.db} does not exist: give the path of an existing "
                         "store, or add --create-db to start a new one there")


def _run_length(scenario, orbits=None, duration_s=None) -> float:
    duration = scenario.duration_s(orbits=orbits, duration_s=duration_s)
    if not duration > 0:
        raise UsageError(f"{scenario.source}: the run length is {duration:g} s; give a run "
                         "length > 0 (--orbits, --duration-s, or [run] orbits/duration_s)")
    return duration


def _kernel_cached(kernel) -> bool:
    """Whether numba's on-disk cache holds an index for `kernel` (always, without the JIT)."""
    stats = getattr(kernel, "stats", None)
    if stats is None:
        return True
    module = kernel.py_func.__module__.rsplit(".", 1)[-1]
    return any(Path(stats.cache_path).glob(f"{module}.{kernel.py_func.__name__}-*.nbi"))


def _compiled(kernel) -> bool:
    """Whether `kernel` was compiled in this process rather than loaded from the cache."""
    stats = getattr(kernel, "stats", None)
    return stats is not None and sum(stats.cache_misses.values()) > 0


@contextmanager
def _compiling(log: logging.Logger, *kernels):
    """Around the code that compiles `kernels` (or loads them from the cache): says so first
    when the cache is cold, and afterwards, if they were compiled, how long it took. Yields a
    dict whose "seconds" is that time once the block is done."""
    if not all(_kernel_cached(k) for k in kernels):
        log.info(COMPILING)
    timing = {}
    started = time.perf_counter()
    yield timing
    timing["seconds"] = time.perf_counter() - started
    if any(_compiled(k) for k in kernels):
        log.info("kernels compiled in %.1f s (cached for the next runs)", timing["seconds"],
                 extra={"compile_seconds": timing["seconds"]})


def _check_orbit(scenario, duration_s: float):
    """Refuse a run whose orbit SGP4 cannot propagate (it decays) before anything is logged,
    so that it is one line whatever the kernel cache holds: the steps that begin and end each
    of the environment's blocks are propagated, and where one fails, every step up to it, for
    the error the run itself would give (OrbitLost, naming the first step that fails)."""
    import numpy as np

    from fdir.simulator.environment import BLOCK_STEPS
    from fdir.simulator.orbit import OrbitLost
    from fdir.simulator.satellite import uplinked_orbit
    from fdir.simulator.time import julian_dates

    orbit, step_s = uplinked_orbit(scenario), scenario.run.step_s
    blocks = max(1, math.ceil(math.ceil(duration_s / step_s) / BLOCK_STEPS))
    ends = np.arange(blocks) * BLOCK_STEPS
    try:
        orbit.propagate(*julian_dates(scenario.epoch, np.sort(np.concatenate(
            [ends, ends + BLOCK_STEPS - 1])) * step_s))
    except OrbitLost:
        orbit.propagate(*julian_dates(scenario.epoch, np.arange(blocks * BLOCK_STEPS) * step_s))
        raise


def _plant_kernels():
    from fdir.simulator.plant import actuate, observe

    return observe, actuate


def _flight_kernels():
    from fdir.simulator.flight_software import context_buffered_step, context_step

    return context_step, context_buffered_step


def _recovery(args, enabled: bool, needs: str, default: str) -> str:
    """--recovery's value, refused where the option that puts FDIR in the loop is not given
    (it would be ignored without a word)."""
    if args.recovery is not None and not enabled:
        raise UsageError(f"--recovery {args.recovery} applies with {needs} only")
    return args.recovery or default


def _simulate(args) -> int:
    from fdir.simulator.scenario import load
    from fdir.simulator.simulation import Simulation, closed_loop_block

    recovery = _recovery(args, args.fdir is not None, "--fdir", "ignore")
    scenario = load(args.scenario)
    if args.seed is not None:
        scenario.run.seed = args.seed
    duration = _run_length(scenario, args.orbits, args.duration_s)
    from fdir.simulator.records import Records

    Records.check_fits(math.ceil(duration / scenario.run.step_s))  # before the kernels load
    _check_orbit(scenario, duration)
    # a batch run needs only the block; the loop with FDIR, the live kernels
    kernels = ((closed_loop_block,) if args.fdir is None
               else (*_plant_kernels(), *_flight_kernels()))
    with _compiling(_log(args), *kernels) as compiled:
        sim = Simulation(scenario, duration_s=duration)
        if args.fdir is None:
            # one throwaway step, so that the timed run does not include compilation
            Simulation(scenario, duration_s=scenario.run.step_s).run(1)
        else:
            sim.load_kernels()
    desc = "simulate" if args.fdir is None else f"simulate, FDIR {args.fdir}/{recovery}"
    writer = None
    if args.out and Path(args.out).exists():
        _log(args).warning("replacing %s once the run is whole", args.out)
    if args.out and args.fdir is None:
        from .mcap_io import RunWriterThread

        # written while it is simulated, on the other core
        writer = RunWriterThread(args.out, scenario.satellite_id, scenario.epoch,
                                 scenario.run.seed)
    try:
        with tqdm(total=sim.n_steps, unit="step", desc=desc, disable=args.quiet) as bar:
            def progress(done, total):
                bar.update(done - bar.n)

            if args.fdir is None:
                records = sim.run(progress=progress,
                                  on_block=None if writer is None else writer.advance)
                summary = records.summary()
            else:
                from .loop import fly

                result = fly(scenario, args.fdir, recovery, duration_s=duration,
                             progress=progress)
                records, summary = result.records, result.summary
    except BaseException:  # Ctrl-C included: no file that looks whole
        if writer is not None:
            writer.abort()
        raise
    if writer is not None:
        writer.close()
    summary["compile_seconds"] = compiled["seconds"]
    if args.out and writer is None:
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
    from .dataset import build_dataset, plan

    from fdir.simulator.scenario import load

    from .dataset import clear_destination

    recovery = _recovery(args, args.fdir is not None, "--fdir oracle", "reset")
    for scenario in args.scenarios:  # a bad one is one line before the bar, not after it
        load(scenario)
    total = len(plan(args.scenarios, args.seeds, first_seed=args.first_seed))
    clear_destination(args.out)  # once nothing else can refuse the run
    # the passes' warnings print above the bar instead of through it
    with logging_redirect_tqdm(), tqdm(total=total, unit="pass", desc="dataset",
                                       disable=args.quiet) as bar:
        index = build_dataset(args.scenarios, args.seeds, args.out, jobs=args.jobs,
                              orbits=args.orbits, fdir=args.fdir, recovery=recovery,
                              first_seed=args.first_seed,
                              oracle_delay_steps=args.oracle_delay_steps,
                              progress=lambda entry: bar.update(1))
    print(f"{len(index['passes'])} passes in {args.out} (index: {Path(args.out) / 'index.json'})")
    return 0


def _report(args) -> int:
    from .report import anomaly_report

    path = anomaly_report(args.out, orbits=args.orbits, seed=args.seed, quiet=args.quiet)
    print(f"report written to {path}")
    return 0


def _experiments(args) -> int:
    from .experiments import Config, experiments_report

    cfg = Config(orbits=args.orbits, learned_orbits=args.learned_orbits, seeds=args.seeds,
                 train_orbits=args.train_orbits, features_orbits=min(2.0, args.orbits),
                 timing_samples=args.timing_samples)
    with logging_redirect_tqdm():
        path = experiments_report(args.out, cfg, jobs=args.jobs, quiet=args.quiet)
    print(f"report written to {path}")
    return 0


def _scenarios(paths, fleet: int | None = None):
    """The scenarios of the satellites to fly: each file's, or its fleet's ([fleet], or
    `fleet` satellites spread along its orbit)."""
    from fdir.simulator.scenario import fleet as expand, load

    scenarios = [member for p in (paths or [None]) for member in expand(load(p), fleet)]
    ids = [s.satellite_id for s in scenarios]
    if len(set(ids)) != len(ids):
        twice = sorted({x for x in ids if ids.count(x) > 1})[0]
        raise UsageError(f"satellite id {twice} is flown twice: give each scenario its own "
                         "[satellite] id (or its fleet its own [fleet] id_prefix)")
    return scenarios


def _ids(scenarios, shown: int = 5) -> str:
    ids = [s.satellite_id for s in scenarios]
    return ", ".join(ids) if len(ids) <= shown else f"{', '.join(ids[:shown])}, ..., {ids[-1]}"


def _fleet_switch_interval() -> None:
    """A fleet's process hands a burst of messages from Zenoh's threads to its dispatcher
    thread one by one; at Python's default 5 ms switch interval each handover of the GIL may
    wait that long, which a burst of 50 samples turns into tens of milliseconds."""
    sys.setswitchinterval(FLEET_SWITCH_INTERVAL_S)


def _satellite(args) -> int:
    from . import zenoh_io
    from .satellite import SatelliteService

    scenarios = _scenarios(args.scenario, args.fleet)
    _fleet_switch_interval()
    duration = None
    if args.duration_s is not None or args.orbits is not None:
        duration = _run_length(scenarios[0], args.orbits, args.duration_s)
    session = zenoh_io.session_from_args(args)
    bus = zenoh_io.ZenohBus(session)
    try:
        with _compiling(_log(args), *_plant_kernels()):
            node = SatelliteService(bus, scenarios, speed=args.speed, duration_s=duration,
                                    wait_for=tuple(args.wait_for))
        try:
            stop = _Stop(node.stop.set)
            _started(args, f"{len(scenarios)} satellite(s) ({_ids(scenarios)}), speed {args.speed}")
            node.start()
            while not node.finished and not stop.wait(0.2):
                pass
        finally:
            node.close()
        failed = node.events["failed"]
    finally:
        bus.close()
        session.close()
    return stop.code(1 if failed else 0)


def _estimator(args) -> int:
    from . import zenoh_io
    from .estimator import EstimatorService

    scenarios = _scenarios(args.scenario, args.fleet)
    _fleet_switch_interval()
    session = zenoh_io.session_from_args(args)
    bus = zenoh_io.ZenohBus(session)
    try:
        with _compiling(_log(args), *_flight_kernels()):
            node = EstimatorService(bus, scenarios, recovery=args.recovery,
                                    buffer_steps=args.buffer_steps,
                                    log_interval_s=args.log_interval_s)
        try:
            stop = _Stop()
            _started(args, f"flight software of {len(scenarios)} satellite(s) ({_ids(scenarios)}), "
                           f"recovery {args.recovery}")
            while not stop.wait(1.0):
                node.log_counters()
        finally:
            node.close()
    finally:
        bus.close()
        session.close()
    return stop.code()


def _diagnose(args) -> int:
    from .pipeline import DiagnosisPipeline

    options = {"lease_s": args.lease_s}
    if args.model is not None and args.serve_model is not None:
        raise UsageError("give --model BUNDLE or --serve-model NAME, not both")
    if args.model is not None:
        from fdir.models.served import ServedBundle

        options["detector_factory"] = ServedBundle.factory(args.model)
    if args.shard is not None and args.from_mcap:
        raise UsageError("--shard splits the satellites of a live fleet between workers; "
                         "offline (--from), leave it out")
    if args.serve_model is not None and args.from_mcap:
        raise UsageError("--serve-model serves the registry's production alias live; offline "
                         "(--from), give the version's folder with --model")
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
        code = 0
    else:
        from . import zenoh_io
        from .diagnose import DiagnoseService
        from .store import AlertStore

        _require_db(args)
        # a bad endpoint or config file is refused before --create-db makes a store
        zenoh_io.config(args.listen, args.connect, args.mode, args.zenoh_config)
        with ExitStack() as cleanup:  # closed in reverse: watcher, bus, session, store
            store = AlertStore(args.db, create=args.create_db)
            cleanup.callback(store.close)
            resolve = None
            if args.serve_model is not None:
                from fdir.models.served import ServedBundle

                from .model_watch import registry_resolver
                from .registry import Registry, default_root

                registry = Registry(args.registry or default_root(args.db), store)
                resolve = registry_resolver(registry, args.serve_model)
                target = resolve()
                if target is None:
                    raise UsageError(f"{args.serve_model} has no production version in "
                                     f"{registry.root}; promote one: fdir models promote "
                                     f"{args.serve_model}@N --reason TEXT")
                options["detector_factory"] = ServedBundle.factory(target[1], target[0])
                _log(args).info("serving %s, the production alias of %s in %s", target[0],
                                args.serve_model, registry.root, extra={"served": target[0]})
            session = zenoh_io.session_from_args(args)
            cleanup.callback(session.close)
            bus = zenoh_io.ZenohBus(session)
            cleanup.callback(bus.close)
            metrics = None
            if args.metrics_port is not None:
                from .metrics import DiagnoseMetrics

                metrics = DiagnoseMetrics()
                try:
                    metrics_port = metrics.serve(args.metrics_port)
                except OSError as exc:
                    raise UsageError(f"cannot serve metrics on 127.0.0.1:{args.metrics_port}: "
                                     f"{exc.strerror}; give another --metrics-port (0 picks a "
                                     "free one)") from exc
                cleanup.callback(metrics.close)
            shadow = None
            if resolve is not None:
                from .shadow import Shadow

                shadow = Shadow(args.serve_model, store)
            node = DiagnoseService(bus, store, DiagnosisPipeline(**options),
                                   command_timeout_s=args.command_timeout_s, gap_s=args.gap_s,
                                   log_interval_s=args.log_interval_s, metrics=metrics,
                                   shadow=shadow, shard=args.shard,
                                   takeover_s=args.takeover_s,
                                   command_threads=args.command_threads)
            if resolve is not None:
                from .model_watch import ModelWatcher

                def record(entry, name=args.serve_model):
                    store.record_model_swap(name, node.session, entry)

                watcher = ModelWatcher(node, resolve, served=target[0],
                                       interval_s=args.model_check_s, on_record=record).start()
                cleanup.callback(watcher.close)
                shadow_watcher = ModelWatcher(
                    node, registry_resolver(registry, args.serve_model, "shadow"),
                    interval_s=args.model_check_s, swap=node.shadow_start,
                    clear=node.shadow_stop, role="shadow", on_record=record).start()
                cleanup.callback(shadow_watcher.close)
                node.problem_sources += [watcher.problem, shadow_watcher.problem]
            try:
                stop = _Stop()
                where = "" if metrics is None else \
                    f", metrics http://127.0.0.1:{metrics_port}/metrics"
                if args.shard is not None:
                    where += (f", shard {args.shard} (takeover after {args.takeover_s:g} s "
                              "of a shard's absence)")
                _started(args, f"alert store {store.path}, gap limit {args.gap_s:g} s{where}",
                         store=store.path)
                # a tick writes the health snapshot /health ages: often enough that an outage
                # shows within a second of the gap limit
                while not stop.wait(TICK_S):
                    node.tick()
            finally:
                node.close()
            summary = _diagnose_summary(node.pipeline, store.events(), store.commands())
        code = stop.code()
    text = json.dumps(summary, indent=2)
    if args.summary_json:
        Path(args.summary_json).write_text(text + "\n")
    if args.from_mcap:
        print(text)
    return code


def _diagnose_summary(pipeline, events, commands) -> dict:
    return {"samples": pipeline.samples, "dropped": dict(pipeline.dropped),
            "alerts_opened": sum(e["event"] == "opened" for e in events),
            "alerts_closed": sum(e["event"] == "closed" for e in events),
            "events": events, "commands": len(commands)}


def _listening(host: str, port: int):
    """A TCP socket bound to host:port and listening; a port in use is one line (UsageError)."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        raise UsageError(f"cannot listen on {host}:{port}: {exc.strerror}; "
                         "give another --port (0 picks a free one)") from exc
    return sock


def _api(args) -> int:
    import uvicorn

    from fdir.api.app import create_app
    from fdir.api.auth import TokenError

    from .store_backends import check_url, is_url

    _require_db(args)
    # bound and listening here, so that a port in use is one line, --port 0 gets its real
    # port logged, and the URL logged takes connections from then on (they wait in the
    # backlog until the server accepts)
    sock = _listening(args.host, args.port)
    port = sock.getsockname()[1]
    url = f"http://{args.host}:{port}"
    version = logs.package_version()
    shown = check_url(args.db)[0] if is_url(args.db) else args.db
    with ExitStack() as cleanup:  # closed in reverse: bus, session, socket
        cleanup.callback(sock.close)
        bus = None
        if args.connect or args.listen or args.zenoh_config:
            from . import zenoh_io

            session = zenoh_io.session_from_args(args)
            cleanup.callback(session.close)
            bus = zenoh_io.ZenohBus(session)
            cleanup.callback(bus.close)
        try:
            app = create_app(args.db, create=args.create_db, token_file=args.token_file,
                             stale_after_s=args.stale_after_s, bus=bus)
        except TokenError as exc:
            raise UsageError(f"API token: {exc}") from exc
        # logged once the store is open: a store that cannot be used is the only line
        _log(args).info("fdir %s api started: %s (docs %s/docs), alert store %s", version,
                        url, url, shown, extra={"version": version, "url": url,
                                                "store": shown})
        if bus is not None:
            _log(args).info("live feed for the dashboard from Zenoh (%s %s)", args.mode,
                            " ".join(args.connect + args.listen) or args.zenoh_config)

        class Server(uvicorn.Server):
            # the dashboard's event streams never end by themselves, and a stop waits for
            # the responses under way
            def handle_exit(self, sig, frame):
                app.state.stop_streams()
                super().handle_exit(sig, frame)

        Server(uvicorn.Config(app, log_level="warning", log_config=None)).run(sockets=[sock])
    return 0


def _router(args) -> int:
    import zenoh

    from . import zenoh_io

    config = zenoh_io.config(args.listen, args.connect, "router", args.config)
    if args.config is None and not args.listen:
        config.insert_json5("listen/endpoints", json.dumps([DEFAULT_ROUTER]))
    for setting in args.cfg:
        path, _, value = setting.partition(":")
        try:
            config.insert_json5(path, value)
        except zenoh.ZError as exc:
            why = ("VALUE is not JSON5" if "Json5Err" in str(exc) else
                   f"no key {path} in a Zenoh config" if "unknown key" in str(exc) else
                   zenoh_io.reason(exc))
            raise UsageError(f"--cfg {setting}: {why}; give KEY:VALUE with VALUE in JSON5, "
                             "e.g. --cfg 'transport/auth/usrpwd/dictionary_file:"
                             "\"/run/credentials.txt\"'") from None
    endpoints = json.loads(config.get_json("listen/endpoints"))
    listen = ", ".join(endpoints)
    session = zenoh_io.open_configured(config, endpoints)
    try:
        stop = _Stop()
        version = logs.package_version()
        _log(args).info("fdir %s router started: zenoh router, listen %s, config %s", version,
                        listen, args.config or "none",
                        extra={"version": version, "listen": listen, "config": args.config})
        stop.wait()
    finally:
        session.close()
    return stop.code()


def _record(args) -> int:
    from . import zenoh_io
    from .recorder import Recorder

    session = zenoh_io.session_from_args(args)
    try:
        recorder = Recorder(session, args.out)
        try:
            stop = _Stop()
            _started(args, f"recording fdir/** to {args.out}", out=args.out)
            stop.wait(args.duration_s)
        finally:
            recorder.close()
    finally:
        session.close()
    if recorder.count == 0:
        _log(args).warning("nothing arrived in %s: is a process publishing fdir telemetry %s?",
                           args.out, f"behind --connect {' '.join(args.connect)}"
                           if args.connect else "on this host (or give --connect ENDPOINT)")
    print(f"{recorder.count} messages in {args.out}")
    return stop.code()


def _replay(args) -> int:
    from . import zenoh_io
    from .mcap_io import scan
    from .recorder import Replayer

    log = _log(args)
    topics = scan(args.file)  # a file that cannot be read is refused before any session
    _started(args, f"replaying {sum(topics.values())} messages on {len(topics)} topics of "
                   f"{args.file}", file=args.file, topics=sorted(topics))
    session = zenoh_io.session_from_args(args)
    try:
        replayer = Replayer(session, topics)
        try:
            time.sleep(args.delay_s)
            matched = replayer.matched()
            if matched:
                log.info("%d of %d topics have subscribers: %s", len(matched), len(topics),
                         ", ".join(matched), extra={"matched": matched})
            else:
                hint = (f"is a process subscribed behind --connect {' '.join(args.connect)}?"
                        if args.connect else
                        "start diagnose with --listen tcp/127.0.0.1:7447 and give replay "
                        "--connect tcp/127.0.0.1:7447 (or connect both to one router)")
                log.warning("no subscriber for any of the %d topics after %g s, the replay "
                            "goes nowhere: %s", len(topics), args.delay_s, hint)
            count = replayer.run(args.file, args.speed)
        finally:
            replayer.close()
    finally:
        session.close()
    print(f"{count} messages replayed")
    return 0


def _demo(args) -> int:
    from fdir.simulator.scenario import load
    from fdir.simulator.simulation import Simulation, closed_loop_block

    from .demo import DEFAULT_SCENARIO, run_demo

    if args.port:  # refused before any process starts, as `fdir api` refuses it
        _listening("127.0.0.1", args.port).close()
    scenario = load(str(args.scenario or DEFAULT_SCENARIO))  # a bad one refused at once
    # compiled (or loaded) here, where the message reaches the terminal, before the processes
    # start: they then load the kernels from the cache rather than each compile them at once,
    # with the message in their log only
    with _compiling(_log(args), *_plant_kernels(), *_flight_kernels(), closed_loop_block):
        Simulation(scenario, duration_s=scenario.run.step_s).load_kernels().run(1)
    run_demo(args.scenario, orbits=args.orbits, speed=args.speed, recovery=args.recovery,
             serve=args.serve, record=args.record,
             summary_json=args.summary_json, workdir=args.workdir, api_port=args.port,
             quiet=args.quiet, log_format=args.log_format)
    return 0


def _number(kind, zero: bool = False):
    """An argparse type: a `kind` number > 0 (>= 0 with `zero`)."""
    bound = ">= 0" if zero else "> 0"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a {kind.__name__}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text} is not a finite number")
        if not (value >= 0 if zero else value > 0):
            raise argparse.ArgumentTypeError(f"{text} is not {bound}")
        return value
    return parse


_POSITIVE_FLOAT = _number(float)
_POSITIVE_INT = _number(int)
_NON_NEGATIVE_FLOAT = _number(float, zero=True)
_NON_NEGATIVE_INT = _number(int, zero=True)


def _persistence(text: str) -> tuple[int, int] | None:
    """An argparse type: K/N with 1 <= K <= N, or auto (None)."""
    if text == "auto":
        return None
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not K/N (e.g. 3/5) or auto") from None
    if not 1 <= k <= n:
        raise argparse.ArgumentTypeError(f"{text}: K/N needs 1 <= K <= N")
    return k, n


def _frozen_repeats(text: str) -> int | None:
    """An argparse type: N >= 2 repeats, or 0 for no frozen-value check (None)."""
    try:
        repeats = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if repeats == 0:
        return None
    if repeats < 2:
        raise argparse.ArgumentTypeError(f"{text}: give 2 or more repeats, or 0 for none")
    return repeats


def _output_file(text: str) -> str:
    """An argparse type: a file to write, in a folder that exists (refused before a long run
    rather than after it)."""
    folder = Path(text).parent
    if not folder.is_dir():
        raise argparse.ArgumentTypeError(f"cannot write {text}: folder {folder} does not exist")
    if Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"cannot write {text}: it is a directory; give a file "
                                         f"name")
    return text


def _new_recording(text: str) -> str:
    """An argparse type: a recording that does not exist yet. A recording cannot be made
    again; replacing one with what a mistyped endpoint receives (nothing) would lose it."""
    _output_file(text)
    if Path(text).exists():
        raise argparse.ArgumentTypeError(f"{text} exists: fdir record does not replace a "
                                         f"recording; give another --out or remove it first")
    return text


def _plot_file(text: str) -> str:
    """An argparse type: an output file whose extension matplotlib can write."""
    from matplotlib.backend_bases import FigureCanvasBase

    _output_file(text)
    formats = FigureCanvasBase.get_supported_filetypes()
    if Path(text).suffix.lstrip(".").lower() not in formats:
        raise argparse.ArgumentTypeError(f"cannot plot to {text}: give a file ending in "
                                         f"{', '.join('.' + f for f in sorted(formats))}")
    return text


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{value} is not a port (0..65535)")
    return value


def _detector(choices):
    """An argparse type: one of `choices`, or a bundle folder (it holds a model card)."""
    def parse(text: str) -> str:
        from fdir.models.served import is_bundle

        if text in choices or is_bundle(text):
            return text
        raise argparse.ArgumentTypeError(f"{text!r} is neither one of {', '.join(choices)} "
                                         "nor a model bundle folder (no model.json in it)")
    return parse


def _shard(text: str):
    from .shard import parse

    return parse(text)


def _speed(text: str):
    """An argparse type: `max` or a real-time factor > 0."""
    if text == "max":
        return text
    try:
        return _POSITIVE_FLOAT(text)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"{exc}; give a real-time factor > 0 (1: real time) "
                                         f"or max") from None


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, unless it has none (the help says what
    leaving it out does)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default == []:
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """Bad arguments in one line (what is wrong, and where the help is), exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")

    def parse_args(self, args=None, namespace=None):
        # argparse hands a command's unknown options up to the top parser, whose error
        # would point at `fdir --help` rather than the command's own help
        parsed, extras = self.parse_known_args(args, namespace)
        if extras:
            prog = " ".join(filter(None, (self.prog, getattr(parsed, "command", None),
                                          *(getattr(parsed, dest, None)
                                            for dest in ("report", "action")))))
            self.exit(2, f"{prog}: unrecognized arguments: {' '.join(extras)} "
                         f"(see {prog} --help)\n")
        return parsed


def _log_interval(parser) -> None:
    parser.add_argument("--log-interval-s", type=_POSITIVE_FLOAT, default=10.0,
                        help="log the counters (samples, rate, drops by reason) this often")


def _zenoh_arguments(parser) -> None:
    from .zenoh_io import add_arguments

    add_arguments(parser)
    mode = parser._option_string_actions["--mode"]
    # zenoh_io declares the option without a word on it
    mode.help = mode.help or ("Zenoh role: peer (talks to peers directly), client (through "
                              "a router) or router")
    logs.add_argument(parser)


def _train(args) -> int:
    from .train import train

    started = time.perf_counter()
    card = train(args.dataset, args.detector, args.isolator, args.out,
                 features=[f.strip() for f in args.features.split(",") if f.strip()],
                 validation_seeds=args.validation_seeds, persistence=args.persistence,
                 seeds=args.seeds, calibrated=not args.no_calibrate, quiet=args.quiet,
                 jobs=args.jobs, frozen_repeats=args.frozen_repeats,
                 max_error_deg=args.max_error_deg, lof_window=args.lof_window,
                 lof_reference=not args.lof_window_only)
    figures = ", ".join(f"{k} {'n/a' if v is None else f'{v:.4f}'}"
                        for k, v in card["validation"]["detector"].items() if k != "samples")
    print(f"{card['name']} {card['version']} written to {args.out} in "
          f"{time.perf_counter() - started:.1f} s; validation {figures}")
    return 0


def _evaluate(args) -> int:
    from .evaluate import evaluate

    recovery = _recovery(args, args.closed_loop, "--closed-loop", "reset")
    summary = evaluate(args.model, args.dataset, seeds=args.seeds, baseline=args.baseline,
                       orbit_period_s=args.orbit_period_s, quiet=args.quiet,
                       closed_loop_recovery=recovery if args.closed_loop else None,
                       stream=args.stream, jobs=args.jobs)
    text = json.dumps(summary, indent=2)
    print(text)
    if args.summary_json:
        Path(args.summary_json).write_text(text + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="fdir", description="Streaming FDIR for CubeSat ADCS",
                     epilog=EXIT_STATUS, formatter_class=_Formatter)
    parser.add_argument("--version", action="version",
                        version=f"fdir {logs.package_version()}",
                        help="print the version and exit")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name, help):
        return commands.add_parser(name, help=help, description=help, epilog=EXIT_STATUS,
                                   formatter_class=_Formatter)

    def reading_jobs(p):
        p.add_argument("--jobs", type=_POSITIVE_INT, default=os.cpu_count() or 1,
                       help="processes reading the dataset's passes, one a core by default")

    def run_length(p, orbits_default=None, what="run length"):
        group = p.add_mutually_exclusive_group()
        group.add_argument("--orbits", type=_POSITIVE_FLOAT, default=orbits_default,
                           help=f"{what} in orbits (> 0)"
                                + ("" if orbits_default else "; default: the scenario's"))
        group.add_argument("--duration-s", type=_POSITIVE_FLOAT,
                           help=f"{what} in seconds (> 0)")

    sim = command("simulate", "run the closed-loop simulator")
    sim.add_argument("--scenario", help="scenario TOML file, or the name of a shipped one "
                     "(default: the thesis satellite)")
    run_length(sim)
    sim.add_argument("--seed", type=_NON_NEGATIVE_INT,
                     help="overrides the scenario's [run] seed (>= 0)")
    sim.add_argument("--out", type=_output_file, help="write every step to this MCAP file")
    sim.add_argument("--summary-json", type=_output_file,
                     help="write the summary figures to this file")
    sim.add_argument("--plot", type=_plot_file,
                     help="write a PNG of estimation and pointing error")
    # the names alone: service.loop would import every service to parse the arguments
    from fdir.models import IN_PROCESS_DETECTORS as DETECTOR_CHOICES

    sim.add_argument("--fdir", type=_detector(DETECTOR_CHOICES), metavar="DETECTOR",
                     help=f"fly with the diagnosis in the loop (in process, the processes' own "
                          f"code over an in-memory bus): {', '.join(DETECTOR_CHOICES)}, or a "
                          f"model bundle folder (fdir train); oracle = perfect detection from "
                          f"the truth labels, in-process only; default: no diagnosis")
    sim.add_argument("--recovery", choices=("ignore", "reset", "combination"),
                     help="the estimator's recovery with --fdir (thesis chapter 7; default "
                          "ignore, as fdir estimator's; fdir demo flies reset)")
    sim.add_argument("--quiet", action="store_true", help="no progress bars")
    sim.set_defaults(handler=_simulate)

    data = command("dataset", "simulate many labelled passes to MCAP files")
    data.add_argument("--scenarios", nargs="+", required=True,
                      help="scenario TOML files, or names of shipped ones (e.g. nominal)")
    data.add_argument("--seeds", type=_POSITIVE_INT, default=1,
                      help="N seeds per scenario (>= 1), from --first-seed on")
    data.add_argument("--first-seed", type=_POSITIVE_INT, default=1,
                      help="the first seed, so that datasets flown apart share no seed")
    data.add_argument("--out", required=True, help="output directory")
    data.add_argument("--jobs", type=_POSITIVE_INT, default=1,
                      help="passes run in parallel (>= 1)")
    data.add_argument("--orbits", type=_POSITIVE_FLOAT,
                      help="run length of every pass in orbits (> 0); default: each scenario's")
    data.add_argument("--fdir", choices=("oracle",),
                      help="fly every pass with perfect detection and isolation in the loop "
                           "(training data where the estimate stays healthy); default: no FDIR")
    data.add_argument("--recovery", choices=("ignore", "reset", "combination"),
                      help="the oracle's recovery with --fdir oracle (default reset)")
    data.add_argument("--oracle-delay-steps", type=_NON_NEGATIVE_INT, default=0,
                      help="the oracle detects this many steps late, so that the passes show "
                           "each anomaly's onset with the sensor still in the filter")
    data.add_argument("--quiet", action="store_true", help="no progress bar")
    data.set_defaults(handler=_dataset)

    node = command("satellite", "plant, sensors and anomalies over Zenoh")
    node.add_argument("--scenario", action="append",
                      help="scenario file (repeat per satellite; default: the thesis satellite)")
    node.add_argument("--fleet", type=_POSITIVE_INT, metavar="N",
                      help="fly N satellites of each scenario, spread along its orbit (ids "
                           "<id>-000.., seeds seed+index; docs/scenarios.md, [fleet])")
    run_length(node)
    node.add_argument("--speed", default="max", type=_speed,
                      help="factor of real time (> 0), or max (lock-step with the estimator)")
    node.add_argument("--wait-for", action="append", default=[], metavar="PROCESS",
                      help="lock-step: also wait until a PROCESS (diagnose, record, ...) is "
                           "alive before the first step (repeatable)")
    _zenoh_arguments(node)
    node.set_defaults(handler=_satellite)

    node = command("estimator", "flight software (EKF, control) over Zenoh")
    node.add_argument("--scenario", action="append",
                      help="scenario file (repeat per satellite; default: the thesis satellite)")
    node.add_argument("--fleet", type=_POSITIVE_INT, metavar="N",
                      help="fly N satellites of each scenario, spread along its orbit (ids "
                           "<id>-000.., seeds seed+index; docs/scenarios.md, [fleet])")
    node.add_argument("--recovery", default="ignore", choices=("ignore", "reset", "combination"),
                      help="what the EKF does when a sensor is excluded (thesis chapter 7)")
    node.add_argument("--buffer-steps", type=_POSITIVE_INT, default=30,
                      help="EKF-reset buffer length in steps")
    _log_interval(node)
    _zenoh_arguments(node)
    node.set_defaults(handler=_estimator)

    node = command("diagnose", "diagnosis pipeline, alerts and commands")
    node.add_argument("--db", default="alerts.db",
                      help="alert store (must exist): a SQLite file, or "
                           "postgresql://user@host:port/dbname")
    node.add_argument("--create-db", action="store_true",
                      help="create the alert store if --db does not exist")
    node.add_argument("--from", dest="from_mcap",
                      help="diagnose a recorded MCAP pass offline (no Zenoh, no store)")
    node.add_argument("--summary-json", type=_output_file,
                      help="write the run's alerts and counters here")
    node.add_argument("--lease-s", type=_POSITIVE_FLOAT, default=60.0,
                      help="exclusion lease in message time, renewed while the alert is open")
    node.add_argument("--command-timeout-s", type=_POSITIVE_FLOAT, default=1.0,
                      help="wait this long for the estimator's reply (then no_reply, retried)")
    node.add_argument("--command-threads", type=_NON_NEGATIVE_INT, default=COMMAND_THREADS,
                      help="send the exclusion commands from this many threads, in order per "
                           "satellite, so that an unanswered one holds back only its own "
                           "satellite's samples (0: on the thread that reads the samples, "
                           "each command holding every satellite back until its reply)")
    node.add_argument("--model", metavar="BUNDLE",
                      help="diagnose with a trained model bundle (fdir train) instead of the "
                           "chi-square baseline")
    node.add_argument("--serve-model", metavar="NAME",
                      help="serve the production alias of NAME from the model registry, and "
                           "swap to its new version whenever the alias moves (fdir models); "
                           "NAME's shadow alias, when set, runs beside it, its decisions "
                           "stored, never sent")
    node.add_argument("--registry", metavar="DIR",
                      help="the model registry folder (default: next to --db)")
    node.add_argument("--model-check-s", type=_POSITIVE_FLOAT, default=0.05,
                      help="how often the production and shadow aliases are checked (one "
                           "indexed query each)")
    node.add_argument("--gap-s", type=_POSITIVE_FLOAT, default=3.0,
                      help="no estimate from a satellite (or its process gone) this long while "
                           "its pass is on opens an operational alert")
    node.add_argument("--metrics-port", type=_port, default=None,
                      help="serve Prometheus /metrics on this 127.0.0.1 port (0 picks a free "
                           "one; default: none)")
    node.add_argument("--shard", type=_shard, metavar="I/N",
                      help="serve only the satellites of shard I of N (1 <= I <= N; "
                           "rendezvous hashing of the satellite id over the live shards), "
                           "and take over those of a shard gone for --takeover-s; the "
                           "README's 'Deploying'; default: every satellite")
    node.add_argument("--takeover-s", type=_POSITIVE_FLOAT, default=3.0,
                      help="with --shard: a shard whose liveliness token has been absent "
                           "this long (since it went, or since this worker started) has its "
                           "satellites taken over by the others")
    _log_interval(node)
    _zenoh_arguments(node)
    node.set_defaults(handler=_diagnose)

    node = command("router", "a Zenoh router the processes connect to as clients")
    node.add_argument("--config", metavar="FILE",
                      help="Zenoh router config (JSON5), e.g. docker/zenoh-router.json5 "
                           "(credentials, access control); default: none, multicast "
                           f"scouting off, listening on {DEFAULT_ROUTER}")
    node.add_argument("--listen", action="append", default=[],
                      help="endpoint to listen on, instead of the config's (repeatable)")
    node.add_argument("--connect", action="append", default=[],
                      help="another router to connect to (repeatable)")
    node.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                      help="set one config key on top of the file, VALUE in JSON5, as zenohd "
                           "--cfg does (repeatable)")
    logs.add_argument(node)
    node.set_defaults(handler=_router)

    node = command("api", "HTTP API over the alert store (127.0.0.1 unless --host)")
    node.add_argument("--db", default="alerts.db",
                      help="alert store (must exist): a SQLite file, or "
                           "postgresql://user@host:port/dbname")
    node.add_argument("--create-db", action="store_true",
                      help="create the alert store if --db does not exist")
    node.add_argument("--port", type=_port, default=8000,
                      help="TCP port (0..65535; 0 picks a free one)")
    node.add_argument("--host", default="127.0.0.1",
                      help="address to listen on; 0.0.0.0 in a container whose port is "
                           "published (docker/compose.yaml), never on an open network "
                           "without TLS in front")
    node.add_argument("--token-file",
                      help="bearer token for the mutating endpoints, created (mode 0600) if "
                           "missing; FDIR_API_TOKEN overrides it (default: <db>.token)")
    node.add_argument("--stale-after-s", type=_POSITIVE_FLOAT, default=3.0,
                      help="/health is degraded when the diagnosis's snapshot is older")
    _zenoh_arguments(node)
    node._option_string_actions["--connect"].help += "; with it (or --listen, or "\
        "--zenoh-config) the dashboard's live view is fed from Zenoh, without it the API "\
        "opens no session"
    node.set_defaults(handler=_api)

    node = command("record", "record every fdir/@v1/** message to MCAP")
    node.add_argument("--out", required=True, type=_new_recording,
                      help="MCAP file to write (refused if it exists)")
    node.add_argument("--duration-s", type=_POSITIVE_FLOAT,
                      help="stop after this long (default: at SIGINT or SIGTERM)")
    _zenoh_arguments(node)
    node.set_defaults(handler=_record)

    node = command("replay", "republish a recorded MCAP file")
    node.add_argument("file", help="MCAP file (from fdir record, simulate --out or dataset)")
    node.add_argument("--speed", default="1", type=_speed,
                      help="factor of the recorded timing (> 0), or max")
    node.add_argument("--delay-s", type=_NON_NEGATIVE_FLOAT, default=1.0,
                      help="wait this long for subscribers before the first message")
    _zenoh_arguments(node)
    node.set_defaults(handler=_replay)

    node = command("demo", "the whole loop over Zenoh, one command")
    node.add_argument("--scenario", help="scenario TOML file, or the name of a shipped one "
                      "(examples/scenarios/, e.g. nominal); default: sun_reflection")
    node.add_argument("--orbits", type=_POSITIVE_FLOAT, default=2.0,
                      help="run length in orbits (> 0)")
    node.add_argument("--speed", default="max", type=_speed,
                      help="factor of real time (> 0), or max (lock-step)")
    node.add_argument("--recovery", default="reset", choices=("ignore", "reset", "combination"),
                      help="the estimator's recovery mode (thesis chapter 7)")
    node.add_argument("--serve", action="store_true",
                      help="print the live dashboard's URL before the run starts, and keep "
                           "the API up afterwards, until SIGINT or SIGTERM")
    node.add_argument("--record", type=_new_recording,
                      help="also record every message to this MCAP file")
    node.add_argument("--summary-json", type=_output_file,
                      help="write the run's figures to this file")
    node.add_argument("--workdir",
                      help="keep the alert store, plot and logs in this folder (default: a "
                           "temporary folder, removed at the end); a store left there by an "
                           "earlier run is kept, renamed alerts-<time>.db")
    node.add_argument("--port", type=_port, default=0,
                      help="API port on 127.0.0.1 (0..65535; 0 picks a free one)")
    node.add_argument("--quiet", action="store_true", help="no progress bar")
    logs.add_argument(node)
    node.set_defaults(handler=_demo)

    report = command("report", "experiment reports")
    which = report.add_subparsers(dest="report", required=True, metavar="REPORT")
    anomalies = which.add_parser("anomalies", help="the thesis's chapter 5, rerun",
                                 description="the thesis's chapter 5, rerun",
                                 formatter_class=_Formatter)
    anomalies.add_argument("--out", default="docs/reports/anomalies",
                           help="folder the report and its figures are written to")
    anomalies.add_argument("--orbits", type=_POSITIVE_FLOAT, default=30.0,
                           help="run length of each pass in orbits (> 0)")
    anomalies.add_argument("--seed", type=_NON_NEGATIVE_INT, default=1,
                           help="noise seed of every pass (>= 0)")
    anomalies.add_argument("--quiet", action="store_true", help="no progress bars")
    anomalies.set_defaults(handler=_report)
    experiments = which.add_parser(
        "experiments", help="the thesis's chapters 6 to 10, reproduced and finished",
        description="the thesis's chapters 6 to 10, reproduced and finished: features, "
                    "recovery, detection, isolation, combined, run times, beyond the thesis "
                    "and a claims table; every run is cached in OUT/cache, so an interrupted "
                    "report resumes", formatter_class=_Formatter)
    experiments.add_argument("--out", default="docs/reports/experiments",
                             help="folder the report, its figures and its cache are written to")
    experiments.add_argument("--orbits", type=_POSITIVE_FLOAT, default=30.0,
                             help="length in orbits (> 0) of the recovery passes without "
                                  "a learned model and of the detection and isolation "
                                  "sweeps (the degraded oracle in the loop)")
    experiments.add_argument("--learned-orbits", type=_POSITIVE_FLOAT, default=5.0,
                             help="length in orbits (> 0) of the best learned pair's "
                                  "recovery passes and of chapter 10's combinations")
    experiments.add_argument("--seeds", type=_POSITIVE_INT, default=3,
                             help="seeds of each training scenario (the largest "
                                  "validates; with 1 the training passes calibrate too)")
    experiments.add_argument("--train-orbits", type=_POSITIVE_FLOAT, default=2.0,
                             help="length of each training pass in orbits (> 0)")
    experiments.add_argument("--timing-samples", type=_POSITIVE_INT, default=1000,
                             help="rows each model's per-sample prediction time is measured "
                                  "on (a p99 is given from 1000)")
    experiments.add_argument("--jobs", type=_POSITIVE_INT, default=1,
                             help="passes flown at a time")
    experiments.add_argument("--quiet", action="store_true", help="no progress bar")
    experiments.set_defaults(handler=_experiments)

    node = command("train", "train a detector and an isolator into a model bundle")
    node.add_argument("--dataset", required=True, help="a dataset written by `fdir dataset`")
    node.add_argument("--detector", required=True, help="decision-tree, random-forest, svm, "
                      "isolation-forest, extended-isolation-forest, lof or innovation-chi2")
    node.add_argument("--isolator", required=True, help="decision-tree, random-forest or svm")
    node.add_argument("--features", default="nis,window",
                      help="comma-separated feature groups: lof, regression, nis, window, raw (the LOF detector needs lof)")
    node.add_argument("--lof-window", type=_POSITIVE_INT, metavar="N",
                      help="with lof: also score each sample against the satellite's own last "
                           "N samples (column lof_window; N above the LOF's 20 neighbours)")
    node.add_argument("--lof-window-only", action="store_true",
                      help="with lof and --lof-window: against that window only, not the "
                           "nominal reference learned at training, whose raw measurements "
                           "are of other epochs")
    node.add_argument("--validation-seeds", type=int, nargs="+",
                      help="seeds held out for validation (default: the largest)")
    node.add_argument("--seeds", type=int, nargs="+",
                      help="use the passes of these seeds only (default: every pass), so that "
                           "others stay held out for `fdir evaluate`")
    node.add_argument("--persistence", type=_persistence, default="auto", metavar="K/N|auto",
                      help="the bundle alarms once its detector has found K of the last N "
                           "samples anomalous; auto (the default): the calibration chooses "
                           "1/1, 2/3 or 3/5 for the best event-wise F0.5 on the validation "
                           "passes, then the shortest delay (3/5 without calibration)")
    node.add_argument("--no-calibrate", action="store_true",
                      help="keep the detector's fitted threshold (by default it is chosen "
                           "for the best event-wise F0.5 on the validation passes)")
    node.add_argument("--frozen-repeats", type=_frozen_repeats, default=3, metavar="N",
                      help="beside the detector, implicate a sensor whose reading has been "
                           "exactly the same on N valid samples in a row (a stuck sensor; "
                           "models/frozen_reading.py); 0: no such check")
    node.add_argument("--max-error-deg", type=_POSITIVE_FLOAT, metavar="X",
                      help="learn only from the steps whose estimate is within X degrees of "
                           "the truth (for passes flown without FDIR, whose estimate diverges "
                           "after an anomaly); default: every step")
    node.add_argument("--out", required=True, help="bundle directory to write")
    reading_jobs(node)
    node.add_argument("--quiet", action="store_true", help="no progress bar")
    node.set_defaults(handler=_train)

    node = command("evaluate", "evaluate a model bundle on dataset passes, offline")
    node.add_argument("--model", required=True, help="a bundle directory written by `fdir train`")
    node.add_argument("--dataset", required=True, help="a dataset written by `fdir dataset`")
    node.add_argument("--seeds", type=int, nargs="+",
                      help="evaluate the passes of these seeds only (default: every pass)")
    node.add_argument("--baseline", action="store_true",
                      help="also score the chi-square baseline on the same passes "
                           "(innovation_chi2)")
    node.add_argument("--orbit-period-s", type=_POSITIVE_FLOAT,
                      help="orbital period for the false alerts per 30 orbits (default: each "
                           "anomaly-free pass's scenario file)")
    node.add_argument("--closed-loop", action="store_true",
                      help="also fly every pass again with the bundle in the loop (and the "
                           "baseline, with --baseline): attitude_error_deg")
    node.add_argument("--recovery", choices=("ignore", "reset", "combination"),
                      help="the estimator's recovery mode in the --closed-loop runs (default "
                           "reset)")
    node.add_argument("--stream", action="store_true",
                      help="serve each pass one step at a time, as the diagnosis service "
                           "does, rather than over its feature table at once (slower; the "
                           "same decisions but where a score is within rounding of its "
                           "threshold)")
    node.add_argument("--summary-json", type=_output_file,
                      help="also write the figures (printed as JSON) to this file")
    reading_jobs(node)
    node.add_argument("--quiet", action="store_true", help="no progress bar")
    node.set_defaults(handler=_evaluate)

    from .models_cli import add_parser as add_models

    add_models(command, _Formatter, _POSITIVE_FLOAT)
    return parser


def _imported(*names: tuple[str, str]) -> tuple[type[BaseException], ...]:
    """The exception classes `(module, name)` of the modules this run has imported (one not
    imported cannot have raised)."""
    return tuple(getattr(sys.modules[m], n) for m, n in names if m in sys.modules)


def _user_errors() -> tuple[type[BaseException], ...]:
    """Bad input or a refused resource (exit 2): the CLI's own, the file system's, a bad
    scenario, MCAP file, dataset or model bundle, a Zenoh endpoint that cannot be used,
    training or evaluation input that cannot be used, a refusal of the model registry."""
    return (UsageError, OSError) + _imported(
        ("fdir.simulator.scenario", "ScenarioError"), ("fdir.simulator.records", "RunTooLong"),
        ("fdir.simulator.orbit", "OrbitLost"),
        ("fdir.service.mcap_io", "McapError"), ("fdir.service.dataset", "DatasetError"),
        ("zenoh", "ZError"), ("fdir.service.zenoh_io", "ConfigError"),
        ("fdir.models.bundle", "BundleError"), ("fdir.service.passes", "PassError"),
        ("fdir.service.train", "TrainError"), ("fdir.service.evaluate", "EvaluateError"),
        ("fdir.models.vetting", "RegistryError"), ("fdir.service.store_backends", "BadStoreUrl"),
        ("fdir.service.store_backends", "NotAStore"))


def main(argv: list[str] | None = None) -> int:
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _interrupt)
    args = None
    try:
        args = build_parser().parse_args(argv)
        logs.configure(getattr(args, "log_format", "text"))
        return args.handler(args)
    except BrokenPipeError:
        # whoever read the output has gone (`| head`): nothing more to tell them, and the
        # interpreter's last flush must not fail on the closed pipe either
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Interrupted as stop:
        return 128 + stop.signum
    except KeyboardInterrupt:
        return 128 + signal.SIGINT
    except Exception as exc:
        failed = isinstance(exc, _imported(("fdir.service.demo", "RunFailed")))
        if not failed and not isinstance(exc, _user_errors()):
            raise
        command = " ".join(filter(None, ("fdir", getattr(args, "command", None))))
        print(f"{command}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1 if failed else 2


if __name__ == "__main__":
    sys.exit(main())
