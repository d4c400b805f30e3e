"""The deployment's Zenoh configs (docker/): they load in zenoh, and a router opened with
docker/zenoh-router.json5 on a free loopback port admits a client of
docker/zenoh-client.json5 with the right user and password, refuses one without credentials
or with a wrong password, and routes the fdir key space but no other key."""

from __future__ import annotations

import json
import threading
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from fdir import telemetry
from fdir.service import zenoh_io

DOCKER = Path(__file__).resolve().parent.parent / "docker"
ROUTER = DOCKER / "zenoh-router.json5"
CLIENT = DOCKER / "zenoh-client.json5"
USERS = {"diagnose": "diagnose-secret", "satellite": "satellite-secret"}


@pytest.mark.parametrize("path", [ROUTER, CLIENT], ids=lambda p: p.name)
def test_the_config_loads_in_zenoh(path):
    config = zenoh.Config.from_file(str(path))
    assert json.loads(config.get_json("mode")) == path.stem.removeprefix("zenoh-")


@contextmanager
def router(tmp_path):
    credentials = tmp_path / "credentials.txt"
    credentials.write_text("".join(f"{user}:{password}\n" for user, password in USERS.items()))
    config = zenoh.Config.from_file(str(ROUTER))
    endpoint = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(credentials)))
    session = zenoh.open(config)
    try:
        yield endpoint
    finally:
        session.close()


def client(endpoint, user=None, password=None) -> zenoh.Session:
    config = zenoh.Config.from_file(str(CLIENT))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if user is None:
        config.insert_json5("transport/auth/usrpwd", "{}")
    else:
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(config)


def test_the_router_refuses_a_client_without_credentials_or_with_a_wrong_password(tmp_path):
    with router(tmp_path) as endpoint:
        with pytest.raises(zenoh.ZError):
            client(endpoint)
        with pytest.raises(zenoh.ZError):
            client(endpoint, "diagnose", "not-the-password")
        with pytest.raises(zenoh.ZError):
            client(endpoint, "intruder", "diagnose-secret")


def test_the_router_routes_the_fdir_key_space_and_nothing_else_between_users(tmp_path):
    with router(tmp_path) as endpoint:
        ground = client(endpoint, "diagnose", USERS["diagnose"])
        space = client(endpoint, "satellite", USERS["satellite"])
        try:
            fdir_keys, other_keys, arrived = [], [], threading.Event()

            def on_fdir(sample):
                fdir_keys.append(str(sample.key_expr))
                arrived.set()

            subscribers = [ground.declare_subscriber("fdir/@v1/**", on_fdir),
                           ground.declare_subscriber("other/**",
                                                     lambda s: other_keys.append(str(s.key_expr)))]
            # the token goes after the subscriptions through the same router: once the other
            # session sees it, they are in place
            token = ground.liveliness().declare_token(
                telemetry.process_liveliness_key("diagnose", telemetry.new_session()))
            seen = threading.Event()
            watcher = space.liveliness().declare_subscriber(
                telemetry.process_liveliness_key("diagnose"), lambda s: seen.set(), history=True)
            assert seen.wait(10.0), "the diagnosis's liveliness token never reached the satellite"
            # one session, one router, one link: the denied key is sent first, so had it been
            # routed it would have arrived before the allowed one
            space.put("other/cubesat-1/sensors", b"{}")
            space.put("fdir/@v1/cubesat-1/sensors", b"{}")
            assert arrived.wait(10.0), "an fdir message between two users was not routed"
            assert fdir_keys == ["fdir/@v1/cubesat-1/sensors"]
            assert other_keys == []
            watcher.undeclare()
            token.undeclare()
            for subscriber in subscribers:
                subscriber.undeclare()
        finally:
            space.close()
            ground.close()


def test_a_process_logs_in_with_its_zenoh_config_file_and_the_options_on_top(tmp_path):
    """What `--zenoh-config FILE` does: the file's credentials, the command line's mode and
    endpoints."""
    good, bad = tmp_path / "good.json5", tmp_path / "bad.json5"
    for path, password in ((good, USERS["diagnose"]), (bad, "not-the-password")):
        path.write_text(json.dumps({"mode": "peer", "transport": {"auth": {"usrpwd": {
            "user": "diagnose", "password": password}}}}))
    with router(tmp_path) as endpoint:
        c = zenoh_io.config(connect=[endpoint], mode="client", config_file=good)
        assert json.loads(c.get_json("mode")) == "client"
        assert json.loads(c.get_json("connect/endpoints")) == [endpoint]
        session = zenoh_io.open_session(connect=[endpoint], mode="client", config_file=good)
        try:
            assert len(list(session.info.routers_zid())) == 1  # logged in to the router
        finally:
            session.close()
        with pytest.raises(zenoh_io.ConfigError, match="cannot open the Zenoh session: Unable "
                                                       "to connect"):
            zenoh_io.open_session(connect=[endpoint], mode="client", config_file=bad)
    with pytest.raises(ValueError, match="cannot load Zenoh config"):
        zenoh_io.config(config_file=tmp_path / "missing.json5")
