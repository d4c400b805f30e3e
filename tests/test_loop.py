"""FDIR in one process (fdir.service.loop): the services over the in-memory bus give the compiled
batch loop's numbers when nothing is diagnosed, the same numbers run after run, the oracle's
recovery, and `fdir simulate --fdir` on the command line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from fdir.service.loop import fly
from fdir.simulator.scenario import from_dict, load
from fdir.simulator.simulation import Simulation

REFLECTION = "examples/scenarios/sun_reflection.toml"


def test_the_services_without_a_diagnosis_fly_the_batch_loop_bit_for_bit():
    scenario = from_dict({"run": {"duration_s": 1500},
                          "anomaly": [{"kind": "bias", "sensor": "sun_sensor", "bias_deg": 3.0,
                                       "start_s": 600}]})
    batch = Simulation(scenario).run()
    result = fly(scenario, detector=None, recovery="reset")
    for name in ("x", "p_diag", "sample", "truth_q", "innovation", "excluded", "wheel_cmd"):
        assert np.array_equal(getattr(result.records, name), getattr(batch, name)), name
    assert result.summary["alerts_opened"] == 0 and result.summary["fdir"]["detector"] is None


@pytest.fixture(scope="module")
def reflection_runs():
    scenario = load(REFLECTION)
    duration = scenario.duration_s(orbits=0.5)
    return {(d, r): fly(load(REFLECTION), d, r, duration_s=duration)
            for d in ("innovation-chi2", "oracle") for r in ("ignore", "reset")}, duration


def test_the_same_scenario_and_seed_give_the_same_numbers(reflection_runs):
    runs, duration = reflection_runs
    again = fly(load(REFLECTION), "innovation-chi2", "reset", duration_s=duration)
    first = runs[("innovation-chi2", "reset")]
    assert np.array_equal(again.records.x, first.records.x)
    key = lambda e: (e["source"]["sequence"], e["sensor"], e["event"], e["statistic"])  # noqa: E731
    assert [key(e) for e in again.events] == [key(e) for e in first.events]
    assert ([(c["source"]["sequence"], c["action"], s) for c, s in again.commands]
            == [(c["source"]["sequence"], c["action"], s) for c, s in first.commands])


def test_detection_on_the_reflected_sample_and_exclusion_at_the_next(reflection_runs):
    runs, _ = reflection_runs
    result = runs[("innovation-chi2", "reset")]
    records = result.records
    struck = int(np.argmax(records.anomaly_active[:, 0]))
    assert records.anomaly_active[struck, 0], "no reflection in this half orbit"
    opened = [e for e in result.events if e["event"] == "opened" and e["sensor"] == "sun_sensor"]
    assert opened[0]["source"]["sequence"] == struck  # the gross rule: that very sample
    assert not records.excluded[struck, 2] and records.excluded[struck + 1, 2]
    commands = [(c["action"], c["sensor"], status) for c, status in result.commands]
    assert commands[0] == ("exclude", "sun_sensor", "ack")


def test_oracle_and_chi2_with_reset_keep_the_reflection_pass_near_nominal(reflection_runs):
    runs, duration = reflection_runs
    nominal = fly(from_dict({"satellite": {"id": "cubesat-refl"}}), None, duration_s=duration)
    free = nominal.summary["attitude_error_deg"]["mean"]
    for detector in ("oracle", "innovation-chi2"):
        mean = runs[(detector, "reset")].summary["attitude_error_deg"]["mean"]
        assert mean < 1.25 * free, (detector, mean, free)
    assert runs[("oracle", "reset")].summary["fdir"]["model_version"].startswith("oracle")


def test_simulate_with_fdir_on_the_command_line(tmp_path):
    out = tmp_path / "summary.json"
    done = subprocess.run([sys.executable, "-m", "fdir.service.cli", "simulate", "--scenario",
                           REFLECTION, "--duration-s", "1200", "--fdir", "innovation-chi2",
                           "--recovery", "reset", "--summary-json", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(out.read_text())
    assert {"alerts_opened", "commands_acked", "fdir"} <= set(summary)
    assert summary["fdir"]["detector"] == "innovation-chi2"
    assert summary["fdir"]["recovery"] == "reset"
    assert summary["alerts_opened"] >= 1 and summary["commands_acked"] >= 1
    assert summary["steps"] == 1200
