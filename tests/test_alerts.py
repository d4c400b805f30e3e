"""The alert state machine on synthetic detector decisions (transitions, the number of
emissions, including "nothing changed, nothing emitted", and which sensors it wants out), the
chi-square detector's persistence and gross rules, the exclusion reconciler, and the store:
on real SQLite files (refusing a missing file, a closed file complete without its log, an
older file's migration) and, for what the store does (health rows, aggregates, filters,
acknowledgements, transactions), on a SQLite file and on a real PostgreSQL server alike."""

import json
import os
import shutil
import sqlite3
import time

import pytest
from store_helpers import event, fill

from fdir import telemetry
from fdir.models.baseline import Decision, InnovationChiSquare, chi2_quantile
from fdir.service.alerts import AlertMachine, AlertPolicy, severity_of
from fdir.service.exclusions import Exclusions
from fdir.service.migrations import MIGRATIONS, AddColumn, statements
from fdir.service.store import (SCHEMA_VERSION, AlertStore, BadStoreUrl, StoreMissing,
                                StoreUnavailable)
from fdir.service.store_backends import open_backend

T = 10.0


def decision(sun=None, mag=1.0, failing=()):
    stats = {"magnetometer": mag}
    if sun is not None:
        stats["sun_sensor"] = sun
    isolated = max(failing, key=lambda s: stats[s]) if failing else None
    return Decision(statistic=stats, failing=set(failing), isolated=isolated, threshold=T)


def machine(**policy):
    ids = iter(range(1000))
    policy.setdefault("exclude_from", "WARNING")
    return AlertMachine("test", lambda sensor: f"{sensor}-{next(ids)}", AlertPolicy(**policy))


def test_chi2_quantile_matches_tables():
    # Abramowitz & Stegun table 26.8 / NIST handbook values
    for p, dof, value in ((0.95, 3, 7.815), (0.999, 3, 16.266), (0.999, 30, 59.703),
                          (0.99, 90, 124.116), (0.05, 10, 3.940), (0.5, 1, 0.4549)):
        assert abs(chi2_quantile(p, dof) - value) < 2e-3 * max(1.0, value / 10), (p, dof)


def test_transitions_emissions_and_what_is_wanted_out():
    m = machine(clear_steps=3, clear_fraction=0.5)
    assert m.step(decision(sun=2.0)) == []  # nothing changed, nothing emitted
    events = m.step(decision(sun=25.0, failing=["sun_sensor"]))
    assert [e["event"] for e in events] == ["opened"] and events[0]["severity"] == "WATCH"
    assert m.wanted() == {}  # WATCH does not exclude
    assert m.step(decision(sun=25.0, failing=["sun_sensor"])) == []  # same severity: silence
    events = m.step(decision(sun=500.0, failing=["sun_sensor"]))
    assert [(e["event"], e["severity"]) for e in events] == [("updated", "DISTRESS")]
    assert list(m.wanted()) == ["sun_sensor"]
    assert m.step(decision(sun=None)) == []  # no reading (eclipse): no evidence
    for _ in range(2):
        # the peak of the window still holds the severity: no update, no close yet
        assert m.step(decision(sun=1.0)) == []
        assert list(m.wanted()) == ["sun_sensor"]
    events = m.step(decision(sun=1.0))
    assert [e["event"] for e in events] == ["closed"] and m.wanted() == {}
    assert m.step(decision(sun=1.0)) == []


def test_hysteresis_a_reading_between_clear_and_open_levels_keeps_it_open():
    m = machine(clear_steps=2, clear_fraction=0.5)
    m.step(decision(sun=40.0, failing=["sun_sensor"]))
    for _ in range(1, 10):
        events = m.step(decision(sun=7.0))  # below the threshold, above half of it
        assert all(e["event"] != "closed" for e in events)
    assert "sun_sensor" in m.open


def test_only_the_isolated_sensor_opens_an_alert_and_ids_are_new_each_time():
    m = machine(clear_steps=1)
    events = m.step(decision(sun=1e6, mag=50.0, failing=["sun_sensor", "magnetometer"]))
    assert [(e["event"], e["sensor"], e["severity"]) for e in events] == [
        ("opened", "sun_sensor", "CRITICAL")]
    first = events[0]["alert_id"]
    m.step(decision(sun=0.0, mag=0.0))
    again = m.step(decision(sun=1e6, failing=["sun_sensor"]))
    assert again[0]["event"] == "opened" and again[0]["alert_id"] != first


def test_a_resumed_alert_keeps_its_id_and_wants_its_sensor_out():
    m = machine()
    event = m.resume("sun_sensor", "old-id", "CRITICAL", T)
    assert event["event"] == "resumed" and event["alert_id"] == "old-id"
    assert list(m.wanted()) == ["sun_sensor"]
    assert m.step(decision(sun=1e6, failing=["sun_sensor"])) == []  # no second alert


def test_persistence_debounces_marginal_innovations_only():
    d = InnovationChiSquare(probability=0.999, k=3, n=5)
    cov = [[1e-6, 0, 0], [0, 1e-6, 0], [0, 0, 1e-6]]

    def estimate(residual):
        return {"innovations": {"sun_sensor": {"residual": residual, "covariance": cov,
                                               "valid": True, "applied": True}}}

    marginal = [0.005, 0.0, 0.0]  # NIS 25: above the threshold (16.3), below 10x
    quiet = [0.0, 0.0, 0.0]
    verdicts = [d.update(estimate(e)).isolated for e in (marginal, quiet, marginal, quiet,
                                                         marginal)]
    assert verdicts == [None, None, None, None, "sun_sensor"]
    fresh = InnovationChiSquare(probability=0.999, k=3, n=5)
    gross = [0.1, 0.0, 0.0]  # NIS 10 000
    # the first reading after a gap is spared the gross rule (the estimate may have drifted)
    assert fresh.update(estimate(gross)).isolated is None
    assert fresh.update({"innovations": {}}).isolated is None  # no reading: a gap
    assert fresh.update(estimate(quiet)).isolated is None
    assert fresh.update(estimate(gross)).isolated == "sun_sensor"  # acted on at once
    assert severity_of(2.0) == "WATCH" and severity_of(1e4) == "CRITICAL"


def test_a_sustained_small_bias_fails_the_windowed_test():
    d = InnovationChiSquare(probability=0.99999, window=30)
    cov = [[1e-6, 0, 0], [0, 1e-6, 0], [0, 0, 1e-6]]
    small = {"innovations": {"magnetometer": {"residual": [0.0027, 0.0, 0.0],  # NIS 7.29
                                              "covariance": cov, "valid": True,
                                              "applied": True}}}
    verdicts = [d.update(small).isolated for _ in range(40)]
    assert small["innovations"]["magnetometer"]["residual"][0] ** 2 / 1e-6 < d.threshold
    assert verdicts[:29] == [None] * 29  # no single reading fails, nor a short window
    assert set(verdicts[29:]) == {"magnetometer"}  # 30 x 7.29 = 219 > 195
    # its alert's strength is the windowed test's (219 / 195), not the one reading's 7.29 / 25
    m = machine(exclude_from="WATCH")
    m.step(d.update(small))
    assert 1.0 < m.wanted()["magnetometer"].strength < 1.2


def test_an_alerts_strength_is_its_strongest_evidence_and_a_resumed_one_its_severitys():
    m = machine(exclude_from="WATCH")
    m.step(decision(mag=30.0, failing=["magnetometer"]))
    m.step(decision(mag=80.0, failing=["magnetometer"]))
    m.step(decision(mag=float("nan"), failing=["magnetometer"]))
    m.step(decision(mag=20.0))
    assert m.wanted()["magnetometer"].strength == 8.0
    assert m.wanted()["magnetometer"].age == 3  # samples decided since it opened
    m.resume("sun_sensor", "old-id", "DISTRESS", T)
    assert m.wanted()["sun_sensor"].strength == 10.0


def _estimate(t_s, excluded=(), leases=None, sun_valid=True):
    from datetime import datetime, timedelta, timezone
    at = datetime(2026, 6, 21, tzinfo=timezone.utc) + timedelta(seconds=t_s)
    valid = {"valid": True}
    return {"time": at.isoformat().replace("+00:00", "Z"), "excluded": list(excluded),
            "leases": leases or {}, "source": {"session": "s", "sequence": int(t_s)},
            "innovations": {"magnetometer": valid, "horizon_sensor": valid,
                            "sun_sensor": valid if sun_valid else {"valid": False}}}


class _Alert:
    alert_id, reason = "a-1", "CRITICAL"

    def __init__(self, strength: float = 1.0, age: int = 0):
        self.strength, self.age = strength, age


def test_reconciler_sends_what_differs_retries_renews_and_restores_only_what_is_out():
    ids = iter(range(1000))
    x = Exclusions("sat", "diag", lambda: f"c{next(ids)}", lease_s=60, retry_after_s=5)
    want = {"sun_sensor": _Alert()}
    [first] = x.reconcile(_estimate(0), want, "v")
    assert (first["action"], first["sensor"]) == ("exclude", "sun_sensor")
    assert first["expires_at"] == "2026-06-21T00:01:00Z"
    x.on_reply(first, None)  # no reply: the same command again, same id
    [again] = x.reconcile(_estimate(1), want, "v")
    assert again["command_id"] == first["command_id"]
    # the retry is awaited: a sample decided before its answer does not send it once more
    assert x.reconcile(_estimate(1.5), want, "v") == []
    x.on_reply(again, {"status": "refused"})
    assert x.reconcile(_estimate(2), want, "v") == []  # refused: wait retry_after_s
    [retry] = x.reconcile(_estimate(7), want, "v")
    assert retry["command_id"] != first["command_id"]
    x.on_reply(retry, {"status": "ack"})
    lease = {"sun_sensor": "2026-06-21T00:01:07Z"}
    assert x.reconcile(_estimate(8, ["sun_sensor"], lease), want, "v") == []
    [renew] = x.reconcile(_estimate(40, ["sun_sensor"], lease), want, "v")  # 27 s left
    assert renew["action"] == "exclude" and "renewal" in renew["reason"]
    x.on_reply(renew, {"status": "ack"})
    [restore] = x.reconcile(_estimate(41, ["sun_sensor"], lease), {}, "v")
    assert restore["action"] == "restore" and restore["alert_id"] is None
    x.on_reply(restore, {"status": "ack"})
    assert x.reconcile(_estimate(42), {}, "v") == []  # not excluded: no restore
    # what the estimator's guard would refuse is not asked for: in eclipse (no sun reading)
    # the magnetometer cannot go, the horizon sensor would be the last vector
    mag = {"magnetometer": _Alert()}
    assert x.reconcile(_estimate(50, sun_valid=False), mag, "v") == []
    [out] = x.reconcile(_estimate(51), mag, "v")
    assert (out["action"], out["sensor"]) == ("exclude", "magnetometer")


def test_where_not_every_wanted_sensor_can_go_the_first_wanted_goes():
    ids = iter(range(1000))
    x = Exclusions("sat", "diag", lambda: f"c{next(ids)}", lease_s=60, retry_after_s=5)
    # a reflection: the isolator ranks the sun sensor first and implicates the horizon
    # sensor too; with the magnetometer and those two, only one can go
    want = {"sun_sensor": _Alert(), "horizon_sensor": _Alert()}
    [out] = x.reconcile(_estimate(0), want, "v")
    assert (out["action"], out["sensor"]) == ("exclude", "sun_sensor")
    # while that command is unanswered, the horizon sensor still cannot go
    assert x.reconcile(_estimate(0.5), want, "v") == []
    x.on_reply(out, {"status": "ack"})
    assert x.reconcile(_estimate(1, ["sun_sensor"], {"sun_sensor": "2026-06-21T00:01:00Z"}),
                       want, "v") == []
    # ranked the other way, the other goes
    y = Exclusions("sat", "diag", lambda: f"d{next(ids)}", lease_s=60, retry_after_s=5)
    [other] = y.reconcile(_estimate(0), dict(reversed(want.items())), "v")
    assert other["sensor"] == "horizon_sensor"
    # refused, it keeps its place until its retry: the other is not asked for meanwhile
    y.on_reply(other, {"status": "refused"})
    reversed_want = dict(reversed(want.items()))
    assert y.reconcile(_estimate(1), reversed_want, "v") == []
    [retry] = y.reconcile(_estimate(6), reversed_want, "v")
    assert retry["sensor"] == "horizon_sensor" and retry["command_id"] != other["command_id"]
    # no longer wanted, it holds nothing back
    [sun] = y.reconcile(_estimate(7), {"sun_sensor": _Alert()}, "v")
    assert sun["sensor"] == "sun_sensor"


def test_a_stronger_alert_makes_room_by_more_than_the_margin_and_the_weaker_goes_back_first():
    ids = iter(range(1000))
    x = Exclusions("sat", "diag", lambda: f"c{next(ids)}", lease_s=60, retry_after_s=5,
                   room_margin=1.25)
    lease = "2026-06-21T00:01:00Z"
    # a weak magnetometer alert opened first and took the one exclusion there is room for
    want = {"magnetometer": _Alert(1.2)}
    [mag] = x.reconcile(_estimate(0), want, "v")
    x.on_reply(mag, {"status": "ack"})
    out = (["magnetometer"], {"magnetometer": lease})
    # the sun sensor's alert opens, stronger but within the margin (1.45 < 1.2 x 1.25): no trade
    want = {"magnetometer": _Alert(1.2), "sun_sensor": _Alert(1.45)}
    assert x.reconcile(_estimate(1, *out), want, "v") == []
    # beyond it: the magnetometer is restored first, so the estimator's guard lets the sun
    # sensor go after it
    want["sun_sensor"] = _Alert(1.6)
    restore, sun = x.reconcile(_estimate(2, *out), want, "v")
    assert (restore["action"], restore["sensor"]) == ("restore", "magnetometer")
    assert "making room for sun_sensor" in restore["reason"]
    assert (sun["action"], sun["sensor"]) == ("exclude", "sun_sensor")
    # while both are unanswered nothing more goes
    assert x.reconcile(_estimate(2.5, *out), want, "v") == []
    x.on_reply(restore, {"status": "ack"})
    x.on_reply(sun, {"status": "ack"})
    swapped = (["sun_sensor"], {"sun_sensor": lease})
    assert x.reconcile(_estimate(3, *swapped), want, "v") == []
    # the magnetometer must now beat the sun sensor's 1.6 x 1.25 = 2.0 to come back out
    want["magnetometer"] = _Alert(1.9)
    assert x.reconcile(_estimate(4, *swapped), want, "v") == []
    want["magnetometer"] = _Alert(2.1)
    back = x.reconcile(_estimate(5, *swapped), want, "v")
    assert [(c["action"], c["sensor"]) for c in back] == [("restore", "sun_sensor"),
                                                          ("exclude", "magnetometer")]
    # an alert out for longer than room_steps samples keeps its place: a later, stronger
    # alert is new evidence about its own sensor, not against the one out
    settled = Exclusions("sat", "diag", lambda: f"e{next(ids)}", lease_s=60, retry_after_s=5,
                         room_steps=5)
    assert settled.reconcile(_estimate(0, *out), {"magnetometer": _Alert(1.1, age=6),
                                                  "sun_sensor": _Alert(100.0)}, "v") == []
    young = settled.reconcile(_estimate(1, *out), {"magnetometer": _Alert(1.1, age=5),
                                                   "sun_sensor": _Alert(100.0)}, "v")
    assert [(c["action"], c["sensor"]) for c in young] == [("restore", "magnetometer"),
                                                           ("exclude", "sun_sensor")]
    # with room for both (the star tracker reading), nothing is restored
    y = Exclusions("sat", "diag", lambda: f"d{next(ids)}", lease_s=60, retry_after_s=5)
    roomy = _estimate(0, *out)
    roomy["innovations"]["star_tracker"] = {"valid": True}
    [both] = y.reconcile(roomy, {"magnetometer": _Alert(1.2), "sun_sensor": _Alert(1.6)}, "v")
    assert (both["action"], both["sensor"]) == ("exclude", "sun_sensor")


def test_an_exclusion_on_its_way_is_not_displaced_and_room_is_made_once_it_is_in_effect():
    ids = iter(range(1000))
    x = Exclusions("sat", "diag", lambda: f"c{next(ids)}", lease_s=60, retry_after_s=5)
    lease = {"magnetometer": "2026-06-21T00:01:00Z"}
    [mag] = x.reconcile(_estimate(0), {"magnetometer": _Alert(1.2)}, "v")
    want = {"magnetometer": _Alert(1.2), "sun_sensor": _Alert(1.6)}
    # unanswered, the magnetometer's exclusion counts as made: the sun sensor cannot go yet
    # (sent now, it would reach the estimator after it and be refused)
    assert x.reconcile(_estimate(0.5), want, "v") == []
    x.on_reply(mag, {"status": "ack"})
    assert x.reconcile(_estimate(0.8), want, "v") == []  # acknowledged, not yet in effect
    restore, sun = x.reconcile(_estimate(1, ["magnetometer"], lease), want, "v")
    assert [(c["action"], c["sensor"]) for c in (restore, sun)] == [
        ("restore", "magnetometer"), ("exclude", "sun_sensor")]
    # the sun sensor's alert closes while the restore is on its way: the magnetometer is
    # asked out again at once, not one estimate after the restore lands
    [again] = x.reconcile(_estimate(1.5, ["magnetometer"], lease),
                          {"magnetometer": _Alert(1.2)}, "v")
    assert (again["action"], again["sensor"]) == ("exclude", "magnetometer")


def test_a_sensor_without_a_reading_takes_no_place():
    ids = iter(range(1000))
    x = Exclusions("sat", "diag", lambda: f"c{next(ids)}", lease_s=60, retry_after_s=5)
    # in eclipse the estimator has lifted the magnetometer's exclusion (two vectors left);
    # the sun sensor, with no reading, is not asked out in its place (out of the filter
    # already, it would hold the place a sensor that reads needs); when the sun returns the
    # stronger of the two goes, and nothing trades places after
    want = {"magnetometer": _Alert(1.5), "sun_sensor": _Alert(1.7)}
    assert x.reconcile(_estimate(0, sun_valid=False), want, "v") == []
    [sun] = x.reconcile(_estimate(1), want, "v")
    assert (sun["action"], sun["sensor"]) == ("exclude", "sun_sensor")
    want = {"magnetometer": _Alert(1.7), "sun_sensor": _Alert(1.5)}
    y = Exclusions("sat", "diag", lambda: f"d{next(ids)}", lease_s=60, retry_after_s=5)
    assert y.reconcile(_estimate(0, sun_valid=False), want, "v") == []
    [mag] = y.reconcile(_estimate(1), want, "v")
    y.on_reply(mag, {"status": "ack"})
    out = (["magnetometer"], {"magnetometer": "2026-06-21T00:01:00Z"})
    assert y.reconcile(_estimate(2, *out), want, "v") == []


def test_a_store_that_must_exist_refuses_a_missing_file_and_creates_nothing(tmp_path):
    path = tmp_path / "typo.db"
    with pytest.raises(StoreMissing) as refused:
        AlertStore(path, create=False)
    assert isinstance(refused.value, FileNotFoundError)
    assert str(path) in str(refused.value) and "--create-db" in str(refused.value)
    assert list(tmp_path.iterdir()) == []
    AlertStore(path).close()
    AlertStore(path, create=False).close()


def test_a_closed_store_file_copied_alone_holds_every_table_and_row(tmp_path):
    path = tmp_path / "alerts.db"
    # A second connection stays open, as the API's does while diagnosis stops: SQLite's own
    # checkpoint at the last close does not run then.
    reader = AlertStore(path)
    writer = AlertStore(path)
    fill(writer)
    writer.write_health("diagnose", {"status": "ok"})
    expected = (writer.alerts(limit=1000), writer.commands(), writer.counters())
    writer.close()
    copy = tmp_path / "copy" / "alerts.db"
    copy.parent.mkdir()
    shutil.copyfile(path, copy)
    reader.close()
    copied = AlertStore(copy, create=False)
    assert (copied.alerts(limit=1000), copied.commands(), copied.counters()) == expected
    assert expected[0][1] == 4 and len(expected[1]) == 4
    assert copied.read_health()["diagnose"]["payload"] == {"status": "ok"}
    copied.close()


def test_health_rows_are_replaced_and_stamped_with_unix_time(db):
    store = AlertStore(db)
    assert store.read_health() == {}
    store.write_health("diagnose", {"status": "degraded", "problems": ["x"]})
    before = time.time()
    store.write_health("diagnose", {"status": "ok", "problems": []})
    store.write_health("estimator", {"status": "ok"})
    after = time.time()
    health = store.read_health()
    assert set(health) == {"diagnose", "estimator"}
    assert health["diagnose"]["payload"] == {"status": "ok", "problems": []}
    assert before <= health["diagnose"]["updated_at"] <= after
    store.close()


def test_each_diagnosis_process_keeps_its_counters_and_removes_only_its_own_health(db):
    store = AlertStore(db)
    store.set_counters({"samples": 10, "dropped_stale": 1})  # unsharded: `diagnose`
    store.set_counters({"samples": 7, "commands_ack": 2}, "diagnose/1of2")
    store.set_counters({"samples": 5}, "diagnose/2of2")
    assert store.counters() == {"samples": 22, "dropped_stale": 1, "commands_ack": 2}
    store.set_counters({"samples": 9}, "diagnose/2of2")  # its own replaced, no one else's
    assert store.counters() == {"samples": 26, "dropped_stale": 1, "commands_ack": 2}
    store.write_health("diagnose/1of2", {"status": "ok", "session": "s1"})
    store.write_health("diagnose/2of2", {"status": "ok", "session": "s2"})
    # a stopping process leaves the row a successor of the same component wrote
    assert store.remove_health("diagnose/1of2", "an-older-session") is False
    assert set(store.read_health()) == {"diagnose/1of2", "diagnose/2of2"}
    assert store.remove_health("diagnose/1of2", "s1") is True
    assert set(store.read_health()) == {"diagnose/2of2"}
    assert store.remove_health("diagnose/1of2", "s1") is False
    store.write_health("diagnose", ["not", "a", "snapshot"])
    assert store.remove_health("diagnose", "s0") is False
    assert store.remove_health("diagnose") is True and set(store.read_health()) == \
        {"diagnose/2of2"}
    assert store.counters()["samples"] == 26  # counters outlive the snapshots
    store.close()


def _store_of_version(db, version: int, fill_in) -> None:
    """A store at `version`, made by the migrations up to it, then `fill_in(transaction)`."""
    backend = open_backend(db, create=True)
    with backend.exclusive() as tx:
        for migration in MIGRATIONS[:version]:
            for step in migration.steps:
                columns = backend.columns(step.table) if isinstance(step, AddColumn) else None
                for sql in statements(step, backend.dialect, columns):
                    tx.execute(sql)
            backend.set_version(migration.version, migration.about)
        fill_in(tx)
    assert backend.version() == version
    backend.close()


def test_a_store_of_version_7_keeps_its_counters_as_the_unsharded_diagnosiss(db):
    _store_of_version(db, 7, lambda tx: tx.execute("INSERT INTO counters VALUES (?, ?)",
                                                   ("samples", 1234)))
    store = AlertStore(db, create=False)
    assert store.counters() == {"samples": 1234}
    store.set_counters({"samples": 6}, "diagnose/1of2")
    assert store.counters() == {"samples": 1240}
    store.set_counters({"samples": 1}, "diagnose")
    assert store.counters() == {"samples": 7}
    assert store._backend.version() == SCHEMA_VERSION
    store.close()


def test_aggregates_for_metrics_count_what_was_stored(db):
    store = AlertStore(db)
    fill(store)
    store.record_event(event("sat-1-2", kind="updated", severity="DISTRESS", t_s=400.0,
                             sensor="magnetometer"))
    # sat-1-2 was paged CRITICAL: it counts as such once lowered
    assert store.alert_counts() == {("WARNING", "closed"): 1, ("CRITICAL", "open"): 1,
                                    ("DISTRESS", "open"): 1, ("WATCH", "closed"): 1}
    assert store.command_counts() == {"ack": 2, "refused": 1, None: 1}
    assert sorted(store.command_latencies_ms()) == [("ack", 3.5), ("ack", 42.0),
                                                    ("refused", 7.0)]
    store.close()


def test_an_alert_lowered_after_its_page_keeps_its_peak_for_filters_and_tallies(db):
    """The demo's sun reflection: opened CRITICAL, lowered to WATCH once the sensor is out,
    closed. It is found as having reached CRITICAL, not as being CRITICAL, and counted as
    CRITICAL; an alert that rises has its current severity as its peak."""
    store = AlertStore(db)
    for kind, severity, t_s in (("opened", "CRITICAL", 60.0), ("updated", "WARNING", 70.0),
                                ("updated", "WATCH", 80.0), ("closed", "WATCH", 400.0)):
        store.record_event(event("glint", kind, severity, t_s))
    for kind, severity, t_s in (("opened", "WATCH", 90.0), ("updated", "DISTRESS", 95.0)):
        store.record_event(event("rising", kind, severity, t_s, sensor="magnetometer"))
    glint = store.alert("glint")
    assert (glint["severity"], glint["peak_severity"], glint["status"]) == \
        ("WATCH", "CRITICAL", "closed")
    rising = store.alert("rising")
    assert (rising["severity"], rising["peak_severity"]) == ("DISTRESS", "DISTRESS")
    ids = lambda **f: [a["id"] for a in store.alerts(**f)[0]]  # noqa: E731
    for window in ({}, {"since_t_s": 0.0}):  # counted from the tallies, then from the rows
        assert ids(peak_severity="CRITICAL", **window) == ["glint"]
        assert store.alerts(peak_severity="CRITICAL", **window)[1] == 1
        assert store.alerts(severity="CRITICAL", **window) == ([], 0)
        assert ids(severity="WATCH", **window) == ["glint"]
        assert ids(peak_severity="WATCH", **window) == []
        assert ids(peak_severity="DISTRESS", status="open", **window) == ["rising"]
    assert store.alert_counts() == {("CRITICAL", "closed"): 1, ("DISTRESS", "open"): 1}
    tallies = store.query("SELECT severity, peak_severity, status, n FROM alert_tallies"
                          " WHERE n > 0 ORDER BY severity")
    assert [tuple(r[c] for c in ("severity", "peak_severity", "status", "n"))
            for r in tallies] == [("DISTRESS", "DISTRESS", "open", 1),
                                  ("WATCH", "CRITICAL", "closed", 1)]
    store.close()


def _v8_alert(tx, alert_id: str, events: list[tuple[str, str]], statistic=40.0) -> None:
    """An alert as the code of schema 8 stored it: its row at its last severity, its events
    (kind, severity) with their payloads."""
    for i, (kind, severity) in enumerate(events):
        payload = event(alert_id, kind, severity, 60.0 + i) | {"statistic": statistic}
        tx.execute("INSERT INTO alert_events (alert_id, event, t_s, payload)"
                   " VALUES (?, ?, ?, ?)", (alert_id, kind, 60.0 + i, json.dumps(payload)))
    kind, severity = events[-1]
    tx.execute("INSERT INTO alerts (id, satellite, sensor, severity, status, detector,"
               " opened_t_s, updated_t_s, opened_sequence, peak_statistic, threshold, reason,"
               " created_at, kind) VALUES (?, 'sat-1', 'sun_sensor', ?, ?, 'test', 60.0,"
               " 70.0, 60, 40.0, 25.9, 'old', '2026-06-21T00:01:00Z', 'sensor')",
               (alert_id, severity, "closed" if kind == "closed" else "open"))


def test_a_store_of_version_8_gains_each_alerts_peak_from_its_events(db):
    def version_8(tx):
        _v8_alert(tx, "glint", [("opened", "CRITICAL"), ("updated", "WATCH"),
                                ("closed", "WATCH")])
        _v8_alert(tx, "rising", [("opened", "WARNING"), ("updated", "DISTRESS")])
        # json.dumps writes NaN, which neither backend's JSON functions read
        _v8_alert(tx, "nan", [("opened", "DISTRESS"), ("updated", "WARNING")],
                  statistic=float("nan"))
        _v8_alert(tx, "resumed", [("resumed", "WARNING")])
        tx.execute("INSERT INTO alerts (id, satellite, sensor, severity, status, detector,"
                   " opened_t_s, updated_t_s, opened_sequence, peak_statistic, threshold,"
                   " reason, created_at) VALUES ('no-events', 'sat-2', 'magnetometer',"
                   " 'WARNING', 'open', 'test', 1.0, 1.0, 1, 30.0, 25.9, 'old',"
                   " '2026-01-01T00:00:00Z')")
        # the tallies as schema 8 kept them, by current severity
        tallied = "satellite, sensor, severity, status, kind, detector"
        tx.execute(f"INSERT INTO alert_tallies SELECT {tallied}, COUNT(*) FROM alerts"
                   f" GROUP BY {tallied}")

    _store_of_version(db, 8, version_8)
    store = AlertStore(db, create=False)
    assert store._backend.version() == SCHEMA_VERSION == 10
    peaks = {a["id"]: (a["severity"], a["peak_severity"])
             for a in store.alerts(limit=100)[0]}
    assert peaks == {"glint": ("WATCH", "CRITICAL"), "rising": ("DISTRESS", "DISTRESS"),
                     "nan": ("WARNING", "DISTRESS"), "resumed": ("WARNING", "WARNING"),
                     "no-events": ("WARNING", "WARNING")}
    # the tallies were made again with the peaks: counts and totals follow them
    assert store.alert_counts() == {("CRITICAL", "closed"): 1, ("DISTRESS", "open"): 2,
                                    ("WARNING", "open"): 2}
    assert store.alerts(peak_severity="CRITICAL")[1] == 1
    assert store.alerts(severity="CRITICAL")[1] == 0
    assert store.alerts(peak_severity="DISTRESS", severity="WARNING")[1] == 1
    store.record_event(event("nan", "updated", "CRITICAL", 500.0))
    store.record_event(event("nan", "closed", "WATCH", 600.0))
    assert store.alert("nan")["peak_severity"] == "CRITICAL"
    assert store.alert_counts() == {("CRITICAL", "closed"): 2, ("DISTRESS", "open"): 1,
                                    ("WARNING", "open"): 2}
    store.close()


def test_a_file_of_the_first_schema_gains_the_newer_columns_and_tables(tmp_path):
    path = tmp_path / "old.db"
    old = sqlite3.connect(path)
    old.executescript("""
        CREATE TABLE alerts (
            id TEXT PRIMARY KEY, satellite TEXT NOT NULL, sensor TEXT NOT NULL,
            severity TEXT NOT NULL, status TEXT NOT NULL, detector TEXT NOT NULL,
            opened_t_s REAL NOT NULL, updated_t_s REAL NOT NULL, closed_t_s REAL,
            opened_sequence INTEGER NOT NULL, peak_statistic REAL NOT NULL,
            threshold REAL NOT NULL, reason TEXT NOT NULL, created_at TEXT NOT NULL,
            acked INTEGER NOT NULL DEFAULT 0, acked_at TEXT, acked_by TEXT);
        CREATE TABLE commands (
            id TEXT PRIMARY KEY, alert_id TEXT, satellite TEXT NOT NULL, sensor TEXT NOT NULL,
            action TEXT NOT NULL, issued_at TEXT NOT NULL, payload TEXT NOT NULL,
            reply_status TEXT, reply_reason TEXT, latency_ms REAL);
        INSERT INTO alerts VALUES ('old-1', 'sat-1', 'sun_sensor', 'WARNING', 'open', 'test',
            1.0, 1.0, NULL, 1, 30.0, 25.9, 'old', '2026-01-01T00:00:00Z', 1,
            '2026-01-01T00:01:00Z', 'someone');""")
    old.commit()
    old.close()
    store = AlertStore(path, create=False)
    fill(store)
    kept = store.alert("old-1")
    assert kept["acked"] and kept["acked_by"] == "someone" and kept["close_reason"] is None
    assert store.alert("sat-1-1")["status"] == "closed" and len(store.commands()) == 4
    store.write_health("diagnose", {"status": "ok"})
    assert store.alerts()[1] == 5 and store.alerts(status="open")[1] == 3  # tallied too
    store.close()
    version = sqlite3.connect(path)
    assert version.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    version.close()


def test_an_infinite_statistic_is_reported_as_the_largest_double_on_the_wire(tmp_path):
    import sys

    m = machine()
    (opened,) = m.step(decision(sun=float("inf"), failing=["sun_sensor"]))
    assert opened["statistic"] == sys.float_info.max and opened["severity"] == "CRITICAL"
    message = {"satellite": "sat-1", "time": "2026-03-20T00:00:00Z", "t_s": 0.0,
               "session": "d", "sequence": 0, "source": {"session": "s", "sequence": 0},
               **opened}
    assert telemetry.decode("alerts", telemetry.encode(message))["statistic"] == \
        sys.float_info.max


def test_alerts_filter_by_the_model_version_that_raised_them(db):
    store = AlertStore(db)
    for alert_id, detector in (("a", "rf@1 (random-forest+random-forest@0123abcd)"),
                               ("b", "rf@10 (random-forest+random-forest@4567ef01)"),
                               ("c", "rf@1"), ("d", "innovation-chi2/2(p=0.999)")):
        store.record_event({**event(alert_id), "detector": detector})
    ids = lambda **f: sorted(a["id"] for a in store.alerts(**f)[0])  # noqa: E731
    assert ids(model="rf@1") == ["a", "c"]  # not rf@10
    assert ids(model="rf@10") == ["b"]
    assert ids(model="innovation-chi2/2(p=0.999)") == ["d"]
    assert ids(model="rf") == [] and len(ids()) == 4
    store.close()


def test_filters_pages_acknowledgements_and_order_are_the_same_on_both_backends(db):
    store = AlertStore(db)
    fill(store)
    store.record_event(event("sat-1-2", kind="updated", severity="DISTRESS", t_s=400.0,
                             sensor="magnetometer") | {"statistic": 10.0})
    store.record_event(event("sat-1-2", kind="updated", severity="CRITICAL", t_s=410.0,
                             sensor="magnetometer") | {"statistic": 90.0})
    ids = lambda **f: [a["id"] for a in store.alerts(**f)[0]]  # noqa: E731
    assert ids() == ["sat-1-1", "sat-1-2", "sat-2-1", "sat-2-2"]
    assert ids(satellite="sat-2") == ["sat-2-1", "sat-2-2"]
    assert ids(sensor="magnetometer", status="open") == ["sat-1-2"]
    assert ids(severity="WATCH") == ["sat-2-1"] and ids(kind="telemetry_gap") == []
    assert ids(since_t_s=120.0, until_t_s=180.0) == ["sat-1-2", "sat-2-1"]
    for filters in ({}, {"satellite": "sat-1"}, {"severity": "CRITICAL"}, {"status": "open"},
                    {"sensor": "magnetometer", "severity": "WARNING"}, {"model": "test"},
                    {"status": "closed", "satellite": "sat-2"}, {"since_t_s": 100.0},
                    {"peak_severity": "CRITICAL"}, {"peak_severity": "WARNING"},
                    {"peak_severity": "CRITICAL", "severity": "CRITICAL"}):
        # the tallies count what an alert is now, as the rows say
        items, total = store.alerts(**filters, limit=1000)
        assert total == len(items), filters
    assert store.alerts(severity="CRITICAL")[1] == 1 and store.alerts(status="open")[1] == 2
    page, total = store.alerts(limit=2, offset=1)
    assert [a["id"] for a in page] == ["sat-1-2", "sat-2-1"] and total == 4
    assert store.alerts(offset=2**63 - 1) == ([], 4)
    updated = store.alert("sat-1-2")
    assert updated["peak_statistic"] == 90.0 and updated["severity"] == "CRITICAL"
    assert [e["event"] for e in updated["events"]] == ["opened", "updated", "updated"]
    closed = store.alert("sat-1-1")
    assert (closed["closed_t_s"], closed["close_reason"]) == (300.0, "test closed")
    assert [c["id"] for c in store.alert("sat-2-2")["commands"]] == ["c3", "c4"]
    assert [c["id"] for c in store.commands()] == ["c1", "c2", "c3", "c4"]
    assert set(store.commands()[0]) == set(store.alert("sat-1-1")["commands"][0])
    assert "payload" not in store.commands()[0]
    assert [e["alert_id"] for e in store.events()][:2] == ["sat-1-1", "sat-1-2"]
    assert store.alert("nope") is None and store.ack("nope", "x") is None
    acked = store.ack("sat-1-2", "alice")
    again = store.ack("sat-1-2", "bob")
    assert acked["acked"] is True and again["acked_by"] == "alice"
    assert again["acked_at"] == acked["acked_at"]
    store.set_counters({"samples": 2000, "new": 1})
    assert store.counters()["samples"] == 2000 and store.counters()["dropped_schema"] == 5
    store.check_writable("api", {"pid": 1})
    assert store.read_health()["api"]["payload"] == {"pid": 1}
    with pytest.raises(KeyError):
        with store.transaction() as tx:
            tx.execute("INSERT INTO counters VALUES (?, ?, ?)", ("diagnose", "rolled_back", 1))
            raise KeyError("undo")
    assert "rolled_back" not in store.counters()
    store.close()


def test_a_store_opened_again_keeps_everything_and_its_schema_version(db):
    store = AlertStore(db)
    fill(store)
    expected = (store.alerts(limit=1000), store.commands(), store.counters(), store.events())
    store.close()
    again = AlertStore(db, create=False)
    assert (again.alerts(limit=1000), again.commands(), again.counters(),
            again.events()) == expected
    assert again._backend.version() == SCHEMA_VERSION == MIGRATIONS[-1].version
    again.close()


def test_a_postgresql_database_without_the_store_is_refused_unless_created(postgres):
    url = postgres.new_database()
    with pytest.raises(StoreMissing) as refused:
        AlertStore(url, create=False)
    assert "--create-db" in str(refused.value) and url.rsplit("/", 1)[1] in str(refused.value)
    store = AlertStore(url)
    applied = store.query("SELECT version, about FROM schema_migrations ORDER BY version")
    assert [(r["version"], r["about"]) for r in applied] == \
        [(m.version, m.about) for m in MIGRATIONS]
    store.close()
    AlertStore(url, create=False).close()


def test_a_bad_or_unreachable_postgresql_url_is_one_clear_error(postgres):
    for url in ("postgresql://fdir@127.0.0.1:notaport/db", "postgresql://fdir@127.0.0.1/",
                "postgresql://fdir@127.0.0.1:0/db"):
        with pytest.raises(BadStoreUrl, match="postgresql://user@host:port/dbname"):
            AlertStore(url)
    with pytest.raises(StoreUnavailable, match="cannot connect") as unreachable:
        AlertStore(f"postgresql://fdir:secret@127.0.0.1:{postgres.port}/no_such_db")
    assert "no_such_db" in str(unreachable.value) and "secret" not in str(unreachable.value)


def test_a_postgresql_store_connects_again_after_its_connection_is_lost(postgres):
    import psycopg

    url = postgres.new_database()
    store = AlertStore(url)
    fill(store)
    pid = store.query("SELECT pg_backend_pid() AS pid")[0]["pid"]
    with psycopg.connect(url, autocommit=True) as admin:
        assert admin.execute("SELECT pg_terminate_backend(%s)", (pid,)).fetchone()[0]
    with pytest.raises(store.errors):
        store.alerts()
    assert store.alerts()[1] == 4  # the next call connected again
    assert store.query("SELECT pg_backend_pid() AS pid")[0]["pid"] != pid
    store.close()


_TIE = """
from fdir.models.baseline import InnovationChiSquare
singular = [[0.0, 0, 0], [0, 0.0, 0], [0, 0, 0.0]]  # not positive definite: an infinite NIS
entry = {"residual": [0.1, 0.0, 0.0], "covariance": singular, "valid": True, "applied": True}
d = InnovationChiSquare()
d.update({"innovations": {s: dict(entry, residual=[0.0] * 3, covariance=[[1e-6, 0, 0],
          [0, 1e-6, 0], [0, 0, 1e-6]]) for s in ("sun_sensor", "magnetometer", "horizon_sensor")}})
print(d.update({"innovations": {s: entry for s in ("sun_sensor", "horizon_sensor",
                                                   "magnetometer")}}).isolated)
"""


def test_a_tie_isolates_the_first_sensor_in_every_process():
    """Three sensors fail by the same (infinite) factor: the isolated one is the first of them
    in SENSORS order, whatever the process's string hashing (a set's order follows it)."""
    import subprocess
    import sys

    from fdir.telemetry import SENSORS

    expected = min(("sun_sensor", "horizon_sensor", "magnetometer"), key=SENSORS.index)
    isolated = {subprocess.run([sys.executable, "-c", _TIE], capture_output=True, text=True,
                               check=True, env={**os.environ, "PYTHONHASHSEED": str(seed)}
                               ).stdout.strip() for seed in range(12)}
    assert isolated == {expected}


def test_an_alerts_events_and_commands_are_read_through_an_index(tmp_path):
    """GET /alerts/{id}'s queries (AlertStore.alert) search the events and the commands by
    the alert's id instead of reading every row (SQLite's own query plan)."""
    store = AlertStore(tmp_path / "alerts.db")
    store.close()
    db = sqlite3.connect(tmp_path / "alerts.db")
    for query in ("SELECT payload FROM alert_events WHERE alert_id = ? ORDER BY t_s, rowid",
                  "SELECT * FROM commands WHERE alert_id = ? ORDER BY issued_at"):
        plan = " ".join(row[-1] for row in db.execute(f"EXPLAIN QUERY PLAN {query}", ("a",)))
        assert "USING INDEX" in plan and "SCAN" not in plan.replace("USING INDEX", ""), plan
    db.close()
