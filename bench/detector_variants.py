"""Why the learned detectors are late, offline: variants of the detectors' inputs and
settings on the same features, trained, calibrated and scored alike, on recorded passes.

Each variant is fitted on the training passes of --train (the features fitted there, as
`fdir train` fits them), its threshold and persistence rule calibrated on the validation
seed (`train.calibrate`, as `fdir train --persistence auto`), then scored on the recorded
passes of --held-out (event-wise F0.5, events detected, false alarm runs, median detection
delay, overall and by anomaly kind) and on the anomaly-free passes of --nominal (false alarm
onsets). The passes are scored as recorded: no diagnosis in the loop, so the figures compare
the variants with each other, not with bench/learned.py's closed-loop table.

Variants: the extended isolation forest as `fdir train` builds it (`eif`), on features
log1p-compressed with the constant columns dropped (`eif-log`), with hyperplanes over 3 or
all of those columns (`eif-log-ndim3`, `eif-log-ndim-all`); the random forest (`rf`) and the
SVM (`svm`, `svm-log`) detectors; and any of them with `+repeats`, the count of consecutive
identical readings of each sensor (a frozen sensor repeats its reading to the last bit; a
noisy one never does).

    python bench/detector_variants.py --train DIR --held-out DIR --nominal DIR
        [--validation-seeds 5] [--features nis,window] [--variants eif,eif-log,...]

bench/learned.py flies such datasets (its --out folder: oracle5-<S>x1, heldout5-<S+1>to<S+H>,
nominal-30).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections import defaultdict

import numpy as np

from fdir.models.detectors import (ExtendedIsolationForestDetector, RandomForestDetector,
                                   SVMDetector)
from fdir.models.features import FeatureSpec, FittedFeatures, targets
from fdir.models.scoring import (EventCounts, alarm_onsets, detection_delays_s, event_counts,
                                 event_scores)
from fdir.models.served import persistent
from fdir.service.passes import read_dataset
from fdir.service.train import PERSISTENCE_CHOICES, calibrate, split

REPEATS_CAP = 10


def repeats(p) -> np.ndarray:
    """(T, 3): for the magnetometer, the sun sensor and the horizon sensor, how many steps in a
    row (up to REPEATS_CAP) a reading has equalled the one before, to the last bit; a sensor
    without a reading (all zeros) repeats nothing."""
    out = []
    for reading in (p.magnetometer_T, p.sun_sensor, p.horizon_sensor):
        same = np.r_[False, (reading[1:] == reading[:-1]).all(1)
                     & (np.abs(reading[1:]).sum(1) > 0)]
        run = np.zeros(len(reading))
        for i in np.flatnonzero(same):
            run[i] = run[i - 1] + 1
        out.append(np.minimum(run, REPEATS_CAP))
    return np.stack(out, 1)


class Transformed:
    """A detector on transformed columns, with the detector's threshold as its own."""

    def __init__(self, detector, transform):
        self.detector, self.transform = detector, transform

    def fit(self, X, y):
        self.detector.fit(self.transform(X), y)
        return self

    @property
    def threshold_(self):
        return self.detector.threshold_

    @threshold_.setter
    def threshold_(self, value):
        self.detector.threshold_ = value

    def score(self, X):
        return self.detector.score(self.transform(X))


class Tables:
    """The feature table of every pass, computed once (`table(p)`, as FittedFeatures has it)."""

    def __init__(self, fitted, passes, with_repeats):
        self.names = fitted.names
        self._tables = {}
        for p in passes:
            X = fitted.table(p)[0]
            self._tables[id(p)] = np.concatenate([X, repeats(p)], 1) if with_repeats else X

    def table(self, p):
        return self._tables[id(p)], self.names


def make(variant: str, X: np.ndarray, names: list[str]):
    keep = np.flatnonzero(X.std(0) > 0)
    counts = [i for i, n in enumerate(names) if not n.startswith("has_")]

    def log(Z):
        Z = Z.copy()
        Z[:, counts] = np.log1p(np.maximum(Z[:, counts], 0.0))
        return Z[:, keep]

    return {
        "eif": lambda: ExtendedIsolationForestDetector(),
        "eif-log": lambda: Transformed(ExtendedIsolationForestDetector(), log),
        "eif-log-ndim3": lambda: Transformed(ExtendedIsolationForestDetector(ndim=3), log),
        "eif-log-ndim-all": lambda: Transformed(
            ExtendedIsolationForestDetector(ndim=len(keep)), log),
        "rf": lambda: RandomForestDetector(),
        "svm": lambda: SVMDetector(),
        "svm-log": lambda: Transformed(SVMDetector(), log),
    }[variant]()


def kind_of(p) -> str:
    return p.labels[0][0] if p.labels else "nominal"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--train", required=True)
    parser.add_argument("--held-out", required=True)
    parser.add_argument("--nominal", required=True)
    parser.add_argument("--validation-seeds", type=int, nargs="+", default=[5])
    parser.add_argument("--features", default="nis,window")
    parser.add_argument("--variants", default="eif,eif-log,eif-log-ndim3,eif-log-ndim-all,rf,"
                                              "svm,svm-log,eif+repeats,rf+repeats")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, load average {os.getloadavg()[0]:.2f}")

    started = time.perf_counter()
    train_passes = read_dataset(args.train, jobs=args.jobs)
    held = read_dataset(args.held_out, jobs=args.jobs)
    nominal = read_dataset(args.nominal, jobs=args.jobs)
    training, validation, _ = split(train_passes, args.validation_seeds)
    fitted = FittedFeatures.fit(FeatureSpec(features=tuple(args.features.split(","))), training)
    print(f"read and features: {time.perf_counter() - started:.0f} s; training "
          f"{len(training)} passes, validation {len(validation)}, held out {len(held)} passes "
          f"({sum(map(len, held))} samples), anomaly-free {sum(map(len, nominal))} samples")

    y = targets(training)[0]
    tables = {}
    print("| variant | threshold | rule | validation F0.5 | held-out F0.5 | events detected | "
          "false alarm runs (held out) | median delay s | false alarms (anomaly-free) | "
          "median delay s by kind (detected/events) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for variant in args.variants.split(","):
        base, _, extra = variant.partition("+")
        with_repeats = extra == "repeats"
        if with_repeats not in tables:
            tables[with_repeats] = Tables(fitted, training + validation + held + nominal,
                                          with_repeats)
        t = tables[with_repeats]
        X = np.concatenate([t.table(p)[0] for p in training])
        names = t.names + (["repeats_magnetometer", "repeats_sun_sensor",
                            "repeats_horizon_sensor"] if with_repeats else [])
        detector = make(base, X, names).fit(X, y)
        calibration = calibrate(t, detector, validation, PERSISTENCE_CHOICES)
        k, n = calibration["persistence"]
        total, delays = EventCounts(), []
        by_counts, by_delays = defaultdict(EventCounts), defaultdict(list)
        for p in held:
            alarms = persistent(detector.score(t.table(p)[0]) > detector.threshold_, k, n)
            counts = event_counts(p.anomalous, alarms)
            total += counts
            by_counts[kind_of(p)] += counts
            d = list(detection_delays_s(p.anomalous, alarms, p.t_s))
            delays += d
            by_delays[kind_of(p)] += d
        false_alarms = sum(alarm_onsets(persistent(detector.score(t.table(p)[0])
                                                   > detector.threshold_, k, n))
                           for p in nominal)

        def median(values):
            return f"{np.median(values):.1f}" if values else "-"

        kinds = ", ".join(f"{kind} {median(by_delays[kind])} ({c.detected}/{c.events})"
                          for kind, c in sorted(by_counts.items()) if c.events)
        print(f"| {variant} | {detector.threshold_:.3f} | {k}/{n} | "
              f"{calibration['f05']['calibrated']:.4f} | {event_scores(total)['f05']:.3f} | "
              f"{total.detected}/{total.events} | {total.false_alarms} | {median(delays)} | "
              f"{false_alarms} | {kinds} |", flush=True)


if __name__ == "__main__":
    main()
