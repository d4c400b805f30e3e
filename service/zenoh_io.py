"""Zenoh sessions as the processes open them: peer mode on loopback by default, multicast
scouting off, explicit endpoints; router mode by configuration. Also the signal handling
every process shares."""

from __future__ import annotations

import json
import signal
import socket
import threading

import zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def config(listen: list[str] | None = None, connect: list[str] | None = None,
           mode: str = "peer") -> zenoh.Config:
    if mode not in ("peer", "router", "client"):
        raise ValueError("mode must be peer, router or client")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    c.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    return c


def open_session(listen=None, connect=None, mode="peer") -> zenoh.Session:
    """A session; a peer given nothing to listen on listens on an ephemeral loopback port,
    so the peers that learn of it through gossip can connect to it directly (peers do not
    relay for one another)."""
    if mode == "peer" and not listen:
        listen = ["tcp/127.0.0.1:0"]
    return zenoh.open(config(listen, connect, mode))


def add_arguments(parser):
    parser.add_argument("--listen", action="append", default=[],
                        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", default=[],
                        help="Zenoh endpoint to connect to (repeatable)")
    parser.add_argument("--mode", default="peer", choices=("peer", "router", "client"))


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a process can finish cleanly."""
    event = threading.Event()

    def handler(signum, frame):
        event.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return event
