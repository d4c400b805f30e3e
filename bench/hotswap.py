"""Hot swap under load: a long recorded pass replayed at full speed through the diagnosis
service (the in-memory bus, the very DiagnoseService and ModelWatcher of `fdir diagnose
--serve-model`), once while the registry's production alias moves --swaps times between two
bundles, once without a move. Prints and writes (--summary-json): `samples_expected`,
`samples_processed`, `duplicates` (samples decided more than once), `swap_ms` {p50, max}
(from the alias move to the new version serving), and `latency_ms` {p99_with_swaps,
p99_without} of the sample path (the bus deliveries of a step's messages, decision
included).

    python bench/hotswap.py [--swaps 10] [--pass FILE.mcap] [--orbits 30]
                            [--summary-json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from fdir import telemetry
from fdir.models.served import ServedBundle
from fdir.service.bus import InMemoryBus
from fdir.service.dataset import build_dataset
from fdir.service.diagnose import DiagnoseService
from fdir.service.mcap_io import read_messages, write_run
from fdir.service.model_watch import ModelWatcher, registry_resolver
from fdir.service.pipeline import DiagnosisPipeline
from fdir.service.registry import Registry
from fdir.service.train import train

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("sensors", "actuators", "estimate")


def _long_pass(path: Path, orbits: float) -> Path:
    if not path.exists():
        from fdir.simulator.scenario import load
        from fdir.simulator.simulation import Simulation

        scenario = load(str(ROOT / "examples" / "scenarios" / "panel_dipole.toml"))
        records = Simulation(scenario, duration_s=scenario.duration_s(orbits=orbits)).run()
        write_run(path, records, scenario.satellite_id, scenario.epoch, scenario.run.seed)
    return path


def _bundles(folder: Path) -> list[Path]:
    """Two bundles with the same features (so that their rolling state carries over)."""
    data = folder / "data"
    if not (data / "index.json").exists():
        scenarios = [str(ROOT / "examples" / "scenarios" / f"{s}.toml")
                     for s in ("panel_dipole", "noise", "nominal")]
        build_dataset(scenarios, 2, data, jobs=2, orbits=0.6, fdir="oracle",
                      oracle_delay_steps=5)
    out = []
    for detector in ("decision-tree", "random-forest"):
        bundle = folder / detector
        if not (bundle / "model.json").exists():
            train(data, detector, "decision-tree", bundle, features=["nis", "window"],
                  persistence=(3, 5), quiet=True)
        out.append(bundle)
    return out


def replay(pass_file: Path, bundles: list[Path], swaps: int, work: Path) -> dict:
    registry = Registry.open(work / "alerts.db", root=work / "models", create=True)
    try:
        for bundle in bundles:
            registry.register(bundle, "bench", by="bench/hotswap.py")
        registry.move("bench", "production", 1, by="bench", reason="start")
        bus = InMemoryBus()
        decided: Counter = Counter()
        bus.subscribe(telemetry.all_satellites("diagnosed"),
                      lambda key, m: decided.update([(m["source"]["session"],
                                                      m["source"]["sequence"])]))
        first = registry.resolve("bench")
        service = DiagnoseService(bus, None, DiagnosisPipeline(
            ServedBundle.factory(first[1], "bench@1")), measure_latency=False,
            command_timeout_s=0.001)
        watcher = ModelWatcher(service, registry_resolver(registry, "bench"), served="bench@1",
                               interval_s=0.01).start()
        steps = sum(1 for topic, _, _, _ in read_messages(pass_file)
                    if topic.endswith("/sensors"))
        marks = set(int(steps * (i + 1) / (swaps + 1)) for i in range(swaps))
        moves: list[float] = []
        wanted = threading.Event()

        def mover():
            version = 1
            for _ in range(swaps):
                wanted.wait()
                wanted.clear()
                version = 3 - version
                registry.move("bench", "production", version, by="bench", reason="swap")
                moves.append(time.perf_counter())

        moving = threading.Thread(target=mover, daemon=True)
        moving.start()
        step_ms, current, sensors_seen = [], 0.0, 0
        clock = time.perf_counter
        for topic, _, payload, _ in read_messages(pass_file):
            kind = topic.rsplit("/", 1)[-1]
            if kind not in KINDS:
                continue
            message = telemetry.decode(kind, payload)
            started = clock()
            bus.publish(topic, message)
            current += clock() - started
            if kind == "estimate":
                step_ms.append(current * 1e3)
                current = 0.0
                sensors_seen += 1
                if sensors_seen in marks:
                    wanted.set()
        moving.join(timeout=30)
        deadline = time.monotonic() + 10
        while len(watcher.swaps) < swaps and time.monotonic() < deadline:
            threading.Event().wait(0.01)
        watcher.close()
        service.close()
        done = [s["done_s"] for s in watcher.swaps]
        swap_ms = [(d - m) * 1e3 for m, d in zip(moves, done)]
        return {"samples_expected": steps, "samples_processed": service.pipeline.samples,
                "decided": len(decided), "duplicates": sum(c - 1 for c in decided.values()),
                "dropped": dict(service.pipeline.dropped), "swaps": len(watcher.swaps),
                "failures": watcher.failures, "swap_ms": swap_ms, "step_ms": step_ms}
    finally:
        registry.close()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--swaps", type=int, default=10)
    parser.add_argument("--pass", dest="pass_file", help="a recorded pass (default: one flown)")
    parser.add_argument("--orbits", type=float, default=30.0)
    parser.add_argument("--out", default="/tmp/fdir-bench-hotswap")
    parser.add_argument("--summary-json")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pass_file = Path(args.pass_file) if args.pass_file else \
        _long_pass(out / f"dipole-{args.orbits:g}.mcap", args.orbits)
    bundles = _bundles(out)
    runs = {}
    for name, swaps in (("with_swaps", args.swaps), ("without", 0)):
        with tempfile.TemporaryDirectory(prefix="fdir-hotswap-") as work:
            started = time.perf_counter()
            runs[name] = replay(pass_file, bundles, swaps, Path(work))
            print(f"{name}: {runs[name]['samples_processed']} samples in "
                  f"{time.perf_counter() - started:.1f} s", file=sys.stderr)
    with_swaps, without = runs["with_swaps"], runs["without"]
    swap_ms = with_swaps["swap_ms"]
    summary = {
        "pass": str(pass_file), "swaps_asked": args.swaps, "swaps_done": with_swaps["swaps"],
        "failures": with_swaps["failures"],
        "samples_expected": with_swaps["samples_expected"],
        "samples_processed": with_swaps["samples_processed"],
        "duplicates": with_swaps["duplicates"],
        "lost": with_swaps["samples_expected"] - with_swaps["decided"],
        "dropped": with_swaps["dropped"],
        "swap_ms": {"p50": float(np.median(swap_ms)) if swap_ms else None,
                    "max": float(max(swap_ms)) if swap_ms else None, "n": len(swap_ms)},
        "latency_ms": {"p99_with_swaps": float(np.percentile(with_swaps["step_ms"], 99)),
                       "p99_without": float(np.percentile(without["step_ms"], 99)),
                       "p50_with_swaps": float(np.median(with_swaps["step_ms"])),
                       "p50_without": float(np.median(without["step_ms"])),
                       "samples": len(with_swaps["step_ms"])},
    }
    text = json.dumps(summary, indent=2)
    if args.summary_json:
        Path(args.summary_json).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
