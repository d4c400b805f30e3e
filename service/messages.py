"""The simulator's arrays as wire messages and back (fdir.telemetry is the contract; this is
the one place that knows the simulator's sample layout and record arrays)."""

from __future__ import annotations

import hashlib
from datetime import datetime, timedelta

import numpy as np
import orjson

from fdir.simulator import flight_software as fsw
from fdir.telemetry import SENSORS


_MINUTES: dict = {}  # (epoch, minute) -> "YYYY-MM-DDTHH:MM:" of the steps in that minute


def utc(epoch: datetime, t_s: float) -> str:
    """ISO 8601 UTC time of t_s after epoch; for whole seconds from a whole-second epoch (every
    step of the default scenarios) from a per-minute prefix, six times faster."""
    if t_s == int(t_s) and epoch.microsecond == 0 and t_s >= 0:
        minute, second = divmod(int(t_s) + epoch.second, 60)
        prefix = _MINUTES.get((epoch, minute))
        if prefix is None:
            if len(_MINUTES) > 100_000:
                _MINUTES.clear()
            start = epoch.replace(second=0) + timedelta(minutes=minute)
            prefix = _MINUTES[(epoch, minute)] = start.strftime("%Y-%m-%dT%H:%M:")
        return f"{prefix}{second:02d}Z"
    return (epoch + timedelta(seconds=t_s)).isoformat().replace("+00:00", "Z")


def header(satellite: str, epoch: datetime, t_s: float, session: str, sequence: int) -> dict:
    return {"satellite": satellite, "time": utc(epoch, t_s), "t_s": t_s, "session": session,
            "sequence": int(sequence)}


def batch_session(satellite: str, seed: int, role: str) -> str:
    """The session id a batch run stamps on what it writes: fixed by satellite, seed and role
    (satellite or estimator), so the same run writes the same bytes."""
    return hashlib.sha256(f"{satellite}/{seed}/{role}".encode()).hexdigest()[:16]


def sensors_message(head: dict, s: np.ndarray) -> dict:
    values = s.tolist()
    star = [values[15:18], values[18:21]] if values[fsw.STAR_OK] else []
    return {**head,
            "magnetometer_T": values[0:3], "magnetometer_valid": bool(values[fsw.MAG_OK]),
            "sun_sensor": values[4:7], "sun_sensor_valid": bool(values[fsw.SUN_OK]),
            "horizon_sensor": values[8:11], "horizon_sensor_valid": bool(values[fsw.HOR_OK]),
            "star_tracker": star, "wheel_speed_rad_s": values[12:15]}


def sample_array(message: dict) -> np.ndarray:
    """The flight software's sample layout from a sensors message (inverse of the above)."""
    star = message["star_tracker"]
    values = (message["magnetometer_T"] + [float(message["magnetometer_valid"])]
              + message["sun_sensor"] + [float(message["sun_sensor_valid"])]
              + message["horizon_sensor"] + [float(message["horizon_sensor_valid"])]
              + message["wheel_speed_rad_s"]
              + (star[0] + star[1] + [1.0] if len(star) == 2 else [0.0] * 7))
    return np.array(values, dtype=float)


def actuators_message(head: dict, source: dict, wheel_cmd, dipole_cmd) -> dict:
    return {**head, "source": source, "wheel_torque_nm": np.asarray(wheel_cmd, float).tolist(),
            "magnetorquer_dipole_am2": np.asarray(dipole_cmd, float).tolist()}


def estimate_message(head: dict, source: dict, x, p_diag, innovation, cov, valid, applied,
                     excluded, mode, leases: dict | None = None, sensors=SENSORS) -> dict:
    """`sensors`: those the satellite carries (the star tracker is optional); the others are
    left out of `innovations`."""
    residual = np.asarray(innovation, float).tolist()
    covariance = np.asarray(cov, float).tolist()
    valid, applied = np.asarray(valid).tolist(), np.asarray(applied).tolist()
    innovations = {name: {"valid": valid[j], "applied": applied[j],
                          "residual": residual[j], "covariance": covariance[j]}
                   for j, name in enumerate(SENSORS) if name in sensors}
    x = np.asarray(x, float).tolist()
    return {**head, "source": source, "quaternion": x[3:7], "rate_rad_s": x[0:3],
            "covariance_diagonal": np.asarray(p_diag, float).tolist(),
            "innovations": innovations,
            "excluded": [n for j, n in enumerate(SENSORS) if excluded[j]],
            "leases": dict(leases or {}),
            "mode": "sun" if mode == fsw.SUN_MODE else "nadir"}


def truth_message(head: dict, q, w, h, eclipse, anomalies: list) -> dict:
    return {**head, "quaternion": np.asarray(q, float).tolist(),
            "rate_rad_s": np.asarray(w, float).tolist(),
            "wheel_momentum_nms": np.asarray(h, float).tolist(), "eclipse": bool(eclipse),
            "anomalies": anomalies}


def step_messages(records, i: int, satellite: str, epoch: datetime, seed: int = 0) -> dict:
    """The four messages of record row i of a batch run, as dicts keyed by kind."""
    k = records.first_step + i
    t_s = k * records.step_s
    space = batch_session(satellite, seed, "satellite")
    ground = header(satellite, epoch, t_s, batch_session(satellite, seed, "estimator"), k)
    head = header(satellite, epoch, t_s, space, k)
    source = {"session": space, "sequence": k}
    return {
        "sensors": sensors_message(head, records.sample[i]),
        "actuators": actuators_message(ground, source, records.wheel_cmd[i],
                                       records.dipole_cmd[i]),
        "estimate": estimate_message(ground, source, records.x[i], records.p_diag[i],
                                     records.innovation[i], records.innovation_cov[i],
                                     records.valid[i], records.applied[i], records.excluded[i],
                                     records.mode[i]),
        "truth": truth_message(head, records.truth_q[i], records.truth_w[i],
                               records.truth_h[i], records.eclipse[i],
                               records.active_labels(i)),
    }


# Bulk encoding: the same four messages a step as step_messages, for a block of rows at once,
# as JSON bytes built from the record arrays (orjson formats each array's floats in one call,
# and a bytes template per kind puts them in place) instead of one dict a message.

_BOOLS = np.array([b"false", b"true"], dtype=object)
_MODES = np.array([b'"nadir"', b'"sun"'], dtype=object)


def _rows(values: np.ndarray, what: str) -> list[bytes]:
    """Each row of an (n, ...) array as JSON text without its outer brackets: for an (n, 3)
    array b"x,y,z", for an (n, 3, 3) one b"a,b,c],[d,e,f],[g,h,i". Raises ValueError on a
    non-finite number, as telemetry.encode does (orjson would write it as null)."""
    values = np.ascontiguousarray(values)
    if len(values) == 0:
        return []
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        row = int(np.flatnonzero(~np.isfinite(values.reshape(len(values), -1)).all(axis=1))[0])
        raise ValueError(f"non-finite number in {what} at row {row}: not JSON compliant")
    depth = values.ndim
    text = orjson.dumps(values, option=orjson.OPT_SERIALIZE_NUMPY)[depth:-depth]
    return text.split(b"]" * (depth - 1) + b"," + b"[" * (depth - 1))


def _fill(parts: list) -> list[bytes]:
    """One message a row from `parts`: bytes are the same in every message, lists hold one
    value a row."""
    pieces, columns = [b""], []
    for part in parts:
        if isinstance(part, bytes):
            pieces[-1] += part.replace(b"%", b"%%")
        else:
            columns.append(part)
            pieces.append(b"")
    template = b"%s".join(pieces)
    return [template % row for row in zip(*columns)]


def _flags(mask: np.ndarray, texts: np.ndarray = _BOOLS) -> list[bytes]:
    """texts[1] where mask is true (non-zero), else texts[0]."""
    return texts[np.asarray(mask, dtype=bool).astype(np.intp)].tolist()


def _by_pattern(rows: np.ndarray, text) -> list[bytes]:
    """text(row) of each row of a boolean (n, m) array, computed once per run of equal rows
    (exclusions and anomalies change seldom from one step to the next)."""
    if len(rows) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, np.any(rows[1:] != rows[:-1], axis=1)])
    texts = np.array([text(rows[s]) for s in starts], dtype=object)
    return np.repeat(texts, np.diff(np.r_[starts, len(rows)])).tolist()


def _times(epoch: datetime, t_s: np.ndarray) -> list[bytes]:
    """utc(epoch, t) of each t, vectorised for whole seconds from a whole-second epoch."""
    if (epoch.microsecond == 0 and epoch.year >= 1000 and len(t_s) and t_s[0] >= 0
            and np.all(t_s == np.floor(t_s))):
        start = np.datetime64(epoch.replace(tzinfo=None), "s")
        stamps = start + t_s.astype(np.int64)
        if stamps[-1] < np.datetime64("10000-01-01"):
            return np.char.add(stamps.astype("S19"), b"Z").tolist()
    return [utc(epoch, t).encode() for t in t_s.tolist()]


def block_payloads(records, start: int, stop: int, satellite: str, epoch: datetime,
                   seed: int = 0) -> dict[str, list[bytes]]:
    """The JSON payloads of record rows start..stop-1, by kind, in row order: each decodes to
    step_messages(records, i, ...)[kind] exactly (the same keys, strings and float bits)."""
    rows = slice(start, stop)
    k = records.first_step + np.arange(start, stop, dtype=np.int64)
    t_s = k * records.step_s
    space, ground = (orjson.dumps(batch_session(satellite, seed, role))
                     for role in ("satellite", "estimator"))
    times, seconds, sequences = _times(epoch, t_s), _rows(t_s, "t_s"), _rows(k, "sequence")

    def head(session: bytes) -> list:
        return [b'{"satellite":' + orjson.dumps(satellite) + b',"time":"', times,
                b'","t_s":', seconds, b',"session":' + session + b',"sequence":', sequences]

    source = [b',"source":{"session":' + space + b',"sequence":', sequences, b"}"]
    sample = records.sample[rows]
    star_ok = sample[:, fsw.STAR_OK] != 0
    star = np.full(len(sample), b"[]", dtype=object)
    star[star_ok] = [b"[[" + r + b"]]" for r in
                     _rows(sample[star_ok][:, fsw.STAR].reshape(-1, 2, 3), "star_tracker")]
    sensors = head(space) + [
        b',"magnetometer_T":[', _rows(sample[:, fsw.MAG], "magnetometer_T"),
        b'],"magnetometer_valid":', _flags(sample[:, fsw.MAG_OK]),
        b',"sun_sensor":[', _rows(sample[:, fsw.SUN], "sun_sensor"),
        b'],"sun_sensor_valid":', _flags(sample[:, fsw.SUN_OK]),
        b',"horizon_sensor":[', _rows(sample[:, fsw.HOR], "horizon_sensor"),
        b'],"horizon_sensor_valid":', _flags(sample[:, fsw.HOR_OK]),
        b',"star_tracker":', star.tolist(),
        b',"wheel_speed_rad_s":[', _rows(sample[:, fsw.WHEEL], "wheel_speed_rad_s"), b"]}"]
    actuators = head(ground) + source + [
        b',"wheel_torque_nm":[', _rows(records.wheel_cmd[rows], "wheel_torque_nm"),
        b'],"magnetorquer_dipole_am2":[', _rows(records.dipole_cmd[rows], "dipole"), b"]}"]
    x = records.x[rows]
    estimate = head(ground) + source + [
        b',"quaternion":[', _rows(x[:, 3:7], "quaternion"),
        b'],"rate_rad_s":[', _rows(x[:, 0:3], "rate_rad_s"),
        b'],"covariance_diagonal":[', _rows(records.p_diag[rows], "covariance_diagonal"),
        b'],"innovations":{']
    for j, name in enumerate(SENSORS):
        estimate += [
            (b"," if j else b"") + b'"' + name.encode() + b'":{"valid":',
            _flags(records.valid[rows, j]), b',"applied":', _flags(records.applied[rows, j]),
            b',"residual":[', _rows(records.innovation[rows, j], "residual"),
            b'],"covariance":[[', _rows(records.innovation_cov[rows, j], "covariance"),
            b"]]}"]
    estimate += [
        b'},"excluded":', _by_pattern(records.excluded[rows].astype(bool), lambda on: orjson.dumps(
            [n for n, flag in zip(SENSORS, on) if flag])),
        b',"leases":{},"mode":', _flags(records.mode[rows] == fsw.SUN_MODE, _MODES), b"}"]
    labels = records.labels
    active = records.anomaly_active[rows][:, [lab.slot for lab in labels]].astype(bool)
    truth = head(space) + [
        b',"quaternion":[', _rows(records.truth_q[rows], "truth quaternion"),
        b'],"rate_rad_s":[', _rows(records.truth_w[rows], "truth rate_rad_s"),
        b'],"wheel_momentum_nms":[', _rows(records.truth_h[rows], "wheel_momentum_nms"),
        b'],"eclipse":', _flags(records.eclipse[rows]),
        b',"anomalies":', _by_pattern(active, lambda on: orjson.dumps(
            [{"kind": lab.kind, "affects": list(lab.affects)}
             for lab, flag in zip(labels, on) if flag])), b"}"]
    return {"sensors": _fill(sensors), "actuators": _fill(actuators),
            "estimate": _fill(estimate), "truth": _fill(truth)}
