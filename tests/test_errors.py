"""Bad input to the real `fdir` command gives one line on stderr and exit 2, never a traceback;
SIGINT and SIGTERM stop a process cleanly with 130 and 143; `fdir demo` takes its whole
process group and its temporary folder with it however it is stopped."""

import json
import os
import signal
import socket
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from cli_helpers import FDIR, fdir, one_line_error

from fdir import telemetry
from fdir.service.mcap_io import McapRecorder, scan

EXAMPLES = Path(__file__).parent.parent / "examples" / "scenarios"


def _valid_mcap(path: Path, messages: int = 200) -> Path:
    payload = b'{"x": "' + b"a" * 300 + b'"}'
    with McapRecorder(path) as recorder:
        for i in range(messages):
            recorder.write(telemetry.key("cubesat-1", "sensors"), "sensors", payload,
                           1_000_000_000 + i, i)
    return path


@pytest.fixture(scope="module")
def bad_mcaps(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mcap")
    whole = _valid_mcap(folder / "whole.mcap").read_bytes()
    files = {"missing": folder / "missing.mcap", "empty": folder / "empty.mcap",
             "truncated": folder / "truncated.mcap", "garbage": folder / "garbage.mcap"}
    files["empty"].write_bytes(b"")
    # cut inside its only chunk: nothing whole is left to read (a file cut after whole
    # chunks reads up to the cut, with a warning: tests/test_record_replay.py)
    files["truncated"].write_bytes(whole[:2500])
    files["garbage"].write_bytes(bytes(range(256)) * 40)
    return files


@pytest.mark.parametrize("kind", ["missing", "empty", "truncated", "garbage"])
@pytest.mark.parametrize("command", [("diagnose", "--from"), ("replay",)])
def test_a_bad_mcap_file_is_one_line(bad_mcaps, kind, command):
    path = bad_mcaps[kind]
    line = one_line_error(fdir(*command, path), path.name)
    # replay checks the file before it opens a session, so it never logs its start
    assert "started" not in line


@pytest.mark.parametrize("problem", ["missing", "toml", "field"])
@pytest.mark.parametrize("command", ["demo", "satellite", "estimator", "simulate"])
def test_a_bad_scenario_is_one_line(tmp_path, command, problem):
    path = tmp_path / f"{problem}.toml"
    expected = {"missing": "cannot read scenario", "toml": "not valid TOML",
                "field": "unknown key 'orbitz'"}[problem]
    if problem == "toml":
        path.write_text("[run\n")
    elif problem == "field":
        path.write_text("[run]\norbitz = 1\n")
    one_line_error(fdir(command, "--scenario", path), expected, path.name)


@pytest.mark.parametrize("args", [
    ("simulate", "--orbits", "-1"), ("simulate", "--duration-s", "0"),
    ("demo", "--orbits", "-0.5"), ("dataset", "--scenarios", "x.toml", "--out", "d",
                                   "--orbits", "0"),
    ("report", "anomalies", "--orbits", "-3"), ("satellite", "--duration-s", "-5"),
    ("satellite", "--orbits", "0"),
], ids=lambda a: " ".join(a))
def test_a_run_length_not_above_zero_is_refused(args):
    one_line_error(fdir(*args), args[-2], "not > 0")


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_a_run_length_that_is_not_finite_is_refused(value):
    one_line_error(fdir("simulate", "--orbits", value), "--orbits", "not a finite number")


def test_an_orbit_that_decays_within_the_run_is_one_line(tmp_path):
    path = tmp_path / "decaying.toml"
    path.write_text("[orbit]\nbstar = 10.0\n")  # drag that brings it down within minutes
    # with the kernel cache cold too: refused before "compiling kernels" is logged
    cold = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    for env in (None, cold):
        one_line_error(fdir("simulate", "--scenario", path, "--orbits", "3", "--quiet", env=env),
                       "SGP4 cannot propagate the orbit", "477 s after its epoch", "decayed")


def test_a_run_whose_records_would_not_fit_in_memory_is_refused_before_it_starts():
    one_line_error(fdir("simulate", "--orbits", "1e9", "--quiet"), "GiB", "available",
                   "shorter run")


def test_a_speed_that_is_not_a_number_names_max(tmp_path):
    one_line_error(fdir("replay", tmp_path / "x.mcap", "--speed", "fast"), "--speed",
                   "'fast' is not a float", "or max")


def test_a_negative_seed_is_refused(tmp_path):
    one_line_error(fdir("simulate", "--seed", "-1"), "--seed", "not >= 0")
    path = tmp_path / "seed.toml"
    path.write_text("[run]\nseed = -4\n")
    one_line_error(fdir("simulate", "--scenario", path), path.name, "run.seed must be >= 0")


@pytest.mark.parametrize("command", [("diagnose",), ("api", "--port", "0"), ("models", "list")])
def test_a_store_file_that_is_not_a_database_is_one_line(tmp_path, command):
    db = tmp_path / "notes.txt"
    db.write_text("these are my notes, not an alert store\n" * 100)
    one_line_error(fdir(*command, "--db", db), db.name, "is not an alert store")
    assert db.read_text().startswith("these are my notes")


@pytest.mark.parametrize("argv, unknown", [(("demo", "--seed", "3"), "--seed 3"),
                                           (("report", "anomalies", "--bogus"), "--bogus")])
def test_an_unknown_option_points_at_its_commands_help(argv, unknown):
    prog = "fdir " + " ".join(argv[:-len(unknown.split())])
    one_line_error(fdir(*argv), f"{prog}: unrecognized arguments: {unknown}",
                   f"(see {prog} --help)")


def test_an_api_address_that_is_not_a_url_is_refused_at_parse_time():
    one_line_error(fdir("models", "list", "--api", "notaurl"), "--api", "notaurl",
                   "http://127.0.0.1:8000")


@pytest.mark.parametrize("option", ["--seeds", "--jobs"])
def test_an_empty_or_idle_dataset_is_refused(tmp_path, option):
    out = tmp_path / "d"
    done = fdir("dataset", "--scenarios", EXAMPLES / "dropout.toml", "--out", out, option, 0)
    one_line_error(done, option, "not > 0")
    assert not out.exists()


def test_a_dataset_replaces_the_one_in_its_folder_and_refuses_any_other_folder(tmp_path):
    out, notes = tmp_path / "d", tmp_path / "notes"

    def dataset(folder, seeds):
        return fdir("dataset", "--scenarios", EXAMPLES / "dropout.toml", "--seeds", seeds,
                    "--orbits", "0.002", "--out", folder, "--quiet")

    assert dataset(out, 2).returncode == 0
    again = dataset(out, 1)
    assert again.returncode == 0 and "replacing the dataset" in again.stderr
    index = json.loads((out / "index.json").read_text())
    # no pass of the first dataset is left outside the new index
    assert sorted(p.name for p in out.glob("*.mcap")) == [e["file"] for e in index["passes"]]
    notes.mkdir()
    (notes / "mine.txt").write_text("keep me")
    one_line_error(dataset(notes, 1), "notes", "not empty and not a dataset")
    assert [p.name for p in notes.iterdir()] == ["mine.txt"]
    # an index that lists other files than passes: refused, nothing removed
    (notes / "index.json").write_text(json.dumps({"format": "fdir-dataset/1", "passes": [
        {"file": "pass-0000.mcap"}, {"file": "mine.txt"}]}))
    (notes / "pass-0000.mcap").write_bytes(b"x")
    one_line_error(dataset(notes, 1), "index.json", "not an index fdir dataset wrote")
    assert sorted(p.name for p in notes.iterdir()) == ["index.json", "mine.txt",
                                                       "pass-0000.mcap"]
    # a bad scenario is refused before the dataset in --out is touched
    before = sorted(p.name for p in out.iterdir())
    one_line_error(fdir("dataset", "--scenarios", "no_such_scenario", "--out", out),
                   "no_such_scenario")
    assert sorted(p.name for p in out.iterdir()) == before


def test_a_dataset_without_scenarios_is_refused(tmp_path):
    one_line_error(fdir("dataset", "--scenarios", "--out", tmp_path / "d"), "--scenarios")


def test_a_scenario_whose_own_run_length_is_negative_is_refused(tmp_path):
    path = tmp_path / "negative.toml"
    path.write_text("[run]\norbits = -1\n")
    one_line_error(fdir("simulate", "--scenario", path), path.name, "run length")


@pytest.mark.parametrize("args", [
    ("simulate", "--out"), ("simulate", "--summary-json"), ("simulate", "--plot"),
    ("diagnose", "--from", "x.mcap", "--summary-json"), ("record", "--out"),
    ("demo", "--record"), ("demo", "--summary-json")], ids=" ".join)
def test_an_output_file_in_a_folder_that_does_not_exist_is_refused_before_the_run(tmp_path,
                                                                                   args):
    missing = tmp_path / "no-such-folder"
    one_line_error(fdir(*args, missing / "out"), args[-1], f"folder {missing} does not exist")


@pytest.mark.parametrize("args", [("simulate", "--out"), ("record", "--out"),
                                  ("demo", "--summary-json")], ids=" ".join)
def test_an_output_file_that_is_a_directory_is_refused_before_the_run(tmp_path, args):
    one_line_error(fdir(*args, tmp_path), args[-1], "is a directory")
    assert list(tmp_path.parent.glob(f"{tmp_path.name}.part")) == []


def test_simulate_says_it_replaces_an_archive(tmp_path):
    out = tmp_path / "pass.mcap"
    out.write_bytes(b"an older pass")
    done = fdir("simulate", "--duration-s", "3", "--out", out, "--quiet")
    assert done.returncode == 0, done.stderr
    assert f"replacing {out} once the run is whole" in done.stderr
    assert out.read_bytes().startswith(b"\x89MCAP")


def test_record_refuses_to_replace_a_recording(tmp_path):
    kept = tmp_path / "pass.mcap"
    kept.write_bytes(b"a recording")
    one_line_error(fdir("record", "--out", kept), "pass.mcap exists", "does not replace")
    assert kept.read_bytes() == b"a recording"


def test_a_plot_file_matplotlib_cannot_write_is_refused_before_the_run(tmp_path):
    one_line_error(fdir("simulate", "--duration-s", "5", "--plot", tmp_path / "x.txt"),
                   "--plot", "x.txt", ".png")
    assert not (tmp_path / "x.txt").exists()


@pytest.mark.parametrize("args, needs", [
    (("simulate", "--duration-s", "5"), "--fdir"),
    (("dataset", "--scenarios", "nominal", "--out", "d"), "--fdir oracle"),
    (("evaluate", "--model", "m", "--dataset", "d"), "--closed-loop")],
    ids=["simulate", "dataset", "evaluate"])
def test_a_recovery_without_fdir_in_the_loop_is_refused(tmp_path, args, needs):
    one_line_error(fdir(*args, "--recovery", "reset", cwd=tmp_path), "--recovery reset",
                   f"applies with {needs} only")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("port", ["99999", "-1", "http"])
def test_a_port_out_of_range_is_refused_at_parse_time(port):
    one_line_error(fdir("api", f"--port={port}"), "--port", port)


@contextmanager
def _taken_port():
    """A loopback port that a listening socket holds for the block."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        yield taken.getsockname()[1]


def test_a_port_in_use_is_one_line(tmp_path):
    db = tmp_path / "a.db"
    db.touch()
    with _taken_port() as port:
        one_line_error(fdir("api", "--db", db, "--port", port), f"127.0.0.1:{port}",
                        "--port")


@pytest.mark.parametrize("command", [("diagnose",), ("api", "--port", "0")])
def test_a_store_that_does_not_exist_is_refused_unless_created(tmp_path, command):
    db = tmp_path / "typo.db"
    one_line_error(fdir(*command, "--db", db), db.name, "--create-db")
    assert not db.exists()


@pytest.mark.parametrize("where", ["no folder", "a folder"])
@pytest.mark.parametrize("command", [("diagnose",), ("api", "--port", "0"), ("models", "list")])
def test_a_store_that_cannot_be_created_there_is_one_line(tmp_path, command, where):
    db = tmp_path / "missing" / "a.db" if where == "no folder" else tmp_path
    words = ["folder", "does not exist"] if where == "no folder" else ["is a directory"]
    one_line_error(fdir(*command, "--db", db, "--create-db"), db, *words)
    assert not (tmp_path / "missing").exists()


@pytest.mark.parametrize("problem", ["malformed", "not a host", "no database", "unreachable"])
@pytest.mark.parametrize("command", [("diagnose",), ("api", "--port", "0"), ("models", "list")])
def test_a_postgresql_store_that_cannot_be_used_is_one_line(command, problem):
    port = _free_port()  # nothing listens there
    url = {"malformed": "postgresql://fdir:hunter2@127.0.0.1:port/alerts",
           "not a host": "postgresql://fdir:hunter2@[bad/alerts",
           "no database": f"postgresql://fdir:hunter2@127.0.0.1:{port}",
           "unreachable": f"postgresql://fdir:hunter2@127.0.0.1:{port}/alerts"}[problem]
    words = ["cannot connect to the PostgreSQL store", f"127.0.0.1:{port}/alerts"] \
        if problem == "unreachable" else ["postgresql://user@host:port/dbname"]
    line = one_line_error(fdir(*command, "--db", url), *words)
    assert "hunter2" not in line


@pytest.mark.parametrize("command", [("diagnose",), ("api", "--port", "0"), ("models", "list")])
def test_a_postgresql_database_without_the_store_is_refused_unless_created(postgres, command):
    url = postgres.new_database()
    one_line_error(fdir(*command, "--db", url), url.rsplit("/", 1)[1], "--create-db")


@pytest.mark.parametrize("problem", ["missing", "json5"])
@pytest.mark.parametrize("command", [("satellite",), ("diagnose", "--create-db")])
def test_a_zenoh_config_file_that_cannot_be_used_is_refused(tmp_path, command, problem):
    config = tmp_path / "client.json5"
    if problem == "json5":
        config.write_text("{ mode: ")
    one_line_error(fdir(*command, "--db", tmp_path / "a.db", "--zenoh-config", config)
                    if command[0] == "diagnose" else fdir(*command, "--zenoh-config", config),
                    "cannot load Zenoh config", config.name)


class _Process:
    """A real `fdir` process whose stderr lines are collected as they come."""

    def __init__(self, *args, env=None):
        self.proc = subprocess.Popen([FDIR, *map(str, args)], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        # tqdm redraws its bar with carriage returns: each redraw counts as a line
        for line in self.proc.stderr:
            self.lines.extend(part for part in line.split("\r") if part.strip())

    def wait_for(self, text: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if text in line:
                    return line
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{text!r} not on stderr within {timeout_s:g} s: "
                             f"{''.join(self.lines)[-2000:]}")

    def stop(self, signum: int, timeout_s: float = 30.0) -> int:
        self.proc.send_signal(signum)
        code = self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=5)
        return code

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


SIGNALS = [(signal.SIGINT, 130), (signal.SIGTERM, 143)]


@pytest.mark.parametrize("signum,code", SIGNALS)
def test_simulate_stops_cleanly_on_a_signal(signum, code):
    run = _Process("simulate", "--orbits", "50")
    try:
        run.wait_for("simulate:", 300)  # its progress bar: the run is under way
        assert run.stop(signum) == code
    finally:
        run.kill()
    assert "Traceback" not in "".join(run.lines) and "KeyboardInterrupt" not in "".join(run.lines)


@pytest.mark.parametrize("signum,code", SIGNALS)
@pytest.mark.parametrize("command", [
    ("diagnose", "--db", "{tmp}/alerts.db", "--create-db"),
    ("estimator",),
    # lock-step, it waits for an estimator that never comes when the signal arrives
    ("satellite", "--duration-s", "100"),
    ("record", "--out", "{tmp}/pass.mcap"),
], ids=lambda c: c[0] if isinstance(c, tuple) else None)
def test_a_service_stops_cleanly_on_a_signal(tmp_path, command, signum, code):
    args = [a.format(tmp=tmp_path) for a in command]
    run = _Process(*args, "--listen", f"tcp/127.0.0.1:{_free_port()}")
    try:
        # logged once its subscriptions are declared and its signal handling is in place
        run.wait_for(f"{command[0]} started", 180)
        assert run.stop(signum) == code
    finally:
        run.kill()
    assert "Traceback" not in "".join(run.lines)
    if command[0] == "diagnose":
        assert (tmp_path / "alerts.db").exists()
    if command[0] == "record":
        # finished: the summary and footer written, the file ends with MCAP's magic
        assert (tmp_path / "pass.mcap").read_bytes().endswith(b"\x89MCAP0\r\n")
        assert scan(tmp_path / "pass.mcap") == {}
        assert any("nothing arrived" in line for line in run.lines)


@pytest.mark.parametrize("signum,code", SIGNALS)
def test_api_prints_its_url_serves_and_stops_cleanly_on_a_signal(tmp_path, signum, code):
    db = tmp_path / "alerts.db"
    run = _Process("api", "--db", db, "--create-db", "--port", "0", "--log-format", "json")
    try:
        start = json.loads(run.wait_for("api started", 120))
        assert start["url"].startswith("http://127.0.0.1:") and start["url"] in start["message"]
        assert start["version"] and start["logger"] == "fdir.api"
        health = httpx.get(f"{start['url']}/health", timeout=10)
        # it serves, and says the truth: no diagnosis has reported to this store
        assert health.status_code == 503
        assert any("diagnos" in p for p in health.json()["problems"])
        assert run.stop(signum) == code
    finally:
        run.kill()
    assert "Traceback" not in "".join(run.lines)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _alive(pid: int) -> bool:
    """A process that runs (a zombie, dead but not yet reaped, does not count)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


@pytest.mark.parametrize("signum,code", SIGNALS)
def test_a_signal_to_the_demo_stops_every_child_and_removes_its_folder(tmp_path, signum, code):
    temp = tmp_path / "tmp"
    temp.mkdir()
    # at 50 times real time the live loop lasts about 30 s, long enough to be interrupted
    demo = _Process("demo", "--orbits", "0.3", "--speed", "50", "--quiet", "--log-format",
                    "json", env={**os.environ, "TMPDIR": str(temp)})
    pids = []
    try:
        work = Path(json.loads(demo.wait_for("work folder", 120))["workdir"])
        assert work.parent == temp and work.name.startswith("fdir-demo-")
        satellite = json.loads(demo.wait_for("started satellite", 60))
        pids = [json.loads(line)["pid"] for line in demo.lines if '"child"' in line]
        assert len(pids) == 4
        # every child has said it started, so each is past its imports and on the bus
        log = work / "processes.log"
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            started = {json.loads(line)["logger"] for line in log.read_text().splitlines()
                       if line.startswith("{") and " started: " in line}
            if started >= {"fdir.satellite", "fdir.estimator", "fdir.diagnose", "fdir.api"}:
                break
            time.sleep(0.1)
        else:
            raise AssertionError(f"children not all started: {log.read_text()[-2000:]}")
        assert all(_alive(pid) for pid in pids)
        assert demo.stop(signum, timeout_s=60) == code
        left = [pid for pid in pids if _alive(pid)]
    finally:
        demo.kill()
        for pid in pids:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    assert satellite["pid"] in pids
    assert left == []
    assert not work.exists()
    assert list(temp.iterdir()) == []
    assert "Traceback" not in "".join(demo.lines)


def _demo_to_its_end(tmp_path, *args):
    """A demo run to its end with its temporary folder under tmp_path: (exit code, stderr
    lines, children's pids), once every child is checked to be gone, and the folder too."""
    temp = tmp_path / "tmp"
    temp.mkdir()
    demo = _Process("demo", "--quiet", "--log-format", "json", *args,
                    env={**os.environ, "TMPDIR": str(temp)})
    try:
        code = demo.proc.wait(timeout=600)
        demo._reader.join(timeout=5)
    finally:
        demo.kill()
    pids = [json.loads(line)["pid"] for line in demo.lines if '"child"' in line]
    assert len(pids) == 4
    assert [pid for pid in pids if _alive(pid)] == []
    assert list(temp.iterdir()) == []
    assert "Traceback" not in "".join(demo.lines)
    return code, [line.strip() for line in demo.lines if not line.startswith("{")]


def test_an_error_after_the_live_loop_still_stops_every_child_and_removes_the_folder(tmp_path):
    # a summary file that opens and cannot be written (a directory is refused at parse time)
    summary = "/dev/full"
    code, errors = _demo_to_its_end(tmp_path, "--orbits", "0.1", "--summary-json", summary)
    # stdout has the figures; stderr nothing but the log lines and the one error
    assert code == 2 and len(errors) == 1 and errors[0].endswith(
        f"cannot write the summary to {summary}: No space left on device"), errors


def test_a_child_that_stops_during_the_live_loop_ends_the_demo_in_one_line(tmp_path):
    """The estimator is killed once the satellite flies: the demo stops the others, removes
    its folder and says which child stopped, in one line."""
    temp = tmp_path / "tmp"
    temp.mkdir()
    demo = _Process("demo", "--quiet", "--log-format", "json", "--orbits", "0.3", "--speed",
                    "5", env={**os.environ, "TMPDIR": str(temp)})
    try:
        children = {}
        deadline = time.monotonic() + 240
        while "satellite" not in children and time.monotonic() < deadline:
            children = {json.loads(line)["child"]: json.loads(line)["pid"]
                        for line in list(demo.lines) if '"child"' in line}
            time.sleep(0.1)
        assert "satellite" in children, "".join(demo.lines)[-2000:]
        os.kill(children["estimator"], signal.SIGKILL)
        code = demo.proc.wait(timeout=120)
        demo._reader.join(timeout=5)
    finally:
        demo.kill()
    assert [pid for pid in children.values() if _alive(pid)] == []
    assert list(temp.iterdir()) == []
    assert "Traceback" not in "".join(demo.lines)
    errors = [line.strip() for line in demo.lines if not line.startswith("{")]
    assert code == 1 and len(errors) == 1, errors
    assert errors[0].startswith("fdir demo: the estimator process stopped (exit -9)"), errors


def test_a_busy_demo_port_is_one_line_before_any_process_starts(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        work = tmp_path / "work"
        done = fdir("demo", "--port", port, "--orbits", "0.01", "--quiet", "--workdir", work)
    one_line_error(done, f"127.0.0.1:{port}", "--port")
    assert not work.exists()  # refused before the work folder, or any process, was made


def test_a_demo_keeps_the_store_an_earlier_run_left_in_its_workdir(tmp_path):
    from fdir.service.store import AlertStore

    work = tmp_path / "work"
    work.mkdir()
    earlier = AlertStore(work / "alerts.db")
    earlier.set_counters({"samples": 4321})
    earlier.close()
    done = fdir("demo", "--orbits", "0.01", "--quiet", "--workdir", work, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    kept = list(work.glob("alerts-*.db"))
    assert len(kept) == 1, sorted(p.name for p in work.iterdir())
    assert "kept as " + kept[0].name in done.stderr
    stores = [AlertStore(kept[0], create=False), AlertStore(work / "alerts.db", create=False)]
    counters = [store.counters() for store in stores]
    for store in stores:
        store.close()
    assert counters[0] == {"samples": 4321} and counters[1]["samples"] != 4321


def test_a_bad_or_busy_zenoh_endpoint_is_one_plain_line(tmp_path):
    """Zenoh's refusals come without its Rust wrapping or source paths, and say what to give."""
    db = tmp_path / "alerts.db"
    line = one_line_error(fdir("diagnose", "--listen", "bogus-endpoint", "--db", db,
                               "--create-db"), "--listen bogus-endpoint", "<protocol>/<address>")
    assert "Json5Err" not in line and ".cargo" not in line
    assert not db.exists()  # refused before --create-db made the store
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        line = one_line_error(fdir("diagnose", "--listen", endpoint, "--db", db, "--create-db"),
                              f"cannot listen on {endpoint}", "in use", "--listen")
    assert ".cargo" not in line
    # an IP endpoint without a port: a peer would retry it forever without a word
    one_line_error(fdir("estimator", "--connect", "tcp/127.0.0.1"),
                   "--connect tcp/127.0.0.1", "give a port", "tcp/127.0.0.1:7447")
    one_line_error(fdir("router", "--listen", "tcp/[::1]:70000"),
                   "--listen tcp/[::1]:70000", "port from 0 to 65535", "port 0")
    one_line_error(fdir("estimator", "--connect", "tcp/127.0.0.1:0"),
                   "--connect tcp/127.0.0.1:0", "port from 1 to 65535")
