"""The contract every detector and isolator of models/detectors.py and models/isolators.py
meets, as importable checks (tests/test_models.py runs them over every model).

`check_detector` and `check_isolator` fit the model they are given and assert: finite scores
and decisions of the right shape; one sample at a time equals the batch; two fits with the
same parameters (random_state included) give the same version and outputs; changing a
hyper-parameter changes the version; the export (JSON state and files) loads back as a model
with the same version whose outputs equal the original's, labels exactly and scores to
float32 precision. They return the fitted model.
"""

from __future__ import annotations

import json

import numpy as np

from fdir.telemetry import SENSORS

_SCORE_TOLERANCE = 1e-5  # ONNX tree and SVM operators compute in float32
_ONE_BY_ONE = 120  # rows compared one by one with the batch (per-row calls are slow)


def _changed(model):
    """A copy with its first numeric hyper-parameter changed."""
    params = model.get_params()
    for key, value in params.items():
        if isinstance(value, bool) or value is None:
            continue
        if isinstance(value, int):
            return type(model)(**{**params, key: value + 1}), key
        if isinstance(value, float):
            return type(model)(**{**params, key: value * 0.9 if 0 < value < 1 else value * 1.1}), key
    raise AssertionError(f"{model.name} has no numeric hyper-parameter to change")


def _round_trip(model):
    state, files = model.export()
    state = json.loads(json.dumps(state))
    for name, data in files.items():
        assert isinstance(data, bytes) and data, f"{name}: empty export"
        assert not data.startswith(b"\x80"), f"{name} looks like a pickle"
    return type(model).load(state, files)


def check_detector(model, X_nominal, X_anomalous, y, feature_names=None):
    """Fit `model` on the nominal rows (label 0) and the anomalous pass's rows (labels y) and
    assert the detector contract."""
    X = np.vstack([X_nominal, X_anomalous])
    labels = np.concatenate([np.zeros(len(X_nominal), bool), np.asarray(y, bool)])
    before = model.version
    assert isinstance(before, str) and before, "version must be a non-empty string"
    assert model.fit(X, labels, feature_names=feature_names) is model, "fit must return self"
    assert model.version != before, "the fitted state must enter the version"

    model.reset()
    scores = model.score(X)
    model.reset()
    decisions = model.predict(X)
    assert scores.shape == (len(X),) and np.isfinite(scores).all(), "scores: (n,) finite"
    assert decisions.shape == (len(X),) and decisions.dtype == bool, "predict: (n,) bool"
    if not model.stateful:  # a stateful rule may decide on more than this sample's score
        assert np.array_equal(decisions, scores > model.threshold_), \
            "predict must be score > threshold_"

    rows = X_anomalous[:_ONE_BY_ONE] if model.stateful else X[:: max(1, len(X) // _ONE_BY_ONE)]
    model.reset()
    batch = model.score(rows)
    model.reset()
    batch_decisions = model.predict(rows)
    model.reset()
    verdicts = [model.step(row) for row in rows]
    assert np.array_equal([v.score for v in verdicts], batch), "step scores differ from score"
    assert [v.anomalous for v in verdicts] == list(batch_decisions), "step decisions differ"
    assert all(set(v.implicated) <= set(SENSORS) for v in verdicts)
    model.reset()
    assert np.array_equal([model.score_one(row) for row in rows], batch)
    if not model.stateful:
        assert [model.predict_one(row) for row in rows] == list(batch_decisions)
        assert all(model.implicated(row) == v.implicated for row, v in zip(rows, verdicts))

    twin = type(model)(**model.get_params()).fit(X, labels, feature_names=feature_names)
    twin.reset()
    assert twin.version == model.version, "same parameters and data must give the same version"
    assert np.array_equal(twin.score(X), scores), "fitting must be deterministic"
    other, key = _changed(model)
    other.fit(X, labels, feature_names=feature_names)
    assert other.version != model.version, f"changing {key} must change the version"

    loaded = _round_trip(model)
    assert loaded.version == model.version, "the export must load as the same version"
    loaded.reset()
    again = loaded.score(X)
    loaded.reset()
    again_decisions = loaded.predict(X)
    np.testing.assert_allclose(again, scores, rtol=_SCORE_TOLERANCE, atol=_SCORE_TOLERANCE)
    clear = np.abs(scores - model.threshold_) > 10 * _SCORE_TOLERANCE * (1 + abs(model.threshold_))
    assert np.array_equal(again_decisions[clear], decisions[clear]), \
        "the exported model must decide as the original"
    return model


def check_isolator(model, X, sensors, kinds, feature_names=None):
    """Fit `model` on (X, sensors (n, 4) bool, kinds (n,) str) and assert the isolator
    contract."""
    before = model.version
    assert model.fit(X, sensors, kinds, feature_names=feature_names) is model
    assert model.version != before, "the fitted state must enter the version"
    predicted, predicted_kinds = model.predict(X)
    scores = model.score(X)
    assert predicted.shape == (len(X), len(SENSORS)) and predicted.dtype == bool
    assert predicted_kinds.shape == (len(X),) and set(predicted_kinds) <= set(model.kinds_)
    assert scores.shape == (len(X), len(SENSORS)) and np.isfinite(scores).all()

    rows = np.arange(0, len(X), max(1, len(X) // _ONE_BY_ONE))
    for i in rows:
        implicated, kind = model.predict_one(X[i])
        assert implicated == tuple(s for s, on in zip(SENSORS, predicted[i]) if on)
        assert kind == predicted_kinds[i]
        one_scores, one_implicated, one_kind = model.assess_one(X[i])
        assert np.array_equal(one_scores, scores[i]), "assess_one scores as score does"
        assert (one_implicated, one_kind) == (implicated, kind), "... and names as predict_one"

    twin = type(model)(**model.get_params()).fit(X, sensors, kinds, feature_names=feature_names)
    assert twin.version == model.version, "same parameters and data must give the same version"
    assert np.array_equal(twin.score(X), scores) and np.array_equal(twin.predict(X)[0], predicted)
    other, key = _changed(model)
    other.fit(X, sensors, kinds, feature_names=feature_names)
    assert other.version != model.version, f"changing {key} must change the version"

    loaded = _round_trip(model)
    assert loaded.version == model.version, "the export must load as the same version"
    again, again_kinds = loaded.predict(X)
    assert np.array_equal(again, predicted), "the exported isolator must implicate as the original"
    assert np.array_equal(again_kinds, predicted_kinds), "... and name the same kinds"
    np.testing.assert_allclose(loaded.score(X), scores, rtol=_SCORE_TOLERANCE,
                               atol=_SCORE_TOLERANCE)
    loaded_scores = loaded.score(X)
    for i in rows:  # the served path: one run of each exported output
        one_scores, one_implicated, one_kind = loaded.assess_one(X[i])
        assert np.array_equal(one_scores, loaded_scores[i])
        assert (one_implicated, one_kind) == loaded.predict_one(X[i])
    return model
