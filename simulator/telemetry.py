"""The telemetry contract (ARCHITECTURE.md, "Wire contract"): key expressions, one JSON Schema
per message kind, and the messages a run produces.

Keys are `fdir/@v1/<satellite>/<kind>`; the schemas are versioned by their `$id`
(`fdir.<kind>/1`), and the same schemas name the MCAP channels, so a recorded pass opens in
Foxglove and replays byte for byte. Times are UTC (ISO 8601) plus `t_s`, seconds since the
scenario epoch; units are SI unless a field name says otherwise. Quaternions are scalar last,
ORC -> body (frames.py).
"""

from __future__ import annotations

import json
import re
from datetime import datetime, timedelta

import jsonschema_rs
import numpy as np
import orjson

from . import flight_software as fsw
from .spacecraft import SENSORS

VERSION = "v1"
KINDS = ("sensors", "actuators", "estimate", "truth")
GROUND_KINDS = ("alerts", "command/exclude", "command/reply")
SEVERITIES = ("WATCH", "WARNING", "DISTRESS", "CRITICAL")
SATELLITE_ID = re.compile(r"^[a-z0-9-]+$")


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


def parse_key(key_expr: str) -> tuple[str, str] | None:
    """(satellite, kind) of a concrete key, or None if it is not one of ours."""
    parts = str(key_expr).split("/")
    if len(parts) < 4 or parts[0] != "fdir" or parts[1] != f"@{VERSION}":
        return None
    kind = "/".join(parts[3:])
    if not SATELLITE_ID.match(parts[2]) or kind not in KINDS + GROUND_KINDS:
        return None
    return parts[2], kind


def _vec(n: int, description: str = "") -> dict:
    out = {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}
    if description:
        out["description"] = description
    return out


_HEADER = {
    "satellite": {"type": "string", "pattern": SATELLITE_ID.pattern},
    "time": {"type": "string", "format": "date-time", "description": "UTC"},
    "t_s": {"type": "number", "description": "seconds since the scenario epoch"},
    "sequence": {"type": "integer", "minimum": 0},
}
_HEADER_KEYS = list(_HEADER)


def _schema(kind: str, title: str, properties: dict) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"fdir.{kind}/1",
        "title": title,
        "type": "object",
        "properties": {**_HEADER, **properties},
        "required": _HEADER_KEYS + list(properties),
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
        "wheel_torque_nm": _vec(3, "torque on the wheels N_w, body axes"),
        "magnetorquer_dipole_am2": _vec(3),
    }),
    "estimate": _schema("estimate", "On-board attitude estimate after the step's updates", {
        "quaternion": _vec(4, "ORC -> body, scalar last"),
        "rate_rad_s": _vec(3, "body rate relative to inertial space, body axes"),
        "covariance_diagonal": _vec(7, "P diagonal, state [w (3), q (4)]"),
        "innovations": {"type": "object",
                        "properties": {name: _INNOVATION for name in SENSORS},
                        "additionalProperties": False},
        "excluded": {"type": "array", "items": {"enum": list(SENSORS)}, "uniqueItems": True},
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
}


_SENSOR_NAMES = {"enum": list(SENSORS)}
_TIME = {"type": "string", "format": "date-time"}
SCHEMAS["alerts"] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "$id": "fdir.alerts/1",
    "title": "Alert opened, updated (severity changed) or closed", "type": "object",
    "properties": {
        "satellite": _HEADER["satellite"], "t_s": _HEADER["t_s"], "sequence": _HEADER["sequence"],
        "alert_id": {"type": "string"}, "event": {"enum": ["opened", "updated", "closed"]},
        "sensor": _SENSOR_NAMES, "severity": {"enum": list(SEVERITIES)},
        "status": {"enum": ["open", "closed"]}, "statistic": {"type": "number"},
        "threshold": {"type": "number"}, "detector": {"type": "string"},
        "reason": {"type": "string"},
    },
    "required": ["satellite", "t_s", "sequence", "alert_id", "event", "sensor", "severity",
                 "status", "statistic", "threshold", "detector", "reason"],
    "additionalProperties": False,
}
SCHEMAS["command/exclude"] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "$id": "fdir.command.exclude/1",
    "title": "Exclude a sensor from, or restore it to, the on-board EKF", "type": "object",
    "properties": {
        "command_id": {"type": "string", "minLength": 1}, "satellite": _HEADER["satellite"],
        "sensor": _SENSOR_NAMES, "action": {"enum": ["exclude", "restore"]},
        "reason": {"type": "string"}, "alert_id": {"type": ["string", "null"]},
        "model_version": {"type": "string"}, "issued_at": _TIME, "expires_at": _TIME,
    },
    "required": ["command_id", "satellite", "sensor", "action", "reason", "alert_id",
                 "model_version", "issued_at", "expires_at"],
    "additionalProperties": False,
}
SCHEMAS["command/reply"] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "$id": "fdir.command.reply/1",
    "title": "The estimator's answer to an exclusion command", "type": "object",
    "properties": {
        "command_id": {"type": "string"}, "status": {"enum": ["ack", "refused"]},
        "reason": {"type": "string"}, "excluded": {"type": "array", "items": _SENSOR_NAMES},
        "recovery": {"type": "string"},
    },
    "required": ["command_id", "status", "reason", "excluded", "recovery"],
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


def schema_bytes(kind: str) -> bytes:
    return json.dumps(SCHEMAS[kind], separators=(",", ":"), sort_keys=True).encode()


def _floats(values) -> list:
    return [float(v) for v in np.asarray(values, dtype=float).ravel()]


def header(satellite: str, epoch: datetime, step_s: float, k: int) -> dict:
    t_s = k * step_s
    return {"satellite": satellite,
            "time": (epoch + timedelta(seconds=t_s)).isoformat().replace("+00:00", "Z"),
            "t_s": t_s, "sequence": int(k)}


def sensors_message(head: dict, s: np.ndarray) -> dict:
    star = [_floats(s[15:18]), _floats(s[18:21])] if s[fsw.STAR_OK] else []
    return {**head,
            "magnetometer_T": _floats(s[fsw.MAG]), "magnetometer_valid": bool(s[fsw.MAG_OK]),
            "sun_sensor": _floats(s[fsw.SUN]), "sun_sensor_valid": bool(s[fsw.SUN_OK]),
            "horizon_sensor": _floats(s[fsw.HOR]), "horizon_sensor_valid": bool(s[fsw.HOR_OK]),
            "star_tracker": star, "wheel_speed_rad_s": _floats(s[fsw.WHEEL])}


def sample_array(message: dict) -> np.ndarray:
    """The flight software's sample layout from a sensors message (inverse of the above)."""
    s = np.zeros(fsw.SAMPLE_SIZE)
    s[fsw.MAG] = message["magnetometer_T"]
    s[fsw.MAG_OK] = float(message["magnetometer_valid"])
    s[fsw.SUN] = message["sun_sensor"]
    s[fsw.SUN_OK] = float(message["sun_sensor_valid"])
    s[fsw.HOR] = message["horizon_sensor"]
    s[fsw.HOR_OK] = float(message["horizon_sensor_valid"])
    s[fsw.WHEEL] = message["wheel_speed_rad_s"]
    if len(message["star_tracker"]) == 2:
        s[15:21] = np.ravel(message["star_tracker"])
        s[fsw.STAR_OK] = 1.0
    return s


def actuators_message(head: dict, wheel_cmd, dipole_cmd) -> dict:
    return {**head, "wheel_torque_nm": _floats(wheel_cmd),
            "magnetorquer_dipole_am2": _floats(dipole_cmd)}


def estimate_message(head: dict, x, p_diag, innovation, cov, valid, applied, excluded,
                     mode) -> dict:
    innovations = {
        name: {"valid": bool(valid[j]), "applied": bool(applied[j]),
               "residual": _floats(innovation[j]),
               "covariance": [_floats(row) for row in cov[j]]}
        for j, name in enumerate(SENSORS)}
    return {**head, "quaternion": _floats(x[3:7]), "rate_rad_s": _floats(x[0:3]),
            "covariance_diagonal": _floats(p_diag), "innovations": innovations,
            "excluded": [n for j, n in enumerate(SENSORS) if excluded[j]],
            "mode": "sun" if mode == fsw.SUN_MODE else "nadir"}


def truth_message(head: dict, q, w, h, eclipse, anomalies: list) -> dict:
    return {**head, "quaternion": _floats(q), "rate_rad_s": _floats(w),
            "wheel_momentum_nms": _floats(h), "eclipse": bool(eclipse), "anomalies": anomalies}


def step_messages(records, i: int, satellite: str, epoch: datetime) -> dict:
    """The four messages of record row i, as dicts keyed by kind."""
    head = header(satellite, epoch, records.step_s, records.first_step + i)
    return {
        "sensors": sensors_message(head, records.sample[i]),
        "actuators": actuators_message(head, records.wheel_cmd[i], records.dipole_cmd[i]),
        "estimate": estimate_message(head, records.x[i], records.p_diag[i],
                                     records.innovation[i], records.innovation_cov[i],
                                     records.valid[i], records.applied[i], records.excluded[i],
                                     records.mode[i]),
        "truth": truth_message(head, records.truth_q[i], records.truth_w[i],
                               records.truth_h[i], records.eclipse[i],
                               records.active_labels(i)),
    }


def encode(message: dict) -> bytes:
    """Compact JSON bytes of one message (the payload on the wire and in MCAP)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()
