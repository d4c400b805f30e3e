"""`fdir simulate` end to end: summary fields, an MCAP file whose every message validates
against the JSON Schema its channel names; the first run's word on compiling; the version,
the help of every option, JSON log lines, what replay says of its subscribers, and the
dataset's warning of anomalies that never struck."""

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import jsonschema
import numpy as np

from fdir.service.cli import COMPILING, build_parser
from fdir.service.mcap_io import McapRecorder, read_messages
from fdir import telemetry
from fdir.service.messages import sample_array, step_messages
from fdir.simulator.spacecraft import SENSORS

SUMMARY_FIELDS = {"steps", "sim_seconds", "wall_seconds", "steps_per_second",
                  "attitude_error_deg", "pointing_error_deg", "compile_seconds"}
FDIR = str(Path(sys.executable).parent / "fdir")
EXAMPLES = Path(__file__).parent.parent / "examples" / "scenarios"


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
    assert summary["steps_per_second"] == summary["steps"] / summary["wall_seconds"]
    assert summary["compile_seconds"] > 0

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


TOY_KERNEL = """
from fdir.simulator._jit import njit


@njit
def toy(x):
    return 2.0 * x
"""
COMPILE_NOTICE = """
import logging, sys
sys.path.insert(0, sys.argv[1])
logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(message)s")
from fdir.service.cli import _compiling
import toy_kernels
with _compiling(logging.getLogger("t"), toy_kernels.toy):
    toy_kernels.toy(1.0)
"""


def test_the_first_run_says_it_compiles_and_a_warm_run_does_not(tmp_path):
    """The notice's mechanism on a small kernel of the same kind (compiling every kernel of
    the simulator from a cold cache takes minutes): in a fresh cache it says it compiles and
    how long that took; the next process loads the kernel and says nothing."""
    (tmp_path / "toy_kernels.py").write_text(TOY_KERNEL)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    logs = []
    for _ in range(2):
        done = subprocess.run([sys.executable, "-c", COMPILE_NOTICE, str(tmp_path)],
                              capture_output=True, text=True, timeout=300, env=env)
        assert done.returncode == 0, done.stderr[-2000:]
        logs.append(done.stderr)
    cold, warm = logs
    assert COMPILING in cold and "kernels compiled in" in cold
    assert cold.index(COMPILING) < cold.index("kernels compiled in")
    assert COMPILING not in warm and "kernels compiled in" not in warm


def test_steps_per_second_leaves_compilation_out():
    done = subprocess.run([FDIR, "simulate", "--duration-s", "300", "--quiet"],
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout)
    assert summary["compile_seconds"] >= 0.0
    assert summary["steps_per_second"] == summary["steps"] / summary["wall_seconds"]


def test_version_is_the_installed_package_version():
    done = subprocess.run([FDIR, "--version"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == f"fdir {version('fdir')}"


def _parsers(parser, name="fdir"):
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, child in action.choices.items():
                yield from _parsers(child, f"{name} {sub}")


def test_every_option_of_every_command_says_what_it_does_and_its_default():
    seen = 0
    for name, parser in _parsers(build_parser()):
        text = parser.format_help()
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                continue
            assert action.help and action.help.strip(), (name, action.dest)
            seen += 1
            shown = action.default not in (None, False, [], argparse.SUPPRESS)
            if shown and action.option_strings:
                assert f"(default: {action.default})" in " ".join(text.split()), (name, action.dest)
    assert seen > 60


def _mcap(path, topics):
    with McapRecorder(path) as recorder:
        for i in range(20):
            for kind in topics:
                recorder.write(telemetry.key("cubesat-1", kind), kind, b"{}", 10**9 + i, i)
    return path


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_replay_into_nothing_warns_naming_the_connect_it_needs_in_json_lines(tmp_path):
    path = _mcap(tmp_path / "pass.mcap", ["sensors", "estimate"])
    done = subprocess.run([FDIR, "replay", path, "--speed", "max", "--delay-s", "0.2",
                           "--log-format", "json"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "40 messages replayed" in done.stdout
    lines = [json.loads(line) for line in done.stderr.splitlines()]
    for line in lines:
        assert {"time", "level", "logger", "message"} <= set(line)
        assert line["time"].endswith("Z") and line["logger"] == "fdir.replay"
    start, warning = lines
    assert start["version"] == version("fdir") and sorted(start["topics"]) == [
        telemetry.key("cubesat-1", "estimate"), telemetry.key("cubesat-1", "sensors")]
    assert warning["level"] == "WARNING" and "no subscriber" in warning["message"]
    assert "--connect tcp/127.0.0.1:" in warning["message"]


def test_replay_into_a_running_diagnose_says_which_topics_have_subscribers(tmp_path):
    path = _mcap(tmp_path / "pass.mcap", ["sensors", "estimate", "actuators"])
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    diagnose = subprocess.Popen([FDIR, "diagnose", "--db", tmp_path / "a.db", "--create-db",
                                 "--listen", endpoint], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while "diagnose started" not in diagnose.stderr.readline():
            assert time.monotonic() < deadline and diagnose.poll() is None
        done = subprocess.run([FDIR, "replay", path, "--speed", "max", "--delay-s", "3",
                               "--connect", endpoint], capture_output=True, text=True,
                              timeout=120)
    finally:
        diagnose.send_signal(2)
        diagnose.wait(timeout=30)
    assert done.returncode == 0, done.stderr
    # diagnose subscribes to sensors and estimates, nobody to the actuators
    assert (f"2 of 3 topics have subscribers: {telemetry.key('cubesat-1', 'estimate')}, "
            f"{telemetry.key('cubesat-1', 'sensors')}") in done.stderr
    assert "no subscriber" not in done.stderr


def test_dataset_warns_of_an_anomaly_that_never_struck_in_a_pass(tmp_path):
    done = subprocess.run(
        [FDIR, "dataset", "--scenarios", EXAMPLES / "reaction_wheel_failure.toml",
         EXAMPLES / "dropout.toml", "--out", tmp_path / "d", "--orbits", "0.4", "--quiet"],
        capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    warnings = [line for line in done.stderr.splitlines() if "never struck" in line]
    index = json.loads((tmp_path / "d" / "index.json").read_text())
    never = [(p["file"], a["kind"]) for p in index["passes"] for a in p["anomalies"]
             if a["active_fraction"] == 0.0]
    # the wheel fails at orbit 1, after the pass; the dropout strikes within it
    assert never == [("pass-0000.mcap", "reaction_wheel_failure")]
    assert len(warnings) == 1
    assert "pass-0000.mcap" in warnings[0] and "reaction_wheel_failure" in warnings[0]
