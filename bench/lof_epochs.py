"""How the LOF feature carries to another epoch: the supervised detectors fitted on a dataset's
training passes and scored on its validation passes (`fdir train`'s split by seed and epoch),
with the LOF against the nominal reference learned at training (the default), against a
rolling window of the satellite's own recent samples only (`lof_reference` false), or no
LOF; the share of the validation's anomaly-free steps and of its anomalous steps each
detector calls anomalous at its fitted threshold (the LOF detector: the thesis's 2), every
variant in the same run.

    python bench/lof_epochs.py --dataset DIR [--windows 50 100 200] [--detectors lof svm]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fdir.models.detectors import DETECTORS
from fdir.models.features import FeatureSpec, FittedFeatures, targets
from fdir.service.passes import read_dataset
from fdir.service.train import split

REST = ("regression", "nis", "window")


def variants(windows) -> dict:
    """name -> FeatureSpec."""
    out = {"reference": FeatureSpec(features=("lof",) + REST)}
    for window in windows:
        out[f"window {window}"] = FeatureSpec(features=("lof",) + REST, lof_window=window,
                                              lof_reference=False)
    out["none"] = FeatureSpec(features=REST)
    return out


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--windows", type=int, nargs="+", default=[50, 100, 200])
    parser.add_argument("--detectors", nargs="+",
                        default=["lof", "decision-tree", "random-forest", "svm"])
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    training, validation, _ = split(read_dataset(args.dataset, jobs=args.jobs))
    y, y_validation = targets(training)[0], targets(validation)[0]
    print(f"{args.dataset}: training seeds {sorted({p.seed for p in training})}, validation "
          f"seeds {sorted({p.seed for p in validation})}; {(~y_validation).sum()} anomaly-free "
          f"and {y_validation.sum()} anomalous validation steps")
    print("| LOF | detector | anomaly-free called anomalous | anomalous called anomalous |")
    print("|---|---|---|---|")
    for name, spec in variants(args.windows).items():
        started = time.perf_counter()
        fitted = FittedFeatures.fit(spec, training)
        X, names = fitted.table(training)
        X_validation = fitted.table(validation)[0]
        features_s = time.perf_counter() - started
        for detector_name in args.detectors:
            if detector_name == "lof" and "lof" not in spec.features:
                continue
            detector = DETECTORS[detector_name]().fit(X, y, feature_names=names)
            called = detector.predict(X_validation)
            print(f"| {name} | {detector_name} | {np.mean(called[~y_validation]):.2%} | "
                  f"{np.mean(called[y_validation]):.2%} |", flush=True)
        print(f"<!-- {name}: features {features_s:.1f} s -->", flush=True)


if __name__ == "__main__":
    main()
