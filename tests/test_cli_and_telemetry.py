"""`fdir simulate` end to end: summary fields, an MCAP file whose every message validates
against the JSON Schema its channel names."""

import json
import subprocess
import sys

import jsonschema
import numpy as np

from fdir.service.mcap_io import read_messages
from fdir import telemetry
from fdir.service.messages import sample_array, step_messages
from fdir.simulator.spacecraft import SENSORS

SUMMARY_FIELDS = {"steps", "sim_seconds", "wall_seconds", "steps_per_second",
                  "attitude_error_deg", "pointing_error_deg"}


def test_simulate_writes_summary_and_mcap(tmp_path):
    out = tmp_path / "run.mcap"
    summary_path = tmp_path / "summary.json"
    done = subprocess.run(
        [sys.executable, "-m", "fdir.service.cli", "simulate", "--duration-s", "200", "--seed", "3",
         "--out", str(out), "--summary-json", str(summary_path), "--quiet",
         "--plot", str(tmp_path / "run.png")],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads(summary_path.read_text())
    assert set(summary) == SUMMARY_FIELDS
    assert summary["steps"] == 200 and summary["sim_seconds"] == 200.0
    assert set(summary["attitude_error_deg"]) == {"mean", "p95", "p99", "max", "sunlit", "eclipse"}
    assert set(summary["attitude_error_deg"]["sunlit"]) == {"mean", "p95", "p99", "max"}
    assert set(summary["pointing_error_deg"]) == {"mean", "p95"}

    validators = {telemetry.SCHEMAS[k]["$id"]: jsonschema.Draft202012Validator(telemetry.SCHEMAS[k])
                  for k in telemetry.KINDS}
    topics = {}
    errors = []
    for topic, schema_name, payload, log_ns in read_messages(out):
        topics[topic] = topics.get(topic, 0) + 1
        message = json.loads(payload)
        assert topic.endswith("/" + schema_name.split(".")[1].split("/")[0])
        errors.extend(validators[schema_name].iter_errors(message))
    assert not errors, errors[:3]
    assert topics == {telemetry.key("cubesat-1", k): 200 for k in telemetry.KINDS}


def test_bad_scenario_is_a_clear_error_not_a_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\norbitz = 1\n")
    done = subprocess.run([sys.executable, "-m", "fdir.service.cli", "simulate", "--scenario",
                           str(bad), "--quiet"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "unknown key 'orbitz'" in done.stderr and "Traceback" not in done.stderr


def test_the_wire_names_the_sensors_in_the_kernels_order():
    assert telemetry.SENSORS == SENSORS


def test_encode_refuses_non_finite_numbers_and_keeps_real_nulls():
    assert telemetry.encode({"a": None, "b": "null"}) == b'{"a":null,"b":"null"}'
    for bad in (float("nan"), float("inf")):
        try:
            telemetry.encode({"x": [1.0, bad]})
        except ValueError:
            continue
        raise AssertionError(f"{bad} encoded")


def test_key_expressions():
    assert telemetry.key("cubesat-1", "estimate") == "fdir/@v1/cubesat-1/estimate"
    for bad in ("CubeSat", "a/b", ""):
        try:
            telemetry.key(bad, "sensors")
        except ValueError:
            continue
        raise AssertionError(f"{bad!r} accepted")


def test_messages_reflect_the_records(run_records):
    sim, rec = run_records(orbits=1.0)
    i = 1234
    messages = step_messages(rec, i, "cubesat-1", sim.epoch)
    assert messages["sensors"]["sequence"] == i
    assert np.allclose(messages["estimate"]["quaternion"], rec.x[i, 3:7])
    truth_q = np.array(messages["truth"]["quaternion"])
    error = np.degrees(2 * np.arccos(min(1.0, abs(truth_q @ messages["estimate"]["quaternion"]))))
    assert abs(error - rec.attitude_error_deg()[i]) < 1e-6
    assert np.array_equal(sample_array(messages["sensors"]), rec.sample[i])
    jsonschema.validate(messages["estimate"], telemetry.SCHEMAS["estimate"])
