"""Isolators over the feature table (thesis chapter 9): which sensors to exclude and what kind
of anomaly it is.

Two outputs per sample:
* the sensors implicated, multi-label (several may be at once, or none): one binary classifier
  per sensor of fdir.telemetry.SENSORS, trained to say whether an active anomaly affects it;
* the anomaly kind, one multi-class classifier over the kinds of the training data and 'none'.
An output whose training labels never vary (a sensor no anomaly of the data affects, the star
tracker on a satellite that flies none) is that constant, with no classifier.

Families: `decision-tree`, `random-forest`, `svm` (the detectors' estimators, models/
detectors.py). Contract: `fit(X, sensors (n, 4) bool, kinds (n,) str, feature_names=None)`,
`predict(X) -> (sensors (n, 4) bool, kinds (n,) str)`, `score(X)` (n, 4) the per-sensor
probability (decision function for the SVM; the constant 0 or 1 where there is no classifier),
`predict_one(row) -> (sensors tuple, kind)`, `name`, `version`.
"""

from __future__ import annotations

import numpy as np

from fdir.telemetry import SENSORS

from .detectors import (DecisionTreeEstimator, Model, RandomForestEstimator, SVMEstimator,
                        PROBABILITY_DECIMALS, _matrix, subsample)
from .onnx_export import OnnxModel, to_onnx


class _Output:
    """One output: a fitted estimator, its onnxruntime session, or a constant class.
    A tree or forest decides by the largest probability given to PROBABILITY_DECIMALS (a tie
    going to the first class), an SVM by its own label."""

    def __init__(self, make, X, labels, decision: bool):
        values = np.unique(labels)
        self.decision = decision
        self.classes = [int(v) for v in values]
        self.constant = self.classes[0] if len(values) == 1 else None
        self.estimator = None if self.constant is not None else make().fit(X, labels)
        self.session = None

    @classmethod
    def loaded(cls, entry: dict, files: dict, decision: bool):
        out = cls.__new__(cls)
        out.decision = decision
        out.classes = list(entry["classes"])
        out.constant = entry.get("constant")
        out.estimator = None
        out.session = OnnxModel(files[entry["file"]]) if "file" in entry else None
        return out

    def _probabilities(self, X) -> np.ndarray:
        if self.session is not None:
            p = self.session.run(X)["probabilities"]
        else:
            p = self.estimator.predict_proba(X)
        return np.round(p.astype(float), PROBABILITY_DECIMALS)

    def assess(self, X) -> tuple[np.ndarray, np.ndarray]:
        """(labels, positive_score) from one run of the model: the labels as `labels` gives
        them, and for a binary output the probability (or decision function) of class 1."""
        if self.constant is not None:
            return (np.full(len(X), self.constant, dtype=np.int64),
                    np.full(len(X), float(self.constant)))
        if not self.decision:
            p = self._probabilities(X)
            labels = np.asarray(self.classes, np.int64)[p.argmax(axis=1)]
            return labels, p[:, 1]
        if self.session is not None:
            out = self.session.run(X)
            # a binary SVC without probabilities exports its decision function as [f, -f]
            return (out["label"].reshape(-1).astype(np.int64),
                    out["probabilities"][:, 0].astype(float))
        return self.estimator.predict(X).astype(np.int64), self.estimator.decision_function(X)

    def labels(self, X) -> np.ndarray:
        return self.assess(X)[0]

    def positive_score(self, X) -> np.ndarray:
        """Binary outputs: the probability (or decision function) of class 1."""
        return self.assess(X)[1]


class _Isolator(Model):
    decision = False  # the score is a probability
    max_samples = None  # rows to train on, for the SVM

    def _make(self):
        raise NotImplementedError

    def fit(self, X, sensors, kinds, feature_names=None):
        X = _matrix(X)
        sensors = np.asarray(sensors, bool)
        kinds = np.asarray(kinds).astype(str)
        if sensors.shape != (len(X), len(SENSORS)) or kinds.shape != (len(X),):
            raise ValueError(f"need sensors ({len(X)}, {len(SENSORS)}) and kinds ({len(X)},), "
                             f"got {sensors.shape} and {kinds.shape}")
        self.feature_names_ = self._columns(feature_names, X.shape[1])
        keep = subsample(sensors.any(axis=1) | (kinds != "none"), self.max_samples)
        # every class the data has stays in the subsample: a sensor's or a kind's whose rows
        # the spacing left out
        for labels in [*sensors.T, kinds]:
            for value in np.unique(labels):
                if not (labels[keep] == value).any():
                    keep = np.union1d(keep, np.flatnonzero(labels == value)[:50])
        X, sensors, kinds = X[keep], sensors[keep], kinds[keep]
        self.kinds_ = sorted(set(kinds) | {"none"})
        kind_index = np.array([self.kinds_.index(k) for k in kinds])
        self.sensor_outputs_ = [_Output(self._make, X, sensors[:, j].astype(int), self.decision)
                                for j in range(len(SENSORS))]
        self.kind_output_ = _Output(self._make, X, kind_index, self.decision)
        return self

    def _outputs(self):
        return [*self.sensor_outputs_, self.kind_output_]

    def _state(self):
        if not hasattr(self, "kinds_"):
            return None
        return {"kinds": self.kinds_, "features": self.feature_names_,
                "outputs": [(o.constant, o.estimator) for o in self._outputs()]}

    def score(self, X) -> np.ndarray:
        X = _matrix(X)
        return np.column_stack([o.positive_score(X)
                                for o in self.sensor_outputs_])

    def predict(self, X) -> tuple[np.ndarray, np.ndarray]:
        X = _matrix(X)
        sensors = np.column_stack([o.labels(X) for o in self.sensor_outputs_]).astype(bool)
        kinds = np.array(self.kinds_, dtype=object)[self.kind_output_.labels(X)].astype(str)
        return sensors, kinds

    def predict_one(self, row) -> tuple[tuple, str]:
        sensors, kinds = self.predict(np.asarray(row, float)[None, :])
        return tuple(s for s, on in zip(SENSORS, sensors[0]) if on), str(kinds[0])

    def assess(self, X) -> tuple[np.ndarray, np.ndarray]:
        """(scores (n, 4) as `score`, implicated (n, 4) bool as `predict`'s sensors), each
        sensor output's model run once."""
        X = _matrix(X)
        assessed = [o.assess(X) for o in self.sensor_outputs_]
        return (np.column_stack([score for _, score in assessed]),
                np.column_stack([labels for labels, _ in assessed]).astype(bool))

    def assess_one(self, row) -> tuple[np.ndarray, tuple, str]:
        """One row's per-sensor scores (as `score`), implicated sensors and kind (as
        `predict_one`), each output's model run once."""
        X = np.asarray(row, float)[None, :]
        scores, implicated = self.assess(X)
        kind = self.kinds_[int(self.kind_output_.labels(X)[0])]
        return scores[0], tuple(s for s, on in zip(SENSORS, implicated[0]) if on), str(kind)

    def export(self) -> tuple[dict, dict]:
        """(JSON-able state, files {name: bytes}) with one ONNX file per classifier."""
        files, outputs = {}, []
        for label, output in zip([*SENSORS, "kind"], self._outputs()):
            entry = {"output": label, "classes": output.classes}
            if output.constant is None:
                entry["file"] = f"isolator.{label}.onnx"
                files[entry["file"]] = to_onnx(output.estimator, len(self.feature_names_))
            else:
                entry["constant"] = output.constant
            outputs.append(entry)
        return ({"params": self.get_params(), "feature_names": self.feature_names_,
                 "kinds": self.kinds_, "outputs": outputs,
                 "state_digest": self.state_digest()}, files)

    @classmethod
    def load(cls, state: dict, files: dict):
        model = cls.from_params(state["params"])
        model.feature_names_ = list(state["feature_names"])
        model.kinds_ = list(state["kinds"])
        outputs = [_Output.loaded(o, files, model.decision) for o in state["outputs"]]
        if [o["output"] for o in state["outputs"]] != [*SENSORS, "kind"]:
            raise ValueError(f"isolator outputs must be {', '.join([*SENSORS, 'kind'])}")
        for o in outputs:
            if o.session is not None and o.session.n_features != len(model.feature_names_):
                raise ValueError(f"an isolator ONNX file takes {o.session.n_features} features, "
                                 f"the card names {len(model.feature_names_)}")
        model.sensor_outputs_, model.kind_output_ = outputs[:-1], outputs[-1]
        model._loaded_digest = state["state_digest"]
        return model


class DecisionTreeIsolator(DecisionTreeEstimator, _Isolator):
    pass


class RandomForestIsolator(RandomForestEstimator, _Isolator):
    pass


class SVMIsolator(SVMEstimator, _Isolator):
    """The per-sensor score is the decision function."""

    decision = True


ISOLATORS = {cls.name: cls for cls in (DecisionTreeIsolator, RandomForestIsolator, SVMIsolator)}
"""Every isolator over the feature table, by name."""
