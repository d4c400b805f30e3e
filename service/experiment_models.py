"""The learned models of `fdir report experiments`: every detector and isolator the report
flies, trained once on one dataset, and their run times.

The dataset's passes are read once. A *group* is one feature specification on one subset of
the training scenarios; for each group the features are fitted and the feature table is built
once (service/train.py's split by seed and epoch: the largest seed validates; with one seed
the training passes calibrate too), each detector
it needs is fitted and calibrated (train.calibrate, with the persistence rule) and each
isolator fitted once, and a bundle (models/bundle.py, what `fdir train` writes, but without
its frozen-value check: the report measures the thesis's methods) is saved for every
(detector, isolator) pair flown. A group whose bundles are all on disk is not trained
again; its timings are kept beside them, and a timed group's are measured again (the models
fitted again in memory, the bundles kept) when the report asks for another number of timing
rows.

Run times: training seconds of each detector (fit and calibration) and isolator on this
machine, and in a group marked `timed` (the one the report shows) the per-sample prediction
time of each, one row at a time as the service feeds it: in process (the fitted scikit-learn / isotree object) and as served (the bundle read
back, its models run through ONNX where it exports them).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fdir.models import bundle as bundles
from fdir.models.detectors import DETECTORS
from fdir.models.features import FeatureSpec, FittedFeatures, targets
from fdir.models.isolators import ISOLATORS

from .passes import read_dataset
from .train import calibrate, split

log = logging.getLogger(__name__)

TIMINGS = "timings.json"
# The LOF against the satellite's own last 50 samples, not against a reference of the
# training passes' raw measurements, which are of other epochs: with that reference the
# supervised detectors called 17-44 % of the validation seed's anomaly-free steps anomalous,
# against 3-5 % with the window (python bench/lof_epochs.py, docs/performance.md).
LOF_SPEC = {"lof_window": 50, "lof_reference": False}


def feature_spec(features: tuple) -> FeatureSpec:
    return FeatureSpec(features=tuple(features), **(LOF_SPEC if "lof" in features else {}))


@dataclass(frozen=True)
class Group:
    """A feature specification on a subset of the training scenarios (None: all), the
    (detector, isolator) pairs to save as bundles, and whether its models' prediction times
    are measured (the report gives one group's)."""

    name: str
    features: tuple
    pairs: tuple
    scenarios: tuple | None = None
    timed: bool = False

    def bundle(self, root: Path, detector: str, isolator: str) -> Path:
        return root / self.name / f"{detector}+{isolator}"


def _done(group: Group, root: Path) -> bool:
    """Every bundle of the group saved, with the feature specification the report asks for
    (one saved by a report of other features is trained again)."""
    if not (root / group.name / TIMINGS).exists():
        return False
    wanted = feature_spec(group.features).to_json()
    for d, i in group.pairs:
        card = group.bundle(root, d, i) / bundles.CARD
        if not card.exists() or json.loads(card.read_text()).get("features") != wanted:
            return False
    return True


def _saved_timing_rows(path: Path) -> int | None:
    """The timing rows a group's saved prediction times were asked for (None: unknown); a
    pass shorter than that gave fewer, counted in each time's `samples`."""
    return json.loads(path.read_text()).get("prediction", {}).get("timing_rows")


def _timed(fn):
    started = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - started


def _per_sample_ms(fn, rows) -> dict:
    elapsed = []
    clock = time.perf_counter
    for row in rows:
        started = clock()
        fn(row)
        elapsed.append(clock() - started)
    ms = 1e3 * np.asarray(elapsed)
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "samples": int(ms.size)}


def _step_timer(detector):
    detector.reset()
    return detector.step


def _tables_once(fitted: FittedFeatures) -> FittedFeatures:
    """`fitted.table` of one pass computed once for the group: calibrating each detector
    reads the validation passes' tables again, and the LOF's neighbours are the costly part."""
    compute, tables = fitted.table, {}

    def table(pass_or_passes):
        if not hasattr(pass_or_passes, "t_s"):
            return compute(pass_or_passes)
        if id(pass_or_passes) not in tables:
            tables[id(pass_or_passes)] = compute(pass_or_passes)
        return tables[id(pass_or_passes)]

    fitted.table = table
    return fitted


def _export_once(model):
    """The model's export (its ONNX conversion the costly part) computed on the first bundle
    it is saved in and reused for the others."""
    exported = model.export()
    model.export = lambda: exported
    return model


def _served_as(model) -> str:
    """How a bundle read back serves a model (models/bundle.py's `load`)."""
    if getattr(model, "trees_", None) is not None:
        return "its trees as arrays"
    if hasattr(model, "to_onnx") or hasattr(model, "sensor_outputs_"):
        return "ONNX"
    return "its own format"


def _with_served_as(group: Group, root: Path, prediction: dict) -> dict:
    """The group's prediction timings, each model's with how its bundle serves it, read off
    the bundles on disk (what `fdir diagnose` would load)."""
    out = {"timing_rows": prediction["timing_rows"], "detectors": {}, "isolators": {}}
    for d, i in group.pairs:
        if d in out["detectors"] and i in out["isolators"]:
            continue
        served = bundles.load(group.bundle(root, d, i))
        for kind, name, model in (("detectors", d, served.detector),
                                  ("isolators", i, served.isolator)):
            if name not in out[kind]:
                timed = {k: v for k, v in prediction[kind][name].items()
                         if k in ("in_process", "served")}
                out[kind][name] = {**timed, "served_as": _served_as(model)}
    return out


def _fit_group(group: Group, passes, persistence: tuple):
    """The group's features, detectors (fitted and calibrated) and isolators, in memory, with
    their training times, its training and validation passes."""
    chosen = [p for p in passes if group.scenarios is None
              or Path(p.scenario).stem in group.scenarios]
    if len({p.seed for p in chosen}) > 1:
        training, validation, _ = split(chosen)
    else:  # one seed (a tiny report): the thresholds are calibrated on the training passes
        training = validation = chosen
    spec = feature_spec(group.features)
    fitted, features_s = _timed(lambda: _tables_once(FittedFeatures.fit(spec, training)))
    (X, names), table_s = _timed(lambda: fitted.table(training))
    y, sensors, kinds = targets(training)
    detectors, isolators, timings = {}, {}, {"features_fit_s": features_s, "table_s": table_s,
                                             "samples": int(len(y)),
                                             "training_passes": len(training),
                                             "validation_passes": len(validation),
                                             "detectors": {}, "isolators": {}}
    for name in sorted({d for d, _ in group.pairs}):
        model = DETECTORS[name]()
        _, fit_s = _timed(lambda: model.fit(X, y, feature_names=names))
        _, calibrate_s = _timed(lambda: calibrate(fitted, model, validation, (persistence,)))
        detectors[name] = model
        timings["detectors"][name] = {"fit_s": fit_s, "calibrate_s": calibrate_s,
                                      "training_s": fit_s + calibrate_s}
        log.info("report: %s %s fitted in %.1f s", group.name, name, fit_s + calibrate_s)
    for name in sorted({i for _, i in group.pairs}):
        model = ISOLATORS[name]()
        _, fit_s = _timed(lambda: model.fit(X, sensors, kinds, feature_names=names))
        isolators[name] = model
        timings["isolators"][name] = {"training_s": fit_s}
        log.info("report: %s %s isolator fitted in %.1f s", group.name, name, fit_s)
    return fitted, detectors, isolators, timings, training, validation


def _time_predictions(group: Group, root: Path, fitted, detectors, isolators, validation,
                      timing_rows: int) -> dict:
    """Per-sample prediction times of the group's models, in process and as served from its
    bundles, over the first `timing_rows` rows of a validation pass."""
    rows = fitted.table(validation[0])[0][:timing_rows]
    prediction = {"detectors": {}, "isolators": {}, "timing_rows": timing_rows}
    for d, i in group.pairs:
        if d in prediction["detectors"] and i in prediction["isolators"]:
            continue
        served = bundles.load(group.bundle(root, d, i))
        if d not in prediction["detectors"]:
            prediction["detectors"][d] = {
                "in_process": _per_sample_ms(_step_timer(detectors[d]), rows),
                "served": _per_sample_ms(_step_timer(served.detector), rows)}
        if i not in prediction["isolators"]:
            prediction["isolators"][i] = {
                "in_process": _per_sample_ms(isolators[i].assess_one, rows),
                "served": _per_sample_ms(served.isolator.assess_one, rows)}
    return prediction


def train_group(group: Group, passes, root: Path, persistence: tuple, timing_rows: int) -> dict:
    """Fit and save one group's bundles (module docstring); returns its timings."""
    fitted, detectors, isolators, timings, training, validation = \
        _fit_group(group, passes, persistence)
    # each export (its ONNX conversion the costly part) made once for all its bundles
    detectors = {name: _export_once(m) for name, m in detectors.items()}
    isolators = {name: _export_once(m) for name, m in isolators.items()}
    for d, i in group.pairs:
        bundles.save(group.bundle(root, d, i), fitted, detectors[d], isolators[i],
                     training={"report": group.name, "features": list(group.features),
                               "scenarios": sorted({Path(p.scenario).stem for p in training}),
                               "seeds": sorted({p.seed for p in training}),
                               "samples_fitted": timings["samples"]},
                     validation={}, decision={"persistence": list(persistence)})
    if group.timed:
        timings["prediction"] = _time_predictions(group, root, fitted, detectors, isolators,
                                                  validation, timing_rows)
    (root / group.name / TIMINGS).write_text(json.dumps(timings, indent=1) + "\n")
    return timings


def retime_group(group: Group, passes, root: Path, persistence: tuple,
                 timing_rows: int) -> dict:
    """A trained group's run times measured again over `timing_rows` rows: its models fitted
    again in memory (the in-process times need the fitted objects, which are never saved),
    checked to be the saved ones by version, and timed; the bundles, and so the runs flown
    with them, stay as they are, and so do the saved training times (those of the models
    flown)."""
    fitted, detectors, isolators, _, _, validation = _fit_group(group, passes, persistence)
    for d, i in group.pairs:
        card = json.loads((group.bundle(root, d, i) / bundles.CARD).read_text())
        for kind, model in (("detector", detectors[d]), ("isolator", isolators[i])):
            if card[kind]["version"] != model.version:
                raise RuntimeError(f"{group.bundle(root, d, i)}: the {kind} fitted again is "
                                   f"version {model.version}, the saved one "
                                   f"{card[kind]['version']}: delete the report's cache/models")
    path = root / group.name / TIMINGS
    timings = json.loads(path.read_text())
    timings["prediction"] = _time_predictions(group, root, fitted, detectors, isolators,
                                              validation, timing_rows)
    path.write_text(json.dumps(timings, indent=1) + "\n")
    return timings


def train_groups(dataset_dir, groups, root, persistence=(3, 5), timing_rows: int = 1000,
                 progress=None) -> tuple[dict, float]:
    """Every group's bundles under `root` (trained where missing, timed again where their
    times were measured over other timing rows); ({group: timings}, the seconds spent timing
    trained groups again)."""
    root = Path(root)
    trained = {g.name: _done(g, root) for g in groups}
    timed = {g.name: trained[g.name] and (not g.timed or _saved_timing_rows(
        root / g.name / TIMINGS) == timing_rows) for g in groups}
    passes, retime_s = None, 0.0
    if not all(timed.values()):
        passes, read_s = _timed(lambda: read_dataset(dataset_dir))
        if all(trained.values()):  # read only to time again
            retime_s += read_s
    out = {}
    for group in groups:
        if not trained[group.name]:
            train_group(group, passes, root, persistence, timing_rows)
        elif not timed[group.name]:
            _, seconds = _timed(lambda: retime_group(group, passes, root, persistence,
                                                     timing_rows))
            retime_s += seconds
        out[group.name] = json.loads((root / group.name / TIMINGS).read_text())
        if group.timed:
            out[group.name]["prediction"] = _with_served_as(group, root,
                                                            out[group.name]["prediction"])
        if progress is not None:
            progress(group.name)
    return out, retime_s
