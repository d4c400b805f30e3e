"""Recording, replaying and diagnosing a recorded pass, with real processes over Zenoh on
loopback: a recorder killed mid-pass leaves a file holding all but its last second, a file
cut short is read up to the cut with one warning, a file without fdir telemetry is refused in
one line, and a pass replayed into a live diagnosis reaches the verdicts of `--from`."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
from mcap.writer import Writer

from cli_helpers import FDIR, fdir, one_line_error

from fdir import telemetry
from fdir.service import zenoh_io
from fdir.service.mcap_io import read_messages
from fdir.service.passes import PassError, read_pass
from fdir.service.store import AlertStore


@pytest.fixture(scope="module")
def sun_pass(tmp_path_factory) -> Path:
    """A short pass with one sun-reflection alert and its exclusion (6 804 messages)."""
    path = tmp_path_factory.mktemp("pass") / "pass.mcap"
    done = fdir("simulate", "--scenario", "sun_reflection", "--orbits", "0.3", "--out", path,
                timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return path


class _Process:
    """A real `fdir` process, its stderr in a file read as it grows; killed if still running
    at the end of the block."""

    def __init__(self, tmp_path: Path, name: str, *args):
        self.log = tmp_path / f"{name}.stderr"
        with open(self.log, "w") as err:
            self.proc = subprocess.Popen([FDIR, *map(str, args)], stdout=subprocess.PIPE,
                                         stderr=err, text=True)

    def wait_for(self, text: str, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.log.read_text():
            assert self.proc.poll() is None and time.monotonic() < deadline, \
                f"{text!r} not logged: {self.log.read_text()[-2000:]}"
            time.sleep(0.05)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.communicate(timeout=30)


def _summary(done) -> dict:
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout)


def test_a_killed_recorder_keeps_all_it_received_but_its_last_second(tmp_path):
    port = zenoh_io.free_port()
    out = tmp_path / "rec.mcap"
    sent_at = []
    with _Process(tmp_path, "record", "record", "--out", out, "--listen",
                  f"tcp/127.0.0.1:{port}") as recorder:
        recorder.wait_for("record started")
        session = zenoh_io.open_session(connect=[f"tcp/127.0.0.1:{port}"])
        try:
            publisher = session.declare_publisher(telemetry.key("cubesat-1", "sensors"))
            time.sleep(1.0)  # the recorder's subscription reaches this session
            started = time.monotonic()
            while time.monotonic() - started < 5.0:  # 200 messages/s for 5 s
                publisher.put(json.dumps({"n": len(sent_at)}).encode())
                sent_at.append(time.monotonic())
                time.sleep(0.005)
            recorder.proc.send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            recorder.proc.wait(timeout=30)
        finally:
            session.close()
    done = fdir("diagnose", "--from", out)
    summary = _summary(done)
    assert summary["samples"] == 0  # sensors messages only: nothing a diagnosis takes
    warning = done.stderr.strip().splitlines()
    assert len(warning) == 1 and "WARNING" in warning[0] and "truncated" in warning[0]
    read = int(warning[0].split("read ")[1].split()[0])
    # the file holds the first `read` messages sent, every one, in order
    payloads = [json.loads(p)["n"] for _, _, p, _ in read_messages(out)]
    assert payloads == list(range(read)) and 0 < read < len(sent_at)
    lost_s = killed_at - sent_at[read]
    print(f"killed recorder: {len(sent_at) - read} of {len(sent_at)} messages lost, "
          f"those of the last {lost_s:.2f} s")
    assert lost_s < 2.0  # a chunk a second (recorder.CHUNK_S), written as it completes


def test_a_cut_pass_is_diagnosed_and_replayed_up_to_the_cut(sun_pass, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(sun_pass.read_bytes()[:1_200_000])
    done = fdir("diagnose", "--from", cut)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "WARNING" in lines[0] and "cut.mcap is truncated" in lines[0]
    assert "read 4096 messages" in lines[0]  # the first chunk: 1 024 steps of 4 messages
    assert _summary(done)["samples"] == 1024
    # a dataset's reader does not take part of a pass
    with pytest.raises(PassError, match="truncated"):
        read_pass(cut)
    live = _live(tmp_path, cut)
    assert live["samples"] == 1024
    replayed = (tmp_path / "replay.stderr").read_text()
    assert replayed.count("truncated") == 1 and "read 4096 messages" in replayed
    # nothing readable: the one-line refusal of before
    empty = tmp_path / "head.mcap"
    empty.write_bytes(sun_pass.read_bytes()[:100_000])
    for command in (("diagnose", "--from"), ("replay",)):
        assert "not a readable MCAP file" in one_line_error(fdir(*command, empty), "head.mcap")


def test_a_file_without_fdir_telemetry_is_refused_in_one_line(tmp_path):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema(name="s", encoding="jsonschema", data=b"{}")
        for topic in ("/foo", "/bar", "/baz", "/qux"):
            channel = writer.register_channel(topic=topic, message_encoding="json",
                                              schema_id=schema)
            writer.add_message(channel, log_time=1, data=b"{}", publish_time=1)
        writer.finish()
    for command in (("diagnose", "--from"), ("replay",)):
        line = one_line_error(fdir(*command, path), "other.mcap", "no fdir telemetry",
                              "/bar, /baz, /foo and 1 more")
        assert "Invalid Key Expr" not in line


def _live(tmp_path: Path, path: Path, wait_s: float = 4.0) -> dict:
    """`fdir diagnose` listening, `fdir replay --speed max` of `path` into it; its summary,
    and its health snapshot, once the pass ended and `wait_s` (beyond the 3 s gap limit)
    passed."""
    port = zenoh_io.free_port()
    db, summary = tmp_path / "live.db", tmp_path / "live.json"
    db.unlink(missing_ok=True)
    with _Process(tmp_path, "diagnose", "diagnose", "--db", db, "--create-db", "--listen",
                  f"tcp/127.0.0.1:{port}", "--summary-json", summary) as diagnosis:
        diagnosis.wait_for("diagnose started")
        with _Process(tmp_path, "replay", "replay", path, "--speed", "max", "--connect",
                      f"tcp/127.0.0.1:{port}") as replay:
            assert replay.proc.wait(timeout=300) == 0, replay.log.read_text()[-2000:]
        diagnosis.wait_for("ended alive")  # the replay's end of the pass
        time.sleep(wait_s)
        store = AlertStore(db)
        try:  # what /health would say of it now
            health = store.read_health()["diagnose"]["payload"]
        finally:
            store.close()
        diagnosis.proc.send_signal(signal.SIGTERM)
        assert diagnosis.proc.wait(timeout=60) == 143
    return {**json.loads(summary.read_text()), "health": health}


def _verdicts(summary: dict) -> dict:
    return {"samples": summary["samples"], "alerts_opened": summary["alerts_opened"],
            "alerts_closed": summary["alerts_closed"], "commands": summary["commands"],
            "events": [(e["event"], e.get("kind", "sensor"), e["sensor"], e["severity"],
                        e["time"]) for e in summary["events"]]}


def test_a_live_replay_reaches_the_verdicts_of_the_offline_diagnosis(sun_pass, tmp_path):
    offline = _verdicts(_summary(fdir("diagnose", "--from", sun_pass)))
    live = _live(tmp_path, sun_pass)
    assert _verdicts(live) == offline
    assert offline["samples"] == 1701 and offline["alerts_opened"] == 1
    assert offline["commands"] == 1
    log = (tmp_path / "diagnose.stderr").read_text()
    # no telemetry gap after the end; the exclusion stored but not sent to an estimator
    assert "telemetry_gap" not in log and "no_reply" not in log
    assert "not sent (replayed telemetry)" in log
    health = live["health"]
    assert health["status"] == "ok", health["problems"]
    assert [s["pass"] for s in health["satellites"].values()] == ["ended"]
