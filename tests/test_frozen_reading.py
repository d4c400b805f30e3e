"""The frozen-value check (models/frozen_reading.py): streaming equals batch; on a flown pass
with a stuck magnetometer it names that sensor, within two steps of the fault and only while
the fault holds; and a bundle trained with it implicates the sensor at once, in the served
stream and in `fdir evaluate`'s table alike."""

import json

import numpy as np
import pytest
from cli_helpers import fdir, one_line_error

from fdir.models import bundle
from fdir.models.frozen_reading import READINGS, FrozenReading
from fdir.service.dataset import plan, run_pass
from fdir.service.evaluate import stream_bundle, table_bundle
from fdir.service.passes import read_dataset
from fdir.service.train import TrainError, train
from fdir.telemetry import SENSORS
from test_features import messages_by_step
import test_models

dataset = test_models.dataset
STUCK = """[satellite]\nid = "cubesat-stuck"\n[[anomaly]]\nkind = "stuck"
sensor = "magnetometer"\nstart_s = 100\nduration_s = 80\n"""
MAG = SENSORS.index("magnetometer")


@pytest.fixture(scope="module")
def stuck(tmp_path_factory):
    root = tmp_path_factory.mktemp("stuck")
    (root / "stuck.toml").write_text(STUCK)
    out = root / "data"
    out.mkdir()
    entries = [run_pass(p, str(out)) for p in plan([str(root / "stuck.toml")], 1, 0.05)]
    (out / "index.json").write_text(json.dumps({"format": "fdir-dataset/1", "passes": entries}))
    return out, read_dataset(out)[0]


def _sensors(stuck_dir, p):
    raw = messages_by_step(stuck_dir / p.file)["sensors"]
    return [raw[int(k)] for k in p.sequence]


def test_a_run_of_identical_valid_readings_is_frozen_and_a_gap_does_not_end_it():
    check = FrozenReading(3)
    steps = [(1.0, True), (1.0, True), (2.0, True), (2.0, False), (2.0, True), (2.0, True),
             (-0.0, True), (0.0, True), (0.0, True), (3.0, False)]
    messages = [{"magnetometer_T": [v, 0.0, 0.0], "magnetometer_valid": ok,
                 "horizon_sensor": [0.0, 0.0, 1.0], "horizon_sensor_valid": False,
                 "sun_sensor": [0.0, 0.0, 0.0], "sun_sensor_valid": False, "star_tracker": []}
                 for v, ok in steps]
    streamed = [check.update(m) for m in messages]
    # 2.0 three times among the valid readings (the gap skipped), then -0.0 == 0.0 three times
    assert [("magnetometer" in f) for f in streamed] == \
        [False, False, False, False, False, True, False, False, True, False]
    readings = {s: np.array([m[READINGS[s]] if s != "star_tracker" else np.zeros((2, 3))
                             for m in messages]) for s in SENSORS}
    valid = np.array([[ok, False, False, False] for _, ok in steps])
    batch = FrozenReading(3).transform(readings, valid)
    assert batch[:, MAG].tolist() == [("magnetometer" in f) for f in streamed]
    assert not batch[:, 1:].any()
    # a hot swap carries the runs over: two readings seen before it, the third after it
    before, after = FrozenReading(3), FrozenReading(3)
    before.update(messages[0]), before.update(messages[1])
    after.adopt(before)
    assert after.update(messages[0]) == ("magnetometer",)
    for bad in (1, 2.5, True):
        with pytest.raises(ValueError, match="min_repeats"):
            FrozenReading(bad)


def test_a_stuck_magnetometer_is_frozen_within_two_steps_and_only_while_stuck(stuck):
    stuck_dir, p = stuck
    active = p.sensor_anomalous[:, MAG]
    assert active.any() and not active.all()
    readings = {s: getattr(p, f) for s, f in READINGS.items()}
    frozen = FrozenReading(3).transform(readings, p.sensor_valid)
    assert not frozen[~active].any()  # a live sensor's noise never repeats
    assert not frozen[:, [j for j in range(len(SENSORS)) if j != MAG]].any()
    onset = np.flatnonzero(active)[0]
    # the stuck model repeats the reading before the fault: the third equal one is onset + 1
    assert not frozen[onset, MAG] and frozen[onset + 1:][active[onset + 1:], MAG].all()
    check = FrozenReading(3)
    streamed = np.array([[s in frozen_now for s in SENSORS]
                         for frozen_now in map(check.update, _sensors(stuck_dir, p))])
    assert np.array_equal(streamed, frozen)


def test_a_bundle_with_the_check_implicates_the_stuck_sensor_in_the_stream_and_the_table(
        dataset, stuck, tmp_path):
    stuck_dir, p = stuck
    out = tmp_path / "b"
    train(dataset, "decision-tree", "decision-tree", out, features=["nis"], quiet=True,
          persistence=(3, 5))  # the check with 3 repeats is the default
    loaded = bundle.load(out)
    assert loaded.card["decision"] == {"persistence": [3, 5], "frozen_repeats": 3}
    streamed, table = stream_bundle(loaded, p), table_bundle(loaded, p)
    for name in ("verdicts", "alarms", "implicated", "isolated"):
        assert np.array_equal(getattr(table, name), getattr(streamed, name)), name
    onset = np.flatnonzero(p.sensor_anomalous[:, MAG])[0]
    assert streamed.implicated[onset + 1, MAG] and not streamed.implicated[:onset + 1, MAG].any()
    without = tmp_path / "none"
    train(dataset, "decision-tree", "decision-tree", without, features=["nis"], quiet=True,
          persistence=(3, 5), frozen_repeats=None)
    plain = bundle.load(without)
    assert "frozen_repeats" not in plain.card["decision"] and plain.version != loaded.version
    assert not stream_bundle(plain, p).implicated[onset + 1, MAG]  # the check, not the tree
    card = json.loads((out / "model.json").read_text())
    card["decision"]["frozen_repeats"] = 1
    (out / "model.json").write_text(json.dumps(card))
    with pytest.raises(bundle.BundleError, match="frozen_repeats"):
        bundle.load(out)
    with pytest.raises(TrainError, match="min_repeats"):
        train(dataset, "decision-tree", "decision-tree", tmp_path / "bad", quiet=True,
              frozen_repeats=1)
    for bad in ("1", "x"):
        one_line_error(fdir("train", "--dataset", dataset, "--detector", "decision-tree",
                            "--isolator", "decision-tree", "--frozen-repeats", bad,
                            "--out", tmp_path / "bad"), "--frozen-repeats", bad)
    assert not (tmp_path / "bad").exists()
