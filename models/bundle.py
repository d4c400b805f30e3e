"""Model bundles: a folder holding a trained diagnosis (features, detector, isolator) without
pickle, and its `model.json` card.

Files: `features.json` and `features.npz` (the feature specification and fitted parameters:
the LOF reference, the regression's A, B, c), `detector.onnx` for a scikit-learn detector or
`detector.isotree` (isotree's own serialisation) for the extended isolation forest, and one
`isolator.<output>.onnx` per isolator classifier. The card says what the bundle is: name and
version, the detector and isolator with their hyper-parameters and exported state, the
feature specification, the training data, library versions, validation metrics, creation
time, the decision rule (`decision.persistence`: alarm on k anomalous verdicts of the last
n, models/served.py; `decision.frozen_repeats`, if set: the frozen-value check of the raw
readings, models/frozen_reading.py) and, for every file, its size, sha256 and declared shapes (the ONNX input width, each
array's shape). `load` checks all of it against the files and refuses a mismatch with a
`BundleError` naming the file; the loaded detector and isolator predict through onnxruntime
(isotree for the extended forest).
"""

from __future__ import annotations

import hashlib
import io
import json
import platform
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import numpy as np

from .detectors import DETECTORS, canonical_json
from .features import FittedFeatures
from .frozen_reading import FrozenReading
from .isolators import ISOLATORS

FORMAT = "fdir-bundle/1"
CARD = "model.json"
INTEGRITY = "card_digest"
_LIBRARIES = ("numpy", "scikit-learn", "skl2onnx", "onnx", "onnxruntime", "isotree")


class BundleError(ValueError):
    """A bundle that cannot be loaded; the message says which file and why."""


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _npz_bytes(arrays: dict) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **{k: np.asarray(v) for k, v in arrays.items()})
    return buffer.getvalue()


def _onnx_input_width(data: bytes):
    import onnx

    graph = onnx.load_from_string(data).graph
    dims = graph.input[0].type.tensor_type.shape.dim
    return [d.dim_value if d.HasField("dim_value") else None for d in dims]


def library_versions() -> dict:
    versions = {"python": platform.python_version()}
    for name in _LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def bundle_version(features: FittedFeatures, detector, isolator,
                   decision: dict | None = None) -> str:
    params, arrays = features.to_arrays()
    h = hashlib.sha256(canonical_json(params).encode())
    for key in sorted(arrays):
        h.update(key.encode())
        h.update(np.ascontiguousarray(arrays[key]).tobytes())
    h.update(f"{detector.name}/{detector.version}|{isolator.name}/{isolator.version}".encode())
    if decision:
        h.update(canonical_json(decision).encode())
    return h.hexdigest()[:12]


def check_destination(out_dir) -> None:
    """BundleError unless a bundle may be written at `out_dir`: a folder that does not exist
    yet, an empty one, or one holding a bundle (which `save` replaces). Nothing is changed,
    so a command can refuse a bad --out before it trains."""
    out_dir = Path(out_dir)
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise BundleError(f"{out_dir}: exists and is not a directory")
    if not (out_dir / CARD).exists() and any(out_dir.iterdir()):
        raise BundleError(f"{out_dir}: not empty and not a bundle; choose a new --out directory")


def _clear(out_dir: Path):
    """Make `out_dir` an empty place for a bundle: a bundle written before is replaced (the
    files its card lists go), any other non-empty directory is refused."""
    check_destination(out_dir)
    if not out_dir.exists():
        out_dir.mkdir(parents=True)
        return
    old_card = out_dir / CARD
    if old_card.exists():
        try:
            listed = json.loads(old_card.read_text()).get("files", {})
        except json.JSONDecodeError:
            listed = {}
        for name in listed:
            if "/" not in name:
                (out_dir / name).unlink(missing_ok=True)
        old_card.unlink()
    if any(out_dir.iterdir()):
        raise BundleError(f"{out_dir}: not empty and not a bundle; choose a new --out directory")


def save(out_dir, features: FittedFeatures, detector, isolator, training: dict,
         validation: dict, decision: dict | None = None) -> dict:
    """Write the bundle folder; returns the card."""
    out_dir = Path(out_dir)
    if detector.feature_names_ != features.names or isolator.feature_names_ != features.names:
        raise ValueError("detector, isolator and features disagree on the feature columns")
    _clear(out_dir)
    params, arrays = features.to_arrays()
    detector_state, detector_files = detector.export()
    isolator_state, isolator_files = isolator.export()
    files = {"features.json": json.dumps(params, indent=2, sort_keys=True).encode(),
             "features.npz": _npz_bytes(arrays), **detector_files, **isolator_files}
    described = {}
    for name, data in files.items():
        (out_dir / name).write_bytes(data)
        entry = {"sha256": _sha256(data), "bytes": len(data)}
        if name.endswith(".onnx"):
            entry["input_shape"] = _onnx_input_width(data)
        if name.endswith(".npz"):
            entry["arrays"] = {k: list(np.shape(v)) for k, v in arrays.items()}
        described[name] = entry
    card = {
        "format": FORMAT,
        "name": f"{detector.name}+{isolator.name}",
        "version": bundle_version(features, detector, isolator, decision),
        "created_utc": datetime.now(timezone.utc).isoformat().replace("+00:00", "Z"),
        "features": features.spec.to_json(),
        "detector": {"name": detector.name, "version": detector.version, **detector_state},
        "isolator": {"name": isolator.name, "version": isolator.version, **isolator_state},
        "decision": decision or {},
        "training": training,
        "validation": validation,
        "libraries": library_versions(),
        "files": described,
    }
    card = json.loads(json.dumps(card, default=float))  # as `load` will read it
    card[INTEGRITY] = card_digest(card)
    (out_dir / CARD).write_text(json.dumps(card, indent=2) + "\n")
    return card


def card_digest(card: dict) -> str:
    """sha256 of the card's content but this digest: `load` checks it last, so that an edit
    every other check lets through (a detector's threshold, a validation figure) is refused
    too. A card written before the digest existed has none and is not checked for it."""
    content = {k: v for k, v in card.items() if k != INTEGRITY}
    return hashlib.sha256(canonical_json(content).encode()).hexdigest()


@dataclass
class Bundle:
    """A loaded bundle: the card and the models it describes."""

    path: Path
    card: dict
    features: FittedFeatures
    detector: object
    isolator: object

    @property
    def name(self) -> str:
        return self.card["name"]

    @property
    def version(self) -> str:
        return self.card["version"]


def _read_files(path: Path, card: dict) -> dict:
    files = {}
    for name, entry in card["files"].items():
        file = path / name
        try:
            data = file.read_bytes()
        except FileNotFoundError:
            raise BundleError(f"{file}: listed in {CARD} but missing") from None
        if _sha256(data) != entry["sha256"]:
            raise BundleError(f"{file}: sha256 {_sha256(data)[:12]}... differs from the card's "
                              f"{entry['sha256'][:12]}...; the file was changed after the "
                              f"bundle was written")
        if "input_shape" in entry and _onnx_input_width(data) != entry["input_shape"]:
            raise BundleError(f"{file}: input shape {_onnx_input_width(data)}, the card "
                              f"declares {entry['input_shape']}")
        files[name] = data
    return files


def load(path) -> Bundle:
    """Read and check a bundle folder; raises BundleError on any mismatch."""
    path = Path(path)
    if not path.is_dir():
        raise BundleError(f"{path}: no such folder" if not path.exists() else
                          f"{path}: not a folder; a bundle is the folder `fdir train` writes")
    try:
        card = json.loads((path / CARD).read_text())
    except FileNotFoundError:
        raise BundleError(f"{path / CARD}: no model card; is {path} a bundle written by "
                          f"`fdir train`?") from None
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path / CARD}: not JSON ({exc})") from None
    if card.get("format") != FORMAT:
        raise BundleError(f"{path / CARD}: format {card.get('format')!r}, expected {FORMAT!r}")
    files = _read_files(path, card)
    with np.load(io.BytesIO(files["features.npz"]), allow_pickle=False) as stored:
        arrays = {k: stored[k] for k in stored.files}
    declared = card["files"]["features.npz"].get("arrays", {})
    shapes = {k: list(v.shape) for k, v in arrays.items()}
    if shapes != declared:
        raise BundleError(f"{path / 'features.npz'}: arrays {shapes}, the card declares "
                          f"{declared}")
    try:
        features = FittedFeatures.from_arrays(json.loads(files["features.json"]), arrays)
        if features.spec.to_json() != card["features"]:
            raise ValueError("features.json's specification differs from the card's")
        detector_card, isolator_card = card["detector"], card["isolator"]
        if detector_card["name"] not in DETECTORS or isolator_card["name"] not in ISOLATORS:
            raise ValueError(f"unknown detector {detector_card['name']!r} or isolator "
                             f"{isolator_card['name']!r}")
        detector = DETECTORS[detector_card["name"]].load(detector_card, files)
        isolator = ISOLATORS[isolator_card["name"]].load(isolator_card, files)
    except (KeyError, ValueError, TypeError) as exc:
        raise BundleError(f"{path}: {exc}") from None
    for label, model in (("detector", detector), ("isolator", isolator)):
        if model.feature_names_ != features.names:
            raise BundleError(f"{path / CARD}: the {label}'s feature columns differ from the "
                              f"feature specification's")
        if model.version != card[label]["version"]:
            raise BundleError(f"{path / CARD}: the {label} loads as version {model.version}, "
                              f"the card says {card[label]['version']}")
    persistence = card.get("decision", {}).get("persistence", [1, 1])
    if not (isinstance(persistence, list) and len(persistence) == 2
            and all(isinstance(v, int) for v in persistence) and 1 <= persistence[0] <= persistence[1]):
        raise BundleError(f"{path / CARD}: decision.persistence {persistence!r} is not [k, n] "
                          f"with 1 <= k <= n")
    repeats = card.get("decision", {}).get("frozen_repeats")
    try:
        if repeats is not None:
            FrozenReading(repeats)
    except ValueError as exc:
        raise BundleError(f"{path / CARD}: decision.frozen_repeats: {exc}") from None
    if bundle_version(features, detector, isolator, card.get("decision")) != card["version"]:
        raise BundleError(f"{path / CARD}: the bundle loads as version "
                          f"{bundle_version(features, detector, isolator, card.get('decision'))}"
                          f", the card says {card['version']}")
    if INTEGRITY in card and card[INTEGRITY] != card_digest(card):
        raise BundleError(f"{path / CARD}: edited after training (its content no longer "
                          f"matches its {INTEGRITY} digest); train the bundle again")
    return Bundle(path=path, card=card, features=features, detector=detector, isolator=isolator)
