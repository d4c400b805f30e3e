"""Every detector (with one isolator, or each of --isolators) against the χ² baseline on the
same held-out passes: a dataset is flown (or reused), each pair trained on the seeds below
the largest and evaluated on the largest (`fdir train`'s split by seed and epoch), and one
table printed: event-wise F0.5 (ESA-ADB corrected), channel-aware isolation F0.5, median
detection delay, false alerts per 30 anomaly-free orbits, streaming samples/s.

    python bench/learned.py [--scenarios S.toml ...] [--seeds 3] [--orbits 1] [--jobs 2]
                            [--detectors ...] [--isolators decision-tree] [--features nis,regression]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from fdir.models.detectors import DETECTORS
from fdir.service.dataset import build_dataset
from fdir.service.evaluate import evaluate
from fdir.service.train import train

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ["sun_reflection", "panel_dipole", "magnetometer_bias", "bias", "noise", "nominal"]


def _figures(block: dict) -> list:
    def f(v, digits=3):
        return "-" if v is None else f"{v:.{digits}f}"
    return [f(block["event"]["f05"]), f(block["isolation_f05"]),
            f(block["detection_delay_s"]["median"], 1), f(block["false_alerts_per_30_orbits"], 1),
            f(block["samples_per_second"], 0)]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", nargs="+",
                        default=[str(ROOT / "examples" / "scenarios" / f"{s}.toml")
                                 for s in SCENARIOS])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--orbits", type=float, default=1.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--detectors", nargs="+", default=sorted(DETECTORS))
    parser.add_argument("--isolators", nargs="+", default=["decision-tree"])
    parser.add_argument("--features", default="nis,regression")
    parser.add_argument("--out", default="/tmp/fdir-bench-learned")
    args = parser.parse_args(argv)
    out = Path(args.out)
    data = out / f"data-{args.seeds}x{args.orbits:g}"
    if not (data / "index.json").exists():
        started = time.perf_counter()
        build_dataset(args.scenarios, args.seeds, data, jobs=args.jobs, orbits=args.orbits)
        print(f"dataset: {len(args.scenarios)} scenarios x {args.seeds} seeds x "
              f"{args.orbits:g} orbits in {time.perf_counter() - started:.0f} s", file=sys.stderr)
    features = [f for f in args.features.split(",") if f]
    held_out = [args.seeds]
    rows, baseline = [], None
    for detector in args.detectors:
        for isolator in args.isolators:
            bundle = out / f"{detector}+{isolator}"
            started = time.perf_counter()
            # the LOF detector thresholds the LOF feature itself
            wanted = features + (["lof"] if detector == "lof" and "lof" not in features else [])
            train(data, detector, isolator, bundle, features=wanted, quiet=True)
            trained_s = time.perf_counter() - started
            summary = evaluate(bundle, data, seeds=held_out, baseline=baseline is None,
                               quiet=True)
            baseline = baseline or summary.get("innovation_chi2")
            rows.append([detector, isolator, *_figures(summary), f"{trained_s:.1f}"])
            (out / f"{detector}+{isolator}.json").write_text(json.dumps(summary, indent=2) + "\n")
    header = ["detector", "isolator", "event F0.5", "isolation F0.5", "delay s (median)",
              "false alerts / 30 orbits", "samples/s", "training s"]
    rows.append(["innovation-chi2 (baseline, service)", "-", *_figures(baseline), "-"])
    samples = sum(p["steps"] for p in json.loads((data / "index.json").read_text())["passes"]
                  if p["seed"] in held_out)
    print(f"held-out seed {args.seeds}: {samples} samples; features {args.features}")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
