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
        ({"kind": "bias", "sensor": "sun_sensor", "bias_deg": float("nan")},
         "bias_deg must be a finite number"),
        ({"kind": "noise", "sensor": "sun_sensor", "noise_factor": float("inf")},
         "noise_factor must be a finite number"),
        ({"kind": "stuck", "sensor": "sun_sensor", "duration_s": float("nan")},
         "duration_s must be a finite number >= 0"),
        ({"kind": "stuck", "sensor": "sun_sensor", "start_s": float("inf")},
         "start_s must be a finite number >= 0"),
        ({"kind": "bias", "sensor": "sun_sensor", "bias_deg": 1.0,
          "axis": [0.0, float("nan"), 1.0]}, "axis must be a non-zero"),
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


# Bad values a new-user trial gave `fdir simulate --scenario`: each refused by name, with the
# value and what is allowed (before, a traceback or a meaningless run with exit 0).
BAD_VALUES = [
    ("[orbit]\neccentricity = 1.5", ["orbit.eccentricity", "1.5", ">= 0 and < 1"]),
    ("[orbit]\nmean_motion_rev_per_day = 0", ["orbit.mean_motion_rev_per_day", "> 0 rev/day"]),
    ("[orbit]\nmean_motion_rev_per_day = 20", ["mean elements", "decayed"]),
    ("[orbit]\ninclination_deg = 400", ["orbit.inclination_deg", "400", "0 to 180 deg"]),
    ("[orbit]\nraan_deg = -10", ["orbit.raan_deg", "-10", "0 to 360 deg"]),
    ('[orbit]\ntle = ["1 junk", "2 junk"]', ["orbit.tle", "not a valid element set", "line 1"]),
    ('[satellite]\ninertia_kg_m2 = "big"', ["satellite.inertia_kg_m2", "'big'", "3 numbers",
                                            "> 0 kg m^2"]),
    ("[satellite]\ninertia_kg_m2 = [0.4, 0.45]", ["satellite.inertia_kg_m2", "[0.4, 0.45]",
                                                  "3 numbers"]),
    ("[satellite]\ninertia_kg_m2 = [-0.4, 0.45, 0.3]", ["satellite.inertia_kg_m2", "-0.4",
                                                        "> 0 kg m^2"]),
    ("[satellite]\ninertia_kg_m2 = [0.1, 0.45, 0.3]", ["satellite.inertia_kg_m2",
                                                       "at most the sum of the other two"]),
    ("[initial]\nwheel_momentum_nms = [0.0, 0.0]", ["initial.wheel_momentum_nms", "3 numbers"]),
    ("[initial]\nwheel_momentum_nms = [5, 0, 0]", ["initial.wheel_momentum_nms", "5.0", "0.18 N m s",
                                                   "satellite.wheel_max_momentum_nms"]),
    ("[satellite]\nwheel_max_momentum_nms = 0.01\n[initial]\nwheel_momentum_nms = [0, 0.02, 0]",
     ["initial.wheel_momentum_nms", "0.01 N m s"]),
    ("[run]\nduration_s = inf", ["run.duration_s", "inf", "finite", "> 0 s"]),
    ("[run]\norbits = nan", ["run.orbits", "nan", "finite"]),
    ("[run]\nstep_s = 0", ["run.step_s", "> 0 s"]),
    ("[satellite]\nmagnetometer_sigma_deg = -1", ["satellite.magnetometer_sigma_deg", "-1", ">= 0 deg"]),
    ("[satellite]\nsun_sensor_sigma_deg = -0.1", ["satellite.sun_sensor_sigma_deg", ">= 0 deg"]),
    ("[satellite]\nsun_sensor_fov_deg = 720", ["satellite.sun_sensor_fov_deg", "720",
                                               "> 0 and <= 360 deg"]),
    ("[satellite]\nhorizon_limb_points = 0", ["satellite.horizon_limb_points", ">= 3"]),
    ("[satellite]\nhorizon_min_points = 500", ["satellite.horizon_min_points", "500",
                                               "satellite.horizon_limb_points (180)"]),
    ("[satellite]\nsun_sensor_boresight = [0, 0, 0]", ["satellite.sun_sensor_boresight",
                                                       "non-zero"]),
    ("[satellite]\nwheel_position_m = [[0, 0], [0, 0, 0], [0, 0, 0]]",
     ["satellite.wheel_position_m", "3 lists of 3 numbers"]),
    ("[satellite]\nsigma_n = 1.5", ["satellite.sigma_n", "0 to 1"]),
    ("[control]\nnatural_frequency_rad_s = -0.05", ["control.natural_frequency_rad_s", "-0.05",
                                                    ">= 0 rad/s"]),
    ("[estimator]\nrate_noise_rad_s = -1", ["estimator.rate_noise_rad_s", ">= 0 rad/s"]),
    ("[estimator]\nsubsteps = 0", ["estimator.substeps", ">= 1"]),
    ("[initial]\nattitude_error_deg = 1e308", ["initial.attitude_error_deg", "1e+308",
                                               "0 to 180 deg"]),
    ("[run]\nseed = inf", ["run.seed", "finite"]),
    ("run = 3", ["[run] must be a table"]),
    ("[fleet]\ncount = 2\n[[fleet.satellite]]\nindex = 5", ["index 5", "2 satellites"]),
    ('[fleet]\ntle_file = "nowhere.tle"', ["cannot read TLE file", "nowhere.tle"]),
    ('[fleet]\ntle_file = "utf16.tle"', ["cannot read TLE file", "utf16.tle", "utf-8"]),
]


@pytest.mark.parametrize("text, words", BAD_VALUES, ids=[t.replace("\n", " ") for t, _ in BAD_VALUES])
def test_a_bad_value_is_refused_naming_the_field_the_value_and_what_is_allowed(tmp_path, text,
                                                                               words):
    path = tmp_path / "bad.toml"
    path.write_text(text + "\n")
    (tmp_path / "utf16.tle").write_bytes("\ufeff".encode("utf-16-le"))
    with pytest.raises(sc.ScenarioError) as refused:
        sc.load(path)
    assert all(word in str(refused.value) for word in words), str(refused.value)


@pytest.mark.parametrize("text, words", [
    ("[orbit]\neccentricity = 1.5", ["orbit.eccentricity", "1.5", ">= 0 and < 1"]),
    ('[orbit]\ntle = ["1 junk", "2 junk"]', ["orbit.tle", "not a valid element set"]),
    ('[satellite]\ninertia_kg_m2 = "big"', ["satellite.inertia_kg_m2", "'big'", "3 numbers"]),
    ("[run]\nduration_s = inf", ["run.duration_s", "finite", "> 0 s"]),
    ("[initial]\nwheel_momentum_nms = [5, 0, 0]", ["initial.wheel_momentum_nms", "0.18 N m s"]),
    ("[fleet]\ncount = 2\n[[fleet.satellite]]\nindex = 5", ["index 5", "2 satellites"]),
    (b'[satellite]\nid = "caf\xe9"\n', ["not UTF-8"]),
], ids=["eccentricity", "tle", "inertia", "duration", "wheel_momentum", "fleet", "latin-1"])
def test_fdir_simulate_refuses_a_bad_scenario_in_one_line(tmp_path, text, words):
    from cli_helpers import fdir, one_line_error

    path = tmp_path / "bad.toml"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text + "\n")
    one_line_error(fdir("simulate", "--scenario", path), path.name, *words)


def test_every_numeric_field_has_a_physical_range_its_default_is_within():
    from dataclasses import fields

    from fdir.simulator.orbit import MeanElements

    def toml(value):
        return [toml(v) for v in value] if isinstance(value, tuple) else value

    s = sc.Scenario()
    tables = {"satellite": s.spacecraft, "run": s.run, "initial": s.initial,
              "estimator": s.estimator, "control": s.control}
    for name, obj in tables.items():
        numeric = {f.name for f in fields(obj) if not isinstance(getattr(obj, f.name), (bool, dict))}
        assert numeric == set(sc.LIMITS[name]), name
        given = {key: toml(getattr(obj, key)) for key in numeric if getattr(obj, key) is not None}
        assert getattr(sc.from_dict({name: given}), "spacecraft" if name == "satellite" else name) == obj
    elements = {f.name for f in fields(MeanElements)} - {"epoch", "satnum"}
    assert elements == set(sc.LIMITS["orbit"])
    sc.from_dict({"orbit": {key: getattr(MeanElements(s.epoch), key) for key in elements}})


@pytest.mark.parametrize("table", [
    {"orbit": {"eccentricity": 0, "inclination_deg": 180, "raan_deg": 360, "bstar": -1e-4}},
    {"satellite": {"horizon_min_points": 180, "horizon_limb_points": 180, "sun_sensor_fov_deg": 360,
                   "inertia_kg_m2": [0.3, 0.3, 0.6], "magnetometer_sigma_deg": 0}},
    {"satellite": {"inertia_kg_m2": [0.02, 0.15, 0.17]}},  # a thin plate, 0.02 + 0.15 rounded
    {"initial": {"wheel_momentum_nms": [0.18, -0.18, 0], "attitude_error_deg": 180}},
    {"run": {"orbits": 0.5, "seed": 0}, "control": {"natural_frequency_rad_s": 0}},
])
def test_values_at_the_edge_of_their_range_are_taken(table):
    sc.from_dict(table)
