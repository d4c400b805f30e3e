"""docker/: the compose file parses; every `fdir` command in it and in the Dockerfile is a real
command with real options (checked against the CLI's own argparse parser, option by option,
no abbreviation); the two diagnosis shards split one fleet; the files it mounts exist or are
written by make-secrets.sh, and the Zenoh configs among them load; the compose file's own
router command, run as `fdir router` on a free loopback port, is a real router that the
clients of make-secrets.sh log in to, and that refuses a wrong password."""

from __future__ import annotations

import json
import re
import shlex
import signal
import subprocess
import threading
from pathlib import Path

import pytest
import yaml
import zenoh

from fdir.service import zenoh_io
from fdir.service.cli import build_parser

from cli_helpers import FDIR
from test_shard_processes import listening
from zenoh_helpers import until

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
COMPOSE = yaml.safe_load((DOCKER / "compose.yaml").read_text())
SERVICES = COMPOSE["services"]
IMAGE_SCENARIOS = "/opt/fdir/scenarios/"


def _subcommand(argv: list[str]):
    """The argparse subparser of `fdir argv[1]`."""
    commands = next(a for a in build_parser()._actions if a.dest == "command")
    assert argv[1] in commands.choices, f"fdir has no command {argv[1]!r}"
    return commands.choices[argv[1]]


def _check_fdir_command(argv: list[str]) -> None:
    """`argv` parses with the real CLI, every option spelled out in full."""
    assert argv[0] == "fdir"
    sub = _subcommand(argv)
    for token in argv[2:]:
        if token.startswith("--"):
            name = token.split("=", 1)[0]
            assert name in sub._option_string_actions, f"fdir {argv[1]} has no option {name}"
    try:
        args = build_parser().parse_args(argv[1:])
    except SystemExit as exc:
        raise AssertionError(f"fdir refuses {shlex.join(argv)} (exit {exc.code})") from None
    assert args.command == argv[1]


def _fdir_commands() -> dict[str, list[str]]:
    return {name: service["command"] for name, service in SERVICES.items()
            if isinstance(service.get("command"), list) and service["command"][:1] == ["fdir"]}


def test_the_compose_file_has_the_deployment_s_services():
    assert {"zenoh-router", "satellite", "estimator", "api", "postgres"} <= set(SERVICES)
    assert set(_fdir_commands()) == set(SERVICES) - {"postgres"}
    assert SERVICES["postgres"]["image"].startswith("postgres:")


@pytest.mark.parametrize("name", sorted(_fdir_commands()))
def test_every_command_in_the_compose_file_is_a_real_fdir_command(name):
    argv = _fdir_commands()[name]
    _check_fdir_command(argv)
    for path in argv:
        if path.startswith(IMAGE_SCENARIOS):  # the Dockerfile copies examples/scenarios there
            assert (ROOT / "examples/scenarios" / path.removeprefix(IMAGE_SCENARIOS)).is_file()


def test_the_checker_refuses_what_fdir_would_not_run():
    for argv in (["fdir", "diagnose", "--shard", "3/2"], ["fdir", "diagnose", "--shar", "1/2"],
                 ["fdir", "diagnose", "--no-such-option"]):
        with pytest.raises(AssertionError):
            _check_fdir_command(argv)
    with pytest.raises(AssertionError, match="no command"):
        _check_fdir_command(["fdir", "serve"])


def test_the_diagnosis_shards_cover_one_fleet_once():
    shards = [build_parser().parse_args(argv[1:]).shard for argv in _fdir_commands().values()
              if argv[1] == "diagnose"]
    assert len(shards) == 2
    assert {s.count for s in shards} == {2}
    assert sorted(s.index for s in shards) == [1, 2]


def test_every_fdir_command_in_the_dockerfile_is_real():
    text = (DOCKER / "Dockerfile").read_text().replace("\\\n", " ")
    stages = re.findall(r"^FROM .+$", text, re.M)
    assert len(stages) >= 2, "multi-stage"
    final = text[text.rindex("\nFROM "):]
    user = re.findall(r"^USER (\S+)", final, re.M)
    assert user and user[-1] not in ("root", "0")
    commands = [shlex.split(c) for run in re.findall(r"^RUN (.+)$", final, re.M)
                for c in re.split(r"&&|>/dev/null", run) if c.strip().startswith("fdir ")]
    assert any(argv[1] == "simulate" for argv in commands), "kernels compiled at build time"
    assert final.index("USER ") < final.index("RUN fdir simulate")  # as the user who runs them
    for argv in commands:
        _check_fdir_command(argv)


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("secrets")
    done = subprocess.run(["sh", str(DOCKER / "make-secrets.sh"), str(out / "secrets"),
                           str(out / ".env")], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    again = subprocess.run(["sh", str(DOCKER / "make-secrets.sh"), str(out / "secrets"),
                            str(out / ".env")], capture_output=True, text=True, timeout=30)
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1
    return out


def test_the_files_compose_mounts_exist_or_make_secrets_writes_them(secrets):
    for config in COMPOSE["configs"].values():
        loaded = zenoh.Config.from_file(str(DOCKER / config["file"]))
        assert json.loads(loaded.get_json("mode")) == "router"
    for name, secret in COMPOSE["secrets"].items():
        path = secrets / secret["file"]
        assert path.is_file(), f"make-secrets.sh does not write {secret['file']} ({name})"
        if path.suffix == ".json5":
            assert json.loads(zenoh.Config.from_file(str(path)).get_json("mode")) == "client"
    assert re.fullmatch(r"POSTGRES_PASSWORD=[0-9a-f]{32}\n", (secrets / ".env").read_text())


def _router_argv(secrets: Path, endpoint: str) -> list[str]:
    """The compose file's router command, its container paths mapped onto this checkout and
    the test's secrets, listening on `endpoint`."""
    service = SERVICES["zenoh-router"]
    mounts = {c["target"]: str(DOCKER / COMPOSE["configs"][c["source"]]["file"])
              for c in service["configs"]}
    mounts.update({f"/run/secrets/{name}": str(secrets / COMPOSE["secrets"][name]["file"])
                   for name in service["secrets"]})
    argv = []
    for token in service["command"]:
        for inside, outside in mounts.items():
            token = token.replace(inside, outside)
        argv.append(token)
    return [FDIR, *argv[1:], "--listen", endpoint]


def _client(secrets: Path, user: str, endpoint: str, password: str | None = None):
    config = zenoh_io.config(connect=[endpoint], mode="client",
                             config_file=secrets / "secrets" / f"zenoh-{user}.json5")
    if password is not None:
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(config)


def test_the_compose_router_command_runs_a_router_its_clients_log_in_to(secrets):
    endpoint = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    router = subprocess.Popen(_router_argv(secrets, endpoint), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(router.stdout), daemon=True)
    reader.start()
    try:
        # zenoh.open takes half a second in router mode, and the line follows it
        until(lambda: any("router started" in line for line in lines), 30, "router started")
        assert f"router started: zenoh router, listen {endpoint}" in lines[0]
        with listening(router, endpoint):
            ground = _client(secrets, "diagnose", endpoint)
            space = _client(secrets, "satellite", endpoint)
            try:
                arrived = threading.Event()
                subscriber = ground.declare_subscriber("fdir/@v1/*/sensors",
                                                       lambda sample: arrived.set())
                until(lambda: space.put("fdir/@v1/cubesat-1/sensors", b"{}")
                      or arrived.is_set(), 10, "a put routed between two users")
                subscriber.undeclare()
            finally:
                space.close()
                ground.close()
            with pytest.raises(zenoh.ZError):
                _client(secrets, "diagnose", endpoint, password="not-the-password")
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=15)
        reader.join(timeout=5)
        assert router.returncode == 128 + signal.SIGTERM, lines
    finally:
        if router.poll() is None:
            router.kill()
            router.wait(timeout=5)


def test_a_router_config_that_cannot_be_used_is_one_line_and_exit_2(tmp_path):
    from cli_helpers import fdir, one_line_error

    one_line_error(fdir("router", "--config", tmp_path / "missing.json5"), "missing.json5")
    # the shipped config, but no credentials file where it says
    one_line_error(fdir("router", "--config", DOCKER / "zenoh-router.json5", "--listen",
                        f"tcp/127.0.0.1:{zenoh_io.free_port()}", "--cfg",
                        f'transport/auth/usrpwd/dictionary_file:"{tmp_path / "none.txt"}"'))
    one_line_error(fdir("router", "--cfg", "mode"), "--cfg", "JSON5")


def test_the_api_listens_on_the_host_it_is_given(tmp_path):
    """What the compose file's `--host 0.0.0.0` relies on, shown with another loopback
    address: the API answers there and not on 127.0.0.1."""
    import httpx

    api = subprocess.Popen([FDIR, "api", "--db", tmp_path / "a.db", "--create-db", "--host",
                            "127.0.0.2", "--port", "0", "--log-format", "json"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # the store's migrations log first; the started line says where it listens
        started = next(line for line in map(json.loads, api.stderr)
                       if line["message"].startswith("fdir ") and "url" in line)
        url = started["url"]
        assert url.startswith("http://127.0.0.2:")
        until(lambda: httpx.get(f"{url}/health", timeout=5).status_code in (200, 503), 30,
              "the API answering")
        with pytest.raises(httpx.ConnectError):
            httpx.get(url.replace("127.0.0.2", "127.0.0.1") + "/health", timeout=5)
    finally:
        api.send_signal(signal.SIGTERM)
        try:
            api.wait(timeout=15)
        except subprocess.TimeoutExpired:
            api.kill()
            api.wait(timeout=5)
