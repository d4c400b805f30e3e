"""What a bundle (models/bundle.py) must be before the model registry (service/registry.py)
takes it; `vet(files)` checks it all on the bytes given and raises a `RegistryError` whose
`reason` names the first thing wrong.

* Files: the card `model.json` and the files it lists, nothing else, `max_bytes` at most in
  all. A file is taken for what its content proves it is, never for its name alone: a file
  named `.onnx` must parse as an ONNX ModelProto that `onnx.checker.check_model` accepts and
  that keeps no tensor in external data (a path outside the bundle); `.npz` must be a zip
  whose every array loads without pickle (and not larger than `max_bytes` unpacked); `.json`
  must parse; `.isotree` must start with isotree's own header. A pickle (first byte 0x80, then
  its protocol byte) is refused as such whatever its name.
* The card: `models.bundle.load` succeeds on a copy of the files (the sha256 and shapes of
  every file, a feature specification the service computes, a known detector and isolator,
  graphs that onnxruntime takes).
* Canary: zeros and one fixed random row of the feature width through the detector's `score`
  and `predict` and the isolator's `score` and `predict` must give finite outputs of the
  declared shapes.
"""

from __future__ import annotations

import io
import json
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from fdir.telemetry import SENSORS

from . import bundle

MAX_BUNDLE_BYTES = 64 * 2**20
CANARY_SEED = 20260611
PICKLE_PROTOCOLS = range(2, 6)  # protocols 2 to 5 begin with the PROTO opcode, 0x80
ISOTREE_HEADER = b"isotree_model"
KINDS = {".onnx": "ONNX", ".npz": "npz", ".json": "JSON", ".isotree": "isotree"}


class RegistryError(ValueError):
    """A refused bundle or registry request; `reason` is a short code (`pickle`, `not_onnx`,
    `external_data`, `too_large`, `bad_card`, `canary_nan`, `unknown_model`, ...), the message
    says what and how to fix it."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def is_pickle(data: bytes) -> bool:
    return len(data) >= 2 and data[0] == 0x80 and data[1] in PICKLE_PROTOCOLS


def _graph_tensors(graph):
    yield from graph.initializer
    for sparse in graph.sparse_initializer:
        yield sparse.values
        yield sparse.indices
    yield from _node_tensors(graph.node)


def _node_tensors(nodes):
    for node in nodes:
        for attribute in node.attribute:
            if attribute.HasField("t"):
                yield attribute.t
            yield from attribute.tensors
            if attribute.HasField("g"):
                yield from _graph_tensors(attribute.g)
            for graph in attribute.graphs:
                yield from _graph_tensors(graph)


def _check_onnx(name: str, data: bytes) -> None:
    import onnx
    from google.protobuf.message import DecodeError

    try:
        model = onnx.load_from_string(data)
    except (DecodeError, ValueError, RuntimeError) as exc:
        raise RegistryError("not_onnx", f"{name}: not an ONNX model ({exc})") from None
    tensors = [*_graph_tensors(model.graph),
               *(t for f in model.functions for t in _node_tensors(f.node))]
    external = [t.name for t in tensors
                if t.data_location == onnx.TensorProto.EXTERNAL or len(t.external_data)]
    if external:
        raise RegistryError("external_data", f"{name}: tensor {external[0]!r} keeps its data "
                            f"in an external file; export the model with every tensor inside")
    try:
        onnx.checker.check_model(model)
    except onnx.checker.ValidationError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RegistryError("not_onnx", f"{name}: not a valid ONNX model ({first})") from None


def _check_npz(name: str, data: bytes, max_bytes: int) -> None:
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            unpacked = sum(info.file_size for info in archive.infolist())
    except zipfile.BadZipFile:
        raise RegistryError("not_npz", f"{name}: not an npz archive") from None
    if unpacked > max_bytes:
        raise RegistryError("too_large", f"{name}: {unpacked} bytes unpacked, more than the "
                            f"{max_bytes} a bundle may hold")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as stored:
            for key in stored.files:
                stored[key]
    except ValueError as exc:
        if "pickle" in str(exc):
            raise RegistryError("pickle", f"{name}: an array needs pickle to load ({exc})") \
                from None
        raise RegistryError("not_npz", f"{name}: an array does not load ({exc})") from None
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise RegistryError("not_npz", f"{name}: an array does not load ({exc})") from None


def _check_json(name: str, data: bytes) -> None:
    try:
        json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise RegistryError("not_json", f"{name}: not UTF-8 JSON ({exc})") from None


def check_file(name: str, data: bytes, max_bytes: int = MAX_BUNDLE_BYTES) -> None:
    """Refuse `data` unless its content is what the name `name` says."""
    if is_pickle(data):
        raise RegistryError("pickle", f"{name}: a pickle (it starts with byte 0x80 and "
                            f"protocol byte {data[1]}); a bundle holds no pickle, train it "
                            f"again with `fdir train`")
    suffix = Path(name).suffix
    if suffix not in KINDS:
        raise RegistryError("unexpected_file", f"{name}: a bundle holds only "
                            f"{', '.join(KINDS.values())} files ({', '.join(KINDS)})")
    if suffix == ".onnx":
        _check_onnx(name, data)
    elif suffix == ".npz":
        _check_npz(name, data, max_bytes)
    elif suffix == ".json":
        _check_json(name, data)
    elif not data.startswith(ISOTREE_HEADER):
        raise RegistryError("not_isotree", f"{name}: not an isotree export (no "
                            f"{ISOTREE_HEADER.decode()} header)")


def _listed(files: dict[str, bytes]) -> None:
    if bundle.CARD not in files:
        raise RegistryError("bad_card", f"no {bundle.CARD}: is this a bundle written by "
                            f"`fdir train`?")
    card = json.loads(files[bundle.CARD])
    listed = card.get("files") if isinstance(card, dict) else None
    if not isinstance(listed, dict):
        raise RegistryError("bad_card", f"{bundle.CARD} lists no files")
    extra = sorted(set(files) - set(listed) - {bundle.CARD})
    if extra:
        raise RegistryError("unexpected_file", f"{extra[0]}: not listed in {bundle.CARD}; "
                            f"a bundle holds the files its card lists and nothing else")


def canary(loaded: bundle.Bundle) -> None:
    """Zeros and one fixed random row through the detector and the isolator: refused unless
    the outputs are finite and of the declared shapes."""
    width = len(loaded.features.names)
    X = np.vstack([np.zeros(width), np.random.default_rng(CANARY_SEED).standard_normal(width)])
    try:
        scores = np.asarray(loaded.detector.score(X))
        verdicts = np.asarray(loaded.detector.predict(X))
        probabilities = np.asarray(loaded.isolator.score(X))
        sensors, kinds = (np.asarray(a) for a in loaded.isolator.predict(X))
    # whatever the runtime raises on a graph that cannot run, the bundle is refused
    except Exception as exc:
        raise RegistryError("canary_failed", f"the canary rows do not run through the models "
                            f"({type(exc).__name__}: {exc})") from None
    finally:
        loaded.detector.reset()
    shapes = {"detector score": (scores, (2,)), "detector verdict": (verdicts, (2,)),
              "isolator score": (probabilities, (2, len(SENSORS))),
              "isolator sensors": (sensors, (2, len(SENSORS))), "isolator kind": (kinds, (2,))}
    for label, (value, shape) in shapes.items():
        if value.shape != shape:
            raise RegistryError("canary_shape", f"the canary's {label} has shape "
                                f"{value.shape}, expected {shape}")
    for label in ("detector score", "isolator score"):
        value = shapes[label][0].astype(float)
        if not np.isfinite(value).all():
            raise RegistryError("canary_nan", f"the canary's {label} is not finite "
                                f"({value.tolist()}) on zeros and a random row; the model "
                                f"is broken, do not serve it")


def vet(files: dict[str, bytes], max_bytes: int = MAX_BUNDLE_BYTES) -> dict:
    """Check a bundle given as {file name: content}; returns its card, or raises
    RegistryError. The files are checked, then loaded from a temporary copy."""
    total = sum(len(d) for d in files.values())
    if total > max_bytes:
        raise RegistryError("too_large", f"the bundle holds {total} bytes, more than the "
                            f"{max_bytes} a bundle may hold")
    for name, data in sorted(files.items()):
        if Path(name).name != name or name in ("", ".", ".."):
            raise RegistryError("not_regular", f"{name!r}: a bundle is one flat folder")
        check_file(name, data, max_bytes)
    _listed(files)
    with tempfile.TemporaryDirectory(prefix="fdir-vet-") as tmp:
        for name, data in files.items():
            (Path(tmp) / name).write_bytes(data)
        try:
            loaded = bundle.load(tmp)
        except (bundle.BundleError, KeyError, TypeError, ValueError) as exc:
            text = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__} {exc}"
            raise RegistryError("bad_card", f"the card does not load: "
                                f"{text.replace(tmp, 'bundle')}") from None
        # onnxruntime refuses a graph the checker passes (a type mismatch) with exceptions
        # of its own that derive from Exception alone
        except Exception as exc:
            raise RegistryError("load_failed", f"a model of the bundle does not load "
                                f"({type(exc).__name__}: "
                                f"{str(exc).replace(tmp, 'bundle')})") from None
        canary(loaded)
    return loaded.card
