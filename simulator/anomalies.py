"""Anomaly injection: the [[anomaly]] tables of a scenario, turned into the arrays the compiled
plant reads, and the labels a run records.

Kinds (docs/scenarios.md documents every key, and the rule that makes a step "active" for
each; the plant applies an effect exactly on the steps it labels active):

| kind | affects | active when (inside its window) |
|---|---|---|
| sun_reflection | sun_sensor | sunlight reflected by a panel reaches the aperture (reflection.py) |
| moon_in_horizon_fov | horizon_sensor | the moon straddles the Earth's limb and changes the fitted point set: Earth points in the field of view fall inside its disc, or its own limb points in the field of view join |
| panel_dipole | magnetometer (and the plant's torque) | some panel carries current: sunlit, cell side to the sun, not fully shadowed |
| reaction_wheel_failure | wheel_x/y/z | always: the wheel ignores its commands and keeps its speed |
| bias, drift, noise, stuck, dropout | the given sensor | the sensor has a reading to change (faults.py) |

A window starts at `start_s` (or `start_orbit` orbital periods) and lasts `duration_s`, or to
the end of the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import faults
from .frames import sensor_basis
from .spacecraft import SENSORS, Spacecraft

PHYSICAL = ("sun_reflection", "moon_in_horizon_fov", "panel_dipole", "reaction_wheel_failure")
GENERIC = tuple(faults.KINDS)
KINDS = PHYSICAL + GENERIC
SLOT = {"sun_reflection": 0, "moon_in_horizon_fov": 1, "panel_dipole": 2,
        "reaction_wheel_failure": 3}
FIRST_FAULT_SLOT = 4
FAULT_SENSORS = ("magnetometer", "horizon_sensor", "sun_sensor")
WHEELS = ("x", "y", "z")
AFFECTS = {"sun_reflection": ["sun_sensor"], "moon_in_horizon_fov": ["horizon_sensor"],
           "panel_dipole": ["magnetometer"]}
PARAMETERS = {
    "sun_reflection": {},
    "moon_in_horizon_fov": {},
    "panel_dipole": {"max_current_a": 2.0, "shadow_grid": 8},
    "reaction_wheel_failure": {},
    "bias": {"bias_deg": None, "axis": None},
    "drift": {"drift_deg_per_s": None, "axis": None},
    "noise": {"noise_factor": None},
    "stuck": {},
    "dropout": {},
}
COMMON = {"kind", "sensor", "wheel", "start_s", "start_orbit", "duration_s", "enabled"}


class AnomalyError(ValueError):
    """An [[anomaly]] table that cannot be used."""


@dataclass
class AnomalySpec:
    kind: str
    sensor: str | None = None
    wheel: str | None = None
    start_s: float | None = None
    start_orbit: float | None = None
    duration_s: float | None = None
    enabled: bool = True
    params: dict = field(default_factory=dict)

    @property
    def affects(self) -> list[str]:
        if self.kind == "reaction_wheel_failure":
            return [f"wheel_{self.wheel}"]
        return AFFECTS.get(self.kind, [self.sensor])

    def window_steps(self, step_s: float, period_s: float) -> tuple[float, float]:
        start_s = self.start_s if self.start_s is not None else (self.start_orbit or 0.0) * period_s
        start = float(np.ceil(start_s / step_s - 1e-9))
        end = np.inf if self.duration_s is None else start + round(self.duration_s / step_s)
        return start, end


def parse(table: dict, where: str) -> AnomalySpec:
    """One [[anomaly]] table, checked."""
    if not isinstance(table, dict) or "kind" not in table:
        raise AnomalyError(f"{where}: every [[anomaly]] needs a kind (one of {', '.join(KINDS)})")
    kind = table["kind"]
    if kind not in KINDS:
        raise AnomalyError(f"{where}: unknown anomaly kind {kind!r} (known: {', '.join(KINDS)})")
    allowed = COMMON | set(PARAMETERS[kind])
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise AnomalyError(f"{where}: {kind} takes no key {', '.join(unknown)} "
                           f"(it takes: {', '.join(sorted(allowed))})")
    spec = AnomalySpec(kind=kind)
    for key in ("start_s", "start_orbit", "duration_s"):
        if key in table:
            value = table[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not math.isfinite(value) or value < 0:
                raise AnomalyError(f"{where}: {key} must be a finite number >= 0, got {value!r}")
            setattr(spec, key, float(value))
    if spec.start_s is not None and spec.start_orbit is not None:
        raise AnomalyError(f"{where}: give start_s or start_orbit, not both")
    if "enabled" in table:
        if not isinstance(table["enabled"], bool):
            raise AnomalyError(f"{where}: enabled must be true or false")
        spec.enabled = table["enabled"]
    if kind in GENERIC:
        if table.get("sensor") not in FAULT_SENSORS:
            raise AnomalyError(f"{where}: {kind} needs sensor = one of {', '.join(FAULT_SENSORS)}")
        spec.sensor = table["sensor"]
    elif "sensor" in table:
        raise AnomalyError(f"{where}: {kind} acts on {AFFECTS.get(kind, ['a wheel'])[0]}; "
                           "it takes no sensor key")
    if kind == "reaction_wheel_failure":
        if table.get("wheel") not in WHEELS:
            raise AnomalyError(f"{where}: reaction_wheel_failure needs wheel = x, y or z")
        spec.wheel = table["wheel"]
    elif "wheel" in table:
        raise AnomalyError(f"{where}: only reaction_wheel_failure takes a wheel key")
    for key, default in PARAMETERS[kind].items():
        value = table.get(key, default)
        if key == "axis":
            if value is not None and (
                    not isinstance(value, list) or len(value) != 3
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               and math.isfinite(v) for v in value)
                    or not np.linalg.norm(np.asarray(value, float)) > 0):
                raise AnomalyError(f"{where}: axis must be a non-zero [x, y, z] of finite "
                                   f"numbers, got {value!r}")
        elif value is None:
            raise AnomalyError(f"{where}: {kind} needs {key}")
        elif isinstance(value, bool) or not isinstance(value, (int, float)) or \
                not math.isfinite(value):
            raise AnomalyError(f"{where}: {key} must be a finite number, got {value!r}")
        spec.params[key] = value
    if kind == "noise" and spec.params["noise_factor"] < 0:
        raise AnomalyError(f"{where}: noise_factor must be >= 0")
    if kind == "panel_dipole" and (spec.params["max_current_a"] < 0 or spec.params["shadow_grid"] < 1):
        raise AnomalyError(f"{where}: max_current_a must be >= 0 and shadow_grid >= 1")
    return spec


def check_unique(specs: list[AnomalySpec], where: str):
    kinds = [s.kind for s in specs if s.kind in PHYSICAL]
    for kind in set(kinds):
        if kinds.count(kind) > 1:
            raise AnomalyError(f"{where}: {kind} may appear once (it is a property of the satellite)")


class AnomalyParams(NamedTuple):
    """What the compiled plant reads. Windows are [start step, end step)."""

    reflection_on: bool
    reflection_window: np.ndarray
    panel_corners: np.ndarray  # (P, 4, 3)
    panel_normals: np.ndarray  # (P, 3)
    aperture_centre: np.ndarray
    aperture_axes: np.ndarray  # (2, 3) in the aperture plane
    aperture_half: np.ndarray  # (2,)
    aperture_normal: np.ndarray
    moon_on: bool
    moon_window: np.ndarray
    dipole_on: bool
    dipole_window: np.ndarray
    max_current_a: float
    panel_areas: np.ndarray  # (P,)
    panel_centres: np.ndarray  # (P, 3)
    panel_grids: np.ndarray  # (P, G, 3)
    body_half: np.ndarray
    magnetometer_position: np.ndarray
    wheel_on: bool
    wheel_window: np.ndarray
    wheel_index: int
    faults: np.ndarray  # (M, faults.FAULT_COLUMNS)
    fault_axes: np.ndarray  # (M, 3)


@dataclass
class Label:
    slot: int
    kind: str
    affects: list[str]


def _panel_grid(panel: dict, n: int) -> np.ndarray:
    tip_up, tip_down, hinge_down, hinge_up = panel["corners_m"]
    out = []
    for i in range(n):
        for j in range(n):
            a, b = (i + 0.5) / n, (j + 0.5) / n
            out.append(hinge_down + a * (tip_down - hinge_down) + b * (hinge_up - hinge_down))
    return np.array(out)


def build(specs: list[AnomalySpec], sc: Spacecraft, step_s: float,
          period_s: float) -> tuple[AnomalyParams, list[Label], int]:
    """Compiled-plant arrays, the labels (one per enabled table) and the number of slots."""
    panels = sc.panels()
    ap_basis = sensor_basis(sc.sun_sensor_boresight)
    by_kind = {s.kind: s for s in specs if s.enabled and s.kind in PHYSICAL}
    never = np.array([0.0, 0.0])

    def window(kind):
        spec = by_kind.get(kind)
        return never if spec is None else np.array(spec.window_steps(step_s, period_s))

    dipole = by_kind.get("panel_dipole")
    grid_n = int(dipole.params["shadow_grid"]) if dipole else 1
    fault_specs = [s for s in specs if s.enabled and s.kind in GENERIC]
    table = np.zeros((len(fault_specs), faults.FAULT_COLUMNS))
    axes = np.zeros((len(fault_specs), 3))
    default_axis = {"magnetometer": np.array([0.0, 0.0, 1.0]),
                    "sun_sensor": sensor_basis(sc.sun_sensor_boresight)[0],
                    "horizon_sensor": sensor_basis(sc.horizon_sensor_boresight)[0]}
    labels = []
    for j, spec in enumerate(fault_specs):
        start, end = spec.window_steps(step_s, period_s)
        param = {"bias": np.deg2rad(spec.params.get("bias_deg", 0.0)),
                 "drift": np.deg2rad(spec.params.get("drift_deg_per_s", 0.0)),
                 "noise": spec.params.get("noise_factor", 1.0)}.get(spec.kind, 0.0)
        table[j] = [SENSORS.index(spec.sensor), faults.KINDS[spec.kind], start, end, param]
        axis = spec.params.get("axis")
        axis = default_axis[spec.sensor] if axis is None else np.asarray(axis, dtype=float)
        axes[j] = axis / np.linalg.norm(axis)
    for spec in specs:
        if not spec.enabled:
            continue
        slot = SLOT[spec.kind] if spec.kind in PHYSICAL else FIRST_FAULT_SLOT + fault_specs.index(spec)
        labels.append(Label(slot=slot, kind=spec.kind, affects=spec.affects))
    wheel = by_kind.get("reaction_wheel_failure")
    params = AnomalyParams(
        reflection_on="sun_reflection" in by_kind,
        reflection_window=window("sun_reflection"),
        panel_corners=np.array([p["corners_m"] for p in panels]),
        panel_normals=np.array([p["normal"] for p in panels]),
        aperture_centre=np.asarray(sc.sun_sensor_position_m, dtype=float),
        aperture_axes=ap_basis[0:2].copy(),
        aperture_half=np.asarray(sc.sun_sensor_aperture_m, dtype=float) / 2.0,
        aperture_normal=ap_basis[2].copy(),
        moon_on="moon_in_horizon_fov" in by_kind,
        moon_window=window("moon_in_horizon_fov"),
        dipole_on=dipole is not None,
        dipole_window=window("panel_dipole"),
        max_current_a=float(dipole.params["max_current_a"]) if dipole else 0.0,
        panel_areas=np.array([p["area_m2"] for p in panels]),
        panel_centres=np.array([p["centre_m"] for p in panels]),
        panel_grids=np.array([_panel_grid(p, grid_n) for p in panels]),
        body_half=np.asarray(sc.body_size_m, dtype=float) / 2.0,
        magnetometer_position=np.asarray(sc.magnetometer_position_m, dtype=float),
        wheel_on=wheel is not None,
        wheel_window=window("reaction_wheel_failure"),
        wheel_index=WHEELS.index(wheel.wheel) if wheel else -1,
        faults=table,
        fault_axes=axes,
    )
    return params, labels, FIRST_FAULT_SLOT + len(fault_specs)
