"""Scenario files (TOML). Every key is optional; an empty file is the thesis satellite on the
thesis orbit. docs/scenarios.md documents every key. Unknown tables or keys are refused with
a message naming them, so a typo never silently falls back to a default.

A scenario is named by a path or, for the scenarios shipped with the package
(examples/scenarios/, installed as the package data of `fdir.scenarios`), by its name:
`sun_reflection` or `sun_reflection.toml`. A file that exists wins over a shipped name.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from datetime import datetime
from importlib import resources
from pathlib import Path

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
        if self.tle is not None:
            return Orbit.from_tle(*self.tle)
        return Orbit.from_elements(MeanElements(epoch=self.epoch, **self.elements))

    def duration_s(self, orbits: float | None = None, duration_s: float | None = None) -> float:
        """Run length: explicit arguments first, then [run] duration_s or orbits, else 2 orbits."""
        if duration_s is not None:
            return float(duration_s)
        if orbits is not None:
            return float(orbits) * self.orbit().period_s
        if self.run.duration_s is not None:
            return float(self.run.duration_s)
        return float(self.run.orbits if self.run.orbits is not None else 2.0) * self.orbit().period_s


_ORBIT_ELEMENT_KEYS = {
    "mean_motion_rev_per_day", "inclination_deg", "raan_deg", "eccentricity",
    "arg_perigee_deg", "mean_anomaly_deg", "bstar",
}


def _fill(target, table: dict, where: str):
    known = {f.name: f for f in fields(target)}
    for key, value in table.items():
        if key not in known:
            raise ScenarioError(f"{where}: unknown key '{key}' (known: {', '.join(sorted(known))})")
        current = getattr(target, key)
        if isinstance(current, tuple) and isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        elif isinstance(current, dict):
            if not isinstance(value, dict) or not set(value) <= set(current) or not all(
                    isinstance(v, bool) for v in value.values()):
                raise ScenarioError(f"{where}.{key}: expected a table of true/false with keys "
                                    f"from {', '.join(sorted(current))}, got {value!r}")
            value = {**current, **value}
        elif isinstance(current, bool):
            if not isinstance(value, bool):
                raise ScenarioError(f"{where}.{key}: expected true or false, got {value!r}")
        elif current is None or isinstance(current, (int, float)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ScenarioError(f"{where}.{key}: expected a number, got {value!r}")
            if isinstance(current, int) and not isinstance(current, bool):
                if float(value) != int(value):
                    raise ScenarioError(f"{where}.{key}: expected a whole number, got {value!r}")
                value = int(value)
            elif isinstance(current, float):
                value = float(value)
        setattr(target, key, value)


def from_dict(data: dict, source: str = "<dict>") -> Scenario:
    scenario = Scenario(source=source)
    allowed = {"satellite", "orbit", "run", "initial", "estimator", "control", "anomaly", "fleet"}
    for table in data:
        if table not in allowed:
            raise ScenarioError(f"{source}: unknown table [{table}] (known: {', '.join(sorted(allowed))})")
    satellite = dict(data.get("satellite", {}))
    if "id" in satellite:
        scenario.satellite_id = _satellite_id(satellite.pop("id"), source)
    _fill(scenario.spacecraft, satellite, f"{source} [satellite]")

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
        try:
            scenario.epoch = scenario.orbit().epoch
        except ValueError as exc:
            raise ScenarioError(f"{source}: orbit.tle is not a valid element set: {exc}") from exc
    for key, value in orbit.items():
        if key not in _ORBIT_ELEMENT_KEYS:
            raise ScenarioError(f"{source} [orbit]: unknown key '{key}'")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{source}: orbit.{key}: expected a number, got {value!r}")
        scenario.elements[key] = float(value)

    _fill(scenario.run, data.get("run", {}), f"{source} [run]")
    if scenario.run.orbits is not None and scenario.run.duration_s is not None:
        raise ScenarioError(f"{source}: give run.orbits or run.duration_s, not both")
    if scenario.run.step_s <= 0 or scenario.run.substeps < 1:
        raise ScenarioError(f"{source}: run.step_s must be > 0 and run.substeps >= 1")
    if scenario.run.seed < 0:
        raise ScenarioError(f"{source}: run.seed must be >= 0 (the noise generator's seed), "
                            f"got {scenario.run.seed}")
    _fill(scenario.initial, data.get("initial", {}), f"{source} [initial]")
    _fill(scenario.estimator, data.get("estimator", {}), f"{source} [estimator]")
    _fill(scenario.control, data.get("control", {}), f"{source} [control]")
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
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from exc
    return from_dict(data, source=str(path))
