"""A trained bundle in the diagnosis pipeline: steps joined from sensors, actuators and
estimate whatever order their parts arrive in, the same alerts offline as in process, in the
closed loop with its version on every alert and command, and from the command line."""

import json
import time
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
from cli_helpers import one_line_error

from fdir import telemetry
from fdir.models import bundle
from fdir.models.served import ServedBundle
from fdir.models.vetting import RegistryError
from fdir.service.join import StepJoin
from fdir.service.loop import fly
from fdir.service.mcap_io import read_messages
from fdir.service.passes import read_dataset
from fdir.service.pipeline import DiagnosisPipeline
from fdir.service.train import train
from fdir.simulator.scenario import load
from fdir.telemetry import SENSORS
from test_models import ORBITS, dataset  # noqa: F401 (a fixture, shared)


@pytest.fixture(scope="module")
def trained(dataset):
    root = dataset.parent  # beside the scenario files the passes were flown from
    entries = json.loads((dataset / "index.json").read_text())["passes"]
    card = train(dataset, "decision-tree", "decision-tree", root / "bundle",
                 features=["nis", "regression"], quiet=True)
    return root, dataset, entries, card


def _diagnose(pipeline, messages):
    events = []
    for topic, payload in messages:
        events += pipeline.feed_bytes(topic, payload).events
    return [(e["source"]["sequence"], e["sensor"], e["event"], e["statistic"]) for e in events]


def test_a_step_is_joined_whatever_order_its_parts_come_in_and_bounded():
    dropped = Counter()
    join = StepJoin(("sensors", "actuators", "estimate"), dropped, max_pending=2)
    part = {"sensors": {"session": "s", "sequence": 1},
            "actuators": {"source": {"session": "s", "sequence": 1}},
            "estimate": {"source": {"session": "s", "sequence": 1}}}
    assert join.add("estimate", part["estimate"]) is None
    assert join.add("sensors", part["sensors"]) is None
    assert join.add("actuators", part["actuators"]) == part
    assert join.add("sensors", part["sensors"]) is None  # a resend of a step done with
    assert dropped == {"join_late": 1}
    for k in (2, 3, 4):  # three steps lacking their estimates: the oldest goes
        join.add("sensors", {"session": "s", "sequence": k})
        join.add("actuators", {"source": {"session": "s", "sequence": k}})
    assert dropped == {"join_late": 1, "join_missing_estimate": 1}


def test_offline_the_bundle_gives_the_same_alerts_whatever_the_order_within_a_step(trained):
    root, data, entries, card = trained
    entry = next(e for e in entries if "mag_bias" in e["scenario"])
    by_step = {}
    for topic, _, payload, _ in read_messages(data / entry["file"]):
        if topic.rsplit("/", 1)[-1] in ("sensors", "actuators", "estimate"):
            message = json.loads(payload)
            step = message["sequence"] if topic.endswith("/sensors") else \
                message["source"]["sequence"]
            by_step.setdefault(step, []).append((topic, payload))
    in_order = [m for k in sorted(by_step) for m in by_step[k]]
    reversed_within = [m for k in sorted(by_step) for m in reversed(by_step[k])]
    first = DiagnosisPipeline(ServedBundle.factory(root / "bundle"))
    second = DiagnosisPipeline(ServedBundle.factory(root / "bundle"))
    events = _diagnose(first, in_order)
    assert events == _diagnose(second, reversed_within)
    assert first.samples == second.samples == len(by_step)
    assert dict(first.dropped) == {} and dict(second.dropped) == {}
    assert any(sensor == "magnetometer" and event == "opened" for _, sensor, event, _ in events)


def test_the_watermark_carries_the_decision_and_the_features_the_table_holds(trained):
    root, data, entries, card = trained
    index = next(i for i, e in enumerate(entries) if "mag_bias" in e["scenario"])
    table, names = bundle.load(root / "bundle").features.table(read_dataset(data)[index])
    pipeline = DiagnosisPipeline(ServedBundle.factory(root / "bundle"))
    diagnosed = []
    for topic, _, payload, _ in read_messages(data / entries[index]["file"]):
        out = pipeline.feed_bytes(topic, payload)
        if out.diagnosed is not None:
            assert telemetry.decode("diagnosed", telemetry.encode(out.diagnosed))
            diagnosed.append(out.diagnosed)
    assert len(diagnosed) == len(table)
    assert [d["features"]["savma"] for d in diagnosed] == pytest.approx(
        table[:, names.index("regression_savma")].tolist(), rel=1e-9)
    assert {d["threshold"] for d in diagnosed} == {0.5}
    alarmed = {s for d in diagnosed for s, v in d["statistic"].items() if v >= 0.5}
    assert "magnetometer" in alarmed


def test_the_bundle_in_the_closed_loop_names_its_version(trained):
    root, _, _, card = trained
    scenario = load(root / "mag_bias.toml")
    result = fly(scenario, str(root / "bundle"), "reset",
                 duration_s=scenario.duration_s(orbits=ORBITS))
    version = f"{card['name']}@{card['version']}"
    assert result.summary["fdir"]["model_version"] == version
    opened = [e for e in result.events if e["event"] == "opened"]
    assert opened and {e["detector"] for e in result.events} == {version}
    assert any(e["sensor"] == "magnetometer" for e in opened)
    assert result.commands and {c["model_version"] for c, _ in result.commands} == {version}
    assert all(status == "ack" for _, status in result.commands)


def test_simulate_and_diagnose_take_a_bundle_on_the_command_line(trained, tmp_path):
    root, data, entries, card = trained
    cli = [sys.executable, "-m", "fdir.service.cli"]
    done = subprocess.run([*cli, "simulate", "--scenario", str(root / "mag_bias.toml"),
                           "--duration-s", "200", "--fdir", str(root / "bundle"), "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout)["fdir"]["model_version"] == \
        f"{card['name']}@{card['version']}"
    entry = next(e for e in entries if "mag_bias" in e["scenario"])
    done = subprocess.run([*cli, "diagnose", "--from", str(data / entry["file"]), "--model",
                           str(root / "bundle")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout)["alerts_opened"] >= 1
    for bad in (["simulate", "--fdir", str(tmp_path)],
                ["diagnose", "--from", str(data / entry["file"]), "--model", str(tmp_path)]):
        one_line_error(subprocess.run([*cli, *bad], capture_output=True, text=True,
                                      timeout=120))


def test_evaluate_closed_loop_flies_each_pass_again_with_the_bundle(trained):
    from fdir.service.evaluate import evaluate

    root, data, entries, card = trained
    summary = evaluate(root / "bundle", data, seeds=[2], baseline=True, quiet=True,
                       closed_loop_recovery="reset")
    loop = summary["attitude_error_deg"]
    held_out = [e for e in entries if e["seed"] == 2]
    assert [p["file"] for p in loop["passes"]] == [e["file"] for e in held_out]
    for flown, entry in zip(loop["passes"], held_out):
        # the recorded pass was flown without FDIR: the dataset's own figure, computed apart
        assert abs(flown["without_fdir"]["mean"] - entry["attitude_error_deg"]["mean"]) < 1e-9
        for name in ("with_model", "innovation_chi2"):
            assert 0.0 <= flown[name]["mean"] <= flown[name]["max"] < 180.0
    assert loop["recovery"] == "reset"
    assert set(loop) >= {"with_model", "without_fdir", "innovation_chi2"}
    # the alerts each raised in the loop, scored against the truth of that flight
    in_loop = summary["in_loop"]
    assert set(in_loop) == {"with_model", "innovation_chi2"}
    for block in in_loop.values():
        assert block["sample"]["samples"] == sum(e["steps"] for e in held_out)
        assert {"event", "isolation_f05", "detection_delay_s", "false_alerts_per_30_orbits",
                "by_kind"} <= set(block)
        # what was missed or falsely alarmed is named by the pass that was flown again
        listed = block["missed_events"] + block["false_alarm_runs"]
        assert {m["pass"] for m in listed} <= {e["file"] for e in held_out}
        assert len(block["missed_events"]) == (block["event"]["events"]
                                               - block["event"]["true_positives"])
    # the held-out bias is an 8 degree one, which the baseline sees in the loop too
    assert in_loop["innovation_chi2"]["by_kind"]["bias"]["event"]["recall"] == 1.0


def test_alert_outputs_follow_the_opened_and_closed_events():
    from fdir.service.evaluate import alert_outputs

    class Flown:  # the two fields alert_outputs reads of a pass
        sequence = np.arange(100, 110)

        def __len__(self):
            return 10

    def event(kind, sensor, sequence, alert_kind="sensor"):
        return {"event": kind, "sensor": sensor, "kind": alert_kind,
                "source": {"session": "s", "sequence": sequence}}

    events = [event("opened", "sun_sensor", 102), event("updated", "sun_sensor", 103),
              event("opened", "magnetometer", 104), event("closed", "sun_sensor", 106),
              event("opened", "telemetry", 107, "telemetry_gap"),
              event("opened", "horizon_sensor", 108)]
    out = alert_outputs(Flown(), events)
    sun, mag, hor = (SENSORS.index(s) for s in ("sun_sensor", "magnetometer", "horizon_sensor"))
    assert np.flatnonzero(out.implicated[:, sun]).tolist() == [2, 3, 4, 5]
    assert np.flatnonzero(out.implicated[:, mag]).tolist() == [4, 5, 6, 7, 8, 9]
    assert np.flatnonzero(out.implicated[:, hor]).tolist() == [8, 9]
    assert out.alarms.tolist() == [False, False] + [True] * 8


def _decisions(pipeline, messages):
    """(sequence, the detector's verdict score, the sensors it implicates) of every step."""
    out = []
    for topic, payload in messages:
        result = pipeline.feed_bytes(topic, payload)
        if result.diagnosed is not None:
            sat = next(iter(pipeline.satellites.values()))
            out.append((result.diagnosed["source"]["sequence"], sat.detector.verdict.score,
                        sat.detector.verdict.anomalous))
    return out


@pytest.fixture(scope="module")
def forest(trained):
    """A second bundle with the same features as `trained`'s."""
    root, data, _, _ = trained
    out = root / "forest"
    train(data, "random-forest", "decision-tree", out, features=["nis", "regression"],
          persistence=(2, 3), detector_params={"n_estimators": 10}, quiet=True)
    return out


def test_a_hot_swap_between_two_samples_drops_none_and_carries_the_features(trained, forest):
    """A pass fed through one pipeline whose model is swapped mid-pass, and back: every
    sample is decided once; with the same features the rolling state carries over, so from
    the persistence window on after each swap the decisions are those of a pipeline that
    served that model from the start (a rollback gives the old version's decisions back
    exactly); alert events name the version being served."""
    root, data, entries, card = trained
    other = forest
    entry = next(e for e in entries if "mag_bias" in e["scenario"])
    messages = [(topic, payload) for topic, _, payload, _ in read_messages(data / entry["file"])
                if topic.rsplit("/", 1)[-1] in ("sensors", "actuators", "estimate")]
    tree, forest = ServedBundle.factory(root / "bundle"), ServedBundle.factory(other)
    alone = {"tree": _decisions(DiagnosisPipeline(tree), messages),
             "forest": _decisions(DiagnosisPipeline(forest), messages)}
    swapped = DiagnosisPipeline(tree)
    third = len(messages) // 3
    before = _decisions(swapped, messages[:third])
    report = swapped.swap(forest)
    assert report["to"].startswith("random-forest+decision-tree@")
    assert report["carried"] == [entry["satellite"]] and report["rebuilt"] == []
    middle = _decisions(swapped, messages[third:2 * third])
    assert swapped.satellites[entry["satellite"]].machine.detector_name == report["to"]
    back = swapped.swap(tree)
    assert back["from"] == report["to"] and back["to"] == report["from"]
    after = _decisions(swapped, messages[2 * third:])
    sequences = [d[0] for d in before + middle + after]
    assert sequences == [d[0] for d in alone["tree"]]  # each sample once, none dropped
    assert swapped.samples == len(sequences) and dict(swapped.dropped) == {}
    n = len(before)
    assert before == alone["tree"][:n]
    settled = 3  # the forest's persistence window
    assert middle[settled:] == alone["forest"][n + settled:n + len(middle)]
    assert middle[settled:] != alone["tree"][n + settled:n + len(middle)]  # models differ
    assert after[settled:] == alone["tree"][n + len(middle) + settled:]
    # a model with other features starts them afresh, and says so
    nis_only = root / "nis-only"
    train(data, "decision-tree", "decision-tree", nis_only, features=["nis"], quiet=True)
    rebuilt = swapped.swap(ServedBundle.factory(nis_only))
    assert rebuilt["rebuilt"] == [entry["satellite"]] and rebuilt["carried"] == []
    # the χ² detector takes the estimates alone: a pipeline of bundles refuses it
    from fdir.models import DETECTORS

    with pytest.raises(ValueError, match="needs estimate"):
        swapped.swap(DETECTORS["innovation-chi2"])
    assert swapped.model_version == rebuilt["to"]


def test_diagnose_follows_the_production_alias_without_dropping_a_sample(trained, forest,
                                                                        tmp_path):
    """The diagnosis service fed a recorded pass while the registry's production alias moves
    to another version and back: the watcher loads each off the sample path and swaps between
    two samples; every sample is decided once, alerts name the registered version serving,
    and a version whose stored files were altered is refused while the served one runs on."""
    import os
    import threading

    from fdir.service.bus import InMemoryBus
    from fdir.service.diagnose import DiagnoseService
    from fdir.service.model_watch import ModelWatcher, registry_resolver
    from fdir.service.registry import Registry

    root, data, entries, _ = trained
    entry = next(e for e in entries if "mag_bias" in e["scenario"])
    messages = [(topic, json.loads(payload))
                for topic, _, payload, _ in read_messages(data / entry["file"])
                if topic.rsplit("/", 1)[-1] in ("sensors", "actuators", "estimate")]
    registry = Registry.open(tmp_path / "alerts.db", create=True)
    try:
        late = root / "tree-late"  # the tree again, alarming on 2 of 3: its own card
        train(data, "decision-tree", "decision-tree", late, features=["nis", "regression"],
              persistence=(2, 3), quiet=True)
        for folder in (root / "bundle", forest, late):
            registry.register(folder, "diag", by="test")
        registry.move("diag", "production", 1, by="test", reason="first")
        first = registry.resolve("diag")
        bus = InMemoryBus()
        # no estimator answers here: commands time out at once
        service = DiagnoseService(bus, registry.store, DiagnosisPipeline(
            ServedBundle.factory(first[1], "diag@1")), measure_latency=False,
            command_timeout_s=0.001)
        watcher = ModelWatcher(service, registry_resolver(registry, "diag"), served="diag@1",
                               interval_s=0.01, on_record=lambda record: registry.store
                               .record_model_swap("diag", service.session, record)).start()

        def serving(label, timeout_s=10.0):
            """Block until the watcher serves `label` (it checks every 10 ms)."""
            done = threading.Event()
            deadline = time.monotonic() + timeout_s
            while watcher.served != label and time.monotonic() < deadline:
                done.wait(0.01)
            return watcher.served == label

        quarter = len(messages) // 4
        for topic, message in messages[:quarter]:
            bus.publish(topic, message)
        registry.move("diag", "production", 2, by="test", reason="the forest")
        assert serving("diag@2")
        for topic, message in messages[quarter:2 * quarter]:
            bus.publish(topic, message)
        # version 3's card altered behind the index's back: refused, 2 runs on
        stored = registry.path("diag", 3) / "model.json"
        os.chmod(stored, 0o644)
        stored.write_text(stored.read_text().replace('"decision"', '"decision" '))
        with pytest.raises(RegistryError, match="diag@3 cannot be served"):
            registry.move("diag", "production", 3, by="test", reason="a broken copy")
        # the copy broken after the alias moved there: recorded as a move would record it
        with registry.store.transaction() as db:
            registry._moved(db, "diag", "production", 3, "test", "a broken copy")
        deadline = time.monotonic() + 10.0
        while not watcher.failures and time.monotonic() < deadline:
            threading.Event().wait(0.01)
        assert [f["label"] for f in watcher.failures] == ["diag@3"]
        assert watcher.served == "diag@2"
        service.problem_sources.append(watcher.problem)
        health = service.health()
        assert health["status"] == "degraded" and health["model_version"].startswith("diag@2")
        assert any(p.startswith("model diag@3 refused") and "diag@2 served instead" in p
                   for p in health["problems"]), health["problems"]
        for topic, message in messages[2 * quarter:3 * quarter]:
            bus.publish(topic, message)
        registry.rollback("diag", "production", by="test")  # back to 2: nothing to swap
        deadline = time.monotonic() + 10.0
        while watcher.problem() is not None and time.monotonic() < deadline:
            threading.Event().wait(0.01)
        assert watcher.problem() is None and service.health()["status"] == "ok"
        registry.move("diag", "production", 1, by="test", reason="back to the tree")
        assert serving("diag@1")
        for topic, message in messages[3 * quarter:]:
            bus.publish(topic, message)
        watcher.close()
        steps = len({m["sequence"] for t, m in messages if t.endswith("/sensors")})
        assert service.pipeline.samples == steps
        assert dict(service.pipeline.dropped) == {}
        assert [(w["label"], w["carried"]) for w in watcher.swaps] == \
            [("diag@2", [entry["satellite"]]), ("diag@1", [entry["satellite"]])]
        assert all(w["swap_ms"] < 5000 for w in watcher.swaps)
        # the alert history keeps what the diagnosis did about the alias
        history = registry.store.model_swaps("diag")
        assert [(h["outcome"], h["to_model"]) for h in history] == [
            ("swapped", watcher.swaps[0]["to"]), ("refused", "diag@3"),
            ("swapped", watcher.swaps[1]["to"])]
        assert history[1]["reason"] == watcher.failures[0]["reason"]
        assert history[0]["carried"] == [entry["satellite"]] and history[0]["swap_ms"] > 0
        assert {h["diagnosis_session"] for h in history} == {service.session}
        import httpx
        from test_api import serving

        from fdir.api.app import create_app

        with serving(create_app(tmp_path / "alerts.db", token="t" * 32)) as base:
            served = httpx.get(f"{base}/models/diag/swaps", params={"limit": 2}).json()
            assert served["items"] == json.loads(json.dumps(history[1:]))
            assert httpx.get(f"{base}/models/nothing/swaps").status_code == 404
        detectors = {e["detector"].split(" ")[0] for e in service.events}
        assert detectors <= {"diag@1", "diag@2"} and service.events
        service.close()
    finally:
        registry.close()


def test_diagnose_serve_model_refuses_what_it_cannot_serve(tmp_path):
    from cli_helpers import fdir

    from fdir.service.registry import Registry

    Registry.open(tmp_path / "alerts.db", create=True).close()
    error = one_line_error(fdir("diagnose", "--db", str(tmp_path / "alerts.db"),
                                "--serve-model", "nothing", timeout=60))
    assert "nothing has no production version" in error and "fdir models promote" in error
    assert "not both" in one_line_error(fdir(
        "diagnose", "--db", str(tmp_path / "alerts.db"), "--serve-model", "x", "--model",
        str(tmp_path), timeout=60))
    assert "--model" in one_line_error(fdir(
        "diagnose", "--serve-model", "x", "--from", str(tmp_path / "pass.mcap"), timeout=60))


def test_a_refused_model_stops_being_a_problem_once_its_alias_is_cleared():
    import threading
    from types import SimpleNamespace

    from fdir.service.model_watch import ModelWatcher

    target = {"now": ("m@2", ValueError("its detector.onnx does not load"))}
    watcher = ModelWatcher(SimpleNamespace(lock=threading.Lock()), lambda: target["now"],
                           served=None, clear=lambda: None, role="shadow")
    assert watcher.check() is None
    assert watcher.problem() == ("shadow m@2 refused (its detector.onnx does not load); "
                                 "nothing served instead")
    target["now"] = None  # the shadow alias cleared: nothing is refused any more
    watcher.check()
    assert watcher.problem() is None
