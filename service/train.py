"""Training a diagnosis bundle from a dataset (`fdir train`).

The passes are split by seed and epoch, never by shuffled samples: the validation passes are
those of the validation seeds (by default the dataset's largest seed), and a training pass
that shares an epoch with a validation pass is left out, so that no validation sample has a
sibling of the same geometry in training. The feature parameters (LOF reference, regression
A and B) are fitted on the anomaly-free steps of the training passes, the detector and the
isolator on the training passes' feature table, and the validation metrics are computed pass
by pass (a stateful detector starts afresh with each).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fdir.models import bundle
from fdir.models.detectors import DETECTORS
from fdir.models.features import FeatureSpec, FittedFeatures, targets
from fdir.models.frozen_reading import FrozenReading
from fdir.models.isolators import ISOLATORS
from fdir.models.scoring import EventCounts, detection_delays_s, event_counts, event_scores
from fdir.models.served import persistent
from fdir.telemetry import SENSORS

from .passes import read_dataset

log = logging.getLogger(__name__)


class TrainError(ValueError):
    """Training input that cannot be used; the message says what to change."""


def split(passes, validation_seeds=None) -> tuple[list, list, list]:
    """(training, validation, left out): validation are the passes of `validation_seeds`
    (default: the largest seed), training the others except those sharing an epoch with a
    validation pass."""
    seeds = sorted({p.seed for p in passes})
    if validation_seeds is None:
        if len(seeds) < 2:
            raise TrainError(f"the dataset has one seed ({seeds[0] if seeds else 'none'}); "
                             f"a validation split by seed needs at least two (fdir dataset "
                             f"--seeds 2)")
        validation_seeds = [seeds[-1]]
    validation_seeds = set(validation_seeds)
    validation = [p for p in passes if p.seed in validation_seeds]
    epochs = {p.epoch for p in validation}
    rest = [p for p in passes if p.seed not in validation_seeds]
    training = [p for p in rest if p.epoch not in epochs]
    left_out = [p for p in rest if p.epoch in epochs]
    if not validation:
        raise TrainError(f"no pass has a validation seed {sorted(validation_seeds)} "
                         f"(seeds in the dataset: {seeds})")
    if not training:
        raise TrainError("no training pass is left: every other pass has a validation seed or "
                         "shares an epoch with a validation pass")
    return training, validation, left_out


def _ratio(numerator, denominator):
    return float(numerator / denominator) if denominator else None


def sample_metrics(truth: np.ndarray, predicted: np.ndarray) -> dict:
    """Accuracy, precision and recall of per-sample binary decisions (None where undefined)."""
    truth, predicted = np.asarray(truth, bool), np.asarray(predicted, bool)
    tp = int((truth & predicted).sum())
    return {"samples": int(truth.size), "accuracy": _ratio((truth == predicted).sum(), truth.size),
            "precision": _ratio(tp, predicted.sum()), "recall": _ratio(tp, truth.sum())}


CALIBRATION_QUANTILES = (0.9, 0.95, 0.99, 0.995, 0.999, 0.9995, 0.9999)
CEILING_MARGIN = 1e-6
"""How far below a detector's far score (relative, at least absolute) a threshold stays."""
PERSISTENCE_CHOICES = ((1, 1), (2, 3), (3, 5))
"""The persistence rules `fdir train --persistence auto` chooses from, quickest first."""
DEFAULT_PERSISTENCE = (3, 5)
"""The rule of a bundle whose persistence is not calibrated (auto without calibration, or a
stateful detector)."""


def calibrate(features: FittedFeatures, detector, passes, persistences) -> dict | None:
    """Choose a stateless detector's threshold, and its persistence rule among
    `persistences` ((k, n) pairs, `persistent`), on `passes`, the validation passes: among
    the fitted threshold and the high quantiles of the detector's scores on their anomaly-free
    steps (those above the fitted one), all below the detector's `far_score` where it has one
    (a fitted threshold above it lowered to just below it: the SVM's nominal outliers and its
    blinded sensors alike score its intercept, and a threshold above it, the best on one
    validation seed, found none of a held-out reflection pass's events in the loop; the
    first candidate's figures are reported as the fitted ones), the pair with the best
    event-wise F0.5 (ESA-ADB
    corrected, models/scoring.py; false alarm runs cost precision, and the time alarmed
    outside events costs it again); on a tie the one with the shortest median detection
    delay, then the earlier rule, then the lowest threshold. Returns what was done (with the
    `persistence` chosen), None for a stateful detector (the χ² test keeps its own rule)."""
    if getattr(detector, "stateful", False) or not hasattr(detector, "threshold_"):
        return None
    scores = [(detector.score(features.table(p)[0]), p) for p in passes]

    def tried(threshold, persistence) -> tuple[EventCounts, float]:
        total, delays = EventCounts(), []
        for score, p in scores:
            alarms = persistent(score > threshold, *persistence)
            total += event_counts(p.anomalous, alarms)
            delays.extend(detection_delays_s(p.anomalous, alarms, p.t_s))
        return total, float(np.median(delays)) if delays else math.inf

    fitted = float(detector.threshold_)
    ceiling = detector.far_score() if hasattr(detector, "far_score") else math.inf
    # below the ceiling by more than the served model's float32 rounding of it
    below = ceiling - CEILING_MARGIN * max(1.0, abs(ceiling)) if math.isfinite(ceiling) \
        else math.inf
    lowest = min(fitted, below)  # a fitted threshold above the far score is lowered to it
    nominal = np.concatenate([score[~p.anomalous] for score, p in scores])
    thresholds = [lowest] + sorted(q for q in set(np.quantile(nominal, CALIBRATION_QUANTILES)
                                                  .tolist()) if lowest < q < below) \
        if nominal.size else [lowest]
    results = [(persistence, t, *tried(t, persistence))
               for persistence in persistences for t in thresholds]
    f05 = [event_scores(c)["f05"] or 0.0 for _, _, c, _ in results]
    best = min(range(len(results)), key=lambda i: (-f05[i], results[i][3], i))
    persistence, detector.threshold_, counts, delay_s = results[best]
    first = results[:len(thresholds)]  # the first rule's, at the fitted threshold first
    return {"rule": "of the fitted threshold (lowered to just below the score far from the "
                    "training data, where the detector has one and the threshold is above it) "
                    "and the validation passes' anomaly-free score "
                    f"quantiles {list(CALIBRATION_QUANTILES)} between it and that score, and of "
                    "the persistence "
                    f"rules {[list(r) for r in persistences]}, the best event-wise F0.5 there, "
                    "then the shortest median detection delay, the earlier rule and the lowest "
                    "threshold",
            "threshold_fitted": fitted, "threshold": float(detector.threshold_),
            "threshold_ceiling": None if math.isinf(ceiling) else ceiling,
            "persistence": list(persistence),
            "f05": {"fitted": f05[0], "calibrated": f05[best]},
            "delay_median_s": {"fitted": None if math.isinf(first[0][3]) else first[0][3],
                               "calibrated": None if math.isinf(delay_s) else delay_s},
            "false_alarms": {"fitted": first[0][2].false_alarms,
                             "calibrated": counts.false_alarms},
            "events_detected": {"fitted": first[0][2].detected, "calibrated": counts.detected,
                                "events": counts.events}}


def _describe(passes) -> dict:
    return {"passes": [{"file": p.file, "scenario": p.scenario, "seed": p.seed, "epoch": p.epoch,
                        "steps": len(p)} for p in passes],
            "scenarios": sorted({Path(p.scenario).stem for p in passes}),
            "seeds": sorted({p.seed for p in passes}),
            "epochs": sorted({p.epoch for p in passes}),
            "samples": int(sum(len(p) for p in passes))}


def validate(features: FittedFeatures, detector, isolator, passes) -> dict:
    """The detector's and isolator's per-sample metrics on `passes`."""
    y_all, predicted, sensors_true, sensors_pred, kinds_true, kinds_pred = [], [], [], [], [], []
    for p in passes:
        X, _ = features.table(p)
        y, sensors, kinds = targets(p)
        detector.reset()
        predicted.append(detector.predict(X))
        s, k = isolator.predict(X)
        y_all.append(y)
        sensors_true.append(sensors)
        sensors_pred.append(s)
        kinds_true.append(kinds)
        kinds_pred.append(k)
    y, predicted = np.concatenate(y_all), np.concatenate(predicted)
    sensors_true, sensors_pred = np.vstack(sensors_true), np.vstack(sensors_pred)
    kinds_true, kinds_pred = np.concatenate(kinds_true), np.concatenate(kinds_pred)
    return {
        "detector": sample_metrics(y, predicted),
        "isolator": {
            "sensors": sample_metrics(sensors_true.ravel(), sensors_pred.ravel()),
            "sensors_exact": _ratio((sensors_true == sensors_pred).all(axis=1).sum(), len(y)),
            "by_sensor": {s: sample_metrics(sensors_true[:, j], sensors_pred[:, j])
                          for j, s in enumerate(SENSORS)},
            "kind_accuracy": _ratio((kinds_true == kinds_pred).sum(), len(y)),
        },
    }


def _described(out_dir: Path) -> str:
    """The bundle a folder holds, as its card names it."""
    try:
        card = json.loads((out_dir / bundle.CARD).read_text())
        return f"{card['name']} {card['version']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "its card unreadable"


def train(dataset_dir, detector: str, isolator: str, out_dir,
          features=("lof", "regression", "nis"), validation_seeds=None,
          detector_params: dict | None = None, isolator_params: dict | None = None,
          persistence: tuple[int, int] | None = (1, 1), seeds=None,
          max_error_deg: float | None = None, calibrated: bool = True,
          quiet: bool = False, jobs: int = 1, frozen_repeats: int | None = 3,
          lof_window: int | None = None, lof_reference: bool = True) -> dict:
    """Fit features, detector and isolator on a dataset (its passes of `seeds`, default all)
    and write a bundle that alarms on `persistence` = (k, n): k anomalous verdicts of the
    last n (None: the calibration chooses among PERSISTENCE_CHOICES); returns its card. With `max_error_deg`, the detector and the isolator learn from
    the steps whose estimate is within that angle of the truth only: once an anomaly has made
    the estimate diverge (a pass flown without FDIR), every innovation is large, the anomaly
    active or not, and those steps describe a lost filter rather than the anomaly. With
    `calibrated`, the detector's threshold (and a persistence None) is then chosen for the best
    event-wise F0.5 on the validation passes (`calibrate`). `jobs` processes read the
    passes. With `frozen_repeats` (None: off), the bundle also implicates a sensor whose
    reading repeats exactly that many times in a row (models/frozen_reading.py), a check that
    needs no training and is not part of the validation metrics. `lof_window` and
    `lof_reference`: the LOF feature's window and reference (models/features.py)."""
    if detector not in DETECTORS:
        raise TrainError(f"unknown detector {detector!r}; choose from {', '.join(DETECTORS)}")
    if isolator not in ISOLATORS:
        raise TrainError(f"unknown isolator {isolator!r}; choose from {', '.join(ISOLATORS)}")
    if "lof" not in features and (lof_window is not None or not lof_reference):
        raise TrainError("--lof-window and --lof-window-only are options of the lof feature: "
                         "add lof to --features")
    try:
        spec = FeatureSpec(features=tuple(features), lof_window=lof_window,
                           lof_reference=lof_reference)
        detector_model = DETECTORS[detector](**(detector_params or {}))
        isolator_model = ISOLATORS[isolator](**(isolator_params or {}))
    except (TypeError, ValueError) as exc:
        raise TrainError(str(exc)) from None
    choices = PERSISTENCE_CHOICES if persistence is None else (tuple(persistence),)
    for k, n in choices:
        if not 1 <= k <= n:
            raise TrainError(f"persistence {k}/{n}: give k/n with 1 <= k <= n")
    try:
        if frozen_repeats is not None:
            FrozenReading(frozen_repeats)
    except ValueError as exc:
        raise TrainError(f"frozen-value check: {exc}") from None
    if detector == "innovation-chi2" and "nis" not in spec.features:
        # known before the passes are read: refused at once, in one line
        raise TrainError("the innovation-chi2 detector needs the nis features: add nis to "
                         "--features")
    bundle.check_destination(out_dir)  # refused before the minutes of training, not after
    # said once the new bundle is written: a training that fails leaves the old one in place
    replaced = _described(Path(out_dir)) if (Path(out_dir) / bundle.CARD).exists() else None
    dataset_dir = Path(dataset_dir)
    timings, started = {}, {}
    # no bar where stderr is not a terminal, and none left behind: an error stays one line
    with tqdm(total=6, unit="stage", desc="train", disable=True if quiet else None,
              leave=False) as bar:
        def stage(name):
            bar.set_postfix_str(name)
            started[name] = time.perf_counter()

        def done(name):
            timings[name] = time.perf_counter() - started[name]
            log.info("train: %s took %.2f s", name, timings[name])
            bar.update(1)

        stage("read")
        passes = read_dataset(dataset_dir, seeds=seeds, jobs=jobs)
        if not passes:
            raise TrainError(f"{dataset_dir}: no pass with seeds {sorted(seeds)}")
        index_sha256 = hashlib.sha256((dataset_dir / "index.json").read_bytes()).hexdigest()
        training, validation, left_out = split(passes, validation_seeds)
        done("read")

        stage("features")
        try:
            fitted = FittedFeatures.fit(spec, training)
        except ValueError as exc:
            raise TrainError(f"cannot fit the features on the training passes: {exc}") from None
        X, names = fitted.table(training)
        y, sensors, kinds = targets(training)
        if max_error_deg is not None:
            kept = np.concatenate([p.attitude_error_deg() <= max_error_deg for p in training])
            if not kept.any():
                raise TrainError(f"no training step has its estimate within "
                                 f"{max_error_deg:g} deg of the truth")
            X, y, sensors, kinds = X[kept], y[kept], sensors[kept], kinds[kept]
            log.info("train: %d of %d steps within %g deg", kept.sum(), kept.size,
                     max_error_deg)
        done("features")

        stage("detector")
        try:
            detector_model.fit(X, y, feature_names=names)
        except ValueError as exc:
            raise TrainError(f"cannot train the {detector} detector: {exc}") from None
        done("detector")

        stage("isolator")
        isolator_model.fit(X, sensors, kinds, feature_names=names)
        done("isolator")

        stage("validate")
        calibration = calibrate(fitted, detector_model, validation, choices) \
            if calibrated else None
        k, n = calibration["persistence"] if calibration else \
            choices[0] if len(choices) == 1 else DEFAULT_PERSISTENCE
        metrics = validate(fitted, detector_model, isolator_model, validation)
        done("validate")

        stage("export")
        card = bundle.save(out_dir, fitted, detector_model, isolator_model, training={
            "dataset": str(dataset_dir), "index_sha256": index_sha256,
            "split": {"rule": "validation: the passes of the validation seeds; training: the "
                              "other passes that share no epoch with a validation pass",
                      "validation_seeds": sorted({p.seed for p in validation})},
            "training": _describe(training), "validation": _describe(validation),
            "left_out": [p.file for p in left_out], "nominal_samples": fitted.nominal_samples,
            "max_error_deg": max_error_deg, "samples_fitted": int(len(y)),
            "calibration": calibration,
            "timings_s": {k: round(v, 3) for k, v in timings.items()},
        }, validation=metrics, decision={"persistence": [k, n], **(
            {} if frozen_repeats is None else {"frozen_repeats": frozen_repeats})})
        done("export")
    if replaced is not None:
        log.warning("replaced the bundle in %s (%s) with %s %s", out_dir, replaced,
                    card["name"], card["version"])
    return card
