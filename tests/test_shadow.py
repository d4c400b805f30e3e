"""The shadow lane: the registry's shadow version run by the diagnosis service beside
production on a recorded pass, through the in-memory bus and a real registry and store. Its
commands never reach the bus, production decides exactly as without it, the stored counters
and disagreement runs are those computed from the two pipelines run apart, it follows its
alias (set mid-pass it starts at the next sample, cleared it stops), `GET /models/{name}/
shadow` serves the figures through a real server, and a version-4 store migrates to 5."""

from __future__ import annotations

import json
import sqlite3
import threading
import time

import httpx
import pytest
from store_helpers import fill
from test_api import TOKEN, serving
from test_models import dataset  # noqa: F401 (a fixture, shared)
from test_served import forest, trained  # noqa: F401 (fixtures, shared)

from fdir import telemetry
from fdir.api.app import create_app
from fdir.models.served import ServedBundle
from fdir.service.bus import InMemoryBus
from fdir.service.diagnose import DiagnoseService
from fdir.service.mcap_io import read_messages
from fdir.service.model_watch import ModelWatcher, registry_resolver
from fdir.service.pipeline import DiagnosisPipeline
from fdir.service.registry import Registry
from fdir.service.shadow import Shadow
from fdir.service.store import SCHEMA_VERSION, AlertStore


@pytest.fixture(scope="module")
def recorded(trained):
    """The decoded messages of the biased-magnetometer pass, in the recorded order."""
    root, data, entries, _ = trained
    entry = next(e for e in entries if "mag_bias" in e["scenario"])
    return [(topic, json.loads(payload))
            for topic, _, payload, _ in read_messages(data / entry["file"])
            if topic.rsplit("/", 1)[-1] in ("sensors", "actuators", "estimate")]


def registered(trained, forest, path) -> Registry:
    """A registry at `path`: diag@1 the decision tree (production), diag@2 the forest."""
    registry = Registry.open(path, create=True)
    registry.register(trained[0] / "bundle", "diag", by="test")
    registry.register(forest, "diag", by="test")
    registry.move("diag", "production", 1, by="test", reason="first")
    return registry


class Estimator:
    """Stands in for the estimator on the bus: acknowledges every exclusion command and
    keeps it."""

    def __init__(self, bus):
        self.commands = []
        self.handle = bus.serve(telemetry.all_satellites("command/exclude"), self.on_command)

    def on_command(self, key, command, error):
        self.commands.append(command)
        return {"command_id": command["command_id"], "session": "estimator", "status": "ack",
                "reason": "test", "excluded": [], "leases": {}, "recovery": ""}


def service(registry, shadow: Shadow | None = None):
    """A diagnosis serving diag@1 on its own bus with an estimator, storing into the store
    of `shadow` (none without: its alerts are not mixed in)."""
    bus = InMemoryBus()
    estimator = Estimator(bus)
    node = DiagnoseService(bus, None if shadow is None else shadow.store, DiagnosisPipeline(
        ServedBundle.factory(registry.path("diag", 1), "diag@1")), measure_latency=False,
        shadow=shadow)
    return bus, estimator, node


def shadow_watcher(node, registry) -> ModelWatcher:
    return ModelWatcher(node, registry_resolver(registry, "diag", "shadow"), interval_s=0.01,
                        swap=node.shadow_start, clear=node.shadow_stop, role="shadow").start()


def until_served(watcher, label, timeout_s=10.0) -> bool:
    """Block until the watcher serves `label` (it checks every 10 ms)."""
    wait = threading.Event()
    deadline = time.monotonic() + timeout_s
    while watcher.served != label and time.monotonic() < deadline:
        wait.wait(0.01)
    return watcher.served == label


def decided(pipeline, messages):
    """Per message, what a pipeline fed alone decided: None, or (satellite, the `diagnosed`
    stamp, the sensors with an open alert, alerts opened, commands)."""
    out = []
    for topic, message in messages:
        samples = pipeline.samples
        result = pipeline.feed(topic, message)
        if pipeline.samples == samples:
            out.append(None)
            continue
        satellite = result.diagnosed["satellite"]
        out.append((satellite, result.diagnosed,
                    frozenset(pipeline.satellites[satellite].machine.open),
                    sum(e["event"] == "opened" for e in result.events), len(result.commands)))
    return out


def expected(production, shadow) -> dict:
    """Counters and runs of disagreement from two pipelines' decisions, message by message:
    a run is consecutive samples of a satellite on which the two sets stay the same and
    differ."""
    figures = {"samples": 0, "agreed": 0, "production": 0, "shadow": 0, "withheld": 0}
    runs, current = [], None
    for p, s in zip(production, shadow):
        if p is None or s is None:
            continue
        figures["samples"] += 1
        figures["production"] += p[3]
        figures["shadow"] += s[3]
        figures["withheld"] += s[4]
        said = (sorted(p[2]), sorted(s[2]))
        if current is not None and (current["said"] != said or p[2] == s[2]):
            runs.append(current)
            current = None
        if p[2] == s[2]:
            figures["agreed"] += 1
            continue
        sequence = p[1]["source"]["sequence"]
        if current is None:
            kind = ("production_only" if not s[2] else "shadow_only" if not p[2]
                    else "different_sensors")
            current = {"said": said, "kind": kind, "start": sequence, "start_t_s": p[1]["t_s"],
                       "samples": 0}
        current.update(end=sequence, end_t_s=p[1]["t_s"], samples=current["samples"] + 1)
    if current is not None:
        runs.append(current)
    figures["runs"] = [(r["kind"], r["said"][0], r["said"][1], r["start"], r["end"],
                        r["start_t_s"], r["end_t_s"], r["samples"]) for r in runs]
    return figures


def stored_runs(store, version) -> list:
    rows = store.query("SELECT * FROM shadow_disagreements WHERE name = 'diag' AND version = ?"
                       " ORDER BY start_t_s", (version,))
    return [(r["kind"], json.loads(r["production_sensors"]), json.loads(r["shadow_sensors"]),
             r["start_sequence"], r["end_sequence"], r["start_t_s"], r["end_t_s"], r["samples"])
            for r in rows]


def stored_counts(store, version) -> dict:
    row = store.query("SELECT * FROM shadow_versions WHERE name = 'diag' AND version = ?",
                      (version,))[0]
    return {"samples": row["samples"], "agreed": row["agreed"],
            "production": row["production_opened"], "shadow": row["shadow_opened"],
            "withheld": row["commands_withheld"]}


def production_view(node, estimator):
    """What production did: its alert events and the commands the estimator received."""
    events = [(e["source"]["sequence"], e["sensor"], e["event"], e["severity"],
               e["statistic"], e["detector"]) for e in node.events]
    commands = [(c["source"]["sequence"], c["sensor"], c["action"], c["model_version"])
                for c in estimator.commands]
    return events, commands


@pytest.fixture(scope="module")
def shadowed(trained, forest, recorded, tmp_path_factory):
    """The pass through a service whose shadow is diag@2 from the start, through one
    without a shadow, and through the two pipelines apart."""
    path = tmp_path_factory.mktemp("shadowed") / "alerts.db"
    registry = registered(trained, forest, path)
    try:
        registry.move("diag", "shadow", 2, by="test", reason="a candidate")
        bus, estimator, node = service(registry, Shadow("diag", registry.store))
        watcher = shadow_watcher(node, registry)
        assert until_served(watcher, "diag@2")
        started = time.perf_counter()
        for topic, message in recorded:
            bus.publish(topic, message)
        wall_s = time.perf_counter() - started
        watcher.close()
        node.close()
        with_shadow = production_view(node, estimator)
        sent, shadow_cost = list(node.sent), (node.shadow.cost_s, node.shadow.fed)
        bus, alone_estimator, alone = service(registry)
        for topic, message in recorded:
            bus.publish(topic, message)
        alone.close()
        figures = expected(
            decided(DiagnosisPipeline(ServedBundle.factory(registry.path("diag", 1),
                                                           "diag@1")), recorded),
            decided(DiagnosisPipeline(ServedBundle.factory(registry.path("diag", 2),
                                                           "diag@2")), recorded))
        yield {"path": path, "registry": registry, "with_shadow": with_shadow,
               "alone": production_view(alone, alone_estimator), "sent": sent,
               "figures": figures, "cost": shadow_cost, "wall_s": wall_s,
               "samples": node.pipeline.samples}
    finally:
        registry.close()


def test_the_shadow_sends_nothing_and_production_decides_as_without_it(shadowed):
    events, commands = shadowed["with_shadow"]
    assert (events, commands) == shadowed["alone"]
    assert commands and {c[3].split(" ")[0] for c in commands} == {"diag@1"}
    assert len(shadowed["sent"]) == len(commands)  # every command sent was production's
    assert {c["model_version"].split(" ")[0] for c, _ in shadowed["sent"]} == {"diag@1"}
    figures = shadowed["figures"]
    assert figures["withheld"] > 0  # the shadow had commands to send: none went out
    store = shadowed["registry"].store
    # operators see production's alerts only; the shadow's are in its own table
    alerts, total = store.alerts(limit=1000)
    assert total == figures["production"] > 0
    assert {a["detector"].split(" ")[0] for a in alerts} == {"diag@1"}
    shadow_alerts = store.query("SELECT * FROM shadow_alerts")
    assert len(shadow_alerts) == figures["shadow"] > 0
    assert {json.loads(r["payload"])["detector"].split(" ")[0] for r in shadow_alerts} \
        == {"diag@2"}
    assert not {r["alert_id"] for r in shadow_alerts} & {a["id"] for a in alerts}
    cost_s, fed = shadowed["cost"]
    print(f"\nshadow lane: {cost_s / fed * 1e6:.0f} us a message, {fed} messages, "
          f"{shadowed['samples']} samples, pass {shadowed['wall_s']:.2f} s with the shadow")


def test_the_stored_counters_and_runs_are_those_of_the_two_pipelines_apart(shadowed):
    figures, store = shadowed["figures"], shadowed["registry"].store
    assert stored_counts(store, 2) == {k: figures[k] for k in
                                       ("samples", "agreed", "production", "shadow", "withheld")}
    assert figures["samples"] == shadowed["samples"] and figures["agreed"] < figures["samples"]
    assert stored_runs(store, 2) == figures["runs"] and figures["runs"]
    assert sum(r[-1] for r in figures["runs"]) == figures["samples"] - figures["agreed"]
    assert not store.query("SELECT 1 FROM shadow_disagreements WHERE ongoing = 1")


def test_the_shadow_endpoint_serves_the_figures(shadowed):
    figures = shadowed["figures"]
    with serving(create_app(shadowed["path"], token=TOKEN)) as base:
        answer = httpx.get(f"{base}/models/diag/shadow")
        capped = httpx.get(f"{base}/models/diag/shadow", params={"limit": 2})
        missing = httpx.get(f"{base}/models/nothing/shadow")
        too_many = httpx.get(f"{base}/models/diag/shadow", params={"limit": 1001})
        spec = httpx.get(f"{base}/openapi.json").json()
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["name"] == "diag" and [v["version"] for v in body["items"]] == [2]
    version = body["items"][0]
    assert version["samples"] == figures["samples"]
    assert version["agreement"] == pytest.approx(figures["agreed"] / figures["samples"])
    assert version["alerts_opened"] == {"production": figures["production"],
                                        "shadow": figures["shadow"]}
    runs = version["disagreements"]
    assert runs["total"] == len(figures["runs"])
    assert [(r["kind"], r["production_sensors"], r["shadow_sensors"], r["start"]["sequence"],
             r["end"]["sequence"], r["start"]["t_s"], r["end"]["t_s"], r["samples"])
            for r in runs["items"]] == figures["runs"][-100:]
    assert version["shadow_alerts"]["total"] == figures["shadow"]
    last = capped.json()["items"][0]["disagreements"]
    assert last["total"] == len(figures["runs"])
    assert [r["start"]["sequence"] for r in last["items"]] == \
        [r[3] for r in figures["runs"][-2:]]
    assert missing.status_code == 404 and missing.json()["reason"] == "unknown_model"
    assert too_many.status_code == 422
    assert "/models/{name}/shadow" in spec["paths"]
    assert "ShadowVersion" in spec["components"]["schemas"]


def test_a_shadow_whose_model_fails_stops_and_production_runs_on(shadowed, trained,
                                                                 recorded):
    from fdir.models.bundle import load

    class Failing(ServedBundle):
        def update(self, step):
            raise RuntimeError("a broken candidate")

    loaded = load(trained[0] / "bundle")
    bus, estimator, node = service(shadowed["registry"], Shadow("diag"))
    with node.lock:
        node.shadow_start(lambda: Failing(loaded, "diag@9"), "diag@9")
    for topic, message in recorded:
        bus.publish(topic, message)
    node.close()
    assert production_view(node, estimator) == shadowed["alone"]
    assert [f["label"] for f in node.shadow.failures] == ["diag@9"]
    assert node.shadow.lane is None and node.shadow.fed < 4  # the first joined step


def test_a_shadow_set_mid_pass_starts_at_the_next_sample_and_stops_when_cleared(
        trained, forest, recorded, tmp_path):
    registry = registered(trained, forest, tmp_path / "alerts.db")
    try:
        production = decided(DiagnosisPipeline(ServedBundle.factory(
            registry.path("diag", 1), "diag@1")), recorded)
        # split right after a message production decided a sample on
        steps = [i + 1 for i, d in enumerate(production) if d is not None]
        start, end = steps[len(steps) // 3], steps[2 * len(steps) // 3]
        bus, estimator, node = service(registry, Shadow("diag", registry.store))
        watcher = shadow_watcher(node, registry)
        for topic, message in recorded[:start]:
            bus.publish(topic, message)
        assert node.shadow.lane is None and not node.shadow.pending
        registry.move("diag", "shadow", 2, by="test", reason="a candidate")
        assert until_served(watcher, "diag@2")
        assert node.health()["shadow_version"] == "diag@2"
        for topic, message in recorded[start:end]:
            bus.publish(topic, message)
        registry.clear("diag", "shadow", by="test", reason="seen enough")
        assert until_served(watcher, None)
        fed = node.shadow.fed
        for topic, message in recorded[end:]:
            bus.publish(topic, message)
        assert node.shadow.fed == fed and node.shadow.lane is None
        assert node.health()["shadow_version"] is None
        watcher.close()
        node.close()
        # the lane from its start: a shadow pipeline fed the middle of the pass alone
        shadow = [None] * start + decided(DiagnosisPipeline(ServedBundle.factory(
            registry.path("diag", 2), "diag@2")), recorded[start:end])
        figures = expected(production[:end], shadow)
        assert figures["samples"] == sum(d is not None for d in production[start:end])
        assert stored_counts(registry.store, 2) == {
            k: figures[k] for k in ("samples", "agreed", "production", "shadow", "withheld")}
        assert stored_runs(registry.store, 2) == figures["runs"]
        # the lane's first sample is production's first after the alias moved: every
        # production sample of the middle was compared, none before nor after
        assert next(i for i in range(start, end) if shadow[i] is not None) == \
            next(i for i in range(start, end) if production[i] is not None)
        assert figures["runs"] and figures["agreed"] < figures["samples"]
        assert node.pipeline.samples == sum(d is not None for d in production)
    finally:
        registry.close()


def test_a_version_4_store_migrates_keeping_its_alerts_and_registry(trained, tmp_path):
    path = tmp_path / "old.db"
    with Registry.open(path, create=True) as registry:
        fill(registry.store)
        registry.register(trained[0] / "bundle", "diag", by="test")
    old = sqlite3.connect(path)  # the schema before the shadow: its tables gone, version 4
    for table in ("shadow_versions", "shadow_disagreements", "shadow_alerts", "model_swaps"):
        old.execute(f"DROP TABLE {table}")
    old.execute("PRAGMA user_version = 4")
    old.commit()
    assert not old.execute("SELECT name FROM sqlite_master WHERE name LIKE 'shadow%'"
                           ).fetchall()
    old.close()
    with Registry.open(path) as registry:
        assert registry.store.alerts()[1] == 4 and len(registry.store.commands()) == 4
        assert [v["version"] for v in registry.versions("diag")] == [1]
        assert registry.store.query("SELECT COUNT(*) AS n FROM shadow_versions")[0]["n"] == 0
        assert registry.store.model_swaps("diag") == []
    migrated = sqlite3.connect(path)
    assert migrated.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    migrated.close()
    store = AlertStore(path, create=False)
    assert store.query("SELECT * FROM shadow_alerts") == []
    store.close()


def test_fdir_diagnose_serve_model_runs_the_shadow_and_stores_what_it_saw(
        trained, forest, recorded, tmp_path):
    """`fdir diagnose --serve-model diag` as a process, a client of a router on a free
    loopback port: the shadow set before it starts runs from its first sample, the pass's
    messages published over Zenoh in lock-step (each step once the one before is decided),
    an estimator here acknowledging the commands; clearing
    the alias stops the lane; the figures stored on exit are those of the pipelines apart."""
    import signal
    import subprocess
    import sys

    from zenoh_helpers import until, wait_alive

    from fdir.service import zenoh_io

    db = tmp_path / "alerts.db"
    with registered(trained, forest, db) as registry:
        registry.move("diag", "shadow", 2, by="test", reason="a candidate")
        path = {v: registry.path("diag", v) for v in (1, 2)}
    production = decided(DiagnosisPipeline(ServedBundle.factory(path[1], "diag@1")), recorded)
    figures = expected(production, decided(DiagnosisPipeline(ServedBundle.factory(
        path[2], "diag@2")), recorded))
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    router = zenoh_io.open_session(listen=[hub], mode="router")
    bus = zenoh_io.ZenohBus(router)
    estimator = Estimator(bus)
    watermarks = []
    decided_one = threading.Condition()

    def on_diagnosed(key, message):
        with decided_one:
            watermarks.append(message)
            decided_one.notify_all()

    bus.subscribe(telemetry.all_satellites("diagnosed"), on_diagnosed)
    log = tmp_path / "diagnose.log"
    with open(log, "w") as out:
        process = subprocess.Popen(
            [sys.executable, "-m", "fdir.service.cli", "diagnose", "--db", str(db),
             "--serve-model", "diag", "--mode", "client", "--connect", hub],
            stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_alive(bus, telemetry.process_liveliness_key("diagnose", "*"), 60)
        until(lambda: "shadow serving diag@2" in log.read_text(), 30,
              "the shadow lane to start")
        assert "serving diag@1, the production alias of diag" in log.read_text()
        steps = 0
        for (topic, message), sample in zip(recorded, production):
            bus.publish(topic, message)
            if sample is not None:  # lock-step, as a satellite waits for its watermark
                steps += 1
                with decided_one:
                    assert decided_one.wait_for(lambda: len(watermarks) == steps, 10), \
                        f"sample {steps} not decided within 10 s"
        with Registry.open(db) as registry:
            registry.clear("diag", "shadow", by="test", reason="seen enough")
        until(lambda: "shadow diag@2 no longer served" in log.read_text(), 30,
              "the shadow lane to stop")
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 128 + signal.SIGTERM, log.read_text()[-2000:]
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=10)
        bus.close()
        router.close()
    assert estimator.commands and {c["model_version"].split(" ")[0]
                                   for c in estimator.commands} == {"diag@1"}
    store = AlertStore(db, create=False)
    try:
        assert stored_counts(store, 2) == {k: figures[k] for k in
                                           ("samples", "agreed", "production", "shadow",
                                            "withheld")}
        assert stored_runs(store, 2) == figures["runs"]
        assert {a["detector"].split(" ")[0] for a in store.alerts(limit=1000)[0]} == {"diag@1"}
    finally:
        store.close()
