"""The diagnosis's watch over the data's flow: telemetry gaps and lost processes become
operational alerts (valid `alerts` messages), a finished pass is no gap, and the health
snapshot tells the truth."""

from __future__ import annotations

import pytest

from fdir import telemetry
from fdir.service.health import TelemetryWatch


def _estimate(satellite="sat-1", session="s0", sequence=0, t_s=0.0) -> dict:
    return {"satellite": satellite, "time": "2026-03-20T00:00:00Z", "t_s": t_s,
            "session": "e0", "sequence": sequence,
            "source": {"session": session, "sequence": sequence}}


def _valid(events):
    for event in events:
        telemetry.decode("alerts", telemetry.encode(event))  # raises if not a valid message
    return events


def test_a_gap_opens_after_the_limit_and_closes_when_data_flows():
    watch = TelemetryWatch(telemetry.Sender(), gap_s=3.0)
    assert watch.check(0.0) == []  # nothing seen yet: nothing to miss
    watch.saw(_estimate(), 10.0)
    assert watch.check(12.9) == [] and watch.problems(12.9) == []
    opened = _valid(watch.check(13.0))
    assert [(e["event"], e["kind"], e["sensor"]) for e in opened] == \
        [("opened", "telemetry_gap", "telemetry")]
    assert watch.check(20.0) == []  # opened once
    assert watch.problems(20.0) == ["sat-1: no estimate for 10.0 s"]
    closed = _valid(watch.saw(_estimate(sequence=1, t_s=1.0), 21.0))
    assert [(e["event"], e["alert_id"]) for e in closed] == [("closed", opened[0]["alert_id"])]
    assert "11.0 s" in closed[0]["reason"]
    assert watch.problems(21.0) == []


def test_a_finished_pass_is_no_gap_until_a_new_pass_starts():
    watch = TelemetryWatch(telemetry.Sender(), gap_s=3.0)
    watch.saw(_estimate(session="pass-1"), 0.0)
    assert watch.liveliness("sat-1", "ended", True, 1.0) == []
    assert watch.liveliness("sat-1", "satellite", False, 1.1) == []
    watch.saw(_estimate(session="pass-1", sequence=1), 1.2)  # the last estimate, late
    assert watch.check(100.0) == [] and watch.problems(100.0) == []
    assert watch.snapshot(100.0)["sat-1"]["pass"] == "ended"
    watch.saw(_estimate(session="pass-2"), 200.0)
    assert [e["kind"] for e in watch.check(203.0)] == ["telemetry_gap"]


def test_the_end_of_a_pass_closes_its_open_operational_alerts():
    watch = TelemetryWatch(telemetry.Sender(), gap_s=3.0)
    watch.saw(_estimate(), 0.0)
    assert len(watch.check(5.0)) == 1
    closed = _valid(watch.liveliness("sat-1", "ended", True, 6.0))
    assert [(e["event"], e["reason"]) for e in closed] == [("closed", "the pass ended")]


def test_a_lost_process_gets_the_same_grace_and_closes_when_back():
    watch = TelemetryWatch(telemetry.Sender(), gap_s=2.0)
    assert watch.liveliness("sat-1", "estimator", True, 0.0) == []  # before any data
    watch.saw(_estimate(), 0.5)
    assert watch.snapshot(0.5)["sat-1"]["processes"] == {"satellite": None, "estimator": True}
    watch.liveliness("sat-1", "estimator", False, 1.0)
    watch.saw(_estimate(sequence=1), 1.5)  # one in flight
    assert watch.check(2.9) == []
    assert watch.problems(2.9) == ["sat-1: estimator process lost"]
    lost = _valid(watch.check(3.0))
    assert [(e["kind"], e["sensor"]) for e in lost] == [("process_lost", "estimator")]
    back = _valid(watch.liveliness("sat-1", "estimator", True, 4.0))
    assert [(e["event"], e["alert_id"]) for e in back] == [("closed", lost[0]["alert_id"])]
    # a token gone and back within the grace raises nothing
    watch.saw(_estimate(sequence=2), 4.0)
    watch.liveliness("sat-1", "satellite", False, 4.5)
    watch.liveliness("sat-1", "satellite", True, 5.0)
    assert watch.check(5.5) == []


def test_gap_limit_must_be_positive():
    with pytest.raises(ValueError):
        TelemetryWatch(telemetry.Sender(), gap_s=0.0)


def test_the_diagnosis_alerts_on_a_gap_and_a_lost_process_and_reports_it(tmp_path):
    from fdir.service.bus import InMemoryBus
    from fdir.service.diagnose import DiagnoseService
    from fdir.service.estimator import EstimatorService
    from fdir.service.satellite import SatelliteService
    from fdir.service.store import AlertStore
    from fdir.simulator.scenario import from_dict

    now = [100.0]
    scenario = from_dict({"satellite": {"id": "sat-h"}, "run": {"duration_s": 30}})
    bus = InMemoryBus()
    store = AlertStore(tmp_path / "alerts.db")
    diagnose = DiagnoseService(bus, store, measure_latency=False, gap_s=3.0,
                               clock=lambda: now[0])
    satellite = SatelliteService(bus, [scenario], wait_for=("diagnose",))
    estimator = EstimatorService(bus, [scenario])
    satellite.wait_until_ready()
    flight = satellite.flights[0]

    def wait(seconds):  # the diagnosis ticks every 0.5 s, as its process does
        for _ in range(round(seconds / 0.5)):
            now[0] += 0.5
            diagnose.tick()

    for _ in range(5):
        flight.step()
    diagnose.tick()
    assert store.read_health()["diagnose"]["payload"]["status"] == "ok"
    wait(3.5)  # the satellite stalls
    health = store.read_health()["diagnose"]["payload"]
    assert health["status"] == "degraded"
    assert health["problems"] == ["sat-h: no estimate for 3.5 s"]
    assert health["satellites"]["sat-h"]["processes"] == {"satellite": True, "estimator": True}
    (gap,) = store.alerts(status="open")[0]
    assert (gap["sensor"], gap["severity"]) == ("telemetry", "WARNING")
    flight.step()
    assert store.alerts(status="open")[1] == 0
    now[0] += 4.0  # the diagnosis itself stalls (no tick)
    flight.step()
    diagnose.tick()
    stall = [e for e in diagnose.events if e["sensor"] == "diagnose"]
    assert [(e["kind"], e["event"]) for e in stall] == [("process_lost", "opened"),
                                                         ("process_lost", "closed")]
    assert stall[1]["reason"] == "the diagnosis was stalled for 4.0 s"
    estimator.close()  # the estimator process goes, mid-pass
    wait(3.0)
    assert {a["sensor"] for a in store.alerts(status="open")[0]} == {"telemetry", "estimator"}
    assert {a["sensor"] for a in store.alerts(kind="process_lost")[0]} == {"diagnose",
                                                                          "estimator"}
    assert store.alerts(kind="sensor")[1] == 0
    kinds = [(e["kind"], e["sensor"], e["event"]) for e in diagnose.events]
    assert kinds == [("telemetry_gap", "telemetry", "opened"),
                     ("telemetry_gap", "telemetry", "closed"),
                     ("process_lost", "diagnose", "opened"), ("process_lost", "diagnose", "closed"),
                     ("telemetry_gap", "telemetry", "opened"),
                     ("process_lost", "estimator", "opened")]
    satellite.close()
    diagnose.close()
    store.close()
    # a restarted diagnosis closes the operational alerts it finds open; the watch starts anew
    store = AlertStore(tmp_path / "alerts.db", create=False)
    again = DiagnoseService(InMemoryBus(), store, measure_latency=False)
    assert store.alerts(status="open")[1] == 0
    assert [e["event"] for e in again.events] == ["closed", "closed"]
    again.close()
    store.close()


def test_diagnosis_metrics_match_its_own_counts(tmp_path):
    import urllib.request
    from pathlib import Path

    from prometheus_client.parser import text_string_to_metric_families

    from fdir.service.bus import InMemoryBus
    from fdir.service.diagnose import DiagnoseService
    from fdir.service.estimator import EstimatorService
    from fdir.service.metrics import DiagnoseMetrics
    from fdir.service.satellite import SatelliteService
    from fdir.simulator.scenario import load

    scenario = load(Path(__file__).parent.parent / "examples/scenarios/bias_early.toml")
    bus = InMemoryBus()
    metrics = DiagnoseMetrics()
    diagnose = DiagnoseService(bus, measure_latency=False, metrics=metrics)
    satellite = SatelliteService(bus, [scenario], wait_for=("diagnose",))
    estimator = EstimatorService(bus, [scenario])
    satellite.wait_until_ready()
    flight = satellite.flights[0]
    while flight.step():
        pass
    port = metrics.serve(0)
    try:
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read()
    finally:
        metrics.close()
    samples = {}
    for family in text_string_to_metric_families(text.decode()):
        for s in family.samples:
            samples[(s.name, tuple(sorted(s.labels.items())))] = s.value
    assert samples[("fdir_samples_total", (("satellite", "cubesat-lat"),))] == 150
    assert diagnose.replies["ack"] >= 2  # an exclusion and its restore, at least
    for status, n in diagnose.replies.items():
        total = sum(v for (name, labels), v in samples.items()
                    if name == "fdir_commands_total" and ("status", status) in labels)
        assert total == n
    opened = sum(v for (name, labels), v in samples.items()
                 if name == "fdir_alert_events_total" and ("event", "opened") in labels)
    assert opened == sum(e["event"] == "opened" for e in diagnose.events) >= 1
    assert samples[("fdir_decision_latency_seconds_count", ())] == 150
    for service in (satellite, estimator, diagnose):
        service.close()
