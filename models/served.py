"""A trained bundle (models/bundle.py) as the diagnosis pipeline's detector: fed one joined
step at a time (the satellite's sensor sample, the applied actuators and the estimate of
that step), it computes the bundle's features (FeatureStream), its detector's verdict and,
when the detector alarms, its isolator's sensors; and returns a `baseline.Decision`, as the
χ² baseline does, so that alerts, exclusion commands and recovery are the same code.

A bundle whose card sets `decision.frozen_repeats` also runs the frozen-value check of the raw
readings (models/frozen_reading.py) beside its detector: a sensor frozen for that many steps
is implicated at once, whatever the detector says.

The bundle alarms when its detector's verdict has been anomalous on at least k of the last n
steps (the card's `decision.persistence`, [k, n]; [1, 1] alarms on every anomalous verdict),
so that a lone outlying sample of a nominal pass does not raise an alert, at the price of
k - 1 steps of delay on an anomaly the detector sees at once. The Decision's statistic of a
sensor is the isolator's probability that the sensor is at fault while the bundle alarms,
and 0 while it does not; the threshold is ½. An alert opens
for every sensor the isolator implicates (several at once if it says so) and closes after the
alert policy's calm steps below ¼. Sensors without a reading at this step are not tested.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np

from fdir.telemetry import SENSORS

from .baseline import Decision
from .bundle import Bundle, load
from .frozen_reading import FrozenReading

THRESHOLD = 0.5
NEEDS = ("sensors", "actuators", "estimate")
DEFAULT_PERSISTENCE = (1, 1)
NAMED_FEATURES = {"lof": "lof", "lof_window": "lof_window", "regression_savma": "savma"}
"""Feature columns a served bundle reports with each decision (`features`), by column."""


def persistence(card: dict) -> tuple[int, int]:
    """(k, n) of a bundle's card: alarm on k anomalous verdicts of the last n."""
    k, n = card.get("decision", {}).get("persistence", DEFAULT_PERSISTENCE)
    return int(k), int(n)


def frozen_check(card: dict) -> FrozenReading | None:
    """The frozen-value check a bundle's card asks for (`decision.frozen_repeats`), if any."""
    repeats = card.get("decision", {}).get("frozen_repeats")
    return None if repeats is None else FrozenReading(repeats)


def frozen_table(card: dict, p) -> np.ndarray | None:
    """(T, 4) bool: the card's frozen-value check over a pass's readings (service/passes.py's
    Pass), None when the card has none."""
    check = frozen_check(card)
    return None if check is None else check.transform_pass(p)


def is_bundle(path) -> bool:
    """Whether `path` names a bundle folder (it holds a model card)."""
    return (Path(path) / "model.json").is_file()


class ServedBundle:
    """One satellite's stream through a bundle. `needs` names the messages of a step it
    takes."""

    needs = NEEDS
    threshold = THRESHOLD

    def __init__(self, bundle: Bundle, label: str | None = None):
        self.bundle = bundle
        self.stream = bundle.features.stream()
        # a registered version names itself as registered (name@n), with its content version
        self.model_version = f"{bundle.name}@{bundle.version}" if label is None else \
            f"{label} ({bundle.name}@{bundle.version})"
        self.k, n = persistence(bundle.card)
        self._recent = deque(maxlen=n)
        self.verdict = None  # the detector's verdict of the last step
        self.alarmed = False  # whether the last step met the persistence rule
        self._named = [(i, NAMED_FEATURES[c]) for i, c in enumerate(bundle.features.names)
                       if c in NAMED_FEATURES]
        self.features: dict[str, float] = {}
        self.frozen = frozen_check(bundle.card)
        bundle.detector.reset()

    @classmethod
    def factory(cls, path, label: str | None = None):
        """A per-satellite factory: the bundle is read and checked once; a stateful
        detector (the χ² wrapper keeps per-stream tracks) is read again per satellite, so
        satellites never share its state. `label` is its registered name (name@n)."""
        first = load(path)
        if not getattr(first.detector, "stateful", False):
            return lambda: cls(first, label)
        return lambda: cls(load(path), label)

    def adopt(self, previous) -> bool:
        """Take over the rolling state of the satellite's previous detector (a hot swap):
        the feature stream's windows when both bundles compute the same features (the same
        specification and fitted parameters), and the persistence rule's recent verdicts.
        Returns whether the features carried over; if not, they start afresh here."""
        if not isinstance(previous, ServedBundle):
            return False
        if self.frozen is not None and previous.frozen is not None:
            self.frozen.adopt(previous.frozen)  # raw readings: whatever the features
        if previous.bundle.features.to_json() != self.bundle.features.to_json():
            return False
        self.stream = previous.stream
        self._recent.extend(previous._recent)
        return True

    def update(self, step: dict) -> Decision:
        estimate = step["estimate"]
        row = self.stream.update(step["sensors"], step["actuators"], estimate)
        self.features = {name: float(row[i]) for i, name in self._named}
        verdict = self.verdict = self.bundle.detector.step(row)
        self._recent.append(verdict.anomalous)
        tested = [s for s in SENSORS
                  if s in estimate["innovations"] and estimate["innovations"][s]["valid"]]
        self.alarmed = sum(self._recent) >= self.k
        frozen = () if self.frozen is None else self.frozen.update(step["sensors"])
        if not self.alarmed:
            # the frozen sensors alone: what the detector implicates waits for its rule
            if frozen:
                return decision(tested, frozen, np.zeros(len(SENSORS)))
            return decision(tested, verdict.implicated)
        scores, implicated, _ = self.bundle.isolator.assess_one(row)
        return decision(tested, (*verdict.implicated, *frozen), scores, implicated)


def decision(tested, detector_implicated=(), isolator_scores=None, isolator_implicated=()) \
        -> Decision:
    """One step's Decision: without isolator scores the bundle does not alarm (every tested
    sensor's statistic 0); with them, each tested sensor's statistic is the isolator's
    probability, raised to the threshold for the sensors implicated by the isolator or by the
    detector itself (the χ² wrapper), which fail, the most probable first."""
    if isolator_scores is None:
        return Decision(statistic={s: 0.0 for s in tested}, failing=set(), isolated=None,
                        threshold=THRESHOLD)
    probability = dict(zip(SENSORS, isolator_scores))
    implicated = [s for s in (*isolator_implicated, *detector_implicated) if s in tested]
    statistic = {s: float(probability[s]) for s in tested}
    for s in implicated:
        statistic[s] = max(statistic[s], THRESHOLD)
    # ties in SENSORS order, not a set's (which changes with the process's hash seed)
    ranked = sorted(set(implicated), key=lambda s: (-statistic[s], SENSORS.index(s)))
    return Decision(statistic=statistic, failing=set(ranked),
                    isolated=ranked[0] if ranked else None, threshold=THRESHOLD,
                    implicated=tuple(ranked))


def persistent(anomalous: np.ndarray, k: int, n: int) -> np.ndarray:
    """(T,) bool: at least k of the last n verdicts (fewer at the stream's start) anomalous,
    the persistence rule of `ServedBundle.update` over a whole stream."""
    counts = np.cumsum(np.asarray(anomalous, dtype=np.int64))
    window = counts.copy()
    window[n:] -= counts[:-n]
    return window >= k


def table_decisions(bundle: Bundle, X: np.ndarray, tested: np.ndarray,
                    frozen: np.ndarray | None = None):
    """A whole stream's Decisions at once, equal to `ServedBundle.update` fed its steps in
    order from a fresh start: X is the stream's feature table (FittedFeatures.table, equal to
    the FeatureStream's rows), `tested` (T, 4) bool the sensors with a valid innovation at
    each step, `frozen` (T, 4) bool the card's frozen-value check over the stream
    (`frozen_table`; None: no check). The detector scores the table in one run (a stateful one steps through it),
    the isolator runs once over the alarmed rows. Returns (decisions, verdicts) with
    verdicts the detector's (score, anomalous) per step."""
    detector = bundle.detector
    detector.reset()
    if getattr(detector, "stateful", False):
        verdicts = [detector.step(row) for row in X]
        scores = np.array([v.score for v in verdicts])
        anomalous = np.array([v.anomalous for v in verdicts], dtype=bool)
        implicated_by_detector = [v.implicated for v in verdicts]
    else:
        scores = detector.score(X)
        anomalous = scores > detector.threshold_
        implicated_by_detector = [()] * len(X)
    k, n = persistence(bundle.card)
    on = persistent(anomalous, k, n)
    rows = np.flatnonzero(on)
    isolator_scores = np.zeros((len(X), len(SENSORS)))
    isolator_implicated = np.zeros((len(X), len(SENSORS)), dtype=bool)
    if len(rows):
        isolator_scores[rows], isolator_implicated[rows] = bundle.isolator.assess(X[rows])
    if frozen is None:
        frozen = np.zeros((len(X), len(SENSORS)), dtype=bool)
    # a row of flags as the sensors' names, looked up by the row's bits: a numpy index a
    # row would cost more than the rest of the step
    named = [tuple(s for j, s in enumerate(SENSORS) if code >> j & 1)
             for code in range(1 << len(SENSORS))]
    bits = 1 << np.arange(len(SENSORS))
    tested_codes, frozen_codes = (np.asarray(a, bool) @ bits for a in (tested, frozen))
    isolated_codes = isolator_implicated @ bits
    # a step that does not alarm decides nothing but which sensors it tested: those steps
    # share one Decision per set of tested sensors (none of its readers changes it)
    quiet = [decision(tested_i) for tested_i in named]
    decisions = []
    for i, (tested_i, frozen_i, isolated_i) in enumerate(zip(
            tested_codes.tolist(), frozen_codes.tolist(), isolated_codes.tolist())):
        if on[i]:
            decisions.append(decision(named[tested_i],
                                      (*implicated_by_detector[i], *named[frozen_i]),
                                      isolator_scores[i], named[isolated_i]))
        elif frozen_i:
            decisions.append(decision(named[tested_i], named[frozen_i], isolator_scores[i]))
        else:
            decisions.append(quiet[tested_i])
    return decisions, (scores, anomalous)
