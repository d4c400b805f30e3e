"""How often each sensor's valid reading repeats exactly, inside and outside the anomalies of
dataset passes: what the frozen-value check (models/frozen_reading.py) would flag at each
number of repeats, and how soon after each stuck-sensor event starts it flags it.

    python bench/frozen_repeats.py DATASET [DATASET ...] [--repeats 2 3 5] [--jobs 2]

Prints, per number of repeats and sensor, the samples flagged outside any anomaly of that
sensor (false alarms of the check) and inside one, then each stuck event's delay in seconds
to its first flag at the check's default (3 repeats).
"""

from __future__ import annotations

import argparse
import collections
import sys

import numpy as np

from fdir.models.frozen_reading import FrozenReading
from fdir.service.passes import read_dataset
from fdir.telemetry import SENSORS


def _starts(active: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.diff(np.r_[0, active.astype(np.int8)]) == 1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", nargs="+")
    parser.add_argument("--repeats", type=int, nargs="+", default=[2, 3, 5])
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    if any(r < 2 for r in args.repeats):
        parser.error("--repeats must be >= 2")
    flagged: collections.Counter = collections.Counter()
    delays, samples = [], 0
    for dataset in args.datasets:
        for p in read_dataset(dataset, jobs=args.jobs):
            samples += len(p)
            anomalous = p.sensor_anomalous
            for repeats in args.repeats:
                frozen = FrozenReading(repeats).transform_pass(p)
                for j, sensor in enumerate(SENSORS):
                    inside = anomalous[:, j]
                    flagged[(repeats, sensor, "outside")] += int((frozen[:, j] & ~inside).sum())
                    flagged[(repeats, sensor, "inside")] += int((frozen[:, j] & inside).sum())
            frozen = FrozenReading().transform_pass(p)
            for j, sensor in enumerate(SENSORS):
                stuck = np.zeros(len(p), dtype=bool)
                for (kind, affects), active in zip(p.labels, p.label_active.T):
                    if kind == "stuck" and sensor in affects:
                        stuck |= active
                for start in _starts(stuck):
                    hits = np.flatnonzero(frozen[start:, j] & stuck[start:])
                    delays.append((p.file, sensor, float(p.t_s[start + hits[0]] - p.t_s[start])
                                   if len(hits) else None))
    print(f"{samples} samples of {', '.join(args.datasets)}")
    print("| repeats | sensor | flagged outside its anomalies | flagged inside |")
    print("|---|---|---|---|")
    for repeats in args.repeats:
        for sensor in SENSORS:
            print(f"| {repeats} | {sensor} | {flagged[(repeats, sensor, 'outside')]} | "
                  f"{flagged[(repeats, sensor, 'inside')]} |")
    print("stuck events, delay to the first flag at 3 repeats (s): " + (", ".join(
        f"{f} {s} {'never' if d is None else f'{d:g}'}" for f, s, d in delays) or "none"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
