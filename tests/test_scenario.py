import pytest

from fdir.simulator import scenario as sc


def test_empty_file_is_the_thesis_satellite(tmp_path):
    path = tmp_path / "empty.toml"
    path.write_text("")
    s = sc.load(path)
    assert s.satellite_id == "cubesat-1"
    assert s.spacecraft.inertia_kg_m2 == (0.4, 0.45, 0.3)
    assert s.orbit().period_s == pytest.approx(86400 / 15.2355)
    assert s.duration_s() == pytest.approx(2 * 86400 / 15.2355)


def test_issue_example_keys(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("""
[satellite]
id = "cubesat-7"
[orbit]
epoch = "2026-03-20T00:00:00Z"
mean_motion_rev_per_day = 15.0
inclination_deg = 51.6
raan_deg = 10.0
eccentricity = 0.001
arg_perigee_deg = 20.0
mean_anomaly_deg = 30.0
[run]
duration_s = 100
seed = 4
step_s = 1.0
[initial]
attitude_error_deg = 5.0
""")
    s = sc.load(path)
    assert s.satellite_id == "cubesat-7" and s.run.seed == 4
    assert s.duration_s() == 100.0
    assert s.orbit().satrec.inclo == pytest.approx(0.9005898940290741)
    assert s.initial.attitude_error_deg == 5.0


def test_tle_sets_the_epoch():
    line1 = "1 25544U 98067A   26172.50000000  .00016717  00000-0  10270-3 0  9005"
    line2 = "2 25544  51.6416 247.4627 0006703 130.5360 325.0288 15.72125391563537"
    s = sc.from_dict({"orbit": {"tle": [line1, line2]}})
    assert s.epoch.isoformat().startswith("2026-06-21T12:00:00")


@pytest.mark.parametrize("data, message", [
    ({"satellit": {}}, "unknown table [satellit]"),
    ({"run": {"orbitz": 2}}, "unknown key 'orbitz'"),
    ({"run": {"orbits": "two"}}, "expected a number"),
    ({"run": {"orbits": 1, "duration_s": 5}}, "not both"),
    ({"satellite": {"id": "Bad Id"}}, "[a-z0-9-]+"),
    ({"orbit": {"epoch": "yesterday"}}, "ISO-8601"),
    ({"run": {"substeps": 2.5}}, "whole number"),
    ({"satellite": {"star_tracker_enabled": 1}}, "true or false"),
    ({"satellite": {"disturbances": {"solar_pressure": True}}}, "expected a table of true/false"),
])
def test_bad_scenarios_are_refused_with_the_reason(data, message):
    with pytest.raises(sc.ScenarioError, match=None) as info:
        sc.from_dict(data)
    assert message in str(info.value)


def test_booleans_and_tables_are_taken():
    s = sc.from_dict({"satellite": {"star_tracker_enabled": True,
                                    "disturbances": {"aero": False}},
                      "control": {"natural_frequency_rad_s": 0.1},
                      "estimator": {"rate_noise_rad_s": 1e-5}})
    assert s.spacecraft.star_tracker_enabled is True
    assert s.spacecraft.plant_params().aero_scale == 0.0
    assert s.control.natural_frequency_rad_s == 0.1 and s.estimator.rate_noise_rad_s == 1e-5


def test_every_scenario_key_is_documented():
    from dataclasses import fields
    from pathlib import Path

    doc = (Path(__file__).parent.parent / "docs" / "scenarios.md").read_text()
    s = sc.Scenario()
    names = [f.name for obj in (s.spacecraft, s.run, s.initial, s.estimator, s.control)
             for f in fields(obj)]
    names += ["id", "epoch", "tle", "bstar", "mean_motion_rev_per_day", "raan_deg"]
    missing = [n for n in names if f"`{n}`" not in doc]
    assert not missing, missing


def test_anomaly_tables_are_checked():
    ok = sc.from_dict({"anomaly": [{"kind": "bias", "sensor": "sun_sensor", "bias_deg": 1.0,
                                    "start_orbit": 1}, {"kind": "panel_dipole"}]})
    assert [a.kind for a in ok.anomalies] == ["bias", "panel_dipole"]
    assert ok.anomalies[1].params["max_current_a"] == 2.0
    for bad, message in [
        ({"kind": "sunburn"}, "unknown anomaly kind"),
        ({"kind": "bias", "sensor": "sun_sensor"}, "needs bias_deg"),
        ({"kind": "bias", "bias_deg": 1.0}, "needs sensor"),
        ({"kind": "reaction_wheel_failure"}, "needs wheel"),
        ({"kind": "panel_dipole", "max_current": 1.0}, "takes no key max_current"),
        ({"kind": "stuck", "sensor": "sun_sensor", "start_s": 1, "start_orbit": 1}, "not both"),
        ({"kind": "sun_reflection", "sensor": "sun_sensor"}, "takes no sensor key"),
    ]:
        with pytest.raises(sc.ScenarioError) as info:
            sc.from_dict({"anomaly": [bad]})
        assert message in str(info.value), (bad, str(info.value))
    with pytest.raises(sc.ScenarioError, match="may appear once"):
        sc.from_dict({"anomaly": [{"kind": "sun_reflection"}, {"kind": "sun_reflection"}]})


def test_every_anomaly_key_is_documented():
    from pathlib import Path

    from fdir.simulator import anomalies

    doc = (Path(__file__).parent.parent / "docs" / "scenarios.md").read_text()
    keys = set(anomalies.COMMON) | {k for p in anomalies.PARAMETERS.values() for k in p}
    keys |= set(anomalies.KINDS)
    missing = [k for k in keys if f"`{k}`" not in doc]
    assert not missing, missing


def test_example_scenarios_load():
    from pathlib import Path

    examples = sorted((Path(__file__).parent.parent / "examples" / "scenarios").glob("*.toml"))
    kinds = set()
    for path in examples:
        kinds |= {a.kind for a in sc.load(path).anomalies}
    from fdir.simulator import anomalies

    assert kinds == set(anomalies.KINDS)
