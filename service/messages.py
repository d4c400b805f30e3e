"""The simulator's arrays as wire messages and back (fdir.telemetry is the contract; this is
the one place that knows the simulator's sample layout and record arrays)."""

from __future__ import annotations

import hashlib
from datetime import datetime, timedelta

import numpy as np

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
