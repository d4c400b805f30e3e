"""A degraded oracle: one half of the diagnosis read off the truth labels, right with a given
probability, the other half a real model. The thesis measures each half on its own this way
(chapter 8: detectors "at isolation accuracy 100, 90, 80 and 70 %", the isolation drawn at
random; chapter 9 the converse), and so, in process only, does `fdir report experiments`.

* Isolation accuracy X (a real detector inside, `DegradedDiagnosis(inner, labels,
  isolation_accuracy=X)`): whenever the detector alarms, its isolation is replaced by the
  true answer with probability X and by one of the wrong answers, uniformly, otherwise. The
  true answer is the most precise sensor an active anomaly affects (the oracle's order), or
  "no sensor" when none is (a false alarm, a wheel failure); the answers are the sensors with
  a reading at that step and "no sensor".
* Detection accuracy X (a trained bundle inside, `detection_accuracy=X`): each step's
  decision "some anomaly is active" is the truth with probability X and its negation
  otherwise, drawn afresh every step; on an alarmed step the bundle's isolator names the
  sensors (its features are computed on every step, so its windows are those it would have).

The sensors named fail at once (the oracle's statistic), so that the alert machine, the
exclusion commands and the estimator's recovery that follow are the same as for the oracle.
Draws come from one generator seeded by `seed`: the same pass gives the same draws.
"""

from __future__ import annotations

import numpy as np

from fdir.telemetry import SENSORS

from .baseline import Decision
from .oracle import ORACLE_STATISTIC, TruthLabels

PRECISION_ORDER = ("star_tracker", "sun_sensor", "horizon_sensor", "magnetometer")


class TruthActivity(TruthLabels):
    """The truth labels, and whether any anomaly (a sensor's or not) is active, by sample."""

    def __init__(self, keep: int = 64):
        super().__init__(keep=keep)
        self.anomalous: dict = {}

    def observe(self, truth: dict):
        super().observe(truth)
        self.anomalous[(truth["session"], truth["sequence"])] = bool(truth["anomalies"])
        while len(self.anomalous) > self.keep:
            self.anomalous.pop(next(iter(self.anomalous)))

    def any_active(self, source: dict) -> bool:
        return self.anomalous.get((source["session"], source["sequence"]), False)


class DegradedDiagnosis:
    """`inner` (a pipeline detector: a ServedBundle, or the χ² baseline for isolation
    accuracy) with one half replaced by the truth at the given accuracy (module docstring)."""

    threshold = 1.0

    def __init__(self, inner, labels: TruthActivity, detection_accuracy: float | None = None,
                 isolation_accuracy: float | None = None, seed: int = 0):
        if (detection_accuracy is None) == (isolation_accuracy is None):
            raise ValueError("degrade exactly one of detection and isolation")
        accuracy = detection_accuracy if isolation_accuracy is None else isolation_accuracy
        if not 0.0 <= accuracy <= 1.0:
            raise ValueError(f"an accuracy is a probability in [0, 1], not {accuracy}")
        if detection_accuracy is not None and not hasattr(inner, "bundle"):
            raise ValueError("detection accuracy needs a trained bundle's isolator inside")
        self.inner, self.labels = inner, labels
        self.detection_accuracy, self.isolation_accuracy = detection_accuracy, isolation_accuracy
        self.rng = np.random.default_rng(seed)
        self.needs = tuple(getattr(inner, "needs", ("estimate",)))
        half = "detection" if detection_accuracy is not None else "isolation"
        self.model_version = f"{inner.model_version} with {half} from the truth at " \
                             f"{100 * accuracy:g} %"

    def _estimate(self, step: dict) -> dict:
        return step if self.needs == ("estimate",) else step["estimate"]

    def _isolated_by_model(self, row: np.ndarray, tested: list) -> list:
        """The bundle's isolator's sensors for this step's feature row."""
        scores, implicated, _ = self.inner.bundle.isolator.assess_one(row)
        probability = dict(zip(SENSORS, scores))
        return sorted((s for s in implicated if s in tested), key=lambda s: -probability[s])

    def _isolated_by_truth(self, affected: set, tested: list) -> list:
        true = next((s for s in PRECISION_ORDER if s in affected), None)
        if self.rng.random() < self.isolation_accuracy:
            return [] if true is None else [true]
        wrong = [s for s in [*tested, None] if s != true]
        pick = wrong[int(self.rng.integers(len(wrong)))]
        return [] if pick is None else [pick]

    def update(self, step: dict) -> Decision:
        estimate = self._estimate(step)
        source = estimate["source"]
        tested = [s for s in SENSORS
                  if s in estimate["innovations"] and estimate["innovations"][s]["valid"]]
        if self.detection_accuracy is not None:
            # the features advance every step, so that their windows are those they would
            # have; the isolator, which keeps no state, runs on the alarmed steps only
            row = self.inner.stream.update(step["sensors"], step["actuators"], step["estimate"])
            truth = self.labels.any_active(source)
            alarmed = truth if self.rng.random() < self.detection_accuracy else not truth
            named = self._isolated_by_model(row, tested) if alarmed else []
        else:
            decision = self.inner.update(step)
            alarmed = getattr(self.inner, "alarmed", bool(decision.failing))
            affected = self.labels.of(source) & set(tested)
            named = self._isolated_by_truth(affected, tested) if alarmed else []
        return Decision(statistic={s: ORACLE_STATISTIC if s in named else 0.0 for s in tested},
                        failing=set(named), isolated=named[0] if named else None,
                        threshold=self.threshold, implicated=tuple(named))
