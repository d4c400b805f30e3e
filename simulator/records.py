"""What a run records, step by step, and the figures a summary reports."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from .flight_software import N_SENSORS, SAMPLE_SIZE
from .frames import quat_angle_deg


class RunTooLong(ValueError):
    """A run whose records would not fit in the memory this machine has available."""


def available_memory_bytes() -> int | None:
    """The kernel's estimate of the memory available for a new allocation (Linux's
    MemAvailable), or None where it does not say."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


CHECKED_FROM_BYTES = 2**30
"""Records smaller than this are allocated without asking the kernel what memory is free."""


@functools.cache
def _bytes_per_step(records: type, slots: int) -> int:
    one = records._zeros(1, 0, 1.0, slots, None)
    return sum(v.nbytes for v in vars(one).values() if isinstance(v, np.ndarray))


@dataclass
class Records:
    """Struct of arrays, one row per step. Step k's sample is sensed at t = k * step_s; its
    commands act over [t, t + step_s]; `x` is the estimate after step k's updates,
    `truth_q` the true ORC->body attitude at t and `truth_q_eci` the ECI->body one."""

    first_step: int
    step_s: float
    sample: np.ndarray
    wheel_cmd: np.ndarray
    dipole_cmd: np.ndarray
    wheel_torque: np.ndarray
    x: np.ndarray
    p_diag: np.ndarray
    innovation: np.ndarray
    innovation_cov: np.ndarray
    valid: np.ndarray
    applied: np.ndarray
    excluded: np.ndarray
    mode: np.ndarray
    truth_q: np.ndarray
    truth_q_eci: np.ndarray
    truth_w: np.ndarray
    truth_h: np.ndarray
    eclipse: np.ndarray
    sun_orbit: np.ndarray
    anomaly_active: np.ndarray  # (n, slots) bool, see anomalies.py
    labels: list = field(default_factory=list)  # anomalies.Label per enabled [[anomaly]]
    wall_seconds: float = field(default=0.0)

    @classmethod
    def allocate(cls, n: int, first_step: int, step_s: float, slots: int = 4,
                 labels: list | None = None) -> "Records":
        """Zeroed records of n steps (`check_fits` first)."""
        cls.check_fits(n, slots)
        return cls._zeros(n, first_step, step_s, slots, labels)

    @classmethod
    def check_fits(cls, n: int, slots: int = 4) -> None:
        """RunTooLong if the records of n steps would need more memory than this machine has
        available: a run of a billion orbits is refused in a line, not by numpy's
        allocator."""
        needed = n * _bytes_per_step(cls, slots)
        if needed < CHECKED_FROM_BYTES:  # a step or a pass: no need to ask the kernel
            return
        available = available_memory_bytes()
        if available is not None and needed > available:
            raise RunTooLong(f"a run of {n} steps needs {needed / 2**30:.3g} GiB for its "
                             f"records, more than the {available / 2**30:.3g} GiB available "
                             "here; give a shorter run (--orbits, --duration-s)")

    @classmethod
    def _zeros(cls, n: int, first_step: int, step_s: float, slots: int,
               labels: list | None) -> "Records":
        z = np.zeros
        return cls(
            first_step=first_step, step_s=step_s, sample=z((n, SAMPLE_SIZE)),
            wheel_cmd=z((n, 3)), dipole_cmd=z((n, 3)), wheel_torque=z((n, 3)), x=z((n, 7)),
            p_diag=z((n, 7)), innovation=z((n, N_SENSORS, 3)),
            innovation_cov=z((n, N_SENSORS, 3, 3)), valid=z((n, N_SENSORS), dtype=bool),
            applied=z((n, N_SENSORS), dtype=bool), excluded=z((n, N_SENSORS), dtype=bool),
            mode=z(n), truth_q=z((n, 4)), truth_q_eci=z((n, 4)), truth_w=z((n, 3)), truth_h=z((n, 3)),
            eclipse=z(n, dtype=bool), sun_orbit=z((n, 3)),
            anomaly_active=z((n, slots), dtype=bool), labels=list(labels or []))

    def active(self, label) -> np.ndarray:
        """Per-step flag of one anomaly (an anomalies.Label)."""
        return self.anomaly_active[:, label.slot]

    def active_labels(self, i: int) -> list[dict]:
        """The anomalies active at row i, by kind, with what they affect."""
        return [{"kind": lab.kind, "affects": list(lab.affects)}
                for lab in self.labels if self.anomaly_active[i, lab.slot]]

    def __len__(self) -> int:
        return self.sample.shape[0]

    @property
    def t_s(self) -> np.ndarray:
        return (self.first_step + np.arange(len(self))) * self.step_s

    def attitude_error_deg(self) -> np.ndarray:
        """Angle between the true and the estimated ORC->body attitude."""
        return quat_angle_deg(self.truth_q, self.x[:, 3:7])

    def pointing_error_deg(self, panel_normal=(1.0, 0.0, 0.0), payload=(0.0, 0.0, 1.0)) -> np.ndarray:
        """Sunlit: angle between the main panel normal and the sun; eclipse: between the
        payload axis and nadir (true attitude)."""
        a = _dcm_rows(self.truth_q)
        sun_b = np.einsum("nij,nj->ni", a, self.sun_orbit)
        nadir_b = a[:, :, 2]
        sun_angle = np.degrees(np.arccos(np.clip(sun_b @ np.asarray(panel_normal), -1, 1)))
        nadir_angle = np.degrees(np.arccos(np.clip(nadir_b @ np.asarray(payload), -1, 1)))
        return np.where(self.eclipse, nadir_angle, sun_angle)

    def summary(self) -> dict:
        """The figures `fdir simulate --summary-json` writes (field names are a contract)."""
        err = self.attitude_error_deg()
        point = self.pointing_error_deg()
        steps = len(self)
        sim_seconds = steps * self.step_s
        return {
            "steps": steps,
            "sim_seconds": sim_seconds,
            "wall_seconds": self.wall_seconds,
            "steps_per_second": steps / self.wall_seconds if self.wall_seconds > 0 else None,
            "attitude_error_deg": {
                **_stats(err),
                "sunlit": _stats(err[~self.eclipse]),
                "eclipse": _stats(err[self.eclipse]),
            },
            "pointing_error_deg": {k: v for k, v in _stats(point).items() if k in ("mean", "p95")},
        }


def _stats(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"mean": None, "p95": None, "p99": None, "max": None}
    return {
        "mean": float(np.mean(values)),
        "p95": float(np.percentile(values, 95)),
        "p99": float(np.percentile(values, 99)),
        "max": float(np.max(values)),
    }


def _dcm_rows(q: np.ndarray) -> np.ndarray:
    q1, q2, q3, q4 = q.T
    return np.stack([
        np.stack([q1*q1 - q2*q2 - q3*q3 + q4*q4, 2*(q1*q2 + q3*q4), 2*(q1*q3 - q2*q4)], -1),
        np.stack([2*(q1*q2 - q3*q4), -q1*q1 + q2*q2 - q3*q3 + q4*q4, 2*(q2*q3 + q1*q4)], -1),
        np.stack([2*(q1*q3 + q2*q4), 2*(q2*q3 - q1*q4), -q1*q1 - q2*q2 + q3*q3 + q4*q4], -1),
    ], axis=1)
