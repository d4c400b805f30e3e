"""Event-wise scores of a diagnosis over per-step arrays: truth labels, alarms, the sensors an
alarm implicates and the step times of one pass. Pure functions; `service/evaluate.py` runs
the models and pools the passes.

Definitions (Kotowski et al. 2024, "European Space Agency Benchmark for Anomaly Detection in
Satellite Telemetry", ESA-ADB, its corrected event-wise F-score; the correction is Sehili &
Zhang's), in steps of a pass:
* an *event* is a maximal run of steps where the truth says an anomaly (of the kind scored)
  is active; an *alarm run* is a maximal run of alarmed steps;
* an event is *detected* (TP_e) if some alarmed step falls inside it, missed (FN_e)
  otherwise; several alarm runs inside one event still count once;
* a *false alarm* (FP_e) is an alarm run with no anomalous step at all (of any kind: with
  the kinds scored one at a time, an alarm run on another kind's event is neither a TP_e nor
  an FP_e, as ESA-ADB's label selection does); an alarm run that starts before an event and
  runs into it is that event's detection, not a false alarm;
* TNR = 1 - (alarmed anomaly-free steps) / (anomaly-free steps), the sample-wise true
  negative rate (ESA-ADB measures both in seconds; with a fixed step they are the same);
* precision = TP_e / (TP_e + FP_e) x TNR (the correction: an alarm held through the nominal
  time costs precision even though it is one alarm run), recall = TP_e / (TP_e + FN_e),
  F_beta = (1 + beta^2) P R / (beta^2 P + R), with beta = 0.5.
Channel-aware isolation scores the same way with a stricter TP: an event counts only if at
one of its alarmed steps the implicated sensors are exactly those the active anomalies
affect (none, for an anomaly that affects no sensor, such as a reaction wheel's failure).
Undefined figures (no event, no alarm, no anomaly-free step) are None, never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

BETA = 0.5


def runs(mask) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of the maximal runs of True in a (T,) bool array, ends exclusive."""
    mask = np.asarray(mask, bool)
    edges = np.diff(np.concatenate([[False], mask, [False]]).astype(np.int8))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def correct_isolation(alarms, implicated, affected) -> np.ndarray:
    """(T,) bool: alarmed steps whose implicated sensors (T, S) are exactly the affected ones
    (T, S)."""
    implicated, affected = np.asarray(implicated, bool), np.asarray(affected, bool)
    return np.asarray(alarms, bool) & (implicated == affected).all(axis=1)


@dataclass
class EventCounts:
    """What the event-wise scores are computed from; counts of several passes add up."""

    events: int = 0  # TP_e + FN_e
    detected: int = 0  # TP_e
    isolated: int = 0  # events with a correct isolation at one of their alarmed steps
    false_alarms: int = 0  # FP_e: alarm runs without an anomalous step
    nominal_steps: int = 0
    alarmed_nominal_steps: int = 0

    def __add__(self, other: "EventCounts") -> "EventCounts":
        return EventCounts(*(getattr(self, f.name) + getattr(other, f.name)
                             for f in fields(self)))


def event_counts(anomalous, alarms, events=None, correct=None) -> EventCounts:
    """Counts of one pass: `anomalous` (T,) some anomaly is active, `alarms` (T,), `events`
    (T,) the steps whose runs are the events scored (default: `anomalous`; a subset of it),
    `correct` (T,) alarmed steps isolated correctly (`correct_isolation`; default: none)."""
    anomalous, alarms = np.asarray(anomalous, bool), np.asarray(alarms, bool)
    events = anomalous if events is None else np.asarray(events, bool)
    correct = np.zeros_like(alarms) if correct is None else np.asarray(correct, bool)
    if events.shape != anomalous.shape or alarms.shape != anomalous.shape or \
            correct.shape != anomalous.shape:
        raise ValueError(f"truth {anomalous.shape}, events {events.shape}, alarms "
                         f"{alarms.shape} and correct {correct.shape} must have one shape")
    if (events & ~anomalous).any():
        raise ValueError("the events scored must be anomalous steps")
    counts = EventCounts()
    for start, end in zip(*runs(events)):
        counts.events += 1
        counts.detected += bool(alarms[start:end].any())
        counts.isolated += bool(correct[start:end].any())
    counts.false_alarms = sum(not anomalous[start:end].any() for start, end in zip(*runs(alarms)))
    counts.nominal_steps = int((~anomalous).sum())
    counts.alarmed_nominal_steps = int((alarms & ~anomalous).sum())
    return counts


def _ratio(numerator, denominator):
    return float(numerator / denominator) if denominator else None


def f_beta(precision, recall, beta: float = BETA):
    """None where recall is undefined; 0 where recall is 0 (whatever the precision)."""
    if recall is None:
        return None
    if recall == 0:
        return 0.0
    if precision is None:  # unreachable: an event found needs an alarm
        return None
    denominator = beta ** 2 * precision + recall
    return float((1 + beta ** 2) * precision * recall / denominator) if denominator else 0.0


def event_scores(counts: EventCounts, isolation: bool = False) -> dict:
    """Corrected event-wise precision, recall and F0.5 (module docstring), with what they are
    computed from; with `isolation`, the channel-aware TP (events isolated) in place of the
    events detected. The TNR correction is left out (factor 1, `tnr` None) where no step is
    anomaly-free."""
    tp = counts.isolated if isolation else counts.detected
    tnr = None if counts.nominal_steps == 0 else \
        1.0 - counts.alarmed_nominal_steps / counts.nominal_steps
    precision = _ratio(tp, tp + counts.false_alarms)
    if precision is not None and tnr is not None:
        precision *= tnr
    recall = _ratio(tp, counts.events)
    return {"precision": precision, "recall": recall, "f05": f_beta(precision, recall),
            "tnr": tnr, "events": counts.events, "true_positives": tp,
            "false_alarms": counts.false_alarms}


def detection_delays_s(events, alarms, t_s) -> np.ndarray:
    """Per detected event (a run of `events`), the time of its first alarmed step minus the
    time of its first step, in seconds."""
    events, alarms, t_s = np.asarray(events, bool), np.asarray(alarms, bool), np.asarray(t_s)
    delays = []
    for start, end in zip(*runs(events)):
        hits = np.flatnonzero(alarms[start:end])
        if hits.size:
            delays.append(t_s[start + hits[0]] - t_s[start])
    return np.asarray(delays, dtype=float)


def delay_summary(delays_s) -> dict:
    """Median and 95th percentile (linear interpolation) of detection delays; None without
    a detected event."""
    delays_s = np.asarray(delays_s, dtype=float)
    if delays_s.size == 0:
        return {"median": None, "p95": None, "events": 0}
    return {"median": float(np.median(delays_s)), "p95": float(np.percentile(delays_s, 95)),
            "events": int(delays_s.size)}


def alarm_onsets(alarms) -> int:
    """The number of alarm runs (an alert is raised at each run's first step)."""
    return int(len(runs(alarms)[0]))


def per_30_orbits(count: int, orbits: float):
    """`count` scaled to 30 orbits; None over no time."""
    return float(30.0 * count / orbits) if orbits > 0 else None
