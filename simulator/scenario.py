"""Scenario files (TOML). Every key is optional; an empty file is the thesis satellite on the
thesis orbit. docs/scenarios.md documents every key. Unknown tables or keys are refused with
a message naming them, so a typo never silently falls back to a default, and so is a value of
the wrong type, shape or range: every number is finite and within the physical range LIMITS
gives its field (in the field's units), every vector has its default's length.

A scenario is named by a path or, for the scenarios shipped with the package
(examples/scenarios/, installed as the package data of `fdir.scenarios`), by its name:
`sun_reflection` or `sun_reflection.toml`. A file that exists wins over a shipped name.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from datetime import datetime
from importlib import resources
from pathlib import Path
from typing import NamedTuple

from . import anomalies, fleet as fleets
from .flight_software import ControlConfig, EstimatorConfig
from .orbit import MeanElements, Orbit
from .spacecraft import Spacecraft
from .time import parse_utc

DEFAULT_EPOCH = "2026-06-21T00:00:00Z"


class ScenarioError(ValueError):
    """A scenario file that cannot be used, with the reason."""


@dataclass
class RunConfig:
    orbits: float | None = None
    duration_s: float | None = None
    seed: int = 1
    step_s: float = 1.0
    substeps: int = 10


@dataclass
class InitialConfig:
    attitude_error_deg: float = 10.0
    rate_error_deg_s: float = 0.0
    wheel_momentum_nms: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class Scenario:
    satellite_id: str = "cubesat-1"
    spacecraft: Spacecraft = field(default_factory=Spacecraft)
    epoch: datetime = field(default_factory=lambda: parse_utc(DEFAULT_EPOCH))
    tle: tuple[str, str] | None = None
    elements: dict = field(default_factory=dict)
    run: RunConfig = field(default_factory=RunConfig)
    initial: InitialConfig = field(default_factory=InitialConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    anomalies: list = field(default_factory=list)
    fleet: fleets.FleetConfig | None = None
    source: str = "<defaults>"

    def orbit(self) -> Orbit:
        """The orbit flown; ValueError for one SGP4 cannot fly."""
        if self.tle is not None:
            return Orbit.from_tle(*self.tle).flyable()
        return Orbit.from_elements(MeanElements(epoch=self.epoch, **self.elements)).flyable()

    def duration_s(self, orbits: float | None = None, duration_s: float | None = None) -> float:
        """Run length: explicit arguments first, then [run] duration_s or orbits, else 2 orbits."""
        if duration_s is not None:
            return float(duration_s)
        if orbits is not None:
            return float(orbits) * self.orbit().period_s
        if self.run.duration_s is not None:
            return float(self.run.duration_s)
        return float(self.run.orbits if self.run.orbits is not None else 2.0) * self.orbit().period_s


class Allowed(NamedTuple):
    """The values of one numeric field: finite, from `low` to `high` (an open end leaves the
    bound itself out), in `unit`; `note` says what the field is when the name does not."""

    low: float = -math.inf
    high: float = math.inf
    unit: str = ""
    low_open: bool = False
    high_open: bool = False
    note: str = ""

    def admits(self, x: float) -> bool:
        return (math.isfinite(x) and (x > self.low if self.low_open else x >= self.low)
                and (x < self.high if self.high_open else x <= self.high))

    def __str__(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        if -math.inf < self.low and self.high < math.inf and not (self.low_open or self.high_open):
            text = f"{self.low:g} to {self.high:g}{unit}"
        else:
            bounds = [f"{'>' if self.low_open else '>='} {self.low:g}"] * (self.low > -math.inf)
            bounds += [f"{'<' if self.high_open else '<='} {self.high:g}"] * (self.high < math.inf)
            text = f"{' and '.join(bounds)}{unit}" if bounds else f"finite{f' ({self.unit})' * bool(unit)}"
        return f"{text} ({self.note})" if self.note else text


def _positive(unit: str = "", note: str = "") -> Allowed:
    return Allowed(0.0, unit=unit, low_open=True, note=note)


def _at_least(low: float, unit: str = "", note: str = "") -> Allowed:
    return Allowed(low, unit=unit, note=note)


_SIGMA = _at_least(0.0, "deg", "a 1-sigma noise")
_ANGLE_360 = Allowed(0.0, 360.0, "deg", note="as in a TLE")
_FOV = Allowed(0.0, 360.0, "deg", low_open=True, note="the full field of view")

LIMITS: dict[str, dict[str, Allowed]] = {
    "satellite": {
        "body_size_m": _positive("m"), "inertia_kg_m2": _positive("kg m^2"),
        "panel_size_m": _positive("m"), "panel_cant_deg": Allowed(0.0, 90.0, "deg"),
        "panel_centre_z_m": Allowed(unit="m"), "sun_sensor_position_m": Allowed(unit="m"),
        "sun_sensor_boresight": Allowed(note="a direction"),
        "sun_sensor_aperture_m": _positive("m"), "sun_sensor_fov_deg": _FOV,
        "magnetometer_position_m": Allowed(unit="m"), "horizon_sensor_position_m": Allowed(unit="m"),
        "horizon_sensor_boresight": Allowed(note="a direction"), "horizon_sensor_fov_deg": _FOV,
        "horizon_limb_points": _at_least(3, note="the circle fit needs three"),
        "horizon_min_points": _at_least(0), "magnetometer_sigma_deg": _SIGMA,
        "horizon_sensor_sigma_deg": _SIGMA, "sun_sensor_sigma_deg": _SIGMA,
        "star_tracker_sigma_deg": _SIGMA, "wheel_inertia_kg_m2": _positive("kg m^2"),
        "wheel_max_torque_nm": _at_least(0.0, "N m"),
        "wheel_max_momentum_nms": _at_least(0.0, "N m s"),
        "static_imbalance_g_cm": _at_least(0.0, "g cm"),
        "dynamic_imbalance_g_cm2": _at_least(0.0, "g cm^2"),
        "wheel_position_m": Allowed(unit="m"),
        "magnetorquer_max_dipole_am2": _at_least(0.0, "A m^2"),
        "sigma_n": Allowed(0.0, 1.0, note="an accommodation coefficient"),
        "sigma_t": Allowed(0.0, 1.0, note="an accommodation coefficient"),
        "exit_speed_ratio": _at_least(0.0),
    },
    "orbit": {
        "mean_motion_rev_per_day": _positive("rev/day"),
        "inclination_deg": Allowed(0.0, 180.0, "deg"), "raan_deg": _ANGLE_360,
        "eccentricity": Allowed(0.0, 1.0, high_open=True), "arg_perigee_deg": _ANGLE_360,
        "mean_anomaly_deg": _ANGLE_360, "bstar": Allowed(unit="1/earth radii"),
    },
    "run": {
        "orbits": _positive(note="the run length, in orbits"),
        "duration_s": _positive("s", "the run length"),
        "seed": _at_least(0, note="the noise generator's seed"),
        "step_s": _positive("s"), "substeps": _at_least(1),
    },
    "initial": {
        "attitude_error_deg": Allowed(0.0, 180.0, "deg"),
        "rate_error_deg_s": _at_least(0.0, "deg/s"),
        "wheel_momentum_nms": Allowed(unit="N m s"),  # and within the wheels' peak: _relations
    },
    "estimator": {
        "rate_noise_rad_s": _at_least(0.0, "rad/s", "a 1-sigma noise"), "substeps": _at_least(1),
        "reference_sigma_deg": _SIGMA,
        "initial_rate_sigma_rad_s": _at_least(0.0, "rad/s", "a 1-sigma error"),
    },
    "control": {
        "natural_frequency_rad_s": _at_least(0.0, "rad/s"), "damping": _at_least(0.0),
        "dumping_gain_per_s": _at_least(0.0, "1/s"), "dumping_delay_s": _at_least(0.0, "s"),
    },
}
"""The physical range of every numeric field, by table (a vector's: of each component)."""

_ORBIT_ELEMENT_KEYS = set(LIMITS["orbit"])


def _number(value, name: str, allowed: Allowed, whole: bool = False):
    """`value` as a float (an int when `whole`), or ScenarioError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{name}: expected {'a whole' if whole else 'a'} number, got {value!r}")
    if not math.isfinite(value):
        raise ScenarioError(f"{name} must be finite: {allowed}, got {value!r}")
    if whole and float(value) != int(value):
        raise ScenarioError(f"{name}: expected a whole number, got {value!r}")
    if not allowed.admits(value):
        raise ScenarioError(f"{name} must be {allowed}, got {value!r}")
    return int(value) if whole else float(value)


def _vector(value, template: tuple, name: str, allowed: Allowed) -> tuple:
    """`value` as a tuple of floats of the shape of `template` (3 numbers, or 3 lists of 3)."""
    rows = isinstance(template[0], tuple)
    shape = (f"{len(template)} lists of {len(template[0])} numbers" if rows
             else f"{len(template)} numbers")
    refused = ScenarioError(f"{name} must be {shape}, each {allowed}, got {value!r}")
    if not isinstance(value, list) or len(value) != len(template):
        raise refused
    try:
        if rows:
            return tuple(_vector(v, t, name, allowed) for v, t in zip(value, template))
        return tuple(_number(v, name, allowed) for v in value)
    except ScenarioError:
        raise refused from None


def _fill(target, table: dict, source: str, name: str):
    """Set the fields of `target` that the scenario's table [name] gives, each checked."""
    known = {f.name: f for f in fields(target)}
    for key, value in table.items():
        if key not in known:
            raise ScenarioError(f"{source} [{name}]: unknown key '{key}' "
                                f"(known: {', '.join(sorted(known))})")
        current = getattr(target, key)
        field_name = f"{source}: {name}.{key}"
        limits = LIMITS[name]
        if isinstance(current, tuple):
            value = _vector(value, current, field_name, limits[key])
        elif isinstance(current, dict):
            if not isinstance(value, dict) or not set(value) <= set(current) or not all(
                    isinstance(v, bool) for v in value.values()):
                raise ScenarioError(f"{field_name}: expected a table of true/false with keys "
                                    f"from {', '.join(sorted(current))}, got {value!r}")
            value = {**current, **value}
        elif isinstance(current, bool):
            if not isinstance(value, bool):
                raise ScenarioError(f"{field_name}: expected true or false, got {value!r}")
        elif current is None or isinstance(current, (int, float)):
            value = _number(value, field_name, limits[key], whole=isinstance(current, int))
        setattr(target, key, value)


def _relations(scenario: Scenario, source: str):
    """The checks that need two fields, or a whole vector."""
    craft = scenario.spacecraft
    for key in ("sun_sensor_boresight", "horizon_sensor_boresight"):
        if not any(getattr(craft, key)):
            raise ScenarioError(f"{source}: satellite.{key} must be a direction (a non-zero "
                                f"vector), got {list(getattr(craft, key))}")
    inertia = craft.inertia_kg_m2
    # a thin plate has one moment equal to the sum of the others: rounding is no violation
    if any(moment > (sum(inertia) - moment) * (1 + 1e-9) for moment in inertia):
        raise ScenarioError(f"{source}: satellite.inertia_kg_m2 must be a rigid body's principal "
                            f"moments (each at most the sum of the other two), got {list(inertia)}")
    if craft.horizon_min_points > craft.horizon_limb_points:
        raise ScenarioError(f"{source}: satellite.horizon_min_points must be at most "
                            f"satellite.horizon_limb_points ({craft.horizon_limb_points}), got "
                            f"{craft.horizon_min_points}")
    peak = craft.wheel_max_momentum_nms
    momentum = scenario.initial.wheel_momentum_nms
    if any(abs(h) > peak for h in momentum):
        raise ScenarioError(f"{source}: initial.wheel_momentum_nms must be within the wheels' "
                            f"peak momentum, -{peak:g} to {peak:g} N m s "
                            f"(satellite.wheel_max_momentum_nms), got {list(momentum)}")


def from_dict(data: dict, source: str = "<dict>") -> Scenario:
    scenario = Scenario(source=source)
    allowed = {"satellite", "orbit", "run", "initial", "estimator", "control", "anomaly", "fleet"}
    for table in data:
        if table not in allowed:
            raise ScenarioError(f"{source}: unknown table [{table}] (known: {', '.join(sorted(allowed))})")
    for table in allowed - {"anomaly", "fleet"}:
        if not isinstance(data.get(table, {}), dict):
            raise ScenarioError(f"{source}: [{table}] must be a table, got {data[table]!r}")
    satellite = dict(data.get("satellite", {}))
    if "id" in satellite:
        scenario.satellite_id = _satellite_id(satellite.pop("id"), source)
    _fill(scenario.spacecraft, satellite, source, "satellite")

    orbit = dict(data.get("orbit", {}))
    if "epoch" in orbit:
        try:
            scenario.epoch = parse_utc(orbit.pop("epoch"))
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"{source}: orbit.epoch is not an ISO-8601 time: {exc}") from exc
    if "tle" in orbit:
        tle = orbit.pop("tle")
        if not (isinstance(tle, list) and len(tle) == 2 and all(isinstance(x, str) for x in tle)):
            raise ScenarioError(f"{source}: orbit.tle must be a list of two strings")
        if set(orbit) & _ORBIT_ELEMENT_KEYS:
            raise ScenarioError(f"{source}: give either orbit.tle or mean elements, not both")
        scenario.tle = (tle[0], tle[1])
    for key, value in orbit.items():
        if key not in _ORBIT_ELEMENT_KEYS:
            raise ScenarioError(f"{source} [orbit]: unknown key '{key}'")
        scenario.elements[key] = _number(value, f"{source}: orbit.{key}", LIMITS["orbit"][key])
    what = "orbit.tle is" if scenario.tle else "orbit: the mean elements are"
    try:
        flown = scenario.orbit()
        Orbit.from_tle(*flown.tle()).flyable()  # as uplinked (satellite.uplinked_orbit)
    except ValueError as exc:
        raise ScenarioError(f"{source}: {what} not a valid element set: {exc}") from exc
    if scenario.tle:
        scenario.epoch = flown.epoch

    _fill(scenario.run, data.get("run", {}), source, "run")
    if scenario.run.orbits is not None and scenario.run.duration_s is not None:
        raise ScenarioError(f"{source}: give run.orbits or run.duration_s, not both")
    _fill(scenario.initial, data.get("initial", {}), source, "initial")
    _fill(scenario.estimator, data.get("estimator", {}), source, "estimator")
    _fill(scenario.control, data.get("control", {}), source, "control")
    _relations(scenario, source)
    tables = data.get("anomaly", [])
    if not isinstance(tables, list):
        raise ScenarioError(f"{source}: anomalies are [[anomaly]] tables (an array of tables)")
    try:
        scenario.anomalies = [anomalies.parse(t, f"{source} [[anomaly]] #{i + 1}")
                              for i, t in enumerate(tables)]
        anomalies.check_unique(scenario.anomalies, source)
    except anomalies.AnomalyError as exc:
        raise ScenarioError(str(exc)) from exc
    if "fleet" in data:
        try:
            scenario.fleet = fleets.parse(data["fleet"], source,
                                          lambda text, key: _satellite_id(text, source, key))
        except (fleets.FleetError, anomalies.AnomalyError) as exc:
            raise ScenarioError(str(exc)) from exc
        if scenario.fleet.count is not None or scenario.fleet.tle_file is not None:
            fleet(scenario)  # refused as `fdir satellite` refuses it; without either, --fleet N
    return scenario


def _satellite_id(text, source: str, key: str = "satellite.id") -> str:
    if not isinstance(text, str) or not text or not all(
            c.islower() or c.isdigit() or c == "-" for c in text):
        raise ScenarioError(f"{source}: {key} must match [a-z0-9-]+, got {text!r}")
    return text


def fleet(scenario: Scenario, count: int | None = None) -> list[Scenario]:
    """The scenarios of the satellites `scenario` flies (fleet.expand): itself alone unless
    it has a [fleet] table or `count` is given."""
    try:
        return fleets.expand(scenario, count)
    except fleets.FleetError as exc:
        raise ScenarioError(str(exc)) from exc


def shipped() -> list[str]:
    """Names of the scenarios shipped with the package, sorted."""
    return sorted(entry.name.removesuffix(".toml")
                  for entry in resources.files("fdir.scenarios").iterdir()
                  if entry.name.endswith(".toml"))


def resolve(name_or_path: str | Path):
    """The file a scenario argument names: an existing path as given, else the shipped
    scenario of that name (a Traversable); ScenarioError when it is neither."""
    path = Path(name_or_path)
    if path.exists() or len(path.parts) != 1:
        return path
    shipped_file = resources.files("fdir.scenarios") / f"{path.name.removesuffix('.toml')}.toml"
    if shipped_file.is_file():
        return shipped_file
    raise ScenarioError(f"cannot read scenario {name_or_path}: no such file, and no shipped "
                        f"scenario of that name (shipped: {', '.join(shipped())})")


def load(path: str | Path | None) -> Scenario:
    """Read a scenario file, or a shipped scenario by name; None gives the defaults."""
    if path is None:
        return Scenario()
    source = resolve(path)
    try:
        data = tomllib.loads(source.read_text())
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text, as a TOML file must be: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from exc
    return from_dict(data, source=str(path))
