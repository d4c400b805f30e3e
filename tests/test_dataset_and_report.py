"""Small versions of `fdir dataset` and `fdir report anomalies`."""

import json
import subprocess
import sys
from pathlib import Path

from fdir.service.dataset import plan
from fdir.service.mcap_io import read_messages
from fdir.service.report import REGENERATE, _code, fingerprint

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples" / "scenarios"


def test_plan_spreads_epochs_over_the_year_and_varies_seeds():
    passes = plan(["a.toml", "b.toml"], seeds=3)
    assert [p.seed for p in passes] == [1, 2, 3, 1, 2, 3]
    offsets_days = [p.epoch_offset_s / 86400 for p in passes]
    assert offsets_days[0] == 0 and 300 < offsets_days[-1] < 365.25
    assert len({p.file for p in passes}) == 6


def test_a_dataset_from_a_later_first_seed_shares_no_epoch_with_one_from_seed_1():
    """Held-out passes flown apart (`--first-seed`) must not share a training pass's
    geometry: with i/P of a year alone, pass 0 of every dataset would start at the epoch."""
    training = plan(["a.toml", "b.toml"], seeds=5)
    assert [p.epoch_offset_s for p in training] == \
        [float(round(i / 10 * 365.25 * 86400)) for i in range(10)]  # seed 1: as before
    for first_seed, seeds in ((6, 4), (7, 4), (6, 5), (11, 2)):
        held_out = plan(["a.toml", "b.toml"], seeds=seeds, first_seed=first_seed)
        gaps_days = [abs(a.epoch_offset_s - b.epoch_offset_s) / 86400
                     for a in held_out for b in training]
        assert min(gaps_days) > 0.5, (first_seed, seeds)
        assert all(0 <= p.epoch_offset_s < 365.25 * 86400 for p in held_out)


def test_dataset_writes_one_labelled_mcap_per_pass_and_an_index(tmp_path):
    out = tmp_path / "data"
    done = subprocess.run(
        [sys.executable, "-m", "fdir.service.cli", "dataset", "--scenarios",
         str(EXAMPLES / "reaction_wheel_failure.toml"), str(EXAMPLES / "dropout.toml"),
         "--seeds", "2", "--out", str(out), "--jobs", "2", "--orbits", "0.4", "--quiet"],
        capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    index = json.loads((out / "index.json").read_text())
    assert len(index["passes"]) == 4
    epochs = {p["epoch"] for p in index["passes"]}
    assert len(epochs) == 4
    by_file = {p["file"]: p for p in index["passes"]}
    wheel = by_file["pass-0000.mcap"]
    assert wheel["anomalies"][0]["kind"] == "reaction_wheel_failure"
    # the wheel fails at orbit 1, after this 0.4-orbit pass: never active
    assert wheel["anomalies"][0]["active_fraction"] == 0.0
    dropout = by_file["pass-0002.mcap"]
    assert dropout["anomalies"][0]["active_fraction"] > 0.0
    labelled = 0
    for topic, _, payload, _ in read_messages(out / "pass-0002.mcap"):
        if topic.endswith("/truth"):
            message = json.loads(payload)
            if message["anomalies"]:
                assert message["anomalies"] == [{"kind": "dropout", "affects": ["horizon_sensor"]}]
                labelled += 1
    assert labelled == round(dropout["anomalies"][0]["active_fraction"] * dropout["steps"])


def test_dataset_refuses_a_bad_scenario(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[anomaly]]\nkind = "sunburn"\n')
    done = subprocess.run([sys.executable, "-m", "fdir.service.cli", "dataset", "--scenarios",
                           str(bad), "--out", str(tmp_path / "d"), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "unknown anomaly kind" in done.stderr


def test_anomaly_report_small(tmp_path):
    from fdir.service.report import anomaly_report

    path = anomaly_report(tmp_path, orbits=0.5, quiet=True)
    text = path.read_text()
    results = json.loads((tmp_path / "results.json").read_text())
    assert len(results["rows"]) == 9
    for row in results["rows"]:
        assert (tmp_path / row["png"]).read_bytes()[:4] == b"\x89PNG"
        assert row["title"] in text
    reflection = results["rows"][0]
    assert reflection["kind"] == "sun_reflection"
    assert reflection["with"]["max"] > 10 * reflection["without"]["max"]
    assert results["fingerprint"] == fingerprint()


def test_the_fingerprint_follows_code_and_not_docstrings_or_comments():
    source = '''"""Module."""
SIGMA_DEG = 0.055  # Table 3.2


def noise(x):
    """The noise."""
    return x * SIGMA_DEG
'''
    reworded = source.replace("Module.", "Another module text.").replace(
        "# Table 3.2", "# read as degrees").replace("The noise.", "The noise,\n    on two lines.")
    assert _code(reworded) == _code(source)
    assert "SIGMA_DEG = 0.055" in _code(source) and "Table 3.2" not in _code(source)
    assert _code(source.replace("0.055", "0.056")) != _code(source)
    assert _code(source.replace("return x * SIGMA_DEG", "return x / SIGMA_DEG")) != _code(source)


def test_the_committed_report_is_up_to_date():
    committed = json.loads((ROOT / "docs" / "reports" / "anomalies" / "results.json").read_text())
    assert committed.get("fingerprint") == fingerprint(), (
        "docs/reports/anomalies is stale: the simulator's code, service/report.py or "
        "service/report_notes.md changed since it was generated. Regenerate it from the "
        f"repository's root with `{REGENERATE}` (several minutes) and commit it.")
