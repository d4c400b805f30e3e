"""`/health`, `/metrics` and `/fleet` of a sharded diagnosis, over HTTP from a real uvicorn
server, on a real SQLite file and a real PostgreSQL database: two DiagnoseService workers
(`shard=1/2`, `2/2`) on one in-memory bus and one store each write their own snapshot and
counters; `/health` shows both workers, the union of their satellites and the counters
summed; a worker whose report goes stale is a problem naming its shard; one stopped cleanly
removes its row, and once the survivor has taken its satellites over `/health` is ok again
with one worker; an unsharded diagnosis keeps `diagnose`. From written snapshots: a
satellite and a process are taken from the freshest snapshot that holds them (in `/fleet`
too, with that worker's model), the aggregate status is the worst, an unreadable shard's
report and workers of different deployments are problems."""

from __future__ import annotations

import re
import time

import httpx
from shard_helpers import estimate
from test_api import TOKEN, serving

from fdir import telemetry
from fdir.api.app import create_app
from fdir.service.bus import InMemoryBus
from fdir.service.diagnose import DiagnoseService
from fdir.service.shard import Shard, owner
from fdir.service.store import AlertStore

SATELLITES = [f"sat-{i}" for i in range(8)]
SHARE = {i: {s for s in SATELLITES if owner(s, [1, 2]) == i} for i in (1, 2)}
COMPONENTS = ("diagnose/1of2", "diagnose/2of2")


class _Clock:
    def __init__(self):
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


def _fly(bus: InMemoryBus, steps: range):
    for k in steps:
        for s in SATELLITES:
            bus.publish(telemetry.key(s, "estimate"), estimate(s, k, "est", "sat"))


def _samples_total(base: str) -> float:
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(f"{base}/metrics").text
    return next(s.value for family in text_string_to_metric_families(text)
                for s in family.samples if s.name == "fdir_samples_total")


def test_health_shows_every_shard_names_a_stale_one_and_forgets_one_stopped_cleanly(db):
    assert SHARE[1] and SHARE[2]
    bus, clock = InMemoryBus(), _Clock()
    store = AlertStore(db)
    # a gap limit beyond the test's clock jumps: the only problems are the shards'
    workers = [DiagnoseService(bus, store, shard=Shard(i, 2), takeover_s=3.0, clock=clock,
                               gap_s=60.0, measure_latency=False) for i in (1, 2)]
    try:
        _fly(bus, range(5))
        for worker in workers:
            worker.tick()
        with serving(create_app(db, token=TOKEN, stale_after_s=5.0)) as base:
            answer = httpx.get(f"{base}/health")
            body = answer.json()
            assert set(body["satellites"]) == set(SATELLITES)
            samples = [w.pipeline.samples for w in workers]
            assert samples == [5 * len(SHARE[1]), 5 * len(SHARE[2])]
            assert body["counters"]["samples"] == sum(samples) == 40
            assert _samples_total(base) == 40
            # each worker reports its own share only: the union is both snapshots
            assert set(store.read_health()["diagnose/1of2"]["payload"]["satellites"]) == SHARE[1]
            assert (answer.status_code, body["status"], body["problems"]) == (200, "ok", [])
            assert set(body["diagnoses"]) == set(COMPONENTS)
            for i, (component, worker) in enumerate(zip(COMPONENTS, workers), 1):
                one = body["diagnoses"][component]
                assert (one["shard"], one["session"], one["members"]) == \
                    (f"{i}/2", worker.session, [1, 2])
                assert one["fresh"] and one["counters"]["samples"] == samples[i - 1]
            together = body["diagnose"]
            assert together["present"] and together["fresh"] and together["workers"] == 2
            assert together["status"] == "ok" and together["counters"]["samples"] == 40
            fleet = httpx.get(f"{base}/fleet").json()
            assert {s["satellite"] for s in fleet["satellites"]} == set(SATELLITES)

            # shard 2 stops reporting (its process hangs, or was killed) for a minute
            with store.transaction() as tx:
                tx.execute("UPDATE health SET updated_at = updated_at - 60"
                           " WHERE component = 'diagnose/2of2'")
            workers[0].tick()
            stale = httpx.get(f"{base}/health")
            body = stale.json()
            assert stale.status_code == 503 and body["status"] == "degraded"
            assert len(body["problems"]) == 1, body["problems"]
            assert re.fullmatch(r"diagnosis shard 2/2 last reported 6\d\.\d s ago"
                                r" \(stale after 5 s\)", body["problems"][0]), body["problems"]
            assert body["diagnoses"]["diagnose/1of2"]["fresh"]
            assert not body["diagnoses"]["diagnose/2of2"]["fresh"]
            assert not body["diagnose"]["fresh"] and body["diagnose"]["age_s"] >= 60.0
            assert set(body["satellites"]) == set(SATELLITES)  # its last word still counts

            # shard 2 stops cleanly: its row goes, its counters stay
            workers.pop().close()
            assert set(store.read_health()) & set(COMPONENTS) == {"diagnose/1of2"}
            workers[0].tick()
            body = httpx.get(f"{base}/health").json()
            assert body["problems"] == [
                "diagnosis shard 2/2 has not reported (1 of 2 shards did), yet shard 1/2 "
                "counts it a member: its satellites' diagnosis is not seen here (is it "
                "running on this --db?)"]
            clock.now_s += 3.0  # the survivor's --takeover-s
            workers[0].tick()
            _fly(bus, range(5, 7))
            workers[0].tick()
            back = httpx.get(f"{base}/health")
            body = back.json()
            assert (back.status_code, body["problems"]) == (200, [])
            assert set(body["diagnoses"]) == {"diagnose/1of2"}
            assert body["diagnoses"]["diagnose/1of2"]["members"] == [1]
            assert workers[0].held == set(SATELLITES)
            assert set(body["satellites"]) == set(SATELLITES)
            first = workers[0].pipeline.samples
            assert first == samples[0] + 2 * len(SATELLITES)
            assert body["diagnose"]["workers"] == 1
            assert body["diagnose"]["counters"]["samples"] == first
            assert body["counters"]["samples"] == first + samples[1] == _samples_total(base)
    finally:
        for worker in workers:
            worker.close()
        store.close()


def test_an_unsharded_diagnosis_keeps_its_component_and_removes_it_when_it_stops(db):
    bus, store = InMemoryBus(), AlertStore(db)
    worker = DiagnoseService(bus, store, measure_latency=False)
    try:
        _fly(bus, range(3))
        worker.tick()
        with serving(create_app(db, token=TOKEN, stale_after_s=5.0)) as base:
            body = httpx.get(f"{base}/health").json()
            assert body["status"] == "ok" and set(body["diagnoses"]) == {"diagnose"}
            assert body["diagnose"]["shard"] is None
            assert body["diagnose"]["session"] == worker.session
            assert body["counters"]["samples"] == 3 * len(SATELLITES)
            worker.close()
            worker = None
            gone = httpx.get(f"{base}/health")
            assert gone.status_code == 503 and gone.json()["problems"] == [
                "no health report from the diagnosis process in the store"
                " (is `fdir diagnose` running on this --db?)"]
            assert gone.json()["counters"]["samples"] == 3 * len(SATELLITES)
    finally:
        if worker is not None:
            worker.close()
        store.close()


def _snapshot(shard: str, members: list[int], satellites: dict[str, float], alive: bool,
              model: str) -> dict:
    """A worker's snapshot as DiagnoseService.health writes it: satellites by sample age."""
    now = time.time()
    return {"status": "ok", "problems": [], "session": f"session-{shard}", "model_version": model,
            "shard": {"shard": shard, "members": members, "satellites": sorted(satellites)},
            "satellites": {s: {"last_sample_age_s": age, "last_sample_unix_s": now - age}
                           for s, age in satellites.items()},
            "processes": {"satellite": {"alive": alive}}, "counters": {"samples": 1}}


def test_a_satellite_and_a_process_are_taken_from_the_freshest_snapshot_holding_them(db):
    store = AlertStore(db)
    # shard 2 was killed holding sat-a; shard 1 took it over since and reports it fresher
    store.write_health("diagnose/2of2", _snapshot("2/2", [1, 2], {"sat-a": 40.0}, False, "m@1"))
    store.write_health("diagnose/1of2", _snapshot("1/2", [1], {"sat-a": 0.5, "sat-b": 0.5},
                                                  True, "m@2"))
    with store.transaction() as tx:
        tx.execute("UPDATE health SET updated_at = updated_at - 2"
                   " WHERE component = 'diagnose/2of2'")
    with serving(create_app(db, token=TOKEN, stale_after_s=600.0)) as base:
        body = httpx.get(f"{base}/health").json()
        assert body["problems"] == [] and body["status"] == "ok"
        assert set(body["satellites"]) == {"sat-a", "sat-b"}
        assert body["satellites"]["sat-a"]["last_sample_age_s"] < 5.0
        assert body["processes"] == {"satellite": {"alive": True}}
        assert body["diagnose"]["counters"] == {"samples": 2}
        fleet = {s["satellite"]: s for s in httpx.get(f"{base}/fleet").json()["satellites"]}
        assert fleet["sat-a"]["model_version"] == fleet["sat-b"]["model_version"] == "m@2"
        assert fleet["sat-a"]["last_sample_age_s"] < 5.0

        # now shard 2's report is the fresher: its dead satellite process is the word
        with store.transaction() as tx:
            tx.execute("UPDATE health SET updated_at = updated_at - 4"
                       " WHERE component = 'diagnose/1of2'")
        body = httpx.get(f"{base}/health").json()
        assert body["problems"] == ["process satellite is not alive"]
        assert body["satellites"]["sat-a"]["last_sample_age_s"] >= 40.0
        assert body["satellites"]["sat-b"]["last_sample_age_s"] < 5.0

        # an unsharded diagnosis beside the shards, and a shard's report unreadable
        store.write_health("diagnose", _snapshot("1/1", [1], {}, True, "m@2") | {"shard": None})
        store.write_health("diagnose/1of2", {"status": "fine"})
        problems = httpx.get(f"{base}/health").json()["problems"]
        assert problems[0].startswith("the health report of diagnosis shard 1/2 cannot be "
                                      "read: 1 error(s)"), problems
        assert ("diagnosis workers of different deployments report at once (2 shards, "
                "unsharded): satellites are diagnosed twice or missed; give every worker "
                "the same --shard I/N, or run one unsharded") in problems

        gap = _snapshot("2/2", [1, 2], {"sat-a": 9.0}, True, "m@1") | {
            "status": "degraded", "problems": ["sat-a: no estimate for 9.0 s"]}
        store.write_health("diagnose/2of2", gap)
        body = httpx.get(f"{base}/health").json()
        assert "diagnose 2/2: sat-a: no estimate for 9.0 s" in body["problems"]
        assert body["diagnose"]["status"] == "degraded"
        assert body["diagnoses"]["diagnose"]["status"] == "ok"
    store.close()
