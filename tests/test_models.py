"""Feature table, detectors, isolators, bundles and `fdir train` on a small dataset simulated
here: six short passes (a magnetometer bias, horizon-sensor noise, nominal; seeds 1 and 2,
epochs spread over the year as `fdir dataset` plans them)."""

import hashlib
import json
import subprocess
import sys
import time

import numpy as np
import pytest
from cli_helpers import fdir, one_line_error

from fdir.models import bundle
from fdir.models.baseline import InnovationChiSquare
from fdir.models.checks import check_detector, check_isolator
from fdir.models.detectors import DETECTORS, ChiSquareDetector, canonical_json
from fdir.models.features import FeatureSpec, FittedFeatures, targets
from fdir.models.isolators import ISOLATORS
from fdir.models.lof import RollingLOF
from fdir.service.dataset import plan, run_pass
from fdir.service.passes import read_dataset
from fdir.service.train import split, train
from fdir.telemetry import SENSORS
from test_features import messages_by_step

ORBITS = 0.2
SCENARIOS = {
    "mag_bias": """[satellite]\nid = "cubesat-magbias"\n[[anomaly]]\nkind = "bias"
sensor = "magnetometer"\nbias_deg = 8.0\nstart_s = 300\nduration_s = 500\n""",
    "horizon_noise": """[satellite]\nid = "cubesat-hnoise"\n[[anomaly]]\nkind = "noise"
sensor = "horizon_sensor"\nnoise_factor = 10.0\nstart_s = 400\nduration_s = 500\n""",
    "plain": """[satellite]\nid = "cubesat-plain"\n""",
}
FAST = {"random-forest": {"n_estimators": 15}, "svm": {"max_samples": 800},
        "isolation-forest": {"n_estimators": 50},
        "extended-isolation-forest": {"ntrees": 50, "threshold": None, "nominal_quantile": 0.99}}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    paths = []
    for name, text in SCENARIOS.items():
        paths.append(root / f"{name}.toml")
        paths[-1].write_text(text)
    out = root / "data"
    out.mkdir()
    entries = [run_pass(p, str(out)) for p in plan([str(p) for p in paths], 2, ORBITS)]
    (out / "index.json").write_text(json.dumps({"format": "fdir-dataset/1", "passes": entries}))
    return out


@pytest.fixture(scope="module")
def passes(dataset):
    return read_dataset(dataset)


@pytest.fixture(scope="module")
def fitted(passes):
    training, _, _ = split(passes)
    return FittedFeatures.fit(FeatureSpec(), training)


@pytest.fixture(scope="module")
def tables(passes, fitted):
    """Training rows: the nominal passes', then the anomalous passes' with their labels."""
    training, _, _ = split(passes)
    nominal = [p for p in training if not p.labels]
    anomalous = [p for p in training if p.labels]
    X_nominal, names = fitted.table(nominal)
    X_anomalous, _ = fitted.table(anomalous)
    return {"X_nominal": X_nominal, "X_anomalous": X_anomalous, "names": names,
            "nominal": targets(nominal), "anomalous": targets(anomalous)}


def test_passes_read_by_two_processes_are_those_read_by_one(dataset, passes):
    """The passes come back whole and in index order whatever the number of readers."""
    import dataclasses

    by_two = read_dataset(dataset, jobs=2)
    assert [p.file for p in by_two] == [p.file for p in passes]
    for a, b in zip(by_two, passes):
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            assert (np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
                    if isinstance(x, np.ndarray) else x == y), f.name


# --- features --------------------------------------------------------------------------------

def test_the_dataset_has_what_the_tests_need(passes):
    assert [(p.seed, tuple(k for k, _ in p.labels)) for p in passes] == [
        (1, ("bias",)), (2, ("bias",)), (1, ("noise",)), (2, ("noise",)), (1, ()), (2, ())]
    assert len({p.epoch for p in passes}) == 6
    for p in passes[:4]:
        assert 0.3 < p.anomalous.mean() < 0.5


def test_feature_spec_names_and_json():
    spec = FeatureSpec(features=("nis", "lof"), lof_window=40, lof_k=10)
    assert spec.features == ("lof", "nis")  # the canonical order
    assert spec.names[:2] == ["lof", "lof_window"]
    assert spec.names[2:] == [f"nis_{s}" for s in SENSORS] + [f"has_{s}" for s in SENSORS]
    again = FeatureSpec.from_json(json.loads(json.dumps(spec.to_json())))
    assert again == spec and again.names == spec.names
    with pytest.raises(ValueError, match="unknown feature group.*bogus"):
        FeatureSpec(features=("lof", "bogus"))
    bad = spec.to_json()
    bad["names"] = bad["names"][::-1]
    with pytest.raises(ValueError, match="do not follow"):
        FeatureSpec.from_json(bad)
    # a spec written before lof_reference existed is one against the reference, and its JSON
    # (from which a bundle's version follows) is the same as then
    assert "lof_reference" not in spec.to_json()
    window_only = FeatureSpec(features=("lof", "nis"), lof_window=40, lof_reference=False)
    assert window_only.names[0] == "lof_window" and "lof" not in window_only.names
    assert FeatureSpec.from_json(json.loads(json.dumps(window_only.to_json()))) == window_only
    with pytest.raises(ValueError, match="needs a window"):
        FeatureSpec(features=("lof",), lof_reference=False)


@pytest.mark.parametrize("lof_reference", [True, False], ids=["lof-both", "lof-window-only"])
def test_feature_stream_equals_the_table_and_parameters_round_trip(dataset, passes, tmp_path,
                                                                   lof_reference):
    spec = FeatureSpec(features=("lof", "regression", "nis", "window", "raw"), lof_k=10,
                       lof_window=40, lof_reference=lof_reference, window_nis=5,
                       window_bias=20)
    training, _, _ = split(passes)
    features = FittedFeatures.fit(spec, training)
    bias = passes[1]  # a validation pass
    X, names = features.table(bias)
    assert X.shape == (len(bias), len(names)) and np.isfinite(X).all()
    raw = messages_by_step(dataset / bias.file)
    stream = features.stream()
    streamed = np.array([stream.update(raw["sensors"][k], raw["actuators"][k],
                                       raw["estimate"][k]) for k in map(int, bias.sequence)])
    np.testing.assert_allclose(streamed, X, rtol=1e-9, atol=1e-9)
    stream.reset()
    k = int(bias.sequence[0])
    assert np.abs(stream.update(raw["sensors"][k], raw["actuators"][k], raw["estimate"][k])
                  - X[0]).max() < 1e-9
    # two passes stack, each from its own start
    both, _ = features.table([bias, passes[3]])
    assert np.array_equal(both[:len(bias)], X)
    assert np.array_equal(both[len(bias):], features.table(passes[3])[0])

    params, arrays = features.to_arrays()
    np.savez(tmp_path / "f.npz", **arrays)
    with np.load(tmp_path / "f.npz", allow_pickle=False) as stored:
        again = FittedFeatures.from_arrays(json.loads(json.dumps(params)), dict(stored))
    assert np.array_equal(again.table(bias)[0], X)
    # the anomaly-free steps only entered the fit
    assert features.nominal_samples == sum(int((~p.anomalous).sum()) for p in training)


def test_lof_window_starts_afresh_where_a_reading_is_lost_or_back(passes):
    """A sun-sensor reading back after an eclipse is far from the zeros before it; the window
    LOF forgets its window there rather than calling the return an outlier."""
    spec = FeatureSpec(features=("lof",), lof_k=10, lof_window=40, lof_reference=False)
    training, _, _ = split(passes)
    features = FittedFeatures.fit(spec, training)
    nominal = passes[5]
    sun = nominal.sensor_valid[:, SENSORS.index("sun_sensor")]
    changes = np.flatnonzero(sun[1:] != sun[:-1]) + 1
    assert len(changes) >= 1  # the pass enters or leaves eclipse
    X, _ = features.table(nominal)
    for t in changes:
        assert (X[t:t + 11, 0] == 1.0).all()  # not more than k samples in the window yet
        assert X[t + 11, 0] != 1.0  # and then a LOF again
    without = RollingLOF(k=10, window=40, reference=False).fit(
        np.vstack([np.hstack([p.magnetometer_T, p.sun_sensor, p.horizon_sensor])[~p.anomalous]
                   for p in training]))
    kept = without.score(np.hstack([nominal.magnetometer_T, nominal.sun_sensor,
                                    nominal.horizon_sensor]))
    assert max(kept[t] for t in changes) > 10.0 * np.median(X[:, 0])  # what it avoids


def test_features_see_the_anomalies(passes, fitted):
    """Held-out passes: the magnetometer's NIS and regression innovation rise with its bias,
    the horizon sensor's with its noise (the NIS by a factor of 40 or more here, the
    innovation by 2 to 3)."""
    names = fitted.names
    for p, sensor in ((passes[1], "magnetometer"), (passes[3], "horizon_sensor")):
        X, _ = fitted.table(p)
        active = p.anomalous
        for column, factor in ((f"nis_{sensor}", 10.0), (f"regression_e_{sensor}", 1.5)):
            j = names.index(column)
            assert np.median(X[active, j]) > factor * np.median(X[~active, j]), column


# --- detectors and isolators ------------------------------------------------------------------

def test_lof_detector_reads_the_lof_column_the_table_has():
    X = np.array([[1.0, 3.0], [3.0, 1.0]])
    assert DETECTORS["lof"]().fit(X, feature_names=["nis_x", "lof_window"]).predict(X).tolist() \
        == [True, False]
    # against the reference where the table has it
    assert DETECTORS["lof"]().fit(X, feature_names=["lof", "lof_window"]).predict(X).tolist() \
        == [False, True]
    assert DETECTORS["lof"](column="lof_window").fit(
        X, feature_names=["lof", "lof_window"]).predict(X).tolist() == [True, False]
    with pytest.raises(ValueError, match="'lof' or 'lof_window'"):
        DETECTORS["lof"]().fit(X, feature_names=["nis_x", "nis_y"])


@pytest.mark.parametrize("name", sorted(DETECTORS))
def test_detector_contract(name, tables):
    X_nominal, X_anomalous, names = tables["X_nominal"], tables["X_anomalous"], tables["names"]
    y = tables["anomalous"][0]
    model = DETECTORS[name](**FAST.get(name, {}))
    check_detector(model, X_nominal, X_anomalous, y, feature_names=names)
    scores = model.score(X_anomalous) if not model.stateful else \
        np.array([model.step(row).score for row in X_anomalous])
    # the anomalous samples score higher than the nominal ones, on the training data at least
    assert np.median(scores[y]) > np.median(scores[~y])


def test_chi_square_detector_on_the_table_is_the_baseline_on_the_messages(dataset, passes,
                                                                           fitted):
    bias = passes[1]
    estimates = messages_by_step(dataset / bias.file)["estimate"]
    X, names = fitted.table(bias)
    wrapped = ChiSquareDetector().fit(X, feature_names=names)
    baseline = InnovationChiSquare()
    failing = [baseline.update(estimates[int(k)]).failing for k in bias.sequence]
    verdicts = [wrapped.step(row) for row in X]
    assert [set(v.implicated) for v in verdicts] == failing
    assert any(failing)


@pytest.mark.parametrize("name", sorted(ISOLATORS))
def test_isolator_contract(name, tables):
    X = np.vstack([tables["X_nominal"], tables["X_anomalous"]])
    sensors = np.vstack([tables["nominal"][1], tables["anomalous"][1]])
    kinds = np.concatenate([tables["nominal"][2], tables["anomalous"][2]])
    model = ISOLATORS[name](**FAST.get(name, {}))
    check_isolator(model, X, sensors, kinds, feature_names=tables["names"])
    assert set(model.kinds_) == {"none", "bias", "noise"}
    predicted, predicted_kinds = model.predict(X)
    # on its training data it names the right sensors and kind most of the time
    assert (predicted == sensors).all(axis=1).mean() > 0.9
    assert (predicted_kinds == kinds).mean() > 0.9


# --- bundles ------------------------------------------------------------------------------------

@pytest.mark.parametrize("detector,isolator", [("random-forest", "svm"),
                                               ("isolation-forest", "decision-tree"),
                                               ("extended-isolation-forest", "random-forest")])
def test_bundle_predicts_through_onnxruntime_as_the_fitted_models(detector, isolator, passes,
                                                                   fitted, tables, tmp_path):
    X_train = np.vstack([tables["X_nominal"], tables["X_anomalous"]])
    y = np.concatenate([tables["nominal"][0], tables["anomalous"][0]])
    sensors = np.vstack([tables["nominal"][1], tables["anomalous"][1]])
    kinds = np.concatenate([tables["nominal"][2], tables["anomalous"][2]])
    det = DETECTORS[detector](**FAST.get(detector, {})).fit(X_train, y,
                                                             feature_names=tables["names"])
    iso = ISOLATORS[isolator](**FAST.get(isolator, {})).fit(X_train, sensors, kinds,
                                                             feature_names=tables["names"])
    card = bundle.save(tmp_path / "b", fitted, det, iso, training={"dataset": "test"},
                       validation={})
    loaded = bundle.load(tmp_path / "b")
    assert loaded.version == card["version"] and loaded.name == f"{detector}+{isolator}"
    assert loaded.detector.version == det.version and loaded.isolator.version == iso.version
    if detector != "extended-isolation-forest":
        assert loaded.detector.session_ is not None and loaded.detector.estimator_ is None
    assert all(o.session is not None or o.constant is not None
               for o in loaded.isolator.sensor_outputs_)
    # held-out passes, through the loaded features too
    X, _ = loaded.features.table(passes[1::2])
    assert np.array_equal(X, fitted.table(passes[1::2])[0])
    scores, again = det.score(X), loaded.detector.score(X)
    np.testing.assert_allclose(again, scores, rtol=1e-5, atol=1e-5)
    if detector == "isolation-forest":
        # served through its trees as arrays, to scikit-learn's scores; the ONNX file the
        # bundle keeps for other runtimes gives them too, to float32
        assert loaded.detector.trees_ is not None
        np.testing.assert_allclose(again, scores, rtol=1e-12, atol=1e-12)
        through_onnx = loaded.detector._onnx_scores(loaded.detector.session_.run(X))
        np.testing.assert_allclose(through_onnx, scores, rtol=1e-5, atol=1e-5)
    clear = np.abs(scores - det.threshold_) > 1e-4
    assert np.array_equal(loaded.detector.predict(X)[clear], det.predict(X)[clear])
    for a, b in zip(loaded.isolator.predict(X), iso.predict(X)):
        assert np.array_equal(a, b)
    np.testing.assert_allclose(loaded.isolator.score(X), iso.score(X), rtol=1e-5, atol=1e-5)
    # the card: what the bundle holds, with the sha256 of every file
    assert card["features"]["names"] == tables["names"]
    assert card["detector"]["params"] == det.get_params()
    assert set(card["files"]) == {p.name for p in (tmp_path / "b").iterdir()} - {"model.json"}
    for name, entry in card["files"].items():
        data = (tmp_path / "b" / name).read_bytes()
        assert not data.startswith(b"\x80")
        if name.endswith(".onnx"):
            assert entry["input_shape"] == [None, len(tables["names"])]
    assert {"numpy", "scikit-learn", "skl2onnx", "onnxruntime", "isotree"} <= set(
        card["libraries"])


def test_isolation_trees_score_as_scikit_learn_and_refuse_a_broken_file():
    from sklearn.ensemble import IsolationForest

    from fdir.models.isolation_trees import IsolationTrees

    rng = np.random.default_rng(3)
    forest = IsolationForest(n_estimators=40, max_samples=128, random_state=0).fit(
        rng.normal(size=(2000, 6)))
    X = rng.normal(size=(500, 6)) * 2.0
    trees = IsolationTrees.from_npz(IsolationTrees.of(forest).to_npz())
    np.testing.assert_allclose(trees.score(X), -forest.score_samples(X), rtol=1e-12, atol=0)
    arrays = dict(trees.arrays)
    arrays["left"] = arrays["left"] + len(arrays["left"])
    with pytest.raises(ValueError, match="left points outside"):
        IsolationTrees(arrays, trees.denominator)
    with pytest.raises(ValueError, match="split on 6 features"):
        trees.score(X[:, :5])


def test_a_forest_converts_to_the_graph_of_the_forest_itself(tables):
    """to_onnx converts a bootstrapped forest through an unbootstrapped copy (skl2onnx would
    otherwise draw every tree's bootstrap sample again): the same graph, the forest untouched;
    and the same model converts to the same bytes."""
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType

    from fdir.models.onnx_export import _OPSET, to_onnx

    X = np.vstack([tables["X_nominal"], tables["X_anomalous"]])
    y = np.concatenate([tables["nominal"][0], tables["anomalous"][0]])
    forest = ISOLATORS["random-forest"](n_estimators=5)._make().fit(X, y)
    direct = convert_sklearn(forest, name="RandomForestClassifier", initial_types=[("X", FloatTensorType([None, X.shape[1]]))],
                             target_opset={"": _OPSET, "ai.onnx.ml": 3},
                             options={id(forest): {"zipmap": False}})
    assert to_onnx(forest, X.shape[1]) == direct.SerializeToString() == to_onnx(forest,
                                                                                X.shape[1])
    assert forest.bootstrap and len(forest.estimators_samples_) == 5


def test_a_forest_card_written_before_bootstrap_fraction_loads_at_the_full_bootstrap(tables):
    """A parameter added later (`legacy_params`): a card without it loads at the value the
    models had before (a full bootstrap), with the version it had; the new default (a quarter
    of the rows a tree) is another version; a fraction outside (0, 1] is refused."""
    X = np.vstack([tables["X_nominal"], tables["X_anomalous"]])
    sensors = np.vstack([tables["nominal"][1], tables["anomalous"][1]])
    kinds = np.concatenate([tables["nominal"][2], tables["anomalous"][2]])
    full = ISOLATORS["random-forest"](n_estimators=5, bootstrap_fraction=None).fit(
        X, sensors, kinds, feature_names=tables["names"])
    state, files = full.export()
    del state["params"]["bootstrap_fraction"]  # as an earlier export wrote it
    loaded = ISOLATORS["random-forest"].load(state, files)
    assert loaded.bootstrap_fraction is None and loaded.version == full.version
    params = {k: v for k, v in full.get_params().items() if k != "bootstrap_fraction"}
    # the version an earlier export gave this model, from the parameters it had then
    assert full.version == hashlib.sha256(canonical_json(
        {"name": full.name, "params": params, "state": full.state_digest()}).encode()
    ).hexdigest()[:12]
    quarter = ISOLATORS["random-forest"](n_estimators=5).fit(X, sensors, kinds,
                                                             feature_names=tables["names"])
    assert quarter.bootstrap_fraction == 0.25 and quarter.version != full.version
    assert quarter.sensor_outputs_[0].estimator.max_samples == 0.25
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="bootstrap_fraction"):
            ISOLATORS["random-forest"](bootstrap_fraction=bad)


def test_the_signed_logarithm_exports_to_onnx_at_float32_precision():
    """sign(x) ln(1 + |x|) through onnxruntime equals numpy's to float32 precision from 1e-30
    to float32's largest, tiny magnitudes included (ln(1 + x) in float32 is 0 for a
    regression innovation of 1e-13, which the scaler after it then magnified into scores 5
    apart) and large ones finite (a ln(1 + a) overflows); beyond float32's range, ln(FLT_MAX)."""
    from sklearn.pipeline import Pipeline

    from fdir.models.onnx_export import OnnxModel, to_onnx
    from fdir.models.signed_log import SignedLog

    magnitudes = np.append(np.logspace(-30, 38.5, 686), np.finfo(np.float32).max
                           ).astype(np.float32).astype(float)
    X = np.column_stack([magnitudes, -magnitudes, np.zeros_like(magnitudes),
                         np.full_like(magnitudes, 1e-13)])
    model = Pipeline([("compress", SignedLog())]).fit(X)
    expected = model.transform(X)
    got = OnnxModel(to_onnx(model, X.shape[1])).session.run(None, {
        "X": X.astype(np.float32)})[0]
    np.testing.assert_allclose(got, expected, rtol=4e-7, atol=0)
    assert (got[:, 2] == 0).all() and (np.sign(got[:, 1]) == -1).all()
    beyond = np.array([[np.inf, -np.inf]], np.float32)
    clipped = Pipeline([("compress", SignedLog())]).fit(beyond)
    np.testing.assert_allclose(OnnxModel(to_onnx(clipped, 2)).session.run(
        None, {"X": beyond})[0], [[88.72284, -88.72284]], rtol=1e-6)


def test_an_svm_card_written_before_compress_loads_uncompressed(tables):
    """`compress` came after the first SVM exports: a card without it loads uncompressed with
    the version it had; the default compresses (another version), and through ONNX too; an
    unknown compression is refused."""
    X = np.vstack([tables["X_nominal"], tables["X_anomalous"]])
    y = np.concatenate([np.zeros(len(tables["X_nominal"]), bool), tables["anomalous"][0]])
    plain = DETECTORS["svm"](max_samples=800, compress=None).fit(X, y,
                                                                feature_names=tables["names"])
    state, files = plain.export()
    del state["params"]["compress"]
    loaded = DETECTORS["svm"].load(state, files)
    assert loaded.compress is None and loaded.version == plain.version
    compressed = DETECTORS["svm"](max_samples=800).fit(X, y, feature_names=tables["names"])
    assert compressed.compress == "signed-log" and compressed.version != plain.version
    assert not np.allclose(compressed.score(X), plain.score(X))
    state, files = compressed.export()
    np.testing.assert_allclose(DETECTORS["svm"].load(state, files).score(X),
                               compressed.score(X), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="compress"):
        DETECTORS["svm"](compress="log10")


def test_a_changed_bundle_is_refused(fitted, tables, tmp_path):
    X_train = np.vstack([tables["X_nominal"], tables["X_anomalous"]])
    y = np.concatenate([tables["nominal"][0], tables["anomalous"][0]])
    sensors = np.vstack([tables["nominal"][1], tables["anomalous"][1]])
    kinds = np.concatenate([tables["nominal"][2], tables["anomalous"][2]])
    det = DETECTORS["decision-tree"]().fit(X_train, y, feature_names=tables["names"])
    iso = ISOLATORS["decision-tree"]().fit(X_train, sensors, kinds, feature_names=tables["names"])
    path = tmp_path / "b"
    bundle.save(path, fitted, det, iso, training={}, validation={})
    bundle.load(path)
    card = json.loads((path / "model.json").read_text())

    onnx = path / "detector.onnx"
    original = onnx.read_bytes()
    onnx.write_bytes(original[:-1] + bytes([original[-1] ^ 1]))
    with pytest.raises(bundle.BundleError, match="detector.onnx: sha256 .* differs"):
        bundle.load(path)
    onnx.unlink()
    with pytest.raises(bundle.BundleError, match="detector.onnx: listed in model.json but missing"):
        bundle.load(path)
    onnx.write_bytes(original)

    changed = json.loads(json.dumps(card))
    changed["files"]["features.npz"]["arrays"]["lof.reference"][0] += 1
    (path / "model.json").write_text(json.dumps(changed))
    with pytest.raises(bundle.BundleError, match="features.npz: arrays .* the card declares"):
        bundle.load(path)
    changed = json.loads(json.dumps(card))
    changed["files"]["detector.onnx"]["input_shape"] = [None, 3]
    (path / "model.json").write_text(json.dumps(changed))
    with pytest.raises(bundle.BundleError, match="detector.onnx: input shape"):
        bundle.load(path)
    changed = json.loads(json.dumps(card))
    changed["detector"]["params"]["max_depth"] = 3
    (path / "model.json").write_text(json.dumps(changed))
    with pytest.raises(bundle.BundleError, match="detector loads as version"):
        bundle.load(path)
    for edit in ({"detector": {**card["detector"], "threshold": 5.0}},
                 {"validation": {"detector": {"f05": 1.0}}}, {"training": {"seeds": [1]}}):
        # edits every other check lets through: the threshold is no part of any version
        (path / "model.json").write_text(json.dumps({**card, **edit}))
        with pytest.raises(bundle.BundleError, match="edited after training"):
            bundle.load(path)
    (path / "model.json").write_text(json.dumps(card))
    assert bundle.load(path).version == card["version"]
    with pytest.raises(bundle.BundleError, match="no model card"):
        bundle.load(tmp_path)
    with pytest.raises(bundle.BundleError, match="nope: no such folder"):
        bundle.load(tmp_path / "nope")


# --- training -------------------------------------------------------------------------------------

def test_split_is_by_seed_and_epoch(passes):
    training, validation, left_out = split(passes)
    assert {p.seed for p in training} == {1} and {p.seed for p in validation} == {2}
    assert not {p.epoch for p in training} & {p.epoch for p in validation}
    assert left_out == []
    training, validation, _ = split(passes, validation_seeds=[1])
    assert {p.seed for p in validation} == {1}


def test_train_library_writes_a_bundle_with_validation_metrics(dataset, tmp_path):
    started = time.perf_counter()
    # NIS only: on three training passes the LOF reference and the regression know one
    # epoch each and misjudge the validation epochs' nominal samples
    card = train(dataset, "decision-tree", "decision-tree", tmp_path / "b", features=["nis"],
                 quiet=True)
    elapsed = time.perf_counter() - started
    print(f"train decision-tree + decision-tree on {card['training']['training']['samples']} "
          f"samples: {elapsed:.1f} s ({card['training']['timings_s']}); validation "
          f"{card['validation']['detector']}")
    training = card["training"]
    assert training["training"]["seeds"] == [1] and training["validation"]["seeds"] == [2]
    assert training["training"]["scenarios"] == ["horizon_noise", "mag_bias", "plain"]
    index = (dataset / "index.json").read_bytes()
    assert training["index_sha256"] == hashlib.sha256(index).hexdigest()
    detection = card["validation"]["detector"]
    assert detection["samples"] == training["validation"]["samples"]
    assert detection["accuracy"] > 0.8 and detection["recall"] > 0.9
    assert detection["precision"] > 0.6
    assert card["validation"]["isolator"]["sensors_exact"] > 0.75
    loaded = bundle.load(tmp_path / "b")
    assert loaded.card == card


def test_fdir_train_command(dataset, tmp_path):
    out = tmp_path / "bundle"
    done = subprocess.run(
        [sys.executable, "-m", "fdir.service.cli", "train", "--dataset", str(dataset),
         "--detector", "lof", "--isolator", "random-forest", "--features", "lof,nis",
         "--lof-window", "40", "--lof-window-only", "--max-error-deg", "45", "--out", str(out),
         "--quiet"],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "lof+random-forest" in done.stdout and str(out) in done.stdout
    card = json.loads((out / "model.json").read_text())
    assert card["features"]["features"] == ["lof", "nis"]
    assert card["features"]["names"][0] == "lof_window" and "lof" not in card["features"]["names"]
    assert card["training"]["max_error_deg"] == 45.0
    served = bundle.load(out)
    assert served.detector.threshold_ == 2.0 and served.detector.index_ == 0  # lof_window

    def fails(*args):
        return one_line_error(fdir("train", *args, timeout=300))

    common = ["--isolator", "decision-tree", "--out", str(tmp_path / "x")]
    assert "no index.json" in fails("--dataset", str(tmp_path / "none"), "--detector", "svm",
                                    *common)
    assert "unknown detector 'forest'" in fails("--dataset", str(dataset), "--detector",
                                                "forest", *common)
    assert "unknown feature group" in fails("--dataset", str(dataset), "--detector", "svm",
                                            "--features", "lof,magic", *common)
    assert "needs a window" in fails("--dataset", str(dataset), "--detector", "svm",
                                     "--features", "lof,nis", "--lof-window-only", *common)
    assert "options of the lof feature" in fails("--dataset", str(dataset), "--detector", "svm",
                                                 "--features", "nis", "--lof-window", "50",
                                                 *common)
    assert "must exceed its 20 neighbours" in fails("--dataset", str(dataset), "--detector",
                                                    "svm", "--features", "lof,nis",
                                                    "--lof-window", "20", *common)
    assert "needs the nis features" in fails("--dataset", str(dataset), "--detector",
                                             "innovation-chi2", "--features", "lof", *common)
    assert "--max-error-deg: 0 is not > 0" in fails("--dataset", str(dataset), "--detector",
                                                     "svm", "--max-error-deg", "0", *common)
    # refused before the passes are read and the models trained: one line, no log before it
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("mine")
    assert "exists and is not a directory" in fails(
        "--dataset", str(dataset), "--detector", "svm", "--isolator", "decision-tree",
        "--out", str(not_a_folder))
    assert not_a_folder.read_text() == "mine"
    assert "no pass has a validation seed [7]" in fails(
        "--dataset", str(dataset), "--detector", "svm", "--validation-seeds", "7", *common)


def test_a_bundle_replaces_the_one_before_and_nothing_else(fitted, tables, tmp_path):
    X = np.vstack([tables["X_nominal"], tables["X_anomalous"]])
    y = np.concatenate([tables["nominal"][0], tables["anomalous"][0]])
    sensors = np.vstack([tables["nominal"][1], tables["anomalous"][1]])
    kinds = np.concatenate([tables["nominal"][2], tables["anomalous"][2]])
    names = tables["names"]
    iso = ISOLATORS["decision-tree"]().fit(X, sensors, kinds, feature_names=names)
    path = tmp_path / "b"
    bundle.save(path, fitted, DETECTORS["decision-tree"]().fit(X, y, feature_names=names), iso,
                training={}, validation={})
    assert (path / "detector.onnx").exists()
    forest = DETECTORS["extended-isolation-forest"](ntrees=20).fit(X, y, feature_names=names)
    bundle.save(path, fitted, forest, iso, training={}, validation={})
    assert not (path / "detector.onnx").exists() and (path / "detector.isotree").exists()
    assert bundle.load(path).detector.version == forest.version
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(bundle.BundleError, match="not empty and not a bundle"):
        bundle.save(other, fitted, forest, iso, training={}, validation={})
    assert (other / "notes.txt").read_text() == "mine"


def test_auto_persistence_is_the_rule_of_the_best_validation_f05_then_delay(dataset, passes,
                                                                           tmp_path):
    """`--persistence auto`: the calibration tries every rule of PERSISTENCE_CHOICES with every
    candidate threshold; the bundle alarms on the pair of the best event-wise F0.5 on the
    validation passes, the shortest median delay among those."""
    from fdir.models.scoring import detection_delays_s, event_counts, event_scores
    from fdir.models.served import persistence, persistent
    from fdir.service.train import CALIBRATION_QUANTILES, PERSISTENCE_CHOICES

    options = dict(features=["nis", "window"], quiet=True,
                   detector_params={"n_estimators": 10, "min_samples_leaf": 1})
    train(dataset, "random-forest", "decision-tree", tmp_path / "loose", calibrated=False,
          persistence=(1, 1), **options)
    card = train(dataset, "random-forest", "decision-tree", tmp_path / "auto", persistence=None,
                 **options)
    calibration = card["training"]["calibration"]
    assert card["decision"]["persistence"] == calibration["persistence"]
    assert tuple(calibration["persistence"]) in PERSISTENCE_CHOICES
    _, validation, _ = split(passes)
    loose = bundle.load(tmp_path / "loose")
    scores = [(loose.detector.score(loose.features.table(p)[0]), p) for p in validation]

    def figures(threshold, k, n):
        total, delays = None, []
        for score, p in scores:
            alarms = persistent(score > threshold, k, n)
            counts = event_counts(p.anomalous, alarms)
            total = counts if total is None else total + counts
            delays.extend(detection_delays_s(p.anomalous, alarms, p.t_s))
        return event_scores(total)["f05"] or 0.0, np.median(delays) if delays else np.inf

    nominal = np.concatenate([s[~p.anomalous] for s, p in scores])
    thresholds = [0.5] + sorted(q for q in set(np.quantile(nominal, CALIBRATION_QUANTILES))
                                if q > 0.5)
    tried = {(rule, t): figures(t, *rule) for rule in PERSISTENCE_CHOICES for t in thresholds}
    best = max(tried.values(), key=lambda fd: (fd[0], -fd[1]))
    chosen = bundle.load(tmp_path / "auto")
    assert persistence(chosen.card) == tuple(calibration["persistence"])
    # the chosen pair scores the best (ONNX scores here, scikit-learn's there: 1e-6 apart)
    assert figures(chosen.detector.threshold_, *calibration["persistence"]) == best
    assert calibration["f05"]["calibrated"] == best[0]
    assert calibration["delay_median_s"]["calibrated"] == best[1]
    assert best[0] > 0

def test_calibration_chooses_the_threshold_of_the_best_validation_f05(dataset, passes,
                                                                     tmp_path):
    from fdir.models.scoring import event_counts, event_scores
    from fdir.models.served import persistent
    from fdir.service.train import CALIBRATION_QUANTILES

    options = dict(features=["nis"], persistence=(2, 3), quiet=True,
                   detector_params={"n_estimators": 10, "min_samples_leaf": 1})
    loose = train(dataset, "random-forest", "decision-tree", tmp_path / "loose",
                  calibrated=False, **options)
    tight = train(dataset, "random-forest", "decision-tree", tmp_path / "tight", **options)
    assert loose["training"]["calibration"] is None
    calibration = tight["training"]["calibration"]
    _, validation, _ = split(passes)
    loaded = bundle.load(tmp_path / "loose")
    scores = [(loaded.detector.score(loaded.features.table(p)[0]), p.anomalous)
              for p in validation]

    def f05(threshold):
        total = None
        for score, anomalous in scores:
            counts = event_counts(anomalous, persistent(score > threshold, 2, 3))
            total = counts if total is None else total + counts
        return event_scores(total)["f05"] or 0.0

    nominal = np.concatenate([s[~a] for s, a in scores])
    candidates = [0.5] + sorted(q for q in set(np.quantile(nominal, CALIBRATION_QUANTILES))
                                if q > 0.5)
    best = max(f05(t) for t in candidates)
    chosen = bundle.load(tmp_path / "tight").detector.threshold_
    # training scores through scikit-learn, these through onnxruntime: equal to 1e-6
    assert chosen == calibration["threshold"]
    assert min(abs(chosen - t) for t in candidates) < 1e-5
    assert f05(chosen) == best == calibration["f05"]["calibrated"]
    assert all(f05(t) < best for t in candidates if t < chosen)  # the lowest of the best
    assert calibration["f05"]["fitted"] == f05(0.5) <= best
    assert (tight["version"] != loose["version"]) == (chosen != 0.5)
    assert persistent(np.array([1, 0, 1, 1, 0, 0, 1], bool), 2, 3).tolist() == \
        [False, False, True, True, True, False, False]


def test_a_subsampled_fit_keeps_the_start_of_every_anomaly():
    """The SVMs fit on evenly spaced rows; every anomaly's first ONSET_ROWS rows are kept
    beside them, the rows the loop decides on before the estimator stops trusting a sensor."""
    from fdir.models.detectors import ONSET_ROWS, subsample

    anomalous = np.zeros(10_000, bool)
    starts = [0, 433, 433 + 2 * ONSET_ROWS + 4, 5001, 9995]  # two runs 4 rows apart
    for start in starts:
        anomalous[start:start + 2 * ONSET_ROWS] = True
    keep = subsample(anomalous, 100)
    onsets = np.flatnonzero(anomalous & ~np.r_[False, anomalous[:-1]])
    for start in onsets:
        first = np.arange(start, min(start + ONSET_ROWS, len(anomalous)))
        assert np.isin(first[anomalous[first]], keep).all()
        # and no row past the onset that is not also an evenly spaced one
        later = np.arange(start + ONSET_ROWS, start + 2 * ONSET_ROWS)
        assert set(later[np.isin(later, keep)]) <= set(np.linspace(0, 9999, 100).round())
    assert len(keep) <= 100 + len(onsets) * ONSET_ROWS and (np.diff(keep) > 0).all()
    assert len(onsets) == len(starts)
    assert subsample(anomalous, None).tolist() == list(range(10_000))
    assert subsample(anomalous, 20_000).tolist() == list(range(10_000))
    with pytest.raises(ValueError, match="one flag a row"):
        subsample(anomalous.reshape(100, 100), 10)


def test_the_svm_scores_its_far_score_beyond_the_training_data(tables):
    from fdir.models.detectors import SVMDetector

    X = np.vstack([tables["X_nominal"], tables["X_anomalous"]])
    y = np.r_[tables["nominal"][0], tables["anomalous"][0]]
    svm = SVMDetector(max_samples=2000).fit(X, y, feature_names=tables["names"])
    far = np.full((3, X.shape[1]), 1e12) * np.array([[1], [-1], [1]])
    far[2, ::2] = -1e12
    assert svm.score(far) == pytest.approx([svm.far_score()] * 3, abs=1e-12)
    assert svm.score(X[:50]) != pytest.approx([svm.far_score()] * 50, abs=1e-3)
    linear = SVMDetector(kernel="linear", max_samples=300).fit(X, y, feature_names=tables["names"])
    assert linear.far_score() == np.inf  # a linear score does not level off
    saved, _ = svm.export()
    loaded = SVMDetector.load(saved, {"detector.onnx": svm.to_onnx()})
    with pytest.raises(ValueError, match="as fitted"):
        loaded.far_score()


def test_calibration_keeps_the_threshold_below_the_far_score(passes):
    """A threshold at or above the score of readings unlike any trained on can never alarm
    on them: the calibration leaves out the quantiles from the detector's far_score up."""
    from fdir.service.train import calibrate

    training, validation, _ = split(passes)
    features = FittedFeatures.fit(FeatureSpec(features=("nis",)), training)
    columns = [i for i, n in enumerate(features.names) if n.startswith("nis_")]

    class NisSum:
        """The summed NIS columns against a threshold (the calibration's input only)."""

        def __init__(self, far=None):
            self.threshold_ = 0.0
            if far is not None:
                self.far_score = lambda: far

        def score(self, X):
            return np.asarray(X)[:, columns].sum(axis=1)

    free = NisSum()
    unbounded = calibrate(features, free, validation, ((1, 1),))
    assert unbounded["threshold_ceiling"] is None and free.threshold_ > 0
    ceiling = free.threshold_
    bounded = NisSum(far=ceiling)
    result = calibrate(features, bounded, validation, ((1, 1),))
    assert result["threshold_ceiling"] == ceiling
    assert 0 <= bounded.threshold_ < ceiling
    # a far score below the fitted threshold lowers it to just below the far score
    below_fitted = NisSum(far=-2.0)
    result = calibrate(features, below_fitted, validation, ((1, 1),))
    assert result["threshold_fitted"] == 0.0
    assert -2.0 - 1e-5 < below_fitted.threshold_ < -2.0 == result["threshold_ceiling"]


def test_the_extended_forest_scores_a_table_on_every_core_as_on_one(tables):
    from fdir.models.detectors import ExtendedIsolationForestDetector

    forest = ExtendedIsolationForestDetector(ntrees=20).fit(tables["X_nominal"],
                                                            feature_names=tables["names"])
    X = np.vstack([tables["X_nominal"], tables["X_anomalous"]])
    X = np.vstack([X] * (forest.PARALLEL_ROWS // len(X) + 1))
    assert len(X) >= forest.PARALLEL_ROWS
    step = forest.PARALLEL_ROWS - 1
    one_thread = np.concatenate([forest.score(X[i:i + step]) for i in range(0, len(X), step)])
    assert np.array_equal(forest.score(X), one_thread)
    assert forest.model_.nthreads == 1
