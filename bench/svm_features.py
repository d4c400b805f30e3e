"""How the SVM detector carries to another epoch, by feature groups: fitted on a dataset's
training passes and scored on its validation passes (`fdir train`'s split by seed and epoch),
the share of the validation's anomaly-free steps and of its anomalous steps where the SVM's
decision function is above 0, its fitted threshold; with the features' tails compressed by
the signed logarithm (the default, models/signed_log.py) and without, in the same run.

    python bench/svm_features.py --dataset DIR [--features lof,regression,nis,window nis,window ...]
"""

from __future__ import annotations

import argparse

import numpy as np

from fdir.models.detectors import DETECTORS
from fdir.models.features import FeatureSpec, FittedFeatures, targets
from fdir.service.passes import read_dataset
from fdir.service.train import split


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--features", nargs="+",
                        default=["lof,regression,nis,window", "lof,nis,window",
                                 "regression,nis,window", "nis,window"])
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    training, validation, _ = split(read_dataset(args.dataset, jobs=args.jobs))
    print(f"{args.dataset}: training seeds {sorted({p.seed for p in training})}, validation "
          f"seeds {sorted({p.seed for p in validation})}")
    for groups in args.features:
        fitted = FittedFeatures.fit(FeatureSpec(features=tuple(groups.split(","))), training)
        X, names = fitted.table(training)
        X_validation = fitted.table(validation)[0]
        anomalous = targets(validation)[0]
        for compress in ("signed-log", None):
            detector = DETECTORS["svm"](compress=compress).fit(X, targets(training)[0],
                                                               feature_names=names)
            scores = detector.score(X_validation)
            print(f"{groups}, compress {compress}: decision function > 0 on "
                  f"{np.mean(scores[~anomalous] > 0):.2%} of {(~anomalous).sum()} anomaly-free "
                  f"and {np.mean(scores[anomalous] > 0):.2%} of {anomalous.sum()} anomalous "
                  "validation steps")


if __name__ == "__main__":
    main()
