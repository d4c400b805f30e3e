"""The model registry on real files, its index on a real SQLite store and on a real
PostgreSQL server alike: every kind of refused bundle leaves it exactly as it was; versions
are numbered and immutable; aliases move with a history of who, when, from, to and why, and a
rollback serves the version before bit for bit; a version-3 SQLite store migrates to the
current schema; the /models endpoints through a real uvicorn server; and `fdir models`
through subprocesses, on the folder and through the API."""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import pickle
import shutil
import sqlite3
import stat
import tarfile
import threading
import zipfile

import httpx
import numpy as np
import onnx
import pytest
from cli_helpers import fdir, one_line_error
from onnx import TensorProto, helper
from store_helpers import fill
from test_api import AUTH, TOKEN, serving
from test_models import dataset  # noqa: F401 (a fixture, shared)

from fdir.api.app import create_app
from fdir.models import bundle
from fdir.service.bundle_archive import pack
from fdir.service.passes import read_dataset
from fdir.service.registry import Registry, RegistryError, default_root
from fdir.service.store import SCHEMA_VERSION, AlertStore
from fdir.service.train import train


@pytest.fixture(scope="module")
def bundles(dataset, tmp_path_factory):
    """Two bundles of different trees on the NIS features, one of an extended isolation
    forest (isotree's export), and a table to predict on."""
    root = tmp_path_factory.mktemp("bundles")
    train(dataset, "decision-tree", "decision-tree", root / "deep", features=["nis"],
          quiet=True)
    train(dataset, "decision-tree", "decision-tree", root / "shallow", features=["nis"],
          detector_params={"max_depth": 1}, quiet=True)
    train(dataset, "extended-isolation-forest", "decision-tree", root / "forest",
          features=["nis"], detector_params={"ntrees": 20}, quiet=True)
    passes = read_dataset(dataset)
    X, _ = bundle.load(root / "deep").features.table(passes[1])
    return root, X


@pytest.fixture
def registry(db):
    with Registry.open(db, create=True) as opened:
        yield opened


def refuses(store: AlertStore, statement: str, match: str) -> None:
    """The store's database refuses `statement` (a trigger), and it changes nothing."""
    with pytest.raises(store.errors, match=match):
        with store.transaction() as tx:
            tx.execute(statement)


def predictions(loaded, X) -> list[np.ndarray]:
    sensors, kinds = loaded.isolator.predict(X)
    return [loaded.detector.score(X), loaded.isolator.score(X), sensors, kinds]


def snapshot(registry: Registry) -> dict:
    """Everything the registry holds: its index and every file under its folder."""
    files = {}
    if registry.root.exists():
        for path in sorted(registry.root.rglob("*")):
            files[str(path.relative_to(registry.root))] = \
                hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "dir"
    models = registry.models()
    return {"models": models, "files": files,
            "versions": {m["name"]: registry.versions(m["name"]) for m in models},
            "history": {m["name"]: registry.history(m["name"]) for m in models}}


def tampered(source, out, name: str, data: bytes | None = None, card=None):
    """A copy of the bundle `source` with file `name` replaced by `data` (the card's sha256,
    size and input shape following it, and its own digest, so that only the content can be
    refused) and the card passed through `card`."""
    shutil.copytree(source, out)
    described = json.loads((out / bundle.CARD).read_text())
    if data is not None:
        (out / name).write_bytes(data)
        entry = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
        if name.endswith(".onnx") and name in described["files"]:
            entry["input_shape"] = described["files"][name]["input_shape"]
        if name in described["files"]:
            described["files"][name] = entry
    if card is not None:
        card(described)
    described[bundle.INTEGRITY] = bundle.card_digest(described)
    (out / bundle.CARD).write_text(json.dumps(described))
    return out


def detector_graph(width: int, fill=np.nan, weights_type=TensorProto.FLOAT,
                   external: bool = False, one_row: bool = False) -> bytes:
    """A detector graph whose probabilities are X @ W, W filled with `fill` (NaN whatever the
    input by default); with `external` W is kept in a file beside it, with integer weights
    the ONNX checker passes the graph and onnxruntime refuses it, with `one_row` the rows are
    summed into one whatever the number of inputs."""
    values = np.full(width * 2, fill, np.float32) if weights_type == TensorProto.FLOAT \
        else np.full(width * 2, fill, np.int64)
    weights = helper.make_tensor("W", weights_type, [width, 2], values.tobytes(), raw=True)
    if external:
        onnx.external_data_helper.set_external_data(weights, location="weights.bin")
        weights.data_location = TensorProto.EXTERNAL
        weights.ClearField("raw_data")
    nodes = [helper.make_node("MatMul", ["X", "W"], ["rows" if one_row else "probabilities"])]
    initializers = [weights]
    if one_row:
        nodes.append(helper.make_node("ReduceSum", ["rows", "axes"], ["probabilities"],
                                      keepdims=1))
        initializers.append(helper.make_tensor("axes", TensorProto.INT64, [1], [0]))
    graph = helper.make_graph(
        nodes, "tampered",
        [helper.make_tensor_value_info("X", TensorProto.FLOAT, [None, width])],
        [helper.make_tensor_value_info("probabilities", TensorProto.FLOAT, [None, 2])],
        initializer=initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


def npz(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def test_every_refused_bundle_leaves_the_registry_as_it_was(bundles, registry, tmp_path):
    root, _ = bundles
    deep = root / "deep"
    registry.register(deep, "nis-tree", "alice")
    registry.move("nis-tree", "production", 1, "alice", "first")
    before = snapshot(registry)
    width = len(bundle.load(deep).features.names)
    a_pickle = pickle.dumps({"model": "anything"}, protocol=4)
    cases = {
        "pickle": tampered(deep, tmp_path / "p", "model.pkl", a_pickle),
        "pickle renamed .onnx": tampered(deep, tmp_path / "po", "detector.onnx", a_pickle),
        "pickle in an npz": tampered(deep, tmp_path / "pn", "features.npz",
                                     npz(x=np.array([{"a": 1}], dtype=object))),
        "garbage as ONNX": tampered(deep, tmp_path / "g", "detector.onnx",
                                    bytes(range(256)) * 8),
        "garbage as npz": tampered(deep, tmp_path / "gn", "features.npz", b"PK\x03\x04junk"),
        "garbage as JSON": tampered(deep, tmp_path / "gj", "features.json", b"\xff{not json"),
        "garbage as isotree": tampered(deep, tmp_path / "gi", "detector.isotree", b"\0" * 64),
        "an unlisted file": tampered(deep, tmp_path / "u", "notes.json", b"{}"),
        "external data": tampered(deep, tmp_path / "x", "detector.onnx",
                                  detector_graph(width, external=True)),
        "a wrong feature specification": tampered(
            deep, tmp_path / "f", "model.json",
            card=lambda c: c["features"].update(names=c["features"]["names"][::-1])),
        "an unknown feature group": tampered(
            deep, tmp_path / "fg", "model.json",
            card=lambda c: c["features"].update(features=["magic"])),
        "NaN on the canary": tampered(deep, tmp_path / "n", "detector.onnx",
                                      detector_graph(width)),
        "one row for two on the canary": tampered(deep, tmp_path / "r", "detector.onnx",
                                                  detector_graph(width, 0.0, one_row=True)),
        "a graph onnxruntime refuses": tampered(
            deep, tmp_path / "t", "detector.onnx",
            detector_graph(width, 1, weights_type=TensorProto.INT64)),
    }
    link = tampered(deep, tmp_path / "l", "model.json")
    (link / "features.json").unlink()
    (link / "features.json").symlink_to(deep / "features.json")
    cases["a symbolic link"] = link
    expected = {"pickle": "pickle", "pickle renamed .onnx": "pickle",
                "pickle in an npz": "pickle", "garbage as ONNX": "not_onnx",
                "garbage as npz": "not_npz", "garbage as JSON": "not_json",
                "garbage as isotree": "not_isotree",
                "an unlisted file": "unexpected_file", "external data": "external_data",
                "a wrong feature specification": "bad_card",
                "an unknown feature group": "bad_card", "NaN on the canary": "canary_nan",
                "a graph onnxruntime refuses": "load_failed",
                "one row for two on the canary": "canary_shape",
                "a symbolic link": "not_regular"}
    for case, folder in cases.items():
        with pytest.raises(RegistryError) as refused:
            registry.register(folder, "nis-tree", "mallory")
        assert refused.value.reason == expected[case], (case, str(refused.value))
        assert snapshot(registry) == before, case
    with pytest.raises(RegistryError, match="byte 0x80 and protocol byte 4"):
        registry.register(cases["pickle renamed .onnx"], "nis-tree", "mallory")
    with pytest.raises(RegistryError, match="external file"):
        registry.register(cases["external data"], "nis-tree", "mallory")
    with pytest.raises(RegistryError, match="not finite"):
        registry.register(cases["NaN on the canary"], "other", "mallory")
    small = Registry(registry.root, registry.store, max_bundle_bytes=10_000)
    with pytest.raises(RegistryError) as refused:
        small.register(deep, "nis-tree", "mallory")
    assert refused.value.reason == "too_large"
    for bad_name in ("../up", "", "a/b", "x" * 65):
        with pytest.raises(RegistryError) as refused:
            registry.register(deep, bad_name, "mallory")
        assert refused.value.reason == "bad_name"
    assert snapshot(registry) == before
    # the tampered bundles are refused by their content: the same files, untouched, are taken
    assert registry.register(deep, "nis-tree", "alice")["version"] == 2


def test_versions_are_numbered_immutable_and_their_files_stored_once(bundles, registry):
    root, _ = bundles
    first = registry.register(root / "deep", "nis-tree", "alice")
    second = registry.register(root / "shallow", "nis-tree", "bob")
    third = registry.register(root / "deep", "nis-tree", "carol")
    assert [v["version"] for v in (first, second, third)] == [1, 2, 3]
    assert first["files"] == third["files"] and first["files"] != second["files"]
    forest = registry.register(root / "forest", "forest", "alice")
    assert forest["version"] == 1 and "detector.isotree" in forest["files"]
    assert registry.load("forest", 1).detector.name == "extended-isolation-forest"
    assert [m["name"] for m in registry.models()] == ["forest", "nis-tree"]
    objects = [p for p in (registry.root / "objects").rglob("*") if p.is_file()]
    assert sorted(p.name for p in objects) == sorted(set(first["files"].values())
                                                     | set(second["files"].values())
                                                     | set(forest["files"].values()))
    for path in objects:
        assert stat.S_IMODE(path.stat().st_mode) == 0o444
        assert hashlib.sha256(path.read_bytes()).hexdigest() == path.name
    card = json.loads((root / "deep" / bundle.CARD).read_text())
    assert registry.card("nis-tree", 3) == card
    assert first["bundle"] == f"{card['name']}@{card['version']}"
    for statement in ("UPDATE model_versions SET registered_by = 'x'",
                      "DELETE FROM model_versions"):
        refuses(registry.store, statement, "immutable")
    assert registry.versions("nis-tree")[0] == first
    with pytest.raises(RegistryError) as unknown:
        registry.card("nis-tree", 4)
    assert unknown.value.reason == "unknown_version" and "versions: 1, 2, 3" in str(unknown.value)
    with pytest.raises(RegistryError) as unknown:
        registry.model("nope")
    assert unknown.value.reason == "unknown_model"


def test_registrations_at_once_from_separate_connections_get_distinct_numbers(bundles, db):
    root, _ = bundles
    AlertStore(db).close()
    registries = [Registry.open(db) for _ in range(4)]
    start = threading.Barrier(len(registries))
    numbers = []

    def register(registry, source):
        start.wait(timeout=30)
        numbers.append(registry.register(root / source, "nis-tree", "alice")["version"])

    threads = [threading.Thread(target=register, args=(r, ("deep", "shallow")[i % 2]))
               for i, r in enumerate(registries)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    for registry in registries:
        registry.close()
    assert sorted(numbers) == [1, 2, 3, 4]
    with Registry.open(db) as registry:
        for n in numbers:
            assert registry.load("nis-tree", n).card == registry.card("nis-tree", n)


def test_every_load_checks_the_stored_files(bundles, registry):
    root, _ = bundles
    registry.register(root / "deep", "nis-tree", "alice")
    folder = registry.path("nis-tree", 1)
    detector = folder / "detector.onnx"
    original = detector.read_bytes()
    detector.chmod(0o644)
    detector.write_bytes(original[:-1] + bytes([original[-1] ^ 1]))
    with pytest.raises(bundle.BundleError, match="detector.onnx: sha256 .* differs"):
        registry.load("nis-tree", 1)
    # no alias moves to a version that does not load, and nothing is recorded
    with pytest.raises(RegistryError, match="nis-tree@1 cannot be served.*register") as refused:
        registry.move("nis-tree", "production", 1, "alice", "promote")
    assert refused.value.reason == "corrupt_version"
    assert registry.alias_version("nis-tree") is None and registry.history("nis-tree") == []
    detector.write_bytes(original)
    card = folder / bundle.CARD
    text = card.read_text()
    card.chmod(0o644)
    card.write_text(text.replace('"version"', '"version" ', 1))
    with pytest.raises(bundle.BundleError, match="sha256 differs from the index"):
        registry.load("nis-tree", 1)
    card.write_text(text)
    assert registry.load("nis-tree", 1).card == json.loads(text)


def test_aliases_move_with_their_history_and_rollback_serves_the_version_before(bundles,
                                                                               registry):
    root, X = bundles
    registry.register(root / "deep", "nis-tree", "alice")
    registry.register(root / "shallow", "nis-tree", "alice")
    assert registry.resolve("nis-tree") is None and registry.alias_move_id("nis-tree") == 0
    first = registry.move("nis-tree", "production", 1, "alice", "validated on seed 2")
    with pytest.raises(RegistryError) as nothing_before:
        registry.rollback("nis-tree", "production", "x")
    assert nothing_before.value.reason == "no_previous"
    version, path = registry.resolve("nis-tree")
    assert version == 1 and path == registry.root / "versions" / "nis-tree" / "1"
    served_before = predictions(bundle.load(path), X)
    for got, original in zip(served_before, predictions(bundle.load(root / "deep"), X)):
        assert np.array_equal(got, original)
    moved_id = registry.alias_move_id("nis-tree")
    second = registry.move("nis-tree", "production", 2, "bob", "shallower is faster")
    assert registry.alias_move_id("nis-tree") > moved_id
    assert registry.resolve("nis-tree")[0] == 2
    # the shallow tree computes something else: a rollback that served it would be seen
    assert not np.array_equal(predictions(registry.load("nis-tree", 2), X)[0],
                              served_before[0])
    assert registry.move("nis-tree", "production", 2, "bob", "again") == second  # no move
    back = registry.rollback("nis-tree", "production", "carol", "false alerts on seed 3")
    version, path = registry.resolve("nis-tree")
    assert version == 1
    for got, before in zip(predictions(bundle.load(path), X), served_before):
        assert got.dtype == before.dtype and np.array_equal(got, before)
    shadow = registry.move("nis-tree", "shadow", 2, "dave", "watch it beside production")
    cleared = registry.clear("nis-tree", "shadow", "dave", "seen enough")
    assert registry.resolve("nis-tree", "shadow") is None
    history = registry.history("nis-tree")
    assert [(m["alias"], m["from_version"], m["to_version"], m["by"], m["reason"])
            for m in history] == [
        ("production", None, 1, "alice", "validated on seed 2"),
        ("production", 1, 2, "bob", "shallower is faster"),
        ("production", 2, 1, "carol", "false alerts on seed 3"),
        ("shadow", None, 2, "dave", "watch it beside production"),
        ("shadow", 2, None, "dave", "seen enough")]
    assert history == [first, second, back, shadow, cleared]
    assert [m["id"] for m in history] == sorted({m["id"] for m in history})
    assert all(m["at"].endswith("Z") for m in history)
    assert [m["at"] for m in history] == sorted(m["at"] for m in history)
    assert registry.history("nis-tree", "shadow") == history[3:]
    refuses(registry.store, "UPDATE alias_moves SET reason = 'nothing happened'", "append-only")
    for call, reason in (
            (lambda: registry.move("nis-tree", "production", 9, "x", "y"), "unknown_version"),
            (lambda: registry.move("nope", "production", 1, "x", "y"), "unknown_model"),
            (lambda: registry.move("nis-tree", "canary", 1, "x", "y"), "unknown_alias"),
            (lambda: registry.move("nis-tree", "production", 1, "x", " "), "bad_reason"),
            (lambda: registry.clear("nis-tree", "production", "x", "y"), "cannot_clear"),
            (lambda: registry.clear("nis-tree", "shadow", "x", "y"), "not_set")):
        with pytest.raises(RegistryError) as refused:
            call()
        assert refused.value.reason == reason
    assert registry.history("nis-tree") == history
    # a rollback of the clearing points the shadow where it was
    assert registry.rollback("nis-tree", "shadow", "dave")["to_version"] == 2
    assert registry.resolve("nis-tree", "shadow")[0] == 2


def test_a_version_3_store_migrates_keeping_its_alerts(bundles, tmp_path):
    path = tmp_path / "old.db"
    store = AlertStore(path)
    fill(store)
    store.ack("sat-1-1", "someone")
    store.close()
    old = sqlite3.connect(path)  # the schema before the registry: its tables gone, version 3
    for table in ("model_versions", "model_aliases", "alias_moves", "model_swaps",
                  "shadow_versions", "shadow_disagreements", "shadow_alerts"):
        old.execute(f"DROP TABLE {table}")
    old.execute("PRAGMA user_version = 3")
    old.commit()
    assert not old.execute("SELECT name FROM sqlite_master WHERE name LIKE '%model%'"
                           " OR name LIKE 'alias%'").fetchall()
    old.close()
    with Registry.open(path) as registry:
        alerts, total = registry.store.alerts()
        assert total == 4 and registry.store.alert("sat-1-1")["acked_by"] == "someone"
        assert len(registry.store.commands()) == 4
        assert registry.register(bundles[0] / "deep", "nis-tree", "alice")["version"] == 1
    migrated = sqlite3.connect(path)
    assert migrated.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    migrated.close()
    assert default_root(path) == tmp_path / "old.models"
    assert (tmp_path / "old.models" / "versions" / "nis-tree" / "1" / bundle.CARD).is_file()


def archive(folder, kind="tar", extra=()) -> bytes:
    """The bundle as a tar or zip, with `extra` (name, bytes or a tar member) added."""
    buffer = io.BytesIO()
    if kind == "zip":
        with zipfile.ZipFile(buffer, "w") as z:
            for path in sorted(folder.iterdir()):
                z.write(path, f"bundle/{path.name}")
            for name, data in extra:
                z.writestr(name, data)
        return buffer.getvalue()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        tar.add(folder, arcname=".")
        for member, data in extra:
            tar.addfile(member, None if data is None else io.BytesIO(data))
    return buffer.getvalue()


def test_the_models_api_over_a_real_server(bundles, db, tmp_path):
    root, _ = bundles
    AlertStore(db).close()
    models_root = default_root(db)
    tar = {"Content-Type": "application/x-tar"}
    with serving(create_app(db, token=TOKEN)) as base, \
            serving(create_app(db, token=TOKEN, max_bundle_bytes=10_000)) as small:
        upload = f"{base}/models/nis-tree/versions"
        body = pack(root / "deep")
        for headers in ({}, {"Authorization": "Bearer wrong"}):
            refused = httpx.post(upload, content=body, headers={**tar, **headers})
            assert refused.status_code == 401
        created = httpx.post(upload, content=body, headers={**AUTH, **tar},
                             params={"by": "alice"})
        assert created.status_code == 201, created.text
        assert created.json()["version"] == 1 and created.json()["registered_by"] == "alice"
        with Registry.open(db) as registry:
            before = snapshot(registry)

        escaping = tarfile.TarInfo("../escape.json")
        escaping.size = 2
        link = tarfile.TarInfo("features.json")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        pickled = tmp_path / "pickled"
        tampered(root / "deep", pickled, "detector.onnx", pickle.dumps([1], protocol=5))
        for content, headers, status, reason in (
                (archive(root / "deep", extra=[(escaping, b"{}")]), tar, 400, "bad_archive"),
                (archive(root / "deep", extra=[(link, None)]), tar, 400, "bad_archive"),
                (archive(pickled, "zip"), {"Content-Type": "application/zip"}, 400, "pickle"),
                (b"\x00" * 1024, tar, 400, "bad_archive"),
                (body, {"Content-Type": "multipart/form-data; boundary=x"}, 415,
                 "bad_media_type")):
            refused = httpx.post(upload, content=content, headers={**AUTH, **headers})
            assert refused.status_code == status, refused.text
            assert refused.json()["reason"] == reason
        assert "outside the bundle" in httpx.post(
            upload, content=archive(root / "deep", extra=[(escaping, b"{}")]),
            headers={**AUTH, **tar}).json()["detail"]
        too_large = httpx.post(f"{small}/models/nis-tree/versions", headers={**AUTH, **tar},
                               content=body + b"\x00" * (2**20 + 10_000))
        assert too_large.status_code == 413 and too_large.json()["reason"] == "too_large"
        unpacked = httpx.post(f"{small}/models/nis-tree/versions", headers={**AUTH, **tar},
                              content=body)
        assert unpacked.status_code == 413 and unpacked.json()["reason"] == "too_large"
        with Registry.open(db) as registry:
            assert snapshot(registry) == before
        assert not (tmp_path / "escape.json").exists()
        zipped = httpx.post(upload, content=archive(root / "shallow", "zip"),
                            headers={**AUTH, "Content-Type": "application/zip"})
        assert zipped.status_code == 201 and zipped.json()["version"] == 2
        gzipped = httpx.post(upload, content=gzip.compress(body),
                             headers={**AUTH, "Content-Type": "application/gzip"})
        assert gzipped.status_code == 201 and gzipped.json()["version"] == 3

        alias = f"{base}/models/nis-tree/aliases/production"
        move = {"version": 1, "reason": "validated", "by": "alice"}
        assert httpx.put(alias, json=move).status_code == 401
        assert httpx.put(alias, data={"version": "1"}, headers=AUTH).status_code == 415
        moved = httpx.put(alias, json=move, headers=AUTH)
        assert moved.status_code == 200 and moved.json()["to_version"] == 1
        assert httpx.put(alias, json={**move, "version": 2, "reason": "faster"},
                         headers=AUTH).json()["from_version"] == 1
        unknown = httpx.put(alias, json={**move, "version": 7}, headers=AUTH)
        assert unknown.status_code == 404 and unknown.json()["reason"] == "unknown_version"
        assert httpx.put(f"{base}/models/nis-tree/aliases/canary", json=move,
                         headers=AUTH).status_code == 422
        assert httpx.post(f"{alias}/rollback").status_code == 401
        back = httpx.post(f"{alias}/rollback", json={"reason": "false alerts", "by": "carol"},
                          headers=AUTH)
        assert back.status_code == 200 and back.json()["to_version"] == 1
        history = httpx.get(f"{alias}/history").json()["items"]
        assert [(m["from_version"], m["to_version"], m["by"], m["reason"]) for m in history] \
            == [(None, 1, "alice", "validated"), (1, 2, "alice", "faster"),
                (2, 1, "carol", "false alerts")]
        shadow = f"{base}/models/nis-tree/aliases/shadow"
        assert httpx.put(shadow, json={**move, "version": 2}, headers=AUTH).status_code == 200
        assert httpx.delete(shadow, params={"reason": "done"}).status_code == 401
        assert httpx.delete(shadow, params={"reason": "done"}, headers=AUTH).json()[
            "to_version"] is None
        again = httpx.delete(shadow, params={"reason": "done"}, headers=AUTH)
        assert again.status_code == 409 and again.json()["reason"] == "not_set"

        listed = httpx.get(f"{base}/models").json()["items"]
        assert listed == [{"name": "nis-tree", "versions": 3, "latest": 3,
                           "registered_since": created.json()["registered_at"],
                           "aliases": {"production": 1, "shadow": None}}]
        shown = httpx.get(f"{base}/models/nis-tree").json()
        assert [v["version"] for v in shown["versions"]] == [1, 2, 3]
        assert shown["versions"][2]["files"] == shown["versions"][0]["files"]
        card = httpx.get(f"{base}/models/nis-tree/versions/1")
        assert card.json() == json.loads((root / "deep" / bundle.CARD).read_text())
        missing = httpx.get(f"{base}/models/nope")
        assert missing.status_code == 404 and missing.json()["reason"] == "unknown_model"
        assert httpx.get(f"{base}/models/nis-tree/versions/9").status_code == 404
        assert httpx.get(f"{base}/models/..%2Fx").status_code in (404, 422)

        spec = httpx.get(f"{base}/openapi.json").json()
    paths = spec["paths"]
    for path, method in (("/models/{name}/versions", "post"),
                         ("/models/{name}/aliases/{alias}", "put"),
                         ("/models/{name}/aliases/{alias}/rollback", "post"),
                         ("/models/{name}/aliases/shadow", "delete")):
        assert paths[path][method]["security"] == [{"HTTPBearer": []}], path
    assert set(paths["/models/{name}/versions"]["post"]["requestBody"]["content"]) == {
        "application/x-tar", "application/gzip", "application/zip"}
    assert {"/models", "/models/{name}", "/models/{name}/versions/{version}",
            "/models/{name}/aliases/{alias}/history"} <= set(paths)
    assert models_root.is_dir()


def test_fdir_models_on_the_folder_and_through_the_api(bundles, db, tmp_path, monkeypatch):
    root, _ = bundles
    on_folder = ["--db", db, "--registry", tmp_path / "reg"]

    def ok(*args):
        done = fdir("models", *args)
        assert done.returncode == 0, done.stderr
        return done.stdout

    assert "nis-tree@1 registered" in ok("register", root / "deep", "--name", "nis-tree",
                                         "--by", "alice", *on_folder, "--create-db")
    ok("register", root / "shallow", "--name", "nis-tree", *on_folder)
    assert "production of nis-tree: none -> 1" in ok(
        "promote", "nis-tree@1", "--reason", "validated", "--by", "alice", *on_folder)
    ok("promote", "nis-tree@2", "--reason", "faster", *on_folder)
    assert "production of nis-tree: 2 -> 1" in ok("rollback", "nis-tree", *on_folder)
    listed = json.loads(ok("list", *on_folder))
    assert listed[0]["aliases"] == {"production": 1, "shadow": None}
    assert json.loads(ok("show", "nis-tree@2", *on_folder))["name"] == \
        "decision-tree+decision-tree"
    assert [m["to_version"] for m in json.loads(ok("history", "nis-tree", *on_folder))] == \
        [1, 2, 1]

    bad = tmp_path / "bad"
    tampered(root / "deep", bad, "detector.onnx", pickle.dumps([1], protocol=4))
    one_line_error(fdir("models", "register", bad, "--name", "nis-tree", *on_folder),
                   "detector.onnx", "pickle", "0x80")
    one_line_error(fdir("models", "promote", "nis-tree@9", "--reason", "x", *on_folder),
                   "no version 9")
    one_line_error(fdir("models", "promote", "nis-tree@x", "--reason", "x", *on_folder),
                   "NAME@N")
    one_line_error(fdir("models", "list", "--db", tmp_path / "typo.db"), "--create-db")

    monkeypatch.delenv("FDIR_API_TOKEN", raising=False)
    with serving(create_app(db, token=TOKEN, registry_root=tmp_path / "reg")) as base:
        through = ["--api", base]
        assert json.loads(ok("list", *through)) == listed
        one_line_error(fdir("models", "rollback", "nis-tree", *through), "FDIR_API_TOKEN")
        token_file = tmp_path / "token"
        token_file.write_text(TOKEN + "\n")
        assert "nis-tree@3 registered" in ok("register", root / "deep", "--name", "nis-tree",
                                             *through, "--token-file", token_file)
        monkeypatch.setenv("FDIR_API_TOKEN", "wrong")  # it comes first, as in the API
        one_line_error(fdir("models", "promote", "nis-tree@3", "--reason", "x", *through,
                            "--token-file", token_file), "401")
        monkeypatch.delenv("FDIR_API_TOKEN")
        one_line_error(fdir("models", "register", bad, "--name", "nis-tree", *through,
                            "--token-file", token_file), "400", "pickle")
        assert "production of nis-tree: 1 -> 3" in ok(
            "promote", "nis-tree@3", "--reason", "newest", *through, "--token-file",
            token_file)
        history = json.loads(ok("history", "nis-tree", *through))
        assert [(m["from_version"], m["to_version"]) for m in history] == \
            [(None, 1), (1, 2), (2, 1), (1, 3)]
    one_line_error(fdir("models", "list", "--api", base), "cannot reach the API")
