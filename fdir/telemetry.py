"""The wire contract every process shares: key expressions, one JSON Schema per message kind,
the codec, and the session and sequence every message carries.

Keys are `fdir/@v1/<satellite>/<kind>`; the schemas are versioned by their `$id`
(`fdir.<kind>/2`), and the same schemas name the MCAP channels, so a recorded pass opens in
Foxglove and replays byte for byte. Times are UTC (ISO 8601) plus `t_s`, seconds since the
scenario epoch; units are SI unless a field name says otherwise. Quaternions are scalar last,
ORC -> body.

Every message names its sender's `session` (a random id drawn at each process start) and a
`sequence` that counts that sender's messages on that key from 0. A message computed from a
sensor sample (estimate, actuators, alerts, diagnosed) also names the sample in `source`
(the satellite's session and sequence), which is how a step is identified end to end.
"""

from __future__ import annotations

import json
import re
import secrets
from functools import lru_cache

import jsonschema_rs
import orjson

VERSION = "v1"
KINDS = ("sensors", "actuators", "estimate", "truth")
GROUND_KINDS = ("alerts", "command/exclude", "command/reply", "diagnosed")
SEVERITIES = ("WATCH", "WARNING", "DISTRESS", "CRITICAL")
SENSORS = ("magnetometer", "horizon_sensor", "sun_sensor", "star_tracker")
"""Sensor names on the wire; the simulator's kernels index them in this same order."""
ALERT_KINDS = ("sensor", "telemetry_gap", "process_lost")
ALERT_SUBJECTS = ("telemetry", "satellite", "estimator", "diagnose")
"""What an operational alert (kind telemetry_gap or process_lost) names in `sensor`."""
SATELLITE_ID = re.compile(r"^[a-z0-9-]+$")
MAX_SEQUENCE = 2**53 - 1  # the largest integer every JSON reader holds exactly


@lru_cache(maxsize=65536)
def key(satellite: str, kind: str) -> str:
    """Key expression of one satellite's messages of one kind."""
    if not SATELLITE_ID.match(satellite):
        raise ValueError(f"satellite id must match [a-z0-9-]+, got {satellite!r}")
    if kind not in KINDS + GROUND_KINDS:
        raise ValueError(f"unknown message kind {kind!r} (known: {', '.join(KINDS + GROUND_KINDS)})")
    return f"fdir/@{VERSION}/{satellite}/{kind}"


def all_satellites(kind: str) -> str:
    """Key expression matching one kind from every satellite."""
    return f"fdir/@{VERSION}/*/{kind}"


@lru_cache(maxsize=65536)
def parse_key(key_expr: str) -> tuple[str, str] | None:
    """(satellite, kind) of a concrete key, or None if it is not one of ours."""
    parts = str(key_expr).split("/")
    if len(parts) < 4 or parts[0] != "fdir" or parts[1] != f"@{VERSION}":
        return None
    kind = "/".join(parts[3:])
    if not SATELLITE_ID.match(parts[2]) or kind not in KINDS + GROUND_KINDS:
        return None
    return parts[2], kind


def liveliness_key(satellite: str, role: str) -> str:
    """Liveliness token of the process that flies (`satellite`) or estimates (`estimator`)
    one satellite."""
    return f"fdir/@{VERSION}/{satellite}/alive/{role}"


def process_liveliness_key(process: str, session: str = "*") -> str:
    """Liveliness token of a ground process (`diagnose`), one per running process."""
    return f"fdir/@{VERSION}/alive/{process}/{session}"


def new_session() -> str:
    """A fresh session id: 16 random hex digits."""
    return secrets.token_hex(8)


class Sender:
    """What a process stamps on the messages it sends: its session id and, per key, the
    next sequence number."""

    def __init__(self, session: str | None = None):
        self.session = session or new_session()
        self._next: dict[str, int] = {}

    def stamp(self, key_expr: str) -> int:
        sequence = self._next.get(key_expr, 0)
        self._next[key_expr] = sequence + 1
        return sequence


def _vec(n: int, description: str = "") -> dict:
    out = {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}
    if description:
        out["description"] = description
    return out


_SESSION = {"type": "string", "pattern": "^[0-9a-z-]{1,64}$",
            "description": "the sender's session id, new at each process start"}
_SEQUENCE = {"type": "integer", "minimum": 0, "maximum": MAX_SEQUENCE,
             "description": "the sender's count of messages on this key in this session"}
_TIME = {"type": "string", "format": "date-time", "description": "UTC"}
_SOURCE = {"type": "object", "description": "the sensor sample this message answers",
           "properties": {"session": _SESSION, "sequence": _SEQUENCE},
           "required": ["session", "sequence"], "additionalProperties": False}
_HEADER = {
    "satellite": {"type": "string", "pattern": SATELLITE_ID.pattern},
    "time": _TIME,
    "t_s": {"type": "number", "description": "seconds since the scenario epoch"},
    "session": _SESSION,
    "sequence": _SEQUENCE,
}


def _schema(kind: str, title: str, properties: dict, optional: dict | None = None) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"fdir.{kind.replace('/', '.')}/2",
        "title": title,
        "type": "object",
        "properties": {**_HEADER, **properties, **(optional or {})},
        "required": list(_HEADER) + list(properties),
        "additionalProperties": False,
    }


_INNOVATION = {
    "type": "object",
    "properties": {
        "valid": {"type": "boolean", "description": "a reading was there"},
        "applied": {"type": "boolean", "description": "the EKF update used it"},
        "residual": _vec(3, "e = v_B - A(q-) v_O"),
        "covariance": {"type": "array", "items": _vec(3), "minItems": 3, "maxItems": 3,
                       "description": "S = H P H^T + R"},
    },
    "required": ["valid", "applied", "residual", "covariance"],
    "additionalProperties": False,
}
_SENSOR_NAME = {"enum": list(SENSORS)}
_SENSOR_LIST = {"type": "array", "items": _SENSOR_NAME, "uniqueItems": True}
_LEASES = {"type": "object", "description": "when each exclusion lapses unless renewed "
                                            "(message time, UTC)",
           "propertyNames": _SENSOR_NAME, "additionalProperties": _TIME}

SCHEMAS = {
    "sensors": _schema("sensors", "Sensor readings of one step", {
        "magnetometer_T": _vec(3, "body axes"),
        "magnetometer_valid": {"type": "boolean"},
        "sun_sensor": _vec(3, "unit vector to the sun, body axes (zeros when not valid)"),
        "sun_sensor_valid": {"type": "boolean"},
        "horizon_sensor": _vec(3, "unit nadir vector, body axes (zeros when not valid)"),
        "horizon_sensor_valid": {"type": "boolean"},
        "star_tracker": {"type": "array", "items": _vec(3), "maxItems": 2,
                         "description": "body-axis unit vectors of the two reference stars; "
                                        "empty when there is no star tracker"},
        "wheel_speed_rad_s": _vec(3),
    }),
    "actuators": _schema("actuators", "Actuator commands for the next step", {
        "source": _SOURCE,
        "wheel_torque_nm": _vec(3, "torque on the wheels N_w, body axes"),
        "magnetorquer_dipole_am2": _vec(3),
    }),
    "estimate": _schema("estimate", "On-board attitude estimate after the step's updates", {
        "source": _SOURCE,
        "quaternion": _vec(4, "ORC -> body, scalar last"),
        "rate_rad_s": _vec(3, "body rate relative to inertial space, body axes"),
        "covariance_diagonal": _vec(7, "P diagonal, state [w (3), q (4)]"),
        "innovations": {"type": "object",
                        "properties": {name: _INNOVATION for name in SENSORS},
                        "additionalProperties": False},
        "excluded": _SENSOR_LIST,
        "leases": _LEASES,
        "mode": {"enum": ["nadir", "sun"]},
    }),
    "truth": _schema("truth", "Simulator truth, for evaluation only", {
        "quaternion": _vec(4, "true ORC -> body, scalar last"),
        "rate_rad_s": _vec(3),
        "wheel_momentum_nms": _vec(3),
        "eclipse": {"type": "boolean"},
        "anomalies": {"type": "array", "description": "anomalies active at this step",
                      "items": {"type": "object",
                                "properties": {"kind": {"type": "string"},
                                               "affects": {"type": "array",
                                                           "items": {"type": "string"}}},
                                "required": ["kind", "affects"],
                                "additionalProperties": False}},
    }),
    "alerts": _schema("alerts", "Alert opened, updated (severity changed), resumed by a "
                                "restarted diagnosis, or closed", {
        "source": _SOURCE,
        "alert_id": {"type": "string", "minLength": 1},
        "event": {"enum": ["opened", "updated", "resumed", "closed"]},
        "sensor": {"enum": list(SENSORS + ALERT_SUBJECTS),
                   "description": "the sensor at fault; for an operational alert what "
                                  "stopped: telemetry, or the lost process's role"},
        "severity": {"enum": list(SEVERITIES)},
        "status": {"enum": ["open", "closed"]}, "statistic": {"type": "number"},
        "threshold": {"type": "number"}, "detector": {"type": "string"},
        "reason": {"type": "string"},
    }, optional={"kind": {"enum": list(ALERT_KINDS),
                          "description": "sensor (a sensor at fault, the default), "
                                         "telemetry_gap or process_lost"}}),
    "diagnosed": _schema("diagnosed", "The diagnosis has handled this sample and its "
                                      "commands have been answered (lock-step pacing)", {
        "source": _SOURCE,
        "commands": {"type": "integer", "minimum": 0},
    }, optional={
        "statistic": {"type": "object", "propertyNames": _SENSOR_NAME,
                      "additionalProperties": {"type": "number"},
                      "description": "the detector's statistic of each sensor tested"},
        "threshold": {"type": "number", "description": "the statistic's alarm threshold"},
        "features": {"type": "object", "additionalProperties": {"type": "number"},
                     "description": "the features the detector names (a learned bundle's "
                                    "lof, lof_window, savma)"},
    }),
}
SCHEMAS["command/exclude"] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "$id": "fdir.command.exclude/2",
    "title": "Exclude a sensor from, or restore it to, the on-board EKF", "type": "object",
    "properties": {
        "command_id": {"type": "string", "minLength": 1, "maxLength": 200},
        "satellite": _HEADER["satellite"], "session": _SESSION, "source": _SOURCE,
        "sensor": _SENSOR_NAME, "action": {"enum": ["exclude", "restore"]},
        "reason": {"type": "string"}, "alert_id": {"type": ["string", "null"]},
        "model_version": {"type": "string"},
        "issued_at": {**_TIME, "description": "message time of the sample it was issued on"},
        "expires_at": {**_TIME, "description": "message time after which the command is void "
                                               "and an exclusion lapses unless renewed"},
    },
    "required": ["command_id", "satellite", "session", "source", "sensor", "action", "reason",
                 "alert_id", "model_version", "issued_at", "expires_at"],
    "additionalProperties": False,
}
SCHEMAS["command/reply"] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "$id": "fdir.command.reply/2",
    "title": "The estimator's answer to an exclusion command", "type": "object",
    "properties": {
        "command_id": {"type": "string"}, "session": _SESSION,
        "status": {"enum": ["ack", "refused"]}, "reason": {"type": "string"},
        "excluded": _SENSOR_LIST, "leases": _LEASES, "recovery": {"type": "string"},
    },
    "required": ["command_id", "session", "status", "reason", "excluded", "leases", "recovery"],
    "additionalProperties": False,
}


class DecodeError(ValueError):
    """A payload that is not a valid message; `reason` is one of not_json, nan, schema."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def _reject_constant(name):
    raise ValueError(f"non-finite number {name}")


_VALIDATORS: dict = {}


def decode(kind: str, payload: bytes) -> dict:
    """Parse and validate one message; raises DecodeError with the reason. orjson parses and
    jsonschema-rs validates (together about four times faster than the standard library and
    fastjsonschema on an estimate message); only a payload orjson refuses is parsed again, to
    tell a NaN or infinity from a payload that is not JSON at all."""
    try:
        message = orjson.loads(payload)
    except (orjson.JSONDecodeError, TypeError) as exc:
        try:
            json.loads(payload, parse_constant=_reject_constant)
        except ValueError as again:
            if "non-finite" in str(again):
                raise DecodeError("nan", str(again)[:200]) from None
        except (TypeError, UnicodeDecodeError, RecursionError):
            pass
        raise DecodeError("not_json", str(exc)[:200] or type(exc).__name__) from None
    validator = _VALIDATORS.get(kind)
    if validator is None:
        validator = _VALIDATORS[kind] = jsonschema_rs.validator_for(SCHEMAS[kind],
                                                                  validate_formats=True)
    if not validator.is_valid(message):
        detail = next(iter(validator.iter_errors(message))).message
        raise DecodeError("schema", detail[:200])
    return message


def encode(message: dict) -> bytes:
    """Compact JSON bytes of one message (the payload on the wire and in MCAP). orjson writes
    a NaN or an infinity as null, so a payload holding null is written again by the standard
    library, which refuses non-finite numbers (ValueError) and keeps a genuine null."""
    out = orjson.dumps(message)
    if b"null" in out:
        out = json.dumps(message, separators=(",", ":"), allow_nan=False,
                         ensure_ascii=False).encode()
    return out


def schema_bytes(kind: str) -> bytes:
    return json.dumps(SCHEMAS[kind], separators=(",", ":"), sort_keys=True).encode()
