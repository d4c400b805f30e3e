"""`fdir report experiments` end to end at a tiny size, interrupted and resumed; its text
checked against its numbers; and the degraded oracle in the loop."""

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from cli_helpers import FDIR, fdir, one_line_error
from fdir.service.loop import fly, quiet_services
from fdir.simulator.scenario import load

ROOT = Path(__file__).resolve().parent.parent
SECTIONS = ["features", "recovery", "detection", "isolation", "combined", "run_times",
            "beyond", "claims"]
TINY = ["--orbits", "0.02", "--learned-orbits", "0.02", "--train-orbits", "0.3",
        "--seeds", "1", "--timing-samples", "50", "--jobs", "1", "--quiet"]


def _at(results, pointer):
    value = results
    for part in pointer.lstrip("/").split("/"):
        part = part.replace("~1", "/").replace("~0", "~")
        value = value[int(part)] if isinstance(value, list) else value[part]
    return value


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The tiny report, interrupted once its first runs are cached, then resumed."""
    out = tmp_path_factory.mktemp("experiments") / "report"
    runs = out / "cache" / "runs"
    first = subprocess.Popen([FDIR, "report", "experiments", "--out", str(out), *TINY],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 900
        while time.monotonic() < deadline and first.poll() is None and \
                len(list(runs.glob("*.json"))) < 3:
            time.sleep(0.2)
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    finally:
        first.kill()
    kept = {p: p.stat().st_mtime_ns for p in runs.glob("*.json")}
    done = fdir("report", "experiments", "--out", out, *TINY, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return out, kept


def test_an_interrupted_report_resumes_without_flying_again_what_it_had(report):
    out, kept = report
    assert len(kept) >= 3
    for path, mtime in kept.items():
        assert path.stat().st_mtime_ns == mtime, path
    results = json.loads((out / "results.json").read_text())
    assert list(results) == SECTIONS


def test_every_figure_the_readme_shows_is_written(report):
    out, _ = report
    text = (out / "README.md").read_text()
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    # features 2, recovery 3, detection, isolation, combined 2
    assert len(images) == 9
    assert sorted(images) == sorted(p.name for p in out.glob("*.png"))
    for name in images:
        assert (out / name).stat().st_size > 1000, name


def test_every_sentence_with_a_number_holds_the_numbers_of_results_json(report):
    out, _ = report
    text = (out / "README.md").read_text()
    results = json.loads((out / "results.json").read_text())
    checked = 0
    for section in SECTIONS[:-1]:
        assert results[section]["facts"], section
        for fact in results[section]["facts"]:
            assert f"* {fact['text']}" in text
            for ref in fact["refs"].values():
                value = _at(results, ref["pointer"])
                shown = "n/a" if value is None else format(value, ref["format"])
                assert shown in fact["text"], (shown, fact["text"])
                checked += 1
    assert checked > 50


def test_each_claim_is_our_number_and_its_verdict_follows_from_its_rule(report):
    out, _ = report
    text = (out / "README.md").read_text()
    results = json.loads((out / "results.json").read_text())
    rows = results["claims"]["rows"]
    assert len(rows) >= 15
    for row in rows:
        ours, thesis = _at(results, row["pointer"]), row["thesis"]
        assert ours == row["ours"]
        if ours is None:
            expected = "not measured"
        else:
            rule, tolerance = row["rule"], row["tolerance"]
            holds = {"relative": lambda: abs(ours - thesis) <= tolerance * abs(thesis),
                     "absolute": lambda: abs(ours - thesis) <= tolerance,
                     "at_most": lambda: ours <= thesis, "at_least": lambda: ours >= thesis,
                     "equals": lambda: ours == thesis}[rule]()
            expected = "reproduced" if holds else "differs"
        assert row["verdict"] == expected, row
        line = next(line for line in text.splitlines() if line.startswith(f"| {row['claim']} |"))
        shown = ours if isinstance(ours, str) else \
            "n/a" if ours is None else format(ours, row["format"])
        assert f"| {shown} | {row['verdict']} |" in line


def test_detection_from_the_truth_at_100_percent_raises_no_alert_without_an_anomaly(report):
    out, _ = report
    results = json.loads((out / "results.json").read_text())
    quiet = [rows["1"] for rows in results["isolation"]["rows"].values()
             if rows["1"]["anomalous_fraction"] == 0.0]
    assert quiet, "the tiny reflection pass should hold no reflection"
    for row in quiet:
        assert row["alerts"] == 0 and row["accuracy"] == 1.0


def test_a_bad_option_is_one_line(tmp_path):
    done = fdir("report", "experiments", "--out", tmp_path / "r", "--orbits", "-1")
    one_line_error(done, "--orbits")


def _opened(accuracy):
    """(sensor, whether the bias was active at that step) of every alert opened."""
    scenario = load(ROOT / "examples" / "scenarios" / "bias_early.toml")
    with quiet_services():
        result = fly(scenario, "innovation-chi2", "reset", duration_s=120.0,
                     degraded={"isolation": accuracy, "seed": 3})
    active = result.records.anomaly_active.any(axis=1)
    return [(e["sensor"], bool(active[e["source"]["sequence"]]))
            for e in result.events if e["event"] == "opened"]


def test_isolation_from_the_truth_names_the_biased_sensor_at_100_and_never_at_0_percent():
    right, wrong = _opened(1.0), _opened(0.0)
    # at 100 % an alarm without an affected sensor isolates nothing: no alert outside the bias
    assert right and set(right) == {("sun_sensor", True)}
    during = [sensor for sensor, active in wrong if active]
    assert during and "sun_sensor" not in during


def test_a_run_flown_with_a_bundle_is_not_taken_for_the_run_of_its_retrained_successor(tmp_path):
    from fdir.models.bundle import CARD
    from fdir.service.experiment_runs import key

    bundle = tmp_path / "models" / "rf"
    bundle.mkdir(parents=True)
    case = {"scenario": "panel_dipole.toml", "seed": 7, "orbits": 1.0,
            "detector": str(bundle), "recovery": "reset"}
    (bundle / CARD).write_text('{"version": "1.0.0-aaaa"}\n')
    first = key(case)
    assert key(case) == first
    (bundle / CARD).write_text('{"version": "1.0.0-bbbb"}\n')
    assert key(case) != first
    assert key({**case, "detector": None}) == key({**case, "detector": None})
