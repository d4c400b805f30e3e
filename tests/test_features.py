"""The learned diagnosis's features (rolling LOF, regression innovation, per-sensor NIS) and the
dataset pass reader, on a small dataset simulated here: streaming equals batch, exports round
trip exactly, LOF equals scikit-learn's, and the reader's rows match the recorded messages."""

import gc
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import orjson
import pytest
from sklearn.neighbors import LocalOutlierFactor

from fdir.models.baseline import InnovationChiSquare
from fdir.models.lof import RollingLOF
from fdir.models.nis import SensorNIS, nis_rows
from fdir.models.regression_innovation import RegressionInnovation, control_torque_nm
from fdir.service.dataset import PassPlan, run_pass
from fdir.service.mcap_io import McapRecorder, read_messages
from fdir.service.passes import PassError, read_dataset, read_pass
from fdir.telemetry import SENSORS, parse_key

EXAMPLES = Path(__file__).parent.parent / "examples" / "scenarios"
ORBITS = 0.6  # from the default epoch the pass leaves eclipse and the reflection strikes
PLANS = [("sun_reflection", 1), ("panel_dipole", 1), ("nominal", 1), ("nominal", 2)]
SUN, MAGNETOMETER = SENSORS.index("sun_sensor"), SENSORS.index("magnetometer")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Four passes from the same epoch, so that a nominal reference covers the others'
    geometry (a dataset spreads its epochs over the year; a reference learned on one pass
    only knows its own stretch of orbit)."""
    out = tmp_path_factory.mktemp("features")
    entries = [run_pass(PassPlan(index=i, scenario=str(EXAMPLES / f"{name}.toml"), seed=seed,
                                 epoch_offset_s=0.0, orbits=ORBITS, file=f"pass-{i:04d}.mcap"),
                        str(out))
               for i, (name, seed) in enumerate(PLANS)]
    (out / "index.json").write_text(json.dumps({"format": "fdir-dataset/1", "passes": entries}))
    return out


@pytest.fixture(scope="module")
def passes(dataset):
    return read_dataset(dataset)


def measurements(p):
    return np.hstack([p.magnetometer_T, p.sun_sensor, p.horizon_sensor])


def regression_inputs(p):
    """X: every sensor measurement with its validity per column, Y: the control torques."""
    X = np.hstack([p.magnetometer_T, p.sun_sensor, p.horizon_sensor, p.wheel_speed_rad_s])
    columns = [SENSORS.index(s) for s in ("magnetometer", "sun_sensor", "horizon_sensor")]
    valid = np.hstack([np.repeat(p.sensor_valid[:, columns], 3, axis=1),
                       np.ones((len(p), 3), bool)])
    Y = control_torque_nm(p.wheel_torque_nm, p.magnetorquer_dipole_am2, p.magnetometer_T)
    return X, Y, valid


def messages_by_step(path):
    """kind -> sample sequence -> message, from the MCAP file itself."""
    out = {}
    for topic, _, payload, _ in read_messages(path):
        kind = parse_key(topic)[1]
        message = orjson.loads(payload)
        step = message["source"]["sequence"] if "source" in message else message["sequence"]
        out.setdefault(kind, {})[step] = message
    return out


# --- the reader ---------------------------------------------------------------------------

def test_reader_rows_are_the_recorded_messages_of_one_sample(dataset, passes):
    reflection = passes[0]
    raw = messages_by_step(dataset / reflection.file)
    n = len(reflection)
    assert n == len(raw["sensors"]) == 3403
    assert reflection.magnetometer_T.shape == (n, 3) and reflection.residual.shape == (n, 4, 3)
    assert reflection.covariance.shape == (n, 4, 3, 3) and reflection.label_active.shape == (n, 1)
    assert (np.diff(reflection.sequence) == 1).all()
    sensors_session = raw["sensors"][0]["session"]
    assert reflection.session == sensors_session
    for i in np.linspace(0, n - 1, 25).round().astype(int):
        k = int(reflection.sequence[i])
        sensors, actuators = raw["sensors"][k], raw["actuators"][k]
        estimate, truth = raw["estimate"][k], raw["truth"][k]
        assert actuators["source"] == estimate["source"] == {"session": sensors_session,
                                                               "sequence": k}
        assert truth["sequence"] == k and truth["session"] == sensors_session
        assert reflection.t_s[i] == sensors["t_s"] == estimate["t_s"] == truth["t_s"]
        assert reflection.sun_sensor[i].tolist() == sensors["sun_sensor"]
        assert reflection.sensor_valid[i, SUN] == sensors["sun_sensor_valid"]
        assert reflection.wheel_torque_nm[i].tolist() == actuators["wheel_torque_nm"]
        for j, name in enumerate(SENSORS[:3]):
            entry = estimate["innovations"][name]
            assert reflection.residual[i, j].tolist() == entry["residual"]
            assert reflection.innovation_valid[i, j] == entry["valid"]
        assert reflection.truth_quaternion[i].tolist() == truth["quaternion"]
        assert reflection.label_active[i, 0] == bool(truth["anomalies"])
    # the satellite flies no star tracker: its column has no reading
    assert not reflection.sensor_valid[:, 3].any() and not reflection.innovation_valid[:, 3].any()


def test_reader_labels_follow_the_truth_channel(dataset, passes):
    index = json.loads((dataset / "index.json").read_text())
    for p, entry in zip(passes, index["passes"]):
        truth = messages_by_step(dataset / p.file)["truth"]
        truth_active = [bool(truth[int(k)]["anomalies"]) for k in p.sequence]
        assert p.anomalous.tolist() == truth_active
        for (kind, affects), label in zip(p.labels, entry["anomalies"]):
            assert (kind, list(affects)) == (label["kind"], label["affects"])
            assert p.active(kind).mean() == pytest.approx(label["active_fraction"], abs=1e-12)
    reflection, dipole = passes[0], passes[1]
    assert 0.2 < reflection.active("sun_reflection").mean() < 0.6
    assert (reflection.sensor_anomalous[:, SUN]
            == reflection.active("sun_reflection")).all()
    assert not reflection.sensor_anomalous[:, MAGNETOMETER].any()
    assert (dipole.sensor_anomalous[:, MAGNETOMETER]
            == dipole.active("panel_dipole")).all()
    assert passes[2].labels == [] and not passes[2].anomalous.any()


def test_read_dataset_of_fdir_dataset_filters_by_scenario_and_seed(tmp_path):
    out = tmp_path / "data"
    done = subprocess.run(
        [sys.executable, "-m", "fdir.service.cli", "dataset", "--scenarios",
         str(EXAMPLES / "sun_reflection.toml"), str(EXAMPLES / "panel_dipole.toml"),
         "--seeds", "2", "--out", str(out), "--orbits", "0.05", "--quiet"],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    every = read_dataset(out)
    assert [(Path(p.scenario).stem, p.seed) for p in every] == [
        ("sun_reflection", 1), ("sun_reflection", 2), ("panel_dipole", 1), ("panel_dipole", 2)]
    assert all(len(p) == 284 for p in every)
    dipoles = read_dataset(out, scenarios=["panel_dipole"], seeds=[2])
    assert [(p.file, p.satellite, p.seed) for p in dipoles] == [
        ("pass-0003.mcap", "cubesat-dipole", 2)]
    by_path = read_dataset(out, scenarios=[str(EXAMPLES / "sun_reflection.toml")], seeds=[1])
    assert [p.file for p in by_path] == ["pass-0000.mcap"]


def _rewritten(source: Path, out: Path, change) -> Path:
    """`source` copied to `out` with `change(kind, message)` applied to every message: the
    message to write, or None to leave it out."""
    with McapRecorder(out) as recorder:
        for topic, _, payload, log_ns in read_messages(source):
            kind = parse_key(topic)[1]
            message = change(kind, orjson.loads(payload))
            if message is not None:
                recorder.write(topic, kind, orjson.dumps(message), log_ns)
    return out


def test_reader_refuses_a_pass_missing_a_message_and_a_directory_without_index(dataset,
                                                                              tmp_path):
    broken = _rewritten(dataset / "pass-0002.mcap", tmp_path / "broken.mcap", lambda kind, m: (
        None if kind == "estimate" and m["source"]["sequence"] == 100 else m))
    with pytest.raises(PassError, match="1 of 3403 steps have no estimate message .*sequence 100"):
        read_pass(broken)
    with pytest.raises(PassError, match="no index.json"):
        read_dataset(tmp_path)


def test_reader_refuses_a_message_not_as_fdir_writes_it_and_leaves_the_collector_as_it_was(
        dataset, tmp_path):
    source = dataset / "pass-0002.mcap"
    odd = _rewritten(source, tmp_path / "odd.mcap", lambda kind, m: (
        {**m, "wheel_torque_nm": None} if kind == "actuators" and m["source"]["sequence"] == 7
        else m))
    # read_pass pauses the garbage collector while it parses, and must not leave it off
    for enabled in (True, False):
        (gc.enable if enabled else gc.disable)()
        try:
            with pytest.raises(PassError, match=r"actuators message \d+ of 3403 is not as fdir "
                               r"writes it \(.*`\$\.wheel_torque_nm`\)"):
                read_pass(odd)
            assert gc.isenabled() is enabled
            assert len(read_pass(source)) == 3403
            assert gc.isenabled() is enabled
        finally:
            gc.enable()


def test_reader_refuses_a_message_nested_too_deep_and_a_pass_of_two_satellites(dataset,
                                                                                tmp_path):
    source = dataset / "pass-0002.mcap"
    deep, shared = tmp_path / "deep.mcap", tmp_path / "shared.mcap"
    with McapRecorder(deep) as nested, McapRecorder(shared) as two:
        for topic, _, payload, log_ns in read_messages(source):
            satellite, kind = parse_key(topic)
            odd = (b'{"unused":' + b"[" * 5000 + b"]" * 5000 + b"," + payload[1:]
                   if kind == "sensors" and orjson.loads(payload)["sequence"] == 3 else payload)
            nested.write(topic, kind, odd, log_ns)
            two.write(topic, kind, payload, log_ns)
            if kind == "truth":  # another satellite's truth in the same file
                two.write(topic.replace(satellite, "other-sat"), kind, payload, log_ns)
    with pytest.raises(PassError, match=r"sensors message \d+ of 3403 is not as fdir writes it "
                                        r"\(nested too deep\)"):
        read_pass(deep)
    with pytest.raises(PassError, match=r"the messages of 2 satellites \(.*, other-sat\); a "
                                        r"dataset pass is one satellite's"):
        read_pass(shared)


def test_reader_refuses_an_innovation_of_the_wrong_size(dataset, tmp_path):
    def longer_residual(kind, m):
        if kind == "estimate" and m["source"]["sequence"] == 9:
            m["innovations"]["horizon_sensor"]["residual"].append(0.0)
        return m

    odd = _rewritten(dataset / "pass-0002.mcap", tmp_path / "odd.mcap", longer_residual)
    with pytest.raises(PassError, match=r"estimate message \d+ of 3403 is not as fdir writes it "
                       r"\(.*length 3.*`\$\.innovations\.horizon_sensor\.residual`\)"):
        read_pass(odd)


# --- rolling LOF ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lof(passes):
    return RollingLOF(k=20).fit(measurements(passes[2]))


def test_lof_equals_scikit_learn_novelty_lof(passes, lof):
    reference = (measurements(passes[2]) - lof.mean_) / lof.scale_
    queries = np.vstack([measurements(p)[::7] for p in passes])
    sklearn = LocalOutlierFactor(n_neighbors=20, novelty=True).fit(reference)
    ours = lof.score(queries)
    assert np.abs(ours - -sklearn.score_samples((queries - lof.mean_) / lof.scale_)).max() < 1e-9
    assert np.abs(lof.lrd_ - sklearn._lrd).max() < 1e-9 * np.abs(lof.lrd_).max()
    streamed = np.array([lof.score_one(x) for x in queries[:300]])
    assert np.abs(streamed - ours[:300]).max() < 1e-9


def test_lof_is_about_one_on_held_out_nominal_and_above_two_in_the_reflection(passes, lof):
    held_out = lof.score(measurements(passes[3]))  # nominal, another seed
    reflection = passes[0]
    active = reflection.active("sun_reflection")
    during = lof.score(measurements(reflection))[active]
    print(f"LOF held-out nominal: median {np.median(held_out):.3f}, p95 "
          f"{np.percentile(held_out, 95):.3f}; reflection active ({active.sum()} samples): "
          f"median {np.median(during):.1f}, min {during.min():.2f}, "
          f"share above 2 {np.mean(during > 2):.3f}")
    assert 0.9 <= np.median(held_out) <= 1.2
    assert np.median(during) > 4.0 and np.mean(during > 2.0) > 0.9


def test_lof_window_streaming_equals_batch_and_scikit_learn(passes, lof):
    model = RollingLOF(k=10, window=40).fit(measurements(passes[2]))
    X = measurements(passes[0])[1000:1300]
    streamed = [model.score_one(x) for x in X]
    reference, own = model.score(X)
    assert np.abs(np.array([s[0] for s in streamed]) - reference).max() < 1e-9
    streamed_own = np.array([s[1] for s in streamed])
    assert np.isnan(streamed_own[:11]).all() and np.isnan(own[:11]).all()
    assert np.abs(streamed_own[11:] - own[11:]).max() < 1e-9
    Z = (X - model.mean_) / model.scale_
    for t in (11, 39, 40, 41, 150, 299):
        window = LocalOutlierFactor(n_neighbors=10, novelty=True).fit(Z[max(0, t - 40):t])
        assert own[t] == pytest.approx(-window.score_samples(Z[t:t + 1])[0], abs=1e-9)
    model.reset()
    assert np.isnan(model.score_one(X[0])[1])
    # against the window alone: the same numbers, and the arrays hold no reference
    alone = RollingLOF(k=10, window=40, reference=False).fit(measurements(passes[2]))
    assert np.array_equal(alone.score(X), own, equal_nan=True)
    assert np.array_equal([alone.score_one(x) for x in X], own, equal_nan=True)
    params, arrays = alone.to_arrays()
    assert params["reference"] is False and sorted(arrays) == ["mean", "scale"]
    again = RollingLOF.from_arrays(json.loads(json.dumps(params)), arrays)
    assert np.array_equal(again.score(X), own, equal_nan=True)
    with pytest.raises(ValueError, match="needs a window"):
        RollingLOF(k=10, reference=False).fit(measurements(passes[2]))


def test_lof_window_kernel_equals_scikit_learn_over_a_long_stream():
    """The neighbour lists kept from step to step (models/lof.py) give each step the LOF that
    scikit-learn computes from scratch over the same window, also where an outlier burst
    enters and leaves the window."""
    rng = np.random.default_rng(11)
    X = rng.normal(size=(1200, 9))
    X[600:615] += 4.0
    model = RollingLOF(k=20, window=100, reference=False).fit(rng.normal(size=(500, 9)))
    own = model.score(X)
    Z = (X - model.mean_) / model.scale_
    for t in range(21, len(X), 3):
        window = LocalOutlierFactor(n_neighbors=20, novelty=True).fit(Z[max(0, t - 100):t])
        assert own[t] == pytest.approx(-window.score_samples(Z[t:t + 1])[0], abs=1e-9), t
    assert own[600] > 2.0 and np.median(own[200:600]) < 1.2


def test_lof_round_trips_through_json_and_npz(passes, lof, tmp_path):
    params, arrays = lof.to_arrays()
    (tmp_path / "lof.json").write_text(json.dumps(params))
    np.savez(tmp_path / "lof.npz", **arrays)
    with np.load(tmp_path / "lof.npz", allow_pickle=False) as stored:
        again = RollingLOF.from_arrays(json.loads((tmp_path / "lof.json").read_text()),
                                       dict(stored))
    X = measurements(passes[0])[::5]
    assert np.array_equal(again.score(X), lof.score(X))
    assert [again.score_one(x) for x in X[:50]] == [lof.score_one(x) for x in X[:50]]
    arrays["lrd"] = arrays["lrd"][:-1]
    with pytest.raises(ValueError, match="do not fit together"):
        RollingLOF.from_arrays(params, arrays)


# --- regression innovation -------------------------------------------------------------------

def test_regression_recovers_a_known_linear_system():
    rng = np.random.default_rng(3)
    n, m, steps = 4, 2, 3000
    A = 0.9 * np.linalg.qr(rng.normal(size=(n, n)))[0]
    B = rng.normal(size=(n, m))
    c = rng.normal(size=n)
    X, Y = np.zeros((steps, n)), rng.normal(size=(steps, m))
    X[0] = rng.normal(size=n)
    for k in range(steps - 1):
        X[k + 1] = A @ X[k] + B @ Y[k] + c + 1e-6 * rng.normal(size=n)
    model = RegressionInnovation(window=10).fit([(X, Y, None)])
    # the model lives in standardised coordinates z = (x - mean) / scale
    S = np.diag(model.scale_)
    assert np.allclose(S @ model.A_ @ np.linalg.inv(S), A, atol=1e-5)
    assert np.allclose(S @ model.B_, B, atol=1e-5)
    innovations, savma = model.transform(X, Y)
    assert np.abs(innovations).max() < 1e-4 and savma.max() < 1e-8
    # a step of 0.1 in one channel: the innovation shows it at once, SAVMA for N steps
    X[2000:, 0] += 0.1 * model.scale_[0]
    innovations, savma = model.transform(X, Y)
    assert innovations[2000, 0] == pytest.approx(0.1, abs=1e-3)
    assert (savma[2000:2010] > 1e-4).all() and savma[1990:2000].max() < 1e-8


def test_regression_streaming_equals_batch_and_eq_6_8(passes):
    model = RegressionInnovation(gain=0.001, window=30).fit(
        [regression_inputs(passes[2]), regression_inputs(passes[3])])
    X, Y, valid = regression_inputs(passes[0])
    streamed = [model.update(X[k], Y[k], valid[k]) for k in range(len(X))]
    innovations, savma = model.transform(X, Y, valid)
    np.testing.assert_allclose(np.array([s[0] for s in streamed]), innovations, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array([s[1] for s in streamed]), savma, rtol=1e-12, atol=1e-9)
    for k in (0, 5, 29, 30, 1234):
        window = innovations[max(0, k - 29):k + 1]
        assert savma[k] == pytest.approx(np.abs(window.T @ window / len(window)).sum(), rel=1e-12)
    # a channel without a reading at k or k-1 has no innovation
    sun = slice(3, 6)
    gaps = ~valid[1:, 3] | ~valid[:-1, 3]
    assert gaps.any() and (innovations[1:][gaps][:, sun] == 0.0).all()
    assert (innovations[0] == 0.0).all()


def test_regression_savma_is_small_on_held_out_nominal_and_rises_with_the_dipole(passes):
    model = RegressionInnovation().fit([regression_inputs(passes[2])])
    held_out = model.transform(*regression_inputs(passes[3]))[1]
    dipole = passes[1]
    savma = model.transform(*regression_inputs(dipole))[1]
    active = dipole.active("panel_dipole")
    print(f"SAVMA held-out nominal: median {np.median(held_out):.4f}; panel dipole active: "
          f"median {np.median(savma[active]):.4f}, inactive {np.median(savma[~active]):.4f}")
    assert np.median(savma[active]) > 10 * np.median(held_out)


def test_regression_round_trips_through_json_and_npz(passes, tmp_path):
    model = RegressionInnovation(window=20).fit([regression_inputs(passes[2])])
    params, arrays = model.to_arrays()
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    buffer.seek(0)
    with np.load(buffer, allow_pickle=False) as stored:
        again = RegressionInnovation.from_arrays(json.loads(json.dumps(params)), dict(stored))
    X, Y, valid = regression_inputs(passes[0])
    for a, b in zip(again.transform(X, Y, valid), model.transform(X, Y, valid)):
        assert np.array_equal(a, b)
    assert all(np.array_equal(again.update(X[k], Y[k], valid[k])[0],
                              model.update(X[k], Y[k], valid[k])[0]) for k in range(100))


# --- NIS ---------------------------------------------------------------------------------------

def test_nis_streaming_from_messages_equals_batch_from_the_reader(dataset, passes):
    reflection = passes[0]
    estimates = messages_by_step(dataset / reflection.file)["estimate"]
    features = SensorNIS()
    streamed = [features.update(estimates[int(k)]) for k in reflection.sequence]
    nis, applied = features.transform(reflection.residual, reflection.covariance,
                                      reflection.innovation_valid, reflection.applied)
    stream_nis = np.array([s[0] for s in streamed])
    assert np.array_equal(np.isnan(stream_nis), np.isnan(nis))
    assert np.array_equal(np.isnan(nis), ~reflection.innovation_valid)
    # the table's NIS is the stream's to the bit: training and serving see the same values
    assert np.array_equal(stream_nis, nis, equal_nan=True)
    assert np.array_equal(np.array([s[1] for s in streamed]), applied)
    # the closed form against a linear solve, where there is a reading
    t, j = np.nonzero(reflection.innovation_valid)
    e, S = reflection.residual[t, j], reflection.covariance[t, j]
    solved = np.einsum("ti,ti->t", e, np.linalg.solve(S, e[..., None])[..., 0])
    np.testing.assert_allclose(nis[t, j], solved, rtol=1e-9)
    # the baseline's statistic is this same NIS
    decision = InnovationChiSquare().update(estimates[int(reflection.sequence[2000])])
    for sensor, value in decision.statistic.items():
        assert value == nis[2000, SENSORS.index(sensor)]


def test_nis_rows_is_the_scalar_form_to_the_bit_where_s_is_not_positive_definite():
    rng = np.random.default_rng(3)
    residual, covariance = rng.normal(size=(500, 3)), rng.normal(size=(500, 3, 3))
    covariance[0], covariance[1], covariance[2] = 0.0, np.nan, -np.eye(3)
    scalar = [InnovationChiSquare.nis(e.tolist(), S.tolist())
              for e, S in zip(residual, covariance)]
    rows = nis_rows(residual, covariance)
    assert np.array_equal(rows, scalar, equal_nan=True)
    assert rows[0] == rows[2] == np.inf and np.isnan(rows[1])
    assert np.isinf(rows).sum() > 100  # random matrices: many not positive definite


# --- windowed innovation tests ----------------------------------------------------------------

def _innovation_arrays(estimate: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(residual (4, 3), covariance (4, 3, 3), valid (4,)) of one estimate message, as
    service.passes.Pass holds them: NaN for a sensor the message leaves out."""
    residual = np.full((len(SENSORS), 3), np.nan)
    covariance = np.full((len(SENSORS), 3, 3), np.nan)
    valid = np.zeros(len(SENSORS), dtype=bool)
    for j, sensor in enumerate(SENSORS):
        entry = estimate["innovations"].get(sensor)
        if entry is not None:
            residual[j], covariance[j], valid[j] = entry["residual"], entry["covariance"], \
                entry["valid"]
    return residual, covariance, valid


def test_innovation_window_streaming_from_messages_equals_batch_and_a_direct_sum(dataset,
                                                                                  passes):
    from fdir.models.innovation_window import CAP, InnovationWindow

    reflection = passes[0]
    estimates = messages_by_step(dataset / reflection.file)["estimate"]
    window = InnovationWindow(nis_window=7, bias_window=25)
    streamed = [window.update(*_innovation_arrays(estimates[int(k)]))
                for k in reflection.sequence]
    stream_nis = np.array([s[0] for s in streamed])
    stream_bias = np.array([s[1] for s in streamed])
    batch_nis, batch_bias = window.transform(reflection.residual, reflection.covariance,
                                             reflection.innovation_valid)
    np.testing.assert_allclose(stream_nis, batch_nis, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(stream_bias, batch_bias, rtol=1e-9, atol=1e-9)
    # a direct computation at some steps: sums over the valid readings of the window, solved
    nis, _ = SensorNIS().transform(reflection.residual, reflection.covariance,
                                   reflection.innovation_valid, reflection.applied)
    valid = reflection.innovation_valid
    checked = 0
    for t in (3, 400, 1500, 2500, len(reflection) - 1):
        for j in range(len(SENSORS)):
            rows = np.arange(max(0, t - 24), t + 1)
            rows = rows[valid[rows, j]]
            short = np.arange(max(0, t - 6), t + 1)
            short = short[valid[short, j]]
            if not len(rows):
                assert batch_bias[t, j] == 0.0
                continue
            e = reflection.residual[rows, j].sum(axis=0)
            S = reflection.covariance[rows, j].sum(axis=0)
            expected = min(e @ np.linalg.solve(S, e), CAP)
            assert batch_bias[t, j] == pytest.approx(expected, rel=1e-9)
            expected_nis = min(np.mean(nis[short, j]), CAP) if len(short) else 0.0
            assert batch_nis[t, j] == pytest.approx(expected_nis, rel=1e-9, abs=1e-12)
            checked += 1
    assert checked >= 10
    # nominal: the mean NIS is of the order of the readings' degrees of freedom, and the
    # mean-innovation statistic of a χ² with 3 (mean 3), both far below the reflection's
    nominal = passes[2]
    nominal_nis, nominal_bias = window.transform(nominal.residual, nominal.covariance,
                                                 nominal.innovation_valid)
    magnetometer = nominal.innovation_valid[:, MAGNETOMETER]
    assert 0.5 < np.median(nominal_nis[magnetometer, MAGNETOMETER]) < 4.0
    assert 0.3 < np.median(nominal_bias[magnetometer, MAGNETOMETER]) < 6.0
    struck = reflection.active("sun_reflection")
    assert np.median(batch_nis[struck, SUN]) > 100 * np.median(nominal_nis[:, SUN][
        nominal.innovation_valid[:, SUN]])


def test_innovation_window_sums_are_numpys_sliding_window_sums_to_the_bit():
    # the bundles were trained on numpy's sums; the compiled ones must give the same bits
    from numpy.lib.stride_tricks import sliding_window_view

    from fdir.models.innovation_window import _window_sums

    rng = np.random.default_rng(5)
    for shape in ((700, 4), (700, 4, 3), (700, 4, 3, 3), (40, 4, 3)):
        x = rng.normal(size=shape) * 10.0 ** rng.integers(-9, 3, size=shape)
        x[rng.random(shape) < 0.3] = 0.0
        for window in (1, 10, 60):
            padded = np.concatenate([np.zeros((window - 1, *shape[1:])), x])
            expected = sliding_window_view(padded, window, axis=0).sum(axis=-1)
            got = _window_sums(x, window)
            assert got.shape == x.shape
            assert np.array_equal(got.view(np.int64), expected.view(np.int64)), (shape, window)


def test_the_compiled_steps_give_the_bits_of_their_python_and_numpy_readings():
    # the served features run in compiled code, the bundles were trained on numpy's and
    # Python's arithmetic: each kernel must give the same bits, not merely close ones
    from fdir.models.baseline import InnovationChiSquare
    from fdir.models.innovation_window import InnovationWindow, nis_one
    from fdir.models.regression_innovation import RegressionInnovation, _pairwise_sum

    rng = np.random.default_rng(11)
    for n in [*range(0, 40), 127, 128, 129, 143, 144, 145, 255, 256, 257, 300, 1000]:
        a = np.abs(rng.normal(size=n)) * 10.0 ** rng.integers(-12, 3, size=n)
        assert _pairwise_sum(a).hex() == a.sum().hex() if n else _pairwise_sum(a) == 0.0, n
    for _ in range(500):
        e = rng.normal(size=3) * 1e-3
        L = rng.normal(size=(3, 3)) * 1e-3
        S = L @ L.T + (rng.random() < 0.2) * rng.normal(size=(3, 3)) * 1e-6
        assert nis_one(e, S) == InnovationChiSquare.nis(e.tolist(), S.tolist())
    model = RegressionInnovation(window=7)
    n = 12
    model.mean_, model.scale_ = rng.normal(size=n), rng.random(n) + 0.5
    # Fortran-ordered, as `fit` leaves them and the bundles' arrays load
    model.A_, model.B_ = np.asfortranarray(rng.normal(size=(n, n)) * 0.1), \
        np.asfortranarray(rng.normal(size=(n, 6)))
    model.c_ = rng.normal(size=n)
    model.reset()
    ring, prediction, last_valid = np.zeros((7, n)), None, None
    for k in range(40):
        x, y = rng.normal(size=n), rng.normal(size=6)
        valid = np.repeat(rng.random(4) > 0.2, 3)
        e, savma = model.update(x, y, valid)
        z = np.where(valid, (x - model.mean_) / model.scale_, 0.0)
        expected = np.zeros(n) if prediction is None else \
            np.where(valid & last_valid, z - prediction, 0.0)
        prediction = model.A_ @ z + model.B_ @ y + model.c_ + model.gain * expected
        last_valid = valid
        ring[k % 7] = expected
        rows = ring[:k + 1] if k < 7 else ring
        assert np.array_equal(e, expected), k
        assert savma.hex() == float(np.abs(rows.T @ rows / len(rows)).sum()).hex(), k
    with pytest.raises(ValueError, match="12 measurements, 12 valid flags and 6 torques"):
        model.update(np.zeros(n), np.zeros(6), np.ones(10, bool))
    with pytest.raises(ValueError, match=r"\(4, 3\) residuals"):
        InnovationWindow().push(np.zeros((5, 3)), np.zeros((5, 3, 3)), np.ones(5, bool))


def test_innovation_window_caps_a_covariance_that_is_not_positive_definite():
    from fdir.models.innovation_window import CAP, InnovationWindow

    window = InnovationWindow(nis_window=2, bias_window=2)
    residual = np.zeros((len(SENSORS), 3))
    residual[0] = [1e-3, 0.0, 0.0]
    covariance = np.broadcast_to(np.eye(3) * 1e-6, (len(SENSORS), 3, 3)).copy()
    covariance[1] = -np.eye(3)
    valid = np.array([True, True, False, False])
    mean_nis, bias = window.update(residual, covariance, valid)
    assert mean_nis[0] == pytest.approx(1.0) and bias[0] == pytest.approx(1.0)
    assert mean_nis[1] == CAP and bias[1] == CAP
    assert mean_nis[2] == 0.0 and bias[2] == 0.0
    with pytest.raises(ValueError, match="at least one step"):
        InnovationWindow(nis_window=0)


def test_a_dataset_pass_flown_with_the_oracle_keeps_the_estimate_and_says_so(dataset, passes,
                                                                              tmp_path):
    """The reflection pass of the fixture again, with perfect detection and isolation in the
    loop: the sun sensor is out of the filter while the reflection strikes, the estimate stays
    within a degree where without FDIR it diverges, and the index and the reader say how the
    pass was flown."""
    entry = run_pass(PassPlan(index=0, scenario=str(EXAMPLES / "sun_reflection.toml"), seed=1,
                              epoch_offset_s=0.0, orbits=ORBITS, file="oracle.mcap",
                              fdir="oracle", recovery="reset"), str(tmp_path))
    assert (entry["fdir"], entry["recovery"]) == ("oracle", "reset")
    flown = read_pass(tmp_path / "oracle.mcap", entry)
    without = passes[0]
    assert without.fdir is None and flown.fdir == "oracle"
    # the reflection strikes where the attitude lets it: less often on a sun-pointing one
    struck = flown.active("sun_reflection")
    assert 5 <= struck.sum() < without.active("sun_reflection").sum()
    # an exclusion takes effect at the step after the one that decided it
    onsets = np.flatnonzero(np.diff(np.concatenate([[False], struck])).astype(bool) & struck)
    after_onset = struck.copy()
    after_onset[onsets] = False
    assert flown.excluded[after_onset, SUN].all()
    assert not flown.excluded[~struck, MAGNETOMETER].any()
    # (both start 10 degrees off, as the scenario says)
    assert entry["attitude_error_deg"]["mean"] < 0.5
    assert json.loads((dataset / "index.json").read_text())["passes"][0]["attitude_error_deg"][
        "mean"] > 5.0


def test_a_late_oracle_fails_a_sensor_from_its_delayed_reading_on():
    from fdir.models.oracle import TruthLabels, TruthOracle

    labels = TruthLabels()
    oracle = TruthOracle(labels, delay_steps=2)
    affected = [0, 1, 1, 1, 1, 0, 1, 1, 1]
    failing = []
    for k, hit in enumerate(affected):
        labels.observe({"session": "s", "sequence": k, "anomalies": [
            {"kind": "bias", "affects": ["magnetometer"]}] if hit else []})
        estimate = {"source": {"session": "s", "sequence": k},
                    "innovations": {"magnetometer": {"valid": True},
                                    "sun_sensor": {"valid": True}}}
        failing.append(oracle.update(estimate).failing == {"magnetometer"})
    # the third affected reading in a row on; the run starts again after a clear step
    assert failing == [False, False, False, True, True, False, False, False, True]
    assert "2 steps late" in oracle.model_version
    assert "late" not in TruthOracle(labels).model_version
