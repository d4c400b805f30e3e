"""A fleet: one scenario expanded into the scenarios of N satellites.

A scenario's `[fleet]` table (or `fdir satellite --fleet N` over any scenario) names how many
satellites fly and how they differ: ids `<prefix>-<index>`, orbits spread evenly in mean
anomaly along the scenario's orbit plane (or one element set each from a TLE file), seeds
`run.seed + index * seed_step`, the scenario's anomalies on every `anomaly_every`-th
satellite, and `[[fleet.satellite]]` tables that give one satellite its own id, seed or
anomalies. Each satellite of a fleet is an ordinary scenario: flown alone it gives the very
numbers it gives in the fleet (tests/test_fleet.py checks it).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sgp4.api import Satrec

from .orbit import Orbit

MAX_SATELLITES = 100_000


class FleetError(ValueError):
    """A fleet that cannot be flown, with the reason."""


@dataclass
class SatelliteOverride:
    """What one satellite of a fleet has of its own ([[fleet.satellite]])."""

    index: int
    satellite_id: str | None = None
    seed: int | None = None
    anomalies: list | None = None


@dataclass
class FleetConfig:
    count: int | None = None
    id_prefix: str | None = None  # default: the scenario's satellite id
    tle_file: Path | None = None
    seed_step: int = 1
    anomaly_every: int = 1
    satellites: list = field(default_factory=list)


def read_tle_file(path: Path) -> list[tuple[str | None, str, str]]:
    """(name or None, line 1, line 2) of each element set of a TLE file (two- or three-line
    sets; blank lines are skipped)."""
    try:
        lines = [line.rstrip() for line in Path(path).read_text().splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise FleetError(f"cannot read TLE file {path}: {exc}") from exc
    sets, i = [], 0
    while i < len(lines):
        name = None
        if not lines[i].startswith("1 "):
            name, i = lines[i].strip(), i + 1
        if i + 1 >= len(lines) or not (lines[i].startswith("1 ") and lines[i + 1].startswith("2 ")):
            raise FleetError(f"{path}: line {i + 1}: expected a TLE's lines 1 and 2 "
                             "(optionally after a name line)")
        sets.append((name, lines[i], lines[i + 1]))
        i += 2
    if not sets:
        raise FleetError(f"{path}: no element sets in it")
    return sets


def _slug(name: str) -> str:
    out = "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-")
    return "-".join(part for part in out.split("-") if part)


def _elements_of(scenario) -> dict:
    """The scenario's orbit as mean elements (a TLE's, when it gives one)."""
    if scenario.tle is None:
        return dict(scenario.elements)
    rec: Satrec = scenario.orbit().satrec
    return {"mean_motion_rev_per_day": rec.no_kozai * 1440.0 / (2.0 * np.pi),
            "inclination_deg": float(np.rad2deg(rec.inclo)),
            "raan_deg": float(np.rad2deg(rec.nodeo)),
            "eccentricity": float(rec.ecco),
            "arg_perigee_deg": float(np.rad2deg(rec.argpo)),
            "mean_anomaly_deg": float(np.rad2deg(rec.mo)),
            "bstar": float(rec.bstar)}


def expand(scenario, count: int | None = None) -> list:
    """The scenarios of the fleet `scenario` describes; `count` (the command line's --fleet)
    overrides [fleet] count. A scenario without [fleet] and no count is a fleet of one:
    itself."""
    config = scenario.fleet or FleetConfig()
    if scenario.fleet is None and count is None:
        return [scenario]
    where = scenario.source
    sets = read_tle_file(config.tle_file) if config.tle_file is not None else None
    n = count if count is not None else config.count
    if n is None:
        n = len(sets) if sets is not None else None
    if n is None:
        raise FleetError(f"{where}: [fleet] needs count or tle_file (or give --fleet N)")
    if not 1 <= n <= MAX_SATELLITES:
        raise FleetError(f"{where}: a fleet has 1 to {MAX_SATELLITES} satellites, not {n}")
    if sets is not None and n > len(sets):
        raise FleetError(f"{where}: {n} satellites but {config.tle_file} holds {len(sets)} "
                         "element sets; give fewer satellites or more sets")
    prefix = config.id_prefix or scenario.satellite_id
    width = max(3, len(str(n - 1)))
    base_elements = _elements_of(scenario) if sets is None else None
    overrides = {o.index: o for o in config.satellites}
    bad = sorted(i for i in overrides if i >= n)
    if bad:
        raise FleetError(f"{where}: [[fleet.satellite]] index {bad[0]} is beyond the fleet's "
                         f"{n} satellites (indices 0 to {n - 1})")
    members = []
    for i in range(n):
        member = copy.copy(scenario)
        member.fleet = None
        member.run = copy.copy(scenario.run)
        member.satellite_id = f"{prefix}-{i:0{width}d}"
        member.run.seed = scenario.run.seed + i * config.seed_step
        every = config.anomaly_every
        member.anomalies = list(scenario.anomalies) if every and i % every == 0 else []
        if sets is not None:
            name, line1, line2 = sets[i]
            if name and _slug(name):
                member.satellite_id = _slug(name)
            member.tle = (line1, line2)
            member.elements = {}
            try:
                member.epoch = Orbit.from_tle(line1, line2).flyable().epoch
            except ValueError as exc:
                raise FleetError(f"{config.tle_file}: element set {i + 1} is not valid: {exc}") \
                    from exc
        else:
            member.tle = None
            member.elements = dict(base_elements)
            mean_anomaly = base_elements.get("mean_anomaly_deg", 0.0) + 360.0 * i / n
            member.elements["mean_anomaly_deg"] = mean_anomaly % 360.0
        override = overrides.get(i)
        if override is not None:
            if override.satellite_id is not None:
                member.satellite_id = override.satellite_id
            if override.seed is not None:
                member.run.seed = override.seed
            if override.anomalies is not None:
                member.anomalies = list(override.anomalies)
        members.append(member)
    ids = [m.satellite_id for m in members]
    if len(set(ids)) != len(ids):
        twice = sorted({x for x in ids if ids.count(x) > 1})[0]
        raise FleetError(f"{where}: satellite id {twice} is given to two satellites of the fleet")
    return members


def parse(table, source: str, satellite_check) -> FleetConfig:
    """The [fleet] table of a scenario file, checked (`satellite_check(id)` refuses a bad
    satellite id with a ScenarioError; anomaly tables are parsed by the caller's rules)."""
    from . import anomalies

    if not isinstance(table, dict):
        raise FleetError(f"{source}: [fleet] must be a table")
    known = {"count", "id_prefix", "tle_file", "seed_step", "anomaly_every", "satellite"}
    unknown = sorted(set(table) - known)
    if unknown:
        raise FleetError(f"{source} [fleet]: unknown key '{unknown[0]}' "
                         f"(known: {', '.join(sorted(known))})")
    config = FleetConfig()
    for key, minimum in (("count", 1), ("seed_step", 0), ("anomaly_every", 0)):
        if key in table:
            value = table[key]
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise FleetError(f"{source}: fleet.{key} must be a whole number >= {minimum}, "
                                 f"got {value!r}")
            setattr(config, key, value)
    if "id_prefix" in table:
        satellite_check(table["id_prefix"], "fleet.id_prefix")
        config.id_prefix = table["id_prefix"]
    if "tle_file" in table:
        if not isinstance(table["tle_file"], str):
            raise FleetError(f"{source}: fleet.tle_file must be a path (a string)")
        path = Path(table["tle_file"])
        if not path.is_absolute() and Path(source).parent.is_dir():
            path = Path(source).parent / path
        config.tle_file = path
    entries = table.get("satellite", [])
    if not isinstance(entries, list):
        raise FleetError(f"{source}: fleet.satellite entries are [[fleet.satellite]] tables")
    for j, entry in enumerate(entries):
        where = f"{source} [[fleet.satellite]] #{j + 1}"
        if not isinstance(entry, dict) or "index" not in entry:
            raise FleetError(f"{where}: needs index (the satellite's place in the fleet, from 0)")
        extra = sorted(set(entry) - {"index", "id", "seed", "anomaly"})
        if extra:
            raise FleetError(f"{where}: unknown key '{extra[0]}' (known: anomaly, id, index, seed)")
        index = entry["index"]
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise FleetError(f"{where}: index must be a whole number >= 0, got {index!r}")
        override = SatelliteOverride(index)
        if "id" in entry:
            satellite_check(entry["id"], "fleet.satellite.id")
            override.satellite_id = entry["id"]
        if "seed" in entry:
            if isinstance(entry["seed"], bool) or not isinstance(entry["seed"], int):
                raise FleetError(f"{where}: seed must be a whole number, got {entry['seed']!r}")
            override.seed = entry["seed"]
        if "anomaly" in entry:
            if not isinstance(entry["anomaly"], list):
                raise FleetError(f"{where}: anomaly must be an array of tables")
            override.anomalies = [anomalies.parse(t, f"{where} anomaly #{k + 1}")
                                  for k, t in enumerate(entry["anomaly"])]
            anomalies.check_unique(override.anomalies, where)
        config.satellites.append(override)
    indices = [o.index for o in config.satellites]
    if len(set(indices)) != len(indices):
        raise FleetError(f"{source}: two [[fleet.satellite]] tables for one index")
    return config

