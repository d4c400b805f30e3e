"""Offline evaluation of a model bundle on dataset passes (`fdir evaluate`).

The dataset is read once (service/passes.py). Each pass goes through the loaded bundle's
decisions as the diagnosis service serves it (models/served.py: the features of the step's
sensors, actuators and estimate messages, the detector's verdict, its persistence rule, the
isolator) and the service's alert machine (service/alerts.py): a step is alarmed while some
alert is open, and the sensors it implicates are those with an open alert, which is what the
operator sees and what the estimator is told to exclude. By default the decisions of a pass
are computed over its feature table at once (`table_bundle`; `served` "table"), which
equals serving it one step at a time (`stream_bundle`, with `stream`; `served` "stream",
the messages rebuilt from the pass's arrays by `step_messages`) except where a score lies
within rounding of its threshold. `samples_per_second` times the features, the models and
the alert machine; `read_s` is the time reading the passes took.

The figures (models/scoring.py defines the event-wise ones):
* `sample`: accuracy, precision and recall of the per-step alarms against "some anomaly is
  active" (the thesis's prediction accuracy); `verdicts` the same of the detector's own
  per-sample decisions, before persistence and alerts;
* `event`: ESA-ADB's corrected event-wise precision, recall and F0.5; `isolation_f05` the
  channel-aware one (`isolation` holds its parts);
* `detection_delay_s`: median and p95 over detected events of the first alarm's time inside
  the event minus the event's start;
* `false_alerts_per_30_orbits`: alarm onsets on the anomaly-free passes per 30 orbits of
  those passes (orbital periods from their scenario files, or `orbit_period_s`);
* `missed_events` (pass, first and last step's time, kinds) and `false_alarm_runs` (pass,
  times, sensors implicated): the events no alarm fell in and the alarm runs outside every
  event, which the event figures count;
* `by_kind`: per anomaly kind, the sample figures on the passes with that kind (its active
  steps against the anomaly-free ones), the event figures with that kind's runs as the events
  (false alarms and TNR over every pass, as ESA-ADB's label selection) and the delays.
With `baseline`, the same figures under `innovation_chi2` for models/baseline.py's chi-square
test on the passes' EKF innovations through the same alert machine.

With `closed_loop`, every pass is flown again in process (service/loop.py, the processes' own
code) from its scenario, seed and epoch with the bundle in the loop (`with_model`), and with
the χ² baseline (`innovation_chi2`, with `baseline`):
* `attitude_error_deg` (the thesis's estimation metric): mean, p95 and max over every step of
  the passes, and per pass, beside the passes without FDIR (`without_fdir`: the recorded
  estimate, or for a pass recorded with FDIR in the loop, flown again without);
* `in_loop`: the figures above of the alerts each diagnosis raised while it was in the loop,
  against the truth of that flight. This is the honest score on passes recorded with the
  oracle in the loop (`fdir dataset --fdir oracle`), whose innovations show the oracle's
  exclusions, which no real diagnosis has before it detects; and of any detector as it is
  deployed, its own exclusions shaping the innovations it sees next.
"""

from __future__ import annotations

import hashlib
import logging
import time
from datetime import datetime
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fdir.models import bundle as bundles
from fdir.models.baseline import InnovationChiSquare
from fdir.models.served import ServedBundle, frozen_table, table_decisions
from fdir.models.scoring import (alarm_onsets, correct_isolation, delay_summary,
                                 detection_delays_s, event_counts, event_scores,
                                 per_30_orbits, runs, EventCounts)
from fdir.telemetry import SENSORS

from .alerts import AlertMachine, AlertPolicy
from .passes import Pass, read_dataset, read_pass
from .train import sample_metrics

log = logging.getLogger(__name__)

_PROGRESS_STEPS = 1000
_VALID = {name: f"{name}_valid" for name in ("magnetometer", "horizon_sensor", "sun_sensor")}


class EvaluateError(ValueError):
    """Evaluation input that cannot be used; the message says what to change."""


def step_messages(p: Pass, i: int) -> tuple[dict, dict, dict]:
    """Step i's sensors, actuators and estimate messages, with the fields the diagnosis reads
    (an innovation the recorded message left out is left out again: the reader marks it with
    NaN)."""
    valid = p.sensor_valid[i]
    sensors = {"t_s": float(p.t_s[i]), "session": p.session, "sequence": int(p.sequence[i]),
               "magnetometer_T": p.magnetometer_T[i].tolist(),
               "sun_sensor": p.sun_sensor[i].tolist(),
               "horizon_sensor": p.horizon_sensor[i].tolist(),
               "wheel_speed_rad_s": p.wheel_speed_rad_s[i].tolist(),
               "star_tracker": p.star_tracker[i].tolist() if valid[SENSORS.index(
                   "star_tracker")] else []}
    for name, key in _VALID.items():
        sensors[key] = bool(valid[SENSORS.index(name)])
    source = {"session": p.session, "sequence": int(p.sequence[i])}
    actuators = {"source": source, "wheel_torque_nm": p.wheel_torque_nm[i].tolist(),
                 "magnetorquer_dipole_am2": p.magnetorquer_dipole_am2[i].tolist()}
    innovations = {name: {"valid": bool(p.innovation_valid[i, j]),
                          "applied": bool(p.applied[i, j]),
                          "residual": p.residual[i, j].tolist(),
                          "covariance": p.covariance[i, j].tolist()}
                   for j, name in enumerate(SENSORS) if not np.isnan(p.residual[i, j]).all()}
    estimate = {"source": source, "innovations": innovations,
                "excluded": [name for j, name in enumerate(SENSORS) if p.excluded[i, j]]}
    return sensors, actuators, estimate


class Outputs:
    """One pass's diagnosis, per step: `alarms` (T,) bool, some alert open after the step, as
    the service shows it to the operator; `implicated` (T, 4) bool (SENSORS order), the sensors
    with an open alert; `verdicts` (T,) bool, the detector's own per-sample decision; `score`
    (T,) the detector's score (the baseline's: its largest statistic over its threshold);
    `isolated` (T, 4) bool, the sensors the step's decision implicates; and the seconds the
    models took."""

    def __init__(self, n: int):
        self.score = np.zeros(n)
        self.alarms = np.zeros(n, dtype=bool)
        self.verdicts = np.zeros(n, dtype=bool)
        self.implicated = np.zeros((n, len(SENSORS)), dtype=bool)
        self.isolated = np.zeros((n, len(SENSORS)), dtype=bool)
        self.elapsed_s = 0.0


def _steps(p: Pass, messages):
    return (step_messages(p, i) for i in range(len(p))) if messages is None else messages


def _progress(progress, i: int):
    if progress is not None and i % _PROGRESS_STEPS == _PROGRESS_STEPS - 1:
        progress(_PROGRESS_STEPS)


_NO_SENSOR = (False,) * len(SENSORS)


def _alert(machine: AlertMachine, decision) -> tuple[bool, tuple, tuple]:
    """The machine after one step's decision: (an alert open, the sensors with an open alert,
    the sensors the decision implicates), as Outputs' rows."""
    machine.step(decision)
    named = decision.implicated or (decision.isolated,)
    return (bool(machine.open),
            tuple(s in machine.open for s in SENSORS) if machine.open else _NO_SENSOR,
            tuple(s in named for s in SENSORS) if named != (None,) else _NO_SENSOR)


def _put(out: Outputs, i: int, row: tuple[bool, tuple, tuple]) -> None:
    out.alarms[i], out.implicated[i], out.isolated[i] = row


def _stream(detector, p: Pass, messages, progress, verdict) -> Outputs:
    """A pipeline detector (its `update` gets what the pipeline gives it: the joined step, or
    the estimate alone) and an alert machine over one pass; `verdict(decision)` is the
    step's (score, detector's alarm)."""
    out = Outputs(len(p))
    machine = AlertMachine(detector.model_version, lambda sensor: sensor, AlertPolicy())
    joined = tuple(getattr(detector, "needs", ("estimate",))) != ("estimate",)
    clock = time.perf_counter
    for i, (sensors, actuators, estimate) in enumerate(_steps(p, messages)):
        started = clock()
        decision = detector.update({"sensors": sensors, "actuators": actuators,
                                    "estimate": estimate} if joined else estimate)
        _put(out, i, _alert(machine, decision))
        out.elapsed_s += clock() - started
        out.score[i], out.verdicts[i] = verdict(decision)
        _progress(progress, i)
    return out


def tested(p: Pass) -> np.ndarray:
    """(T, 4) bool: the sensors whose innovation the step's estimate message gives as valid,
    those the served bundle tests."""
    return p.innovation_valid & ~np.isnan(p.residual).all(axis=2)


def table_bundle(loaded: bundles.Bundle, p: Pass) -> Outputs:
    """The bundle over one pass as `stream_bundle` serves it, computed over the pass's
    feature table at once (models/served.py `table_decisions`: the features as a table, the
    detector's scores in one run, the isolator over the alarmed rows) and the same alert
    machine step by step. The decisions are the stream's except where a score lies within
    rounding (the table's features equal the stream's to 1e-9) of the threshold."""
    out = Outputs(len(p))
    started = time.perf_counter()
    X, _ = loaded.features.table(p)
    decisions, (out.score, out.verdicts) = table_decisions(loaded, X, tested(p),
                                                           frozen_table(loaded.card, p))
    machine = AlertMachine(f"{loaded.name}@{loaded.version}", lambda sensor: sensor,
                           AlertPolicy())
    for i, d in enumerate(decisions):
        # an idle step's outputs stay as Outputs starts them (no alarm, no sensor)
        if not machine.idle(d):
            _put(out, i, _alert(machine, d))
    out.elapsed_s = time.perf_counter() - started
    return out


def stream_bundle(loaded: bundles.Bundle, p: Pass, messages=None, progress=None) -> Outputs:
    """The bundle over one pass as the service serves it (models/served.py, one step at a
    time, features afresh with the pass) with the service's alert machine; `messages`
    (default: `step_messages`) yields each step's (sensors, actuators, estimate),
    `progress(n)` is told of every n steps done."""
    served = ServedBundle(loaded)
    return _stream(served, p, messages, progress,
                   lambda decision: (served.verdict.score, served.verdict.anomalous))


def batch_bundle(loaded: bundles.Bundle, p: Pass) -> Outputs:
    """The bundle's detector and isolator over one pass's feature table (the training path):
    `verdicts`, `score` and, for every step, `isolated`; no alert machine."""
    out = Outputs(len(p))
    started = time.perf_counter()
    X, _ = loaded.features.table(p)
    loaded.detector.reset()
    out.score = loaded.detector.score(X)
    loaded.detector.reset()
    out.verdicts = loaded.detector.predict(X)
    out.isolated, _ = loaded.isolator.predict(X)
    out.elapsed_s = time.perf_counter() - started
    return out


def stream_baseline(p: Pass, messages=None, progress=None) -> Outputs:
    """models/baseline.py's test over one pass's estimate messages with the service's alert
    machine (arguments as `stream_bundle`'s)."""
    return _stream(InnovationChiSquare(), p, messages, progress,
                   lambda decision: (max(decision.statistic.values(), default=0.0)
                                     / decision.threshold, bool(decision.failing)))


def _duration_s(p: Pass) -> float:
    """The pass's length: its steps times its step."""
    return float(len(p) * np.median(np.diff(p.t_s))) if len(p) > 1 else 0.0


def orbit_periods_s(passes, orbit_period_s: float | None = None) -> dict:
    """Orbital period of each pass's scenario (by scenario as the index names it)."""
    from fdir.simulator.scenario import ScenarioError, load

    periods = {}
    for scenario in sorted({p.scenario for p in passes}):
        if orbit_period_s is not None:
            periods[scenario] = float(orbit_period_s)
            continue
        try:
            periods[scenario] = float(load(scenario).orbit().period_s)
        except (OSError, ScenarioError) as exc:
            raise EvaluateError(f"cannot read the orbital period from scenario {scenario!r} "
                                f"({' '.join(str(exc).split())}); give --orbit-period-s") from None
    return periods


def _listed(p, o: Outputs) -> tuple[list, list]:
    """The pass's events no alarm fell in, and its alarm runs outside every event, each with
    its first and last step's time, and the anomaly kinds or the sensors implicated: what an
    engineer looks at to see why a score is what it is."""
    name = getattr(p, "file", "") or p.scenario
    missed = [{"pass": name, "start_s": float(p.t_s[start]), "end_s": float(p.t_s[end - 1]),
               "kinds": sorted({kind for (kind, _), on in
                                zip(p.labels, p.label_active[start:end].any(axis=0)) if on})}
              for start, end in zip(*runs(p.anomalous)) if not o.alarms[start:end].any()]
    false = [{"pass": name, "start_s": float(p.t_s[start]), "end_s": float(p.t_s[end - 1]),
              "sensors": [sensor for sensor, on in
                          zip(SENSORS, o.implicated[start:end].any(axis=0)) if on]}
             for start, end in zip(*runs(o.alarms)) if not p.anomalous[start:end].any()]
    return missed, false


def score(passes, outputs, periods_s: dict) -> dict:
    """Every figure (module docstring) of one diagnosis's `outputs` (one Outputs per pass),
    with the events it missed and its false alarm runs listed."""
    truth = np.concatenate([p.anomalous for p in passes]) if passes else np.zeros(0, bool)
    alarms = np.concatenate([o.alarms for o in outputs]) if outputs else np.zeros(0, bool)
    counts, delays = EventCounts(), []
    for p, o in zip(passes, outputs):
        correct = correct_isolation(o.alarms, o.implicated, p.sensor_anomalous)
        counts += event_counts(p.anomalous, o.alarms, correct=correct)
        delays.append(detection_delays_s(p.anomalous, o.alarms, p.t_s))
    clean = [(p, o) for p, o in zip(passes, outputs) if not p.anomalous.any()]
    orbits = sum(_duration_s(p) / periods_s[p.scenario] for p, _ in clean)
    onsets = sum(alarm_onsets(o.alarms) for _, o in clean)
    isolation = event_scores(counts, isolation=True)
    summary = {
        "sample": sample_metrics(truth, alarms),
        "verdicts": sample_metrics(truth, np.concatenate([o.verdicts for o in outputs])
                                   if outputs else np.zeros(0, bool)),
        "event": event_scores(counts),
        "isolation_f05": isolation["f05"],
        "isolation": isolation,
        "detection_delay_s": delay_summary(np.concatenate(delays) if delays else []),
        "false_alerts_per_30_orbits": per_30_orbits(onsets, orbits) if clean else None,
        "false_alerts": {"onsets": onsets, "orbits": orbits, "passes": len(clean)},
        "missed_events": [], "false_alarm_runs": [],
        "by_kind": {},
    }
    for p, o in zip(passes, outputs):
        missed, false = _listed(p, o)
        summary["missed_events"] += missed
        summary["false_alarm_runs"] += false
    kinds = sorted({kind for p in passes for kind, _ in p.labels})
    for kind in kinds:
        counts, delays, truth_k, alarms_k = EventCounts(), [], [], []
        for p, o in zip(passes, outputs):
            events = p.active(kind)
            correct = correct_isolation(o.alarms, o.implicated, p.sensor_anomalous)
            counts += event_counts(p.anomalous, o.alarms, events=events, correct=correct)
            delays.append(detection_delays_s(events, o.alarms, p.t_s))
            if any(k == kind for k, _ in p.labels):
                scored = events | ~p.anomalous
                truth_k.append(events[scored])
                alarms_k.append(o.alarms[scored])
        isolation = event_scores(counts, isolation=True)
        summary["by_kind"][kind] = {
            "passes": len(truth_k),
            "sample": sample_metrics(np.concatenate(truth_k), np.concatenate(alarms_k)),
            "event": event_scores(counts),
            "isolation_f05": isolation["f05"],
            "isolation": isolation,
            "detection_delay_s": delay_summary(np.concatenate(delays)),
        }
    return summary


def _seen_in_training(card: dict, passes) -> tuple[list[str], list[str], list[str]]:
    """The passes the bundle was trained on (same scenario, seed and epoch: one simulation),
    the others that share an epoch with a training pass (the geometry it learned), and those
    its threshold and persistence were calibrated on (`fdir train`'s validation passes)."""
    def simulations(part: str) -> set:
        listed = card.get("training", {}).get(part, {}).get("passes", [])
        return {(Path(d["scenario"]).stem, d["seed"], d["epoch"]) for d in listed}

    def key(p):
        return Path(p.scenario).stem, p.seed, p.epoch

    trained, validated = simulations("training"), simulations("validation")
    epochs = {epoch for _, _, epoch in trained}
    seen = [p.file for p in passes if key(p) in trained]
    return (seen, [p.file for p in passes if p.epoch in epochs and p.file not in seen],
            [p.file for p in passes if key(p) in validated])


def _timed(block: dict, samples: int, elapsed_s: float) -> dict:
    return {"samples": samples,
            "samples_per_second": samples / elapsed_s if elapsed_s > 0 else None, **block}


def _error_stats(errors: np.ndarray) -> dict:
    return {"mean": float(errors.mean()), "p95": float(np.percentile(errors, 95)),
            "max": float(errors.max())}


def _pass_scenario(p: Pass):
    """The scenario the pass was flown from: its file, with the pass's seed and epoch."""
    from fdir.simulator.scenario import ScenarioError, load

    try:
        scenario = load(p.scenario)
    except (OSError, ScenarioError) as exc:
        raise EvaluateError(f"cannot fly pass {p.file} again: scenario {p.scenario!r} "
                            f"({' '.join(str(exc).split())})") from None
    scenario.run.seed = p.seed
    scenario.epoch = datetime.fromisoformat(p.epoch.replace("Z", "+00:00"))
    return scenario


def alert_outputs(p: Pass, events) -> Outputs:
    """Outputs of a pass from the alert events a diagnosis emitted while it was flown: a step
    is alarmed while a sensor alert is open (from the step that opened it to the step before
    the one that closed it), and implicates the sensors with one open."""
    out = Outputs(len(p))
    row = {int(sequence): i for i, sequence in enumerate(p.sequence)}
    opened: dict[str, int] = {}
    for event in events:
        if event.get("kind", "sensor") != "sensor" or event["sensor"] not in SENSORS:
            continue
        i = row[int(event["source"]["sequence"])]
        sensor = event["sensor"]
        if event["event"] in ("opened", "resumed"):
            opened.setdefault(sensor, i)
        elif event["event"] == "closed" and sensor in opened:
            out.implicated[opened.pop(sensor):i, SENSORS.index(sensor)] = True
    for sensor, i in opened.items():
        out.implicated[i:, SENSORS.index(sensor)] = True
    out.alarms = out.implicated.any(axis=1)
    out.verdicts = out.alarms.copy()
    return out


def _flown_pass(result, scenario, p: Pass, detector: str, folder: Path) -> Pass:
    """A pass flown in process, through the dataset's own writer and reader, so that its rows
    and labels are built as a recorded pass's are."""
    from .mcap_io import write_run

    path = folder / f"{Path(p.file).stem}-{detector.replace('/', '_')}.mcap"
    write_run(path, result.records, scenario.satellite_id, scenario.epoch, p.seed)
    entry = {"scenario": p.scenario, "seed": p.seed, "epoch": p.epoch, "fdir": detector,
             "anomalies": [{"kind": kind, "affects": list(affects)}
                           for kind, affects in p.labels]}
    flown = read_pass(path, entry)
    path.unlink()
    flown.file = p.file  # named as the pass it flew again
    return flown


def closed_loop(model_dir, passes, recovery: str = "reset", baseline: bool = False,
                periods_s: dict | None = None, progress=None) -> dict:
    """`attitude_error_deg` and `in_loop` of the module docstring."""
    import tempfile

    from .loop import fly, quiet_services

    flown = {"with_model": [], "without_fdir": []}
    diagnosed = {"with_model": ([], [])}
    if baseline:
        flown["innovation_chi2"] = []
        diagnosed["innovation_chi2"] = ([], [])
    detectors = {"with_model": str(model_dir), "innovation_chi2": "innovation-chi2"}
    per_pass = []
    with tempfile.TemporaryDirectory(prefix="fdir-evaluate-") as folder, quiet_services():
        for p in passes:
            scenario = _pass_scenario(p)
            duration_s = len(p) * scenario.run.step_s
            if p.fdir is None:
                errors = {"without_fdir": p.attitude_error_deg()}
            else:  # the recorded estimate had FDIR in the loop
                errors = {"without_fdir": fly(scenario, None, duration_s=duration_s)
                          .records.attitude_error_deg()}
            for name, (flown_passes, outputs) in diagnosed.items():
                result = fly(scenario, detectors[name], recovery, duration_s=duration_s)
                errors[name] = result.records.attitude_error_deg()
                flown_pass = _flown_pass(result, scenario, p, name, Path(folder))
                flown_passes.append(flown_pass)
                outputs.append(alert_outputs(flown_pass, result.events))
            for name, e in errors.items():
                flown[name].append(e)
            per_pass.append({"file": p.file,
                             **{name: _error_stats(e) for name, e in errors.items()}})
            if progress is not None:
                progress(1)
    out = {name: _error_stats(np.concatenate(e)) for name, e in flown.items()}
    out.update({"recovery": recovery, "passes": per_pass})
    periods_s = periods_s or {}
    in_loop = {name: score(flown_passes, outputs, periods_s)
               for name, (flown_passes, outputs) in diagnosed.items()}
    return {"attitude_error_deg": out, "in_loop": in_loop}


def evaluate(model_dir, dataset_dir, seeds=None, baseline: bool = False,
             orbit_period_s: float | None = None, quiet: bool = False,
             closed_loop_recovery: str | None = None, stream: bool = False,
             jobs: int = 1) -> dict:
    """The summary (module docstring) of the bundle at `model_dir` on the passes of
    `dataset_dir` (those of `seeds` when given); with `stream`, each pass is served one step
    at a time (`stream_bundle`) rather than over its feature table (`table_bundle`); `jobs`
    processes read the passes."""
    dataset_dir = Path(dataset_dir)
    loaded = bundles.load(model_dir)
    started = time.perf_counter()
    passes = read_dataset(dataset_dir, seeds=seeds, jobs=jobs)
    read_s = time.perf_counter() - started
    if not passes:
        raise EvaluateError(f"{dataset_dir}: no pass to evaluate"
                            + (f" with seeds {sorted(seeds)}" if seeds else ""))
    clean = [p for p in passes if not p.anomalous.any()]
    periods = orbit_periods_s(clean, orbit_period_s)
    seen, sharing, validated = _seen_in_training(loaded.card, passes)
    if validated:
        calibrated = bool(loaded.card.get("training", {}).get("calibration"))
        log.warning("evaluate: %d of %d passes are the bundle's validation passes, which its "
                    "%s (%s); choose held-out seeds with --seeds", len(validated), len(passes),
                    "threshold was calibrated on" if calibrated else "validation metrics are of",
                    ", ".join(validated[:3]) + (" ..." if len(validated) > 3 else ""))
    if seen:
        log.warning("evaluate: %d of %d passes were in the bundle's training data (%s); "
                    "choose held-out seeds with --seeds", len(seen), len(passes),
                    ", ".join(seen[:3]) + (" ..." if len(seen) > 3 else ""))
    if sharing:
        log.warning("evaluate: %d of %d passes share an epoch with a training pass (%s); "
                    "fly held-out passes with another first seed (fdir dataset --first-seed)",
                    len(sharing), len(passes),
                    ", ".join(sharing[:3]) + (" ..." if len(sharing) > 3 else ""))
    samples = int(sum(len(p) for p in passes))
    outputs, baseline_outputs = [], []
    # no bar where stderr is not a terminal, and none left behind: an error stays one line
    with tqdm(total=samples * (2 if baseline else 1), unit="sample", desc="evaluate",
              disable=True if quiet else None, leave=False) as bar:
        for p in passes:
            if stream:
                outputs.append(stream_bundle(loaded, p, progress=bar.update))
                bar.update(len(p) % _PROGRESS_STEPS)
            else:
                outputs.append(table_bundle(loaded, p))
                bar.update(len(p))
            if baseline:
                baseline_outputs.append(stream_baseline(p, progress=bar.update))
                bar.update(len(p) % _PROGRESS_STEPS)
    elapsed_s = sum(o.elapsed_s for o in outputs)
    summary = {
        "model": {"path": str(model_dir), "name": loaded.name, "version": loaded.version},
        "served": "stream" if stream else "table", "read_s": read_s,
        "dataset": {"path": str(dataset_dir),
                    "index_sha256": hashlib.sha256(
                        (dataset_dir / "index.json").read_bytes()).hexdigest(),
                    "passes": len(passes), "seeds": sorted({p.seed for p in passes}),
                    "scenarios": sorted({Path(p.scenario).stem for p in passes}),
                    "passes_seen_in_training": seen,
                    "passes_sharing_a_training_epoch": sharing,
                    "passes_used_for_validation": validated},
        **_timed(score(passes, outputs, periods), samples, elapsed_s),
    }
    f05 = summary["event"]["f05"]
    log.info("evaluate: %s %s on %d samples, %.0f samples/s, event F0.5 %s", loaded.name,
             loaded.version, samples, summary["samples_per_second"] or 0.0,
             "n/a" if f05 is None else f"{f05:.4f}")
    if baseline:
        summary["innovation_chi2"] = _timed(score(passes, baseline_outputs, periods), samples,
                                            sum(o.elapsed_s for o in baseline_outputs))
    if closed_loop_recovery is not None:
        with tqdm(total=len(passes), unit="pass", desc="closed loop",
                  disable=True if quiet else None, leave=False) as bar:
            summary.update(closed_loop(model_dir, passes, closed_loop_recovery, baseline,
                                       periods, progress=bar.update))
    return summary
