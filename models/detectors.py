"""Detectors over the feature table (models/features.py), behind one contract.

Conventions are scikit-learn's: hyper-parameters are the `__init__` keywords (`get_params`),
`fit(X, y=None, feature_names=None)` learns, and then
* `score(X)` (n,) float, larger is more anomalous, and `predict(X)` (n,) bool;
* `step(row)` one sample's `Verdict` (score, anomalous, the sensors implicated), with
  `score_one`, `predict_one` and `implicated` its parts;
* `name` says the family, `version` is a short hash of the canonical JSON of the
  hyper-parameters and of a digest of the fitted state, so two models share a version only if
  they compute the same thing.
A stateful detector (the chi-square baseline) treats X as one stream: `reset` starts it afresh,
each `step` consumes one sample, and `implicated(row)` names the sensors of the last sample
stepped, which must be `row`.

Families (thesis chapter 8):
* supervised, trained on nominal and anomalous samples (thesis 8.1): `decision-tree` (CART,
  Gini index, eq 8.2), `random-forest` (bootstrap-aggregated CART trees voting, algorithms
  8.3-8.4; scikit-learn averages the trees' probabilities), `svm` (a support vector machine on
  standardised features with an RBF kernel by default, eq 8.3-8.10, the features' heavy tails
  first compressed by a signed logarithm, models/signed_log.py; its score is the signed
  distance function w^T phi(x) + b);
* unsupervised, trained on nominal samples only (a y given to `fit` selects its zeros; thesis
  8.2): `isolation-forest` (Liu, Ting & Zhou 2008; the score is s(x, n) = 2^(-E(h(x))/c(n)),
  eq 8.11-8.13), `extended-isolation-forest` (Hariri, Kind & Brunner 2021, isotree with
  ndim >= 2 hyperplane slopes), both anomalous above s = 1/2 by default (Liu et al.: s near
  1 is anomalous, well below 1/2 normal) or, with threshold None, above a quantile of their
  nominal training scores (the nominal steps hold the EKF's start-up and eclipse transients,
  so a high quantile misses most anomalies), and `lof` (the feature's LOF against the
  thesis's threshold 2);
* `innovation-chi2`: the chi-square baseline (models/baseline.py) fed the table's NIS
  columns, the one detector here that names the sensors it implicates.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fdir.telemetry import SENSORS

from .baseline import InnovationChiSquare
from .features import lof_column
from .isolation_trees import IsolationTrees
from .onnx_export import OnnxModel, to_onnx
from .scoring import runs


@dataclass(frozen=True)
class Verdict:
    """One sample's detection: its score, whether it is anomalous, the sensors implicated."""

    score: float
    anomalous: bool
    implicated: tuple = ()


def _digest_update(h, obj) -> None:
    """Feed a canonical byte form of a fitted object into the hash."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            _digest_update(h, obj.tolist())
        else:
            h.update(str((obj.dtype.str, obj.shape)).encode())
            h.update(np.ascontiguousarray(obj).tobytes())
    elif isinstance(obj, dict):
        for key in sorted(obj, key=str):
            h.update(str(key).encode())
            _digest_update(h, obj[key])
    elif isinstance(obj, (list, tuple)):
        h.update(f"[{len(obj)}".encode())
        for item in obj:
            _digest_update(h, item)
    elif hasattr(obj, "get_params") and hasattr(obj, "fit"):  # a scikit-learn estimator
        h.update(type(obj).__name__.encode())
        _digest_update(h, {k: v for k, v in vars(obj).items()
                           if k.endswith("_") and not k.startswith("_")})
        _digest_update(h, [s for _, s in getattr(obj, "steps", [])])
    elif type(obj).__name__ == "Tree":  # scikit-learn's compiled tree: its node arrays
        _digest_update(h, obj.__getstate__())
    else:
        h.update(repr(obj).encode())


def digest(obj) -> str:
    h = hashlib.sha256()
    _digest_update(h, obj)
    return h.hexdigest()


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


class Model:
    """Hyper-parameters, name and version shared by detectors and isolators."""

    name = "model"
    legacy_params: dict = {}
    """Parameters added after models were first exported, at the value those models had: a
    card without one loads at that value, and a model at that value keeps the version it had
    before the parameter existed."""

    def get_params(self) -> dict:
        keys = [p for p in inspect.signature(type(self).__init__).parameters if p != "self"]
        return {k: getattr(self, k) for k in keys}

    @classmethod
    def from_params(cls, params: dict):
        """The model of an exported card's parameters."""
        return cls(**{**cls.legacy_params, **params})

    def _state(self):
        """What the fitted model computes from (None before `fit`)."""
        return None

    def state_digest(self) -> str | None:
        """sha256 of the fitted state; a model loaded from an export keeps the exporter's."""
        loaded = getattr(self, "_loaded_digest", None)
        if loaded is not None:
            return loaded
        state = self._state()
        return None if state is None else digest(state)

    @property
    def version(self) -> str:
        params = {k: v for k, v in self.get_params().items()
                  if k not in self.legacy_params or v != self.legacy_params[k]}
        text = canonical_json({"name": self.name, "params": params,
                               "state": self.state_digest()})
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def _columns(self, feature_names, n_features):
        names = list(feature_names) if feature_names is not None else \
            [f"x{i}" for i in range(n_features)]
        if len(names) != n_features:
            raise ValueError(f"{len(names)} feature names for {n_features} columns")
        return names


def _matrix(X) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"X must be 2-D (samples x features), got shape {X.shape}")
    if not np.isfinite(X).all():
        raise ValueError("X has NaN or infinite entries")
    return X


class Detector(Model):
    stateful = False
    supervised = False

    def fit(self, X, y=None, feature_names=None):
        raise NotImplementedError

    def score(self, X) -> np.ndarray:
        raise NotImplementedError

    def predict(self, X) -> np.ndarray:
        return self.score(X) > self.threshold_

    def reset(self):
        """Start a new stream (stateless detectors have nothing to forget)."""

    def step(self, row) -> Verdict:
        score = float(self.score(np.asarray(row, float)[None, :])[0])
        return Verdict(score, bool(score > self.threshold_), ())

    def score_one(self, row) -> float:
        return self.step(row).score

    def predict_one(self, row) -> bool:
        return self.step(row).anomalous

    def implicated(self, row) -> tuple:
        return self.step(row).implicated


# --- scikit-learn detectors, exported to and served from ONNX ----------------------------------

class _SklearnDetector(Detector):
    """A scikit-learn estimator or, loaded from an export, its onnxruntime session (`load`);
    `score` uses whichever it has."""

    estimator_ = None
    session_ = None

    def _make(self):
        raise NotImplementedError

    def _sklearn_scores(self, X) -> np.ndarray:
        raise NotImplementedError

    def _onnx_scores(self, outputs: dict) -> np.ndarray:
        raise NotImplementedError

    def _fit_rows(self, X, y):
        return X, y

    def _state(self):
        if self.estimator_ is None:
            return None
        return self.estimator_, {"threshold": self.threshold_, "features": self.feature_names_}

    def fit(self, X, y=None, feature_names=None):
        X = _matrix(X)
        self.feature_names_ = self._columns(feature_names, X.shape[1])
        X_fit, y_fit = self._fit_rows(X, y)
        self.estimator_ = self._make()
        if y_fit is None:
            self.estimator_.fit(X_fit)
        else:
            self.estimator_.fit(X_fit, y_fit)
        self.session_ = None
        self._set_threshold(X_fit, y_fit)
        return self

    def _set_threshold(self, X_fit, y_fit):
        self.threshold_ = 0.5

    def score(self, X) -> np.ndarray:
        X = _matrix(X)
        if self.session_ is not None:
            return np.asarray(self._onnx_scores(self.session_.run(X)), float).reshape(-1)
        return np.asarray(self._sklearn_scores(X), float).reshape(-1)

    def to_onnx(self) -> bytes:
        return to_onnx(self.estimator_, len(self.feature_names_))

    def export(self) -> tuple[dict, dict]:
        """(JSON-able state, files {name: bytes}); `load` inverts."""
        return ({"params": self.get_params(), "threshold": self.threshold_,
                 "feature_names": self.feature_names_, "state_digest": self.state_digest()},
                {"detector.onnx": self.to_onnx()})

    @classmethod
    def load(cls, state: dict, files: dict):
        model = cls.from_params(state["params"])
        model.feature_names_ = list(state["feature_names"])
        model.threshold_ = float(state["threshold"])
        model.session_ = OnnxModel(files["detector.onnx"])
        if model.session_.n_features != len(model.feature_names_):
            raise ValueError(f"detector.onnx takes {model.session_.n_features} features, the "
                             f"card names {len(model.feature_names_)}")
        model._loaded_digest = state["state_digest"]
        return model


def _supervised_rows(X, y):
    if y is None:
        raise ValueError("a supervised detector needs labels y")
    y = np.asarray(y).astype(int).reshape(-1)
    if len(y) != len(X):
        raise ValueError(f"{len(y)} labels for {len(X)} samples")
    if len(np.unique(y)) != 2:
        raise ValueError("a supervised detector needs both nominal and anomalous samples")
    return y


def _spaced(n: int, limit: int | None) -> np.ndarray:
    """At most `limit` indices evenly spaced through range(n) (deterministic subsampling)."""
    if limit is None or n <= limit:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, limit).round().astype(int))


ONSET_ROWS = 10
"""Rows of every anomaly's start a subsampled fit keeps (`subsample`)."""


def subsample(anomalous, limit: int | None) -> np.ndarray:
    """The rows a model fitted on at most about `limit` rows learns from: `limit` evenly spaced
    ones and the first ONSET_ROWS of every run of anomalous rows. In the loop a model decides
    at an anomaly's start, before the estimator stops trusting the sensor; the training
    passes are flown with the oracle a few steps late, so they hold only those few steps of
    each start, and evenly spaced rows (one in 15 to 60 for the SVMs on the report's
    training set) all but drop them: the SVM isolator then implicated the sun sensor on 5 %
    of a held-out reflection pass's first 5 steps of each event, 100 % with them kept.
    The rows are a table of passes laid end to end: a pass that starts anomalous right after
    one that ended anomalous continues its run and keeps no start of its own."""
    anomalous = np.asarray(anomalous, bool)
    if anomalous.ndim != 1:
        raise ValueError(f"one flag a row, got an array of shape {anomalous.shape}")
    keep = _spaced(len(anomalous), limit)
    if len(keep) == len(anomalous):
        return keep
    onsets = [np.arange(start, min(start + ONSET_ROWS, end)) for start, end in
              zip(*runs(anomalous))]
    return np.union1d(keep, np.concatenate([keep[:0], *onsets]))


PROBABILITY_DECIMALS = 6
"""Probabilities are given to 1e-6, which float64 scikit-learn and float32 ONNX agree on, so
that a tie (exactly 1/2, frequent in small leaves with balanced class weights) decides alike."""


class _ProbabilityDetector(_SklearnDetector):
    """Score: the probability of the anomalous class (PROBABILITY_DECIMALS); anomalous above
    1/2."""

    supervised = True

    def _fit_rows(self, X, y):
        return X, _supervised_rows(X, y)

    def _sklearn_scores(self, X):
        return np.round(self.estimator_.predict_proba(X)[:, 1], PROBABILITY_DECIMALS)

    def _onnx_scores(self, outputs):
        return np.round(outputs["probabilities"][:, 1].astype(float), PROBABILITY_DECIMALS)


class DecisionTreeEstimator:
    """CART with the Gini index (thesis 8.1.1); the leaves' class shares are the scores."""

    name = "decision-tree"

    def __init__(self, max_depth: int | None = 12, min_samples_leaf: int = 5,
                 class_weight: str | None = "balanced", random_state: int = 0):
        self.max_depth = max_depth
        self.min_samples_leaf = min_samples_leaf
        self.class_weight = class_weight
        self.random_state = random_state

    def _make(self):
        from sklearn.tree import DecisionTreeClassifier

        return DecisionTreeClassifier(max_depth=self.max_depth,
                                      min_samples_leaf=self.min_samples_leaf,
                                      class_weight=self.class_weight,
                                      random_state=self.random_state)


class RandomForestEstimator:
    """Bootstrap-aggregated CART trees (thesis 8.1.3); the trees' mean class shares. Each tree
    learns from a bootstrap of `bootstrap_fraction` of the rows (None: as many as there are,
    Breiman's forest): a pass's 1 Hz rows repeat each other, and a quarter of them fits a
    forest three times sooner with the same validation accuracy (docs/performance.md)."""

    name = "random-forest"
    legacy_params = {"bootstrap_fraction": None}

    def __init__(self, n_estimators: int = 50, max_depth: int | None = 12,
                 min_samples_leaf: int = 2, class_weight: str | None = "balanced",
                 random_state: int = 0, bootstrap_fraction: float | None = 0.25):
        if bootstrap_fraction is not None and not 0.0 < bootstrap_fraction <= 1.0:
            raise ValueError(f"bootstrap_fraction must be in (0, 1], got {bootstrap_fraction}")
        self.n_estimators = n_estimators
        self.max_depth = max_depth
        self.min_samples_leaf = min_samples_leaf
        self.class_weight = class_weight
        self.random_state = random_state
        self.bootstrap_fraction = bootstrap_fraction

    def _make(self):
        from sklearn.ensemble import RandomForestClassifier

        return RandomForestClassifier(n_estimators=self.n_estimators, max_depth=self.max_depth,
                                      min_samples_leaf=self.min_samples_leaf,
                                      class_weight=self.class_weight,
                                      # the trees are seeded before they are dealt out: the
                                      # forest is the same on any number of threads
                                      random_state=self.random_state, n_jobs=-1,
                                      max_samples=self.bootstrap_fraction)


class SVMEstimator:
    """A support vector machine on standardised features (thesis 8.1.5), trained on
    `max_samples` rows evenly spaced through the data and every anomaly's first ONSET_ROWS
    rows (`subsample`), since fitting a kernel SVM costs the square of the rows."""

    name = "svm"
    legacy_params = {"compress": None}
    COMPRESSIONS = (None, "signed-log")

    def __init__(self, C: float = 10.0, kernel: str = "rbf", gamma: str | float = "scale",
                 class_weight: str | None = "balanced", max_samples: int | None = 3000,
                 compress: str | None = "signed-log"):
        if compress not in self.COMPRESSIONS:
            raise ValueError(f"compress {compress!r}: choose from {self.COMPRESSIONS}")
        self.C = C
        self.kernel = kernel
        self.gamma = gamma
        self.class_weight = class_weight
        self.max_samples = max_samples
        self.compress = compress

    def _make(self):
        from sklearn.pipeline import Pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVC

        from .signed_log import SignedLog

        # the features' heavy tails compressed first (models/signed_log.py says why)
        steps = [("compress", SignedLog())] if self.compress == "signed-log" else []
        return Pipeline([*steps, ("scale", StandardScaler()),
                         ("svc", SVC(C=self.C, kernel=self.kernel, gamma=self.gamma,
                                     class_weight=self.class_weight))])


class DecisionTreeDetector(DecisionTreeEstimator, _ProbabilityDetector):
    pass


class RandomForestDetector(RandomForestEstimator, _ProbabilityDetector):
    pass


class SVMDetector(SVMEstimator, _SklearnDetector):
    """Score: the SVM's decision function; anomalous above 0. Trained on up to 12 000 evenly
    spaced rows (the isolator's SVM on 3 000) and every anomaly's first rows (`subsample`):
    on the report's training set (8 scenarios, seeds 1-2 of 2 orbits trained, seed 3
    validated), 3 000 spaced rows, one in 60, gave a validation event-wise F0.5 of 0.63 once
    calibrated and 12 000 rows 0.85, at about three times the prediction cost (1 677 support
    vectors against 516). Its calibrated threshold stays below `far_score`."""

    supervised = True

    def __init__(self, C: float = 10.0, kernel: str = "rbf", gamma: str | float = "scale",
                 class_weight: str | None = "balanced", max_samples: int | None = 12000,
                 compress: str | None = "signed-log"):
        super().__init__(C=C, kernel=kernel, gamma=gamma, class_weight=class_weight,
                         max_samples=max_samples, compress=compress)

    def _fit_rows(self, X, y):
        y = _supervised_rows(X, y)
        keep = subsample(y == 1, self.max_samples)
        return X[keep], y[keep]

    def _set_threshold(self, X_fit, y_fit):
        self.threshold_ = 0.0

    def far_score(self) -> float:
        """The score of a sample beyond every support vector's reach: there each RBF kernel
        term exp(-gamma |x - x_i|^2) is 0 and the decision function is its intercept
        (thesis eq 8.10). Readings unlike anything trained on, such as a sun sensor blinded
        by a reflection while the estimate has already been pulled away, score this, so a
        threshold at or above it cannot alarm on them (`service/train.py` `calibrate`).
        Infinite for another kernel, whose decision function does not level off; only the
        fitted SVM (in process) has it, not one loaded from a bundle."""
        if self.kernel != "rbf":
            return math.inf
        if getattr(self, "estimator_", None) is None:
            raise ValueError("far_score needs the SVM as fitted, not one loaded from a bundle")
        return float(self.estimator_[-1].intercept_[0])

    def _sklearn_scores(self, X):
        return self.estimator_.decision_function(X)

    def _onnx_scores(self, outputs):
        # skl2onnx's binary SVC without probabilities gives (n, 2) scores [f, -f]
        return outputs["probabilities"][:, 0]


class _Unsupervised:
    """Trained on the nominal rows; anomalous above `threshold`, or, when it is None, above
    the `nominal_quantile` of the training scores."""

    def _nominal_rows(self, X, y):
        if y is None:
            return X
        y = np.asarray(y).astype(bool).reshape(-1)
        if len(y) != len(X):
            raise ValueError(f"{len(y)} labels for {len(X)} samples")
        if y.all():
            raise ValueError("no nominal samples to train on")
        return X[~y]

    def _quantile_threshold(self, scores):
        if self.threshold is not None:
            return float(self.threshold)
        return float(np.quantile(scores, self.nominal_quantile))


class IsolationForestDetector(_Unsupervised, _SklearnDetector):
    name = "isolation-forest"

    def __init__(self, n_estimators: int = 100, max_samples: int | str = 256,
                 threshold: float | None = 0.5, nominal_quantile: float = 0.99,
                 random_state: int = 0):
        self.n_estimators = n_estimators
        self.max_samples = max_samples
        self.threshold = threshold
        self.nominal_quantile = nominal_quantile
        self.random_state = random_state

    def _make(self):
        from sklearn.ensemble import IsolationForest

        return IsolationForest(n_estimators=self.n_estimators, max_samples=self.max_samples,
                               random_state=self.random_state, n_jobs=1)

    def _fit_rows(self, X, y):
        return self._nominal_rows(X, y), None

    def _set_threshold(self, X_fit, y_fit):
        self.threshold_ = self._quantile_threshold(self._sklearn_scores(X_fit))

    trees_ = None  # loaded from detector.trees.npz, which bundles since 2026-12-15 have

    def _sklearn_scores(self, X):
        return -self.estimator_.score_samples(X)

    def _onnx_scores(self, outputs):
        # the converter's scores are decision_function = score_samples - offset_
        return -(outputs["scores"].reshape(-1).astype(float) + self._offset)

    def score(self, X) -> np.ndarray:
        """Loaded, through its trees as arrays (models/isolation_trees.py: scikit-learn's
        scores, in microseconds a row where onnxruntime took milliseconds); the ONNX file
        stays in the bundle for other runtimes, and serves a bundle made before."""
        if self.trees_ is not None and self.session_ is not None:  # loaded, not fitted since
            return self.trees_.score(_matrix(X))
        return super().score(X)

    def export(self):
        state, files = super().export()
        state["offset"] = float(self.estimator_.offset_)
        files["detector.trees.npz"] = IsolationTrees.of(self.estimator_).to_npz()
        return state, files

    @property
    def _offset(self):
        return self.estimator_.offset_ if self.estimator_ is not None else self._loaded_offset

    @classmethod
    def load(cls, state, files):
        model = super().load(state, files)
        model._loaded_offset = float(state["offset"])
        if "detector.trees.npz" in files:
            model.trees_ = IsolationTrees.from_npz(files["detector.trees.npz"])
        return model


# --- extended isolation forest (isotree) ----------------------------------------------------

class ExtendedIsolationForestDetector(_Unsupervised, Detector):
    """Slices along random hyperplanes of `ndim` >= 2 features (isotree); score: isotree's
    standardised outlier score, the same s(x, n) as the isolation forest's."""

    name = "extended-isolation-forest"
    PARALLEL_ROWS = 4096

    def __init__(self, ntrees: int = 100, ndim: int = 2, sample_size: int = 256,
                 threshold: float | None = 0.5, nominal_quantile: float = 0.99,
                 random_state: int = 0):
        self.ntrees = ntrees
        self.ndim = ndim
        self.sample_size = sample_size
        self.threshold = threshold
        self.nominal_quantile = nominal_quantile
        self.random_state = random_state

    model_ = None

    def fit(self, X, y=None, feature_names=None):
        from isotree import IsolationForest

        if self.ndim < 2:
            raise ValueError("the extended isolation forest needs ndim >= 2")
        X = _matrix(X)
        self.feature_names_ = self._columns(feature_names, X.shape[1])
        X_fit = self._nominal_rows(X, y)
        self.model_ = IsolationForest(ntrees=self.ntrees, ndim=min(self.ndim, X.shape[1]),
                                      sample_size=min(self.sample_size, len(X_fit)),
                                      random_seed=self.random_state, nthreads=1,
                                      missing_action="fail")
        self.model_.fit(X_fit)
        self.threshold_ = self._quantile_threshold(self.score(X_fit))
        return self

    def score(self, X):
        """isotree's standardised depth score (Hariri et al. 2021) of every row; a table of
        PARALLEL_ROWS rows or more is scored on every core (each row's score is the same on
        any number of threads), a row or a few on one, beside the other processes."""
        X = _matrix(X)
        if len(X) < self.PARALLEL_ROWS:
            return np.asarray(self.model_.predict(X, output="score"), float)
        self.model_.nthreads = os.cpu_count() or 1
        try:
            return np.asarray(self.model_.predict(X, output="score"), float)
        finally:
            self.model_.nthreads = 1

    def _serialized(self) -> bytes:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "model.isotree"
            self.model_.export_model(str(path), add_metada_file=False)
            return path.read_bytes()

    def _state(self):
        if self.model_ is None:
            return None
        return {"model": self._serialized(), "threshold": self.threshold_,
                "features": self.feature_names_}

    def export(self):
        return ({"params": self.get_params(), "threshold": self.threshold_,
                 "feature_names": self.feature_names_, "state_digest": self.state_digest()},
                {"detector.isotree": self._serialized()})

    @classmethod
    def load(cls, state, files):
        from isotree import IsolationForest

        model = cls.from_params(state["params"])
        model.feature_names_ = list(state["feature_names"])
        model.threshold_ = float(state["threshold"])
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "model.isotree"
            path.write_bytes(files["detector.isotree"])
            model.model_ = IsolationForest.import_model(str(path))
        model.model_.nthreads = 1
        return model


# --- the LOF feature against a threshold ---------------------------------------------------------

class LOFDetector(Detector):
    """The table's `column` (the rolling LOF feature; None: `lof`, against the reference,
    where the table has it, else `lof_window`) against `threshold`, the thesis's 2 when LOF
    is used alone (6.1)."""

    name = "lof"

    def __init__(self, threshold: float = 2.0, column: str | None = None):
        self.threshold = threshold
        self.column = column

    def fit(self, X, y=None, feature_names=None):
        X = _matrix(X)
        self.feature_names_ = self._columns(feature_names, X.shape[1])
        column = self.column or lof_column(self.feature_names_)
        if column not in self.feature_names_:
            wanted = repr(column) if self.column else "'lof' or 'lof_window'"
            raise ValueError(f"the LOF detector needs the feature column {wanted} "
                             f"(features: {', '.join(self.feature_names_)})")
        self.index_ = self.feature_names_.index(column)
        self.threshold_ = float(self.threshold)
        return self

    def _state(self):
        return getattr(self, "feature_names_", None)

    def score(self, X):
        return _matrix(X)[:, self.index_].copy()

    def export(self):
        return {"params": self.get_params(), "feature_names": self.feature_names_}, {}

    @classmethod
    def load(cls, state, files):
        return cls.from_params(state["params"]).fit(
            np.zeros((0, len(state["feature_names"]))), feature_names=state["feature_names"])


# --- the chi-square baseline on the table's NIS columns ----------------------------------------------

_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class ChiSquareDetector(Detector):
    """models/baseline.py's test, sample by sample in stream order over the `nis_<sensor>` and
    `has_<sensor>` columns (a residual (sqrt(NIS), 0, 0) with unit covariance has that NIS).
    Score: the largest NIS over the chi-square threshold; anomalous where some sensor's test
    fails, and those sensors are implicated."""

    name = "innovation-chi2"
    stateful = True

    def __init__(self, probability: float = 0.99999, k: int = 5, n: int = 10,
                 gross_factor: float = 10.0, window: int = 30,
                 window_probability: float = 0.999999999):
        self.probability = probability
        self.k = k
        self.n = n
        self.gross_factor = gross_factor
        self.window = window
        self.window_probability = window_probability

    def fit(self, X, y=None, feature_names=None):
        X = _matrix(X)
        self.feature_names_ = self._columns(feature_names, X.shape[1])
        missing = [c for s in SENSORS for c in (f"nis_{s}", f"has_{s}")
                   if c not in self.feature_names_]
        if missing:
            raise ValueError(f"the chi-square detector needs the nis features "
                             f"(missing columns: {', '.join(missing)})")
        self.nis_index_ = [self.feature_names_.index(f"nis_{s}") for s in SENSORS]
        self.has_index_ = [self.feature_names_.index(f"has_{s}") for s in SENSORS]
        self.reset()
        return self

    def _state(self):
        return getattr(self, "feature_names_", None)

    def reset(self):
        self.baseline_ = InnovationChiSquare(**self.get_params())
        self.threshold_ = 1.0
        self._last = Verdict(0.0, False, ())

    def step(self, row) -> Verdict:
        row = np.asarray(row, float)
        innovations = {}
        for sensor, i, j in zip(SENSORS, self.nis_index_, self.has_index_):
            if row[j] > 0.5:
                innovations[sensor] = {"valid": True, "applied": True,
                                       "residual": (float(np.sqrt(row[i])), 0.0, 0.0),
                                       "covariance": _IDENTITY}
        decision = self.baseline_.update({"innovations": innovations})
        score = max(decision.statistic.values(), default=0.0) / decision.threshold
        self._last = Verdict(float(score), bool(decision.failing),
                             tuple(s for s in SENSORS if s in decision.failing))
        return self._last

    def implicated(self, row) -> tuple:
        return self._last.implicated

    def score(self, X):
        self.reset()
        return np.array([self.step(row).score for row in _matrix(X)])

    def predict(self, X):
        self.reset()
        return np.array([self.step(row).anomalous for row in _matrix(X)], dtype=bool)

    def export(self):
        return {"params": self.get_params(), "feature_names": self.feature_names_}, {}

    @classmethod
    def load(cls, state, files):
        return cls.from_params(state["params"]).fit(
            np.zeros((0, len(state["feature_names"]))), feature_names=state["feature_names"])


DETECTORS = {cls.name: cls for cls in (
    DecisionTreeDetector, RandomForestDetector, SVMDetector, IsolationForestDetector,
    ExtendedIsolationForestDetector, LOFDetector, ChiSquareDetector)}
"""Every detector over the feature table, by name."""
