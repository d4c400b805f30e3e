"""Evaluation: the event-wise scores on hand-made arrays whose answers are worked out here, and
`fdir evaluate` on the small dataset of test_models (a magnetometer bias, horizon-sensor
noise, nominal; seeds 1 and 2)."""

import json
import subprocess
import sys

import numpy as np
import pytest
from cli_helpers import fdir, one_line_error

from fdir.models import bundle
from fdir.models.scoring import (EventCounts, alarm_onsets, correct_isolation, delay_summary,
                                 detection_delays_s, event_counts, event_scores, f_beta,
                                 per_30_orbits, runs)
from fdir.service.evaluate import (EvaluateError, batch_bundle, evaluate, step_messages,
                                   stream_bundle, table_bundle)
from fdir.service.passes import read_dataset
from fdir.service.train import train
from fdir.telemetry import SENSORS
from test_features import messages_by_step
import test_models

dataset = test_models.dataset  # the six short passes, simulated once per module
B = np.array  # short: the arrays below are written as 0/1 lists


def bools(*values):
    return B(values, dtype=bool)


# --- the scores, by hand ------------------------------------------------------------------

def test_runs_at_the_edges():
    starts, ends = runs(bools(1, 1, 0, 1, 0, 0, 1))
    assert starts.tolist() == [0, 3, 6] and ends.tolist() == [2, 4, 7]
    assert [a.tolist() for a in runs(bools(0, 0))] == [[], []]
    assert [a.tolist() for a in runs(bools(1, 1, 1))] == [[0], [3]]
    assert alarm_onsets(bools(1, 0, 1, 1, 0, 1)) == 3 and alarm_onsets(bools()) == 0


def test_an_alarm_run_into_an_event_detects_it_and_one_outside_is_a_false_alarm():
    # events: steps 1-2 and 5-7; alarm runs: 0-1 (runs into the first event) and 9
    anomalous = bools(0, 1, 1, 0, 0, 1, 1, 1, 0, 0)
    alarms = bools(1, 1, 0, 0, 0, 0, 0, 0, 0, 1)
    counts = event_counts(anomalous, alarms)
    assert counts == EventCounts(events=2, detected=1, isolated=0, false_alarms=1,
                                 nominal_steps=5, alarmed_nominal_steps=2)
    scores = event_scores(counts)
    # TNR = 1 - 2/5; precision = 1 / (1 + 1) x 0.6; recall = 1/2
    assert scores["tnr"] == pytest.approx(0.6)
    assert scores["precision"] == pytest.approx(0.3) and scores["recall"] == 0.5
    # F0.5 = 1.25 x 0.3 x 0.5 / (0.25 x 0.3 + 0.5)
    assert scores["f05"] == pytest.approx(0.1875 / 0.575)
    assert detection_delays_s(anomalous, alarms, np.arange(10.0)).tolist() == [0.0]


def test_the_summary_lists_the_events_missed_and_the_false_alarm_runs():
    from fdir.service.evaluate import Outputs, score
    from fdir.service.experiment_runs import FlownPass

    # a bias on steps 1-2 (found), a reflection on 5-7 (missed); a sun-sensor alarm on 9
    active = B([[0, 0], [1, 0], [1, 0], [0, 0], [0, 0], [0, 1], [0, 1], [0, 1], [0, 0], [0, 0]],
               dtype=bool)
    flown = FlownPass(scenario="two.toml", t_s=np.arange(10.0) * 2.0, sequence=np.arange(10),
                      labels=[("bias", ("magnetometer",)), ("sun_reflection", ("sun_sensor",))],
                      label_active=active)
    out = Outputs(10)
    out.alarms = bools(0, 1, 0, 0, 0, 0, 0, 0, 0, 1)
    out.implicated[1, SENSORS.index("magnetometer")] = True
    out.implicated[9, SENSORS.index("sun_sensor")] = True
    summary = score([flown], [out], {})
    assert summary["missed_events"] == [{"pass": "two.toml", "start_s": 10.0, "end_s": 14.0,
                                         "kinds": ["sun_reflection"]}]
    assert summary["false_alarm_runs"] == [{"pass": "two.toml", "start_s": 18.0,
                                            "end_s": 18.0, "sensors": ["sun_sensor"]}]
    assert summary["event"]["events"] == 2 and summary["event"]["false_alarms"] == 1


def test_several_alarm_runs_in_one_event_count_once_and_events_at_both_edges():
    anomalous = bools(1, 1, 1, 1, 0, 0, 1, 1)
    alarms = bools(0, 1, 0, 1, 0, 0, 0, 1)
    counts = event_counts(anomalous, alarms)
    assert (counts.events, counts.detected, counts.false_alarms) == (2, 2, 0)
    scores = event_scores(counts)
    assert (scores["precision"], scores["recall"], scores["f05"], scores["tnr"]) == \
        (1.0, 1.0, 1.0, 1.0)
    t_s = B([0, 1, 2, 3, 4, 5, 6, 6.5])
    delays = detection_delays_s(anomalous, alarms, t_s)
    assert delays.tolist() == [1.0, 0.5]  # steps 1 - 0 and 7 - 6
    # p95 interpolates between 0.5 and 1.0: 0.5 + 0.95 x 0.5
    assert delay_summary(delays) == {"median": 0.75, "p95": pytest.approx(0.975), "events": 2}


def test_scored_by_kind_an_alarm_on_another_kind_is_neither_hit_nor_false_alarm():
    anomalous = bools(0, 1, 1, 0, 1, 1, 0)
    kind_a = bools(0, 1, 1, 0, 0, 0, 0)
    kind_b = bools(0, 0, 0, 0, 1, 1, 0)
    alarms = bools(0, 0, 0, 0, 1, 0, 1)  # on b's event, and at step 6 (false)
    a = event_scores(event_counts(anomalous, alarms, events=kind_a))
    # no hit, one false alarm: precision 0 / 1 x TNR (2/3) = 0, recall 0
    assert (a["events"], a["true_positives"], a["false_alarms"]) == (1, 0, 1)
    assert (a["precision"], a["recall"], a["f05"]) == (0.0, 0.0, 0.0)
    b = event_scores(event_counts(anomalous, alarms, events=kind_b))
    # precision 1/2 x 2/3 = 1/3; F0.5 = 1.25 x 1/3 / (0.25/3 + 1) = 5/13
    assert b["precision"] == pytest.approx(1 / 3) and b["recall"] == 1.0
    assert b["f05"] == pytest.approx(5 / 13)
    with pytest.raises(ValueError, match="must be anomalous steps"):
        event_counts(bools(0, 1), bools(0, 0), events=bools(1, 1))
    with pytest.raises(ValueError, match="one shape"):
        event_counts(bools(0, 1), bools(0, 0, 1))


def test_empty_cases_are_none_not_nan():
    quiet = event_scores(event_counts(bools(0, 0, 0, 0, 0), bools(0, 0, 0, 0, 0)))
    assert (quiet["precision"], quiet["recall"], quiet["f05"], quiet["tnr"]) == \
        (None, None, None, 1.0)
    false_only = event_scores(event_counts(bools(0, 0, 0, 0, 0), bools(0, 1, 0, 0, 0)))
    assert (false_only["precision"], false_only["recall"], false_only["f05"]) == \
        (0.0, None, None)
    missed = event_scores(event_counts(bools(0, 1, 1, 0), bools(0, 0, 0, 0)))
    assert (missed["precision"], missed["recall"], missed["f05"]) == (None, 0.0, 0.0)
    # every step anomalous: no TNR, the precision stands uncorrected
    flooded = event_scores(event_counts(bools(1, 1, 1), bools(0, 1, 0)))
    assert (flooded["tnr"], flooded["precision"], flooded["f05"]) == (None, 1.0, 1.0)
    assert event_scores(EventCounts())["f05"] is None
    assert delay_summary([]) == {"median": None, "p95": None, "events": 0}
    assert detection_delays_s(bools(0, 1), bools(0, 0), B([0.0, 1.0])).size == 0
    assert per_30_orbits(3, 0.0) is None and per_30_orbits(2, 60.0) == 1.0
    assert f_beta(None, None) is None and f_beta(0.0, 0.0) == 0.0


def test_channel_aware_isolation_needs_exactly_the_affected_sensors():
    mag, hor, sun = (SENSORS.index(s) for s in ("magnetometer", "horizon_sensor", "sun_sensor"))

    def sensors(*sets):
        out = np.zeros((len(sets), len(SENSORS)), bool)
        for i, s in enumerate(sets):
            out[i, list(s)] = True
        return out

    # pass 1: a magnetometer event at steps 1-3; step 1 blames two sensors, step 2 the right
    # one, step 4 is a false alarm
    anomalous_1 = bools(0, 1, 1, 1, 0)
    alarms_1 = bools(0, 1, 1, 0, 1)
    correct_1 = correct_isolation(alarms_1, sensors((), (mag, sun), (mag,), (mag,), (sun,)),
                                  sensors((), (mag,), (mag,), (mag,), ()))
    assert correct_1.tolist() == [False, False, True, False, False]  # step 3 has no alarm
    # pass 2: a horizon-sensor event detected at once, blamed on the magnetometer
    anomalous_2 = bools(1, 1, 0)
    alarms_2 = bools(1, 0, 0)
    correct_2 = correct_isolation(alarms_2, sensors((mag,), (), ()), sensors((hor,), (hor,), ()))
    assert not correct_2.any()
    counts = event_counts(anomalous_1, alarms_1, correct=correct_1) + \
        event_counts(anomalous_2, alarms_2, correct=correct_2)
    assert counts == EventCounts(events=2, detected=2, isolated=1, false_alarms=1,
                                 nominal_steps=3, alarmed_nominal_steps=1)
    detection = event_scores(counts)
    assert detection["precision"] == pytest.approx(2 / 3 * 2 / 3) and detection["recall"] == 1
    isolation = event_scores(counts, isolation=True)
    # precision 1/2 x 2/3, recall 1/2: F0.5 = 1.25 x 1/6 / (0.25/3 + 1/2) = 5/14
    assert isolation["precision"] == pytest.approx(1 / 3) and isolation["recall"] == 0.5
    assert isolation["f05"] == pytest.approx(5 / 14)
    # an anomaly that affects no sensor (a wheel) is isolated by an alarm that blames none
    assert correct_isolation(bools(1, 1), sensors((), (sun,)), sensors((), ())).tolist() == \
        [True, False]


# --- the bundle over dataset passes ---------------------------------------------------------

@pytest.fixture(scope="module")
def passes(dataset):
    return read_dataset(dataset)


@pytest.fixture(scope="module")
def tree_bundle(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "tree"
    train(dataset, "decision-tree", "decision-tree", out, features=["nis", "regression"],
          quiet=True)
    return out


def test_step_messages_are_the_recorded_ones_for_the_diagnosis(dataset, passes, tree_bundle):
    """The messages rebuilt from a pass drive the bundle exactly as the recorded ones."""
    p = passes[3]  # horizon noise, validation seed
    raw = messages_by_step(dataset / p.file)
    recorded = [(raw["sensors"][k], raw["actuators"][k], raw["estimate"][k])
                for k in map(int, p.sequence)]
    rebuilt = [step_messages(p, i) for i in range(len(p))]
    for (s, a, e), (s2, a2, e2) in zip(recorded, rebuilt):
        assert {k: s[k] for k in s2} == s2 and {k: a[k] for k in a2} == a2
        assert e2["innovations"] == e["innovations"] and e2["excluded"] == e["excluded"]
    loaded = bundle.load(tree_bundle)
    from_recorded = stream_bundle(loaded, p, recorded)
    from_rebuilt = stream_bundle(loaded, p, rebuilt)
    assert np.array_equal(from_recorded.score, from_rebuilt.score)
    assert np.array_equal(from_recorded.implicated, from_rebuilt.implicated)


@pytest.mark.parametrize("detector,isolator", [("decision-tree", "decision-tree"),
                                               ("isolation-forest", "svm")])
def test_the_stream_equals_the_batch_table_of_the_same_bundle(detector, isolator, dataset,
                                                              passes, tmp_path):
    out = tmp_path / "b"
    train(dataset, detector, isolator, out, features=["nis", "regression"], quiet=True,
          detector_params={"n_estimators": 30} if detector == "isolation-forest" else None,
          isolator_params={"max_samples": 800} if isolator == "svm" else None)
    loaded = bundle.load(out)
    for p in (passes[1], passes[3], passes[5]):
        streamed, batch = stream_bundle(loaded, p), batch_bundle(loaded, p)
        np.testing.assert_allclose(streamed.score, batch.score, rtol=1e-6, atol=1e-6)
        threshold = loaded.detector.threshold_
        clear = np.abs(batch.score - threshold) > 1e-4
        assert clear.mean() > 0.95
        assert np.array_equal(streamed.verdicts[clear], batch.verdicts[clear])
        # persistence 1/1: the served bundle isolates at every anomalous verdict, among the
        # sensors with a reading, what the isolator says over the table
        both = streamed.verdicts & batch.verdicts
        tested = p.innovation_valid[both]
        assert np.array_equal(streamed.isolated[both], batch.isolated[both] & tested)
        assert not streamed.isolated[~streamed.verdicts].any()
        # an alert opens at the first verdict that blames a sensor, is open at every such step
        # and blames the sensors isolated (it stays open the alert policy's calm steps after)
        blamed = streamed.isolated.any(axis=1)
        if blamed.any():
            first = np.flatnonzero(blamed)[0]
            assert not streamed.alarms[:first].any() and streamed.alarms[first]
        assert (streamed.alarms | ~blamed).all()
        assert (streamed.implicated | ~streamed.isolated).all()
        assert not (streamed.implicated & ~streamed.alarms[:, None]).any()
    assert batch_bundle(loaded, passes[1]).verdicts.any()


@pytest.mark.parametrize("detector,isolator", [("extended-isolation-forest", "random-forest"),
                                               ("innovation-chi2", "decision-tree")])
def test_the_table_decisions_are_the_served_stream(detector, isolator, dataset, passes,
                                                   tmp_path):
    """`fdir evaluate`'s table path (features as a table, the detector in one run, the
    isolator over the alarmed rows, the persistence rule over the verdicts) decides as the
    served bundle fed one step at a time: the same alerts, sensors and verdicts."""
    out = tmp_path / "b"
    train(dataset, detector, isolator, out, features=["nis", "window"], quiet=True,
          persistence=(3, 5), detector_params={"ntrees": 30}
          if detector == "extended-isolation-forest" else None)
    loaded = bundle.load(out)
    alarmed = 0
    for p in passes:
        streamed, table = stream_bundle(loaded, p), table_bundle(loaded, p)
        np.testing.assert_allclose(table.score, streamed.score, rtol=1e-12, atol=1e-12)
        for name in ("verdicts", "alarms", "implicated", "isolated"):
            assert np.array_equal(getattr(table, name), getattr(streamed, name)), name
        alarmed += int(table.alarms.sum())
    assert alarmed > 0  # the comparison saw alerts


def test_evaluate_a_chi_square_bundle_equals_the_baseline_block(dataset, passes, tmp_path):
    """A bundle whose detector is the chi-square test on the NIS columns decides where the
    baseline does, so their per-sample verdicts are the same; the baseline block comes from
    the estimate messages through models/baseline.py."""
    out = tmp_path / "chi2"
    train(dataset, "innovation-chi2", "decision-tree", out, features=["nis"], quiet=True)
    summary = evaluate(out, dataset, seeds=[2], baseline=True, quiet=True)
    chi2 = summary["innovation_chi2"]
    held_out = [p for p in passes if p.seed == 2]
    assert summary["samples"] == chi2["samples"] == sum(len(p) for p in held_out)
    assert summary["dataset"]["passes"] == 3 and summary["dataset"]["passes_seen_in_training"] == []
    assert summary["samples_per_second"] > 0 and chi2["samples_per_second"] > 0
    # the same per-sample verdicts; the alerts differ in when they close (the baseline's
    # statistic is the NIS, the bundle's the isolator's probability)
    assert summary["verdicts"] == chi2["verdicts"]
    assert summary["false_alerts"]["passes"] == chi2["false_alerts"]["passes"]
    assert set(summary["by_kind"]) == {"bias", "noise"}
    for kind in ("bias", "noise"):
        assert summary["by_kind"][kind]["event"] == chi2["by_kind"][kind]["event"]
        assert summary["by_kind"][kind]["passes"] == 1
    # the kinds' events make up the events
    assert summary["event"]["events"] == sum(summary["by_kind"][k]["event"]["events"]
                                             for k in ("bias", "noise"))
    # the baseline sees the 8 degree bias (test_models's test of the wrapped detector)
    assert summary["by_kind"]["bias"]["event"]["recall"] == 1.0
    assert summary["by_kind"]["bias"]["detection_delay_s"]["events"] >= 1
    # false alerts: the one anomaly-free held-out pass, 0.2 orbits of it
    assert summary["false_alerts"]["passes"] == 1
    assert summary["false_alerts"]["orbits"] == pytest.approx(0.2, rel=0.01)
    expected = 30 * summary["false_alerts"]["onsets"] / summary["false_alerts"]["orbits"]
    assert summary["false_alerts_per_30_orbits"] == pytest.approx(expected)
    for block in (summary, chi2):
        assert 0 <= block["isolation"]["true_positives"] <= block["event"]["true_positives"]
    json.dumps(summary, allow_nan=False)  # no NaN anywhere
    # evaluated on its own training passes, the bundle says so
    listed = evaluate(out, dataset, seeds=[1, 2], quiet=True)["dataset"]
    assert sorted(listed["passes_seen_in_training"]) == sorted(p.file for p in passes
                                                               if p.seed == 1)
    # and on the passes its threshold was calibrated on
    validation = json.loads((out / "model.json").read_text())["training"]["split"]
    assert validation["validation_seeds"] == [2]
    assert sorted(listed["passes_used_for_validation"]) == sorted(p.file for p in held_out)


def test_training_over_a_bundle_says_which_it_replaces(dataset, tmp_path, caplog):
    out = tmp_path / "chi2"
    train(dataset, "innovation-chi2", "decision-tree", out, features=["nis"], quiet=True)
    first = json.loads((out / "model.json").read_text())["version"]
    assert not any("replaced" in r.getMessage() for r in caplog.records)
    train(dataset, "innovation-chi2", "decision-tree", out, features=["nis"], quiet=True,
          frozen_repeats=None)
    [said] = [r.getMessage() for r in caplog.records if "replaced" in r.getMessage()]
    second = json.loads((out / "model.json").read_text())["version"]
    assert second != first
    assert said == (f"replaced the bundle in {out} (innovation-chi2+decision-tree {first}) "
                    f"with innovation-chi2+decision-tree {second}")


def test_fdir_evaluate_command(dataset, tree_bundle, tmp_path):
    summary_path = tmp_path / "summary.json"
    done = subprocess.run(
        [sys.executable, "-m", "fdir.service.cli", "evaluate", "--model", str(tree_bundle),
         "--dataset", str(dataset), "--seeds", "2", "--summary-json", str(summary_path),
         "--quiet"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    written = json.loads(summary_path.read_text())
    assert json.loads(done.stdout) == written
    assert written["model"]["name"] == "decision-tree+decision-tree"
    assert written["model"]["version"] == bundle.load(tree_bundle).version
    assert {"samples", "samples_per_second", "sample", "event", "isolation_f05",
            "detection_delay_s", "false_alerts_per_30_orbits", "missed_events",
            "false_alarm_runs", "by_kind"} <= set(written)
    assert set(written["event"]) >= {"precision", "recall", "f05"}
    assert "innovation_chi2" not in written

    def fails(*args):
        return one_line_error(fdir("evaluate", *args, timeout=300))

    assert "no model card" in fails("--model", str(tmp_path), "--dataset", str(dataset))
    assert "no index.json" in fails("--model", str(tree_bundle), "--dataset", str(tmp_path))
    assert "no pass to evaluate with seeds [7]" in fails(
        "--model", str(tree_bundle), "--dataset", str(dataset), "--seeds", "7")
    assert "folder" in fails("--model", str(tree_bundle), "--dataset", str(dataset),
                             "--summary-json", str(tmp_path / "none" / "s.json"))


def test_the_orbital_period_comes_from_the_scenario_or_the_option(dataset, tree_bundle,
                                                                  tmp_path):
    index = json.loads((dataset / "index.json").read_text())
    for entry in index["passes"]:
        entry["file"] = str(dataset / entry["file"])
        entry["scenario"] = str(tmp_path / "gone.toml")
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "index.json").write_text(json.dumps(index))
    with pytest.raises(EvaluateError, match="gone.toml.*give --orbit-period-s"):
        evaluate(tree_bundle, moved, seeds=[2], quiet=True)
    given = evaluate(tree_bundle, moved, seeds=[2], orbit_period_s=600.0, quiet=True)
    original = evaluate(tree_bundle, dataset, seeds=[2], quiet=True)
    duration_s = original["false_alerts"]["orbits"] * orbit_period_s(dataset)
    assert given["false_alerts"]["orbits"] == pytest.approx(duration_s / 600.0)
    assert given["event"] == original["event"]


def orbit_period_s(dataset_dir):
    """The plain scenario's period, as the dataset's own scenario file gives it."""
    from fdir.simulator.scenario import load

    entry = next(e for e in json.loads((dataset_dir / "index.json").read_text())["passes"]
                 if not e["anomalies"])
    return load(entry["scenario"]).orbit().period_s
