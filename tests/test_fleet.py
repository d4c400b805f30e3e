"""Fleets: a scenario's [fleet] table (or --fleet N) expanded into satellites, flown together
in one satellite process and one estimator process, each satellite giving the numbers it gives
flown alone; and a fleet at real time through real processes over a Zenoh router."""

from __future__ import annotations

import importlib.util
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from fdir.service.bus import InMemoryBus
from fdir.service.estimator import EstimatorService
from fdir.service.satellite import SatelliteService
from fdir.simulator.orbit import MeanElements, Orbit
from fdir.simulator.scenario import ScenarioError, fleet, from_dict, load
from fdir.simulator.simulation import Simulation
from fdir.simulator.time import parse_utc

from cli_helpers import fdir, one_line_error

ROOT = Path(__file__).resolve().parent.parent
BIAS = {"kind": "bias", "sensor": "sun_sensor", "bias_deg": 2.0, "start_s": 3, "duration_s": 20}
STUCK = {"kind": "stuck", "sensor": "magnetometer", "start_s": 5, "duration_s": 10}


def _bench():
    spec = importlib.util.spec_from_file_location("bench_fleet", ROOT / "bench" / "fleet.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _five(duration_s: float = 40.0) -> dict:
    """Five satellites: different seeds, the bias on every second one, one with its own seed
    and a stuck magnetometer instead."""
    return {"satellite": {"id": "fl"}, "run": {"seed": 7, "duration_s": duration_s},
            "anomaly": [BIAS],
            "fleet": {"count": 5, "anomaly_every": 2,
                      "satellite": [{"index": 3, "seed": 99, "anomaly": [STUCK]}]}}


def test_a_fleet_table_gives_each_satellite_its_id_orbit_seed_and_anomalies():
    members = fleet(from_dict(_five(), "five.toml"))
    assert [m.satellite_id for m in members] == [f"fl-00{i}" for i in range(5)]
    assert [m.run.seed for m in members] == [7, 8, 9, 99, 11]
    assert [[a.kind for a in m.anomalies] for m in members] == [
        ["bias"], [], ["bias"], ["stuck"], ["bias"]]
    assert [m.elements["mean_anomaly_deg"] for m in members] == [0.0, 72.0, 144.0, 216.0, 288.0]
    # spread along one plane: the same orbit normal, positions 72 deg apart at the epoch
    r, v = zip(*(m.orbit().propagate(*_jd(m.epoch)) for m in members))
    normals = [np.cross(a[0], b[0]) / np.linalg.norm(np.cross(a[0], b[0])) for a, b in zip(r, v)]
    assert max(np.linalg.norm(n - normals[0]) for n in normals) < 1e-3
    angle = np.degrees(np.arccos(np.dot(r[0][0], r[1][0])
                                 / np.linalg.norm(r[0][0]) / np.linalg.norm(r[1][0])))
    assert angle == pytest.approx(72.0, abs=0.5)
    # the command line's count wins over the table's; no [fleet] and no count: one satellite
    assert len(fleet(from_dict(_five(), "five.toml"), 12)) == 12
    alone = from_dict({"satellite": {"id": "solo"}})
    assert fleet(alone) == [alone]
    assert [m.satellite_id for m in fleet(alone, 2)] == ["solo-000", "solo-001"]


def _jd(epoch):
    from fdir.simulator.time import julian_dates
    return julian_dates(epoch, np.array([0.0]))


def test_a_fleet_from_a_tle_file_flies_one_element_set_each(tmp_path):
    epoch = parse_utc("2026-06-21T00:00:00Z")
    sets = [Orbit.from_elements(MeanElements(epoch=epoch, raan_deg=raan, satnum=100 + i)).tle()
            for i, raan in enumerate((10.0, 50.0, 90.0))]
    (tmp_path / "fleet.tle").write_text(
        f"ALPHA ONE\n{sets[0][0]}\n{sets[0][1]}\n\n{sets[1][0]}\n{sets[1][1]}\n"
        f"gamma\n{sets[2][0]}\n{sets[2][1]}\n")
    (tmp_path / "fleet.toml").write_text('[satellite]\nid = "tle"\n[fleet]\ntle_file = "fleet.tle"\n')
    members = fleet(load(tmp_path / "fleet.toml"))
    assert [m.satellite_id for m in members] == ["alpha-one", "tle-001", "gamma"]
    assert [m.tle for m in members] == sets
    assert [round(np.degrees(m.orbit().satrec.nodeo), 6) for m in members] == [10.0, 50.0, 90.0]
    assert all(m.epoch == epoch for m in members)
    with pytest.raises(ScenarioError, match="3 element sets"):
        fleet(load(tmp_path / "fleet.toml"), 4)


@pytest.mark.parametrize("table, words", [
    ({"count": 0}, ["fleet.count", ">= 1"]),
    ({"count": 2, "colour": "red"}, ["unknown key 'colour'"]),
    ({"count": 2, "satellite": [{"index": 5}]}, ["index 5", "2 satellites"]),
    ({"count": 2, "satellite": [{"index": 0, "id": "fl-001"}]}, ["fl-001", "two satellites"]),
    ({"tle_file": "nowhere.tle"}, ["cannot read TLE file", "nowhere.tle"]),
    ({"count": 2, "id_prefix": "Bad_Prefix"}, ["fleet.id_prefix", "[a-z0-9-]+"]),
])
def test_a_bad_fleet_is_refused_with_what_is_wrong(tmp_path, table, words):
    lines = ['[satellite]\nid = "fl"\n[fleet]']
    for key, value in table.items():
        if key != "satellite":
            lines.append(f"{key} = {value!r}".replace("'", '"'))
    for entry in table.get("satellite", []):
        lines.append("[[fleet.satellite]]")
        lines += [f"{k} = {v!r}".replace("'", '"') for k, v in entry.items()]
    path = tmp_path / "bad.toml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ScenarioError) as refused:
        fleet(load(path))
    assert all(word in str(refused.value) for word in words), str(refused.value)


def test_fdir_satellite_refuses_a_bad_fleet_in_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[fleet]\ncount = 2\n[[fleet.satellite]]\nindex = 2\n')
    one_line_error(fdir("estimator", "--scenario", path), "index 2", "2 satellites")


def test_fdir_satellite_refuses_two_scenarios_flying_the_same_ids():
    one_line_error(fdir("satellite", "--scenario", "nominal", "--scenario", "nominal",
                        "--fleet", 2, "--duration-s", 1), "cubesat-1-000", "flown twice")


def test_a_fleet_flown_together_gives_each_satellite_its_numbers_alone():
    """Five satellites stepped together in real time (one thread) by one satellite service
    and one estimator service on an in-memory bus equal, bit for bit, each one flown alone."""
    steps = 40
    members = fleet(from_dict(_five(steps), "five.toml"))
    bus = InMemoryBus()
    flown: dict = {m.satellite_id: [] for m in members}
    estimated: dict = {m.satellite_id: [] for m in members}
    satellite = SatelliteService(bus, members, speed=2000.0, observer=lambda f, k, sample, truth, *_:
                                 flown[f.satellite].append((k, sample.copy(), truth["q"].copy())))
    estimator = EstimatorService(bus, members, observer=lambda sat, k, fsw:
                                 estimated[sat].append((k, fsw.state.x.copy(),
                                                        fsw.state.wheel_cmd.copy())))
    satellite.start()
    satellite.join(timeout=120)
    assert satellite.finished and satellite.events["held_commands"] == 0
    satellite.close()
    estimator.close()
    for member in members:
        alone = Simulation(member).run(steps)
        sat = member.satellite_id
        assert [k for k, *_ in flown[sat]] == list(range(steps))
        assert [k for k, *_ in estimated[sat]] == list(range(steps))
        assert np.array_equal(np.array([s for _, s, _ in flown[sat]]), alone.sample), sat
        assert np.array_equal(np.array([q for *_, q in flown[sat]]), alone.truth_q), sat
        assert np.array_equal(np.array([x for _, x, _ in estimated[sat]]), alone.x), sat
        assert np.array_equal(np.array([w for *_, w in estimated[sat]]), alone.wheel_cmd), sat
    # and the satellites differ from one another (seeds, orbits, anomalies)
    samples = [np.array([s for _, s, _ in flown[m.satellite_id]]) for m in members]
    assert all(not np.array_equal(samples[0], other) for other in samples[1:])


def test_a_small_fleet_through_real_processes_over_a_zenoh_router(tmp_path):
    """fdir satellite, estimator and diagnose as processes, clients of a router: every sample
    of every satellite is estimated and diagnosed, and the satellite with a gross fault (its
    magnetometer's reading turned by 30 deg from 4 s) gets the alert, on that sensor."""
    duration = 12
    scenario = tmp_path / "five.toml"
    scenario.write_text(
        '[satellite]\nid = "zf"\n[run]\nseed = 3\n[fleet]\ncount = 5\n'
        '[[fleet.satellite]]\nindex = 2\n[[fleet.satellite.anomaly]]\nkind = "bias"\n'
        'sensor = "magnetometer"\nbias_deg = 30.0\nstart_s = 4\nduration_s = 100\n')
    summary = _bench().run(5, duration, scenario=str(scenario), workdir=tmp_path / "run",
                           startup_timeout_s=240)
    assert summary["samples_flown"] == 5 * duration
    assert summary["samples_published"] == 5 * duration
    assert summary["samples_decided"] == 5 * duration and summary["lost"] == 0
    assert 0 < summary["latency_ms"]["p50"] <= summary["latency_ms"]["p99"]
    assert set(summary["cpu_percent"]) == {"router", "satellite", "estimator", "diagnose",
                                           "observer"}
    with sqlite3.connect(tmp_path / "run" / "diagnose.db") as db:
        alerts = db.execute("SELECT DISTINCT satellite, sensor FROM alerts").fetchall()
    assert ("zf-002", "magnetometer") in alerts
    assert not [a for a in alerts if a[0] != "zf-002"]


def test_two_hundred_satellites_at_real_time_for_30_s_lose_nothing_within_50_ms(tmp_path):
    """The fleet goal at the test suite's scale: 200 satellites at 1 Hz for 30 s through a
    router and two diagnosis shards (one diagnosis where --shard does not exist yet)."""
    summary = _bench().run(200, 30, shards=2, workdir=tmp_path / "run", startup_timeout_s=240)
    assert summary["samples_published"] == 200 * 30 == summary["samples_flown"]
    assert summary["lost"] == 0
    assert summary["latency_ms"]["p99"] <= 50.0, summary
    assert all(0 < cpu < 100 for cpu in summary["cpu_percent"].values()), summary
