"""Zenoh sessions as the processes open them (peer mode on loopback by default, multicast
scouting off, explicit endpoints; router mode by configuration), the bus over a session, and
the signal handling every process shares."""

from __future__ import annotations

import json
import logging
import queue
import re
import signal
import socket
import threading
from collections import Counter
from typing import Callable

import zenoh

from fdir import telemetry

log = logging.getLogger("fdir.bus")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ConfigError(ValueError):
    """A Zenoh config file that cannot be used."""


def config(listen: list[str] | None = None, connect: list[str] | None = None,
           mode: str = "peer", config_file: str | None = None) -> zenoh.Config:
    """A session's configuration: Zenoh's own config file if given (authentication, TLS,
    access control: docker/zenoh-client.json5), with the mode and endpoints set on top;
    multicast scouting stays off unless the file turns it on."""
    if mode not in ("peer", "router", "client"):
        raise ValueError("mode must be peer, router or client")
    if config_file is None:
        c = zenoh.Config()
        c.insert_json5("scouting/multicast/enabled", "false")
    else:
        try:
            c = zenoh.Config.from_file(str(config_file))
        except (zenoh.ZError, OSError) as exc:
            why = reason(exc)
            raise ConfigError(f"cannot load Zenoh config {config_file}: {why}") from None
    c.insert_json5("mode", json.dumps(mode))
    for option, endpoints in (("listen", listen), ("connect", connect)):
        for endpoint in endpoints or []:
            _check_port(option, endpoint)
        if endpoints or config_file is None:
            try:
                c.insert_json5(f"{option}/endpoints", json.dumps(list(endpoints or [])))
            except zenoh.ZError as exc:
                raise ConfigError(f"--{option} {' '.join(endpoints)}: {reason(exc)}") from None
    return c


_PORTED = ("tcp", "udp", "tls", "quic", "ws")


def _check_port(option: str, endpoint: str):
    """An IP endpoint without a port is refused here: Zenoh takes it, and a peer then retries
    connecting to it forever without a word."""
    protocol, _, address = endpoint.split("#")[0].split("?")[0].partition("/")
    if protocol not in _PORTED:
        return
    port = re.search(r":(\d+)$", address)
    lowest = 0 if option == "listen" else 1
    if port is None or not lowest <= int(port.group(1)) <= 65535:
        free = " (port 0: a free one)" if option == "listen" else ""
        raise ConfigError(f"--{option} {endpoint}: give a port from {lowest} to 65535, as in "
                          f"{protocol}/127.0.0.1:7447{free}")


def reason(exc: Exception) -> str:
    """A Zenoh error's message without the library's wrapping and its source location."""
    text = str(exc).split(" at /")[0]
    match = re.search(r'msg: "(.*?)(?:"|$)', text)
    return match.group(1) if match else text


def open_configured(c: zenoh.Config, listen=None) -> zenoh.Session:
    """zenoh.open, its refusals said in one line that names what to change."""
    try:
        return zenoh.open(c)
    except zenoh.ZError as exc:
        why = reason(exc)
        if "TCP listener" in why or "Address already in use" in why:
            where = " ".join(listen or []) or "the configured endpoints"
            if "Address already in use" in why:
                why = "the address is in use"
            raise ConfigError(f"cannot listen on {where}: {why}; give another --listen (port "
                              "0 picks a free one)") from None
        if "user-password dictionary file" in why:
            try:
                path = json.loads(c.get_json("transport/auth/usrpwd/dictionary_file"))
            except (zenoh.ZError, ValueError):
                path = "the one the config names"
            raise ConfigError(f"cannot read the Zenoh credentials file {path} "
                              f"(transport/auth/usrpwd/dictionary_file): {why}") from None
        raise ConfigError(f"cannot open the Zenoh session: {why}") from None


def open_session(listen=None, connect=None, mode="peer", config_file=None) -> zenoh.Session:
    """A session; a peer given nothing to listen on listens on an ephemeral loopback port,
    so the peers that learn of it through gossip can connect to it directly (peers do not
    relay for one another)."""
    if mode == "peer" and not listen and config_file is None:
        listen = ["tcp/127.0.0.1:0"]
    return open_configured(config(listen, connect, mode, config_file), listen)


def session_from_args(args) -> zenoh.Session:
    """The session a process's command line asks for (add_arguments's options)."""
    return open_session(args.listen, args.connect, args.mode, args.zenoh_config)


def add_arguments(parser):
    parser.add_argument("--listen", action="append", default=[],
                        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", default=[],
                        help="Zenoh endpoint to connect to (repeatable)")
    parser.add_argument("--mode", default="peer", choices=("peer", "router", "client"))
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="Zenoh config file (JSON5) for authentication, TLS and access "
                             "control, e.g. docker/zenoh-client.json5; the options above "
                             "override its mode and endpoints")


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a process can finish cleanly."""
    event = threading.Event()

    def handler(signum, frame):
        event.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return event


class _Closer:
    def __init__(self, close: Callable[[], None]):
        self._close = close

    def close(self):
        if self._close is not None:
            close, self._close = self._close, None
            close()


MAX_PAYLOAD_BYTES = 64 * 1024  # a message of ours is 0.5 to 4 KB
MAX_QUEUED_BYTES = 64 * 1024 * 1024


class ZenohBus:
    """service.bus.Bus over a Zenoh session. Messages are encoded on publish and decoded and
    validated on arrival (what cannot be used is counted in `dropped` by reason and dropped).
    Every subscriber and liveliness handler runs on one dispatcher thread, in arrival order,
    so a process sees its inputs one at a time; a query's server runs on Zenoh's thread and
    must guard what it shares.

    Limits: a payload over `max_payload_bytes` (per kind, `payload_limits` overriding) is
    dropped as `oversize` before it is copied or decoded, and the dispatcher's queue holds at
    most `max_queued_bytes` of payload: what arrives beyond is dropped as `queue_full`, so a
    flood costs bounded memory and is counted."""

    def __init__(self, session: zenoh.Session, max_payload_bytes: int = MAX_PAYLOAD_BYTES,
                 max_queued_bytes: int = MAX_QUEUED_BYTES,
                 payload_limits: dict[str, int] | None = None):
        self.session = session
        self.dropped: Counter = Counter()
        self.max_payload_bytes = max_payload_bytes
        self.max_queued_bytes = max_queued_bytes
        self.payload_limits = dict(payload_limits or {})
        self.queued_bytes = 0
        self._queued_lock = threading.Lock()
        self._publishers: dict = {}
        self._expected: dict = {}
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._handles: list = []
        self._thread = threading.Thread(target=self._dispatch, name="bus", daemon=True)
        self._thread.start()

    def _dispatch(self):
        while not self._stop.is_set():
            try:
                item = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                item()
            except Exception:  # a process never dies of one message
                self.dropped["internal_error"] += 1
                log.exception("handler failed")
            finally:
                self._queue.task_done()

    def idle(self) -> bool:
        """Nothing received is waiting to be handled."""
        return self._queue.unfinished_tasks == 0

    def _decoded(self, key: str, payload: bytes) -> dict | None:
        parsed = telemetry.parse_key(key)
        if parsed is None:
            self.dropped["unknown_key"] += 1
            return None
        try:
            return telemetry.decode(parsed[1], payload)
        except telemetry.DecodeError as exc:
            self.dropped[exc.reason] += 1
            return None

    def publish(self, key: str, message: dict) -> None:
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self._publisher(key)
        publisher.put(telemetry.encode(message))

    def _publisher(self, key: str):
        publisher = self._publishers[key] = self.session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK)
        return publisher

    def prepare(self, keys) -> None:
        """Declare the publishers of `keys` now: a fleet's thousands of keys declared on
        their first messages would hold those messages back by seconds."""
        for key in keys:
            if key not in self._publishers:
                self._publisher(key)

    def expect(self, keys) -> None:
        """Declare `keys` to the network: the router then sends their messages by a numeric
        id that this session routes from a cache. A key that arrives undeclared is matched
        against every key expression the session knows, on every message: with a fleet's
        thousands of publishers declared, that matching took a third of a core in each
        diagnosis shard at 1 000 satellites."""
        for key in keys:
            if key not in self._expected:
                self._expected[key] = self.session.declare_keyexpr(key)

    @property
    def expected(self) -> set[str]:
        return set(self._expected)

    def wants(self, key: str) -> bool:
        return True  # a subscriber anywhere on the network may want it (a recorder, say)

    def _limit(self, key: str) -> int:
        parsed = telemetry.parse_key(key)
        return self.payload_limits.get(parsed[1], self.max_payload_bytes) if parsed \
            else self.max_payload_bytes

    def _admit(self, key: str, size: int) -> bool:
        """Whether a payload of `size` bytes on `key` may be queued (counted if not)."""
        if size > self._limit(key):
            self._refuse("oversize", key, size)
            return False
        with self._queued_lock:
            if self.queued_bytes + size > self.max_queued_bytes:
                full = True
            else:
                full = False
                self.queued_bytes += size
        if full:
            self._refuse("queue_full", key, size)
        return not full

    def _refuse(self, reason: str, key: str, size: int):
        self.dropped[reason] += 1
        if self.dropped[reason] in (1, 10, 100) or self.dropped[reason] % 1000 == 0:
            log.warning("dropped %s message(s) as %s (latest: %d bytes on %s)",
                        self.dropped[reason], reason, size, key)

    def subscribe(self, key_expr: str, handler, accept=None) -> _Closer:
        def deliver(key, payload):
            with self._queued_lock:
                self.queued_bytes -= len(payload)
            message = self._decoded(key, payload)
            if message is not None:
                handler(key, message)

        def on_sample(sample: zenoh.Sample):
            key = str(sample.key_expr)
            if accept is not None and not accept(key):
                return
            if self._admit(key, len(sample.payload)):
                self._queue.put(lambda k=key, p=sample.payload.to_bytes(): deliver(k, p))

        sub = self.session.declare_subscriber(key_expr, on_sample)
        return self._keep(sub.undeclare)

    def serve(self, key_expr: str, server) -> _Closer:
        def on_query(query: zenoh.Query):
            key = str(query.key_expr)
            size = len(query.payload) if query.payload is not None else 0
            parsed = telemetry.parse_key(key)
            if size > self._limit(key):
                self._refuse("oversize", key, size)
                message, error = None, "oversize"
            else:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                try:
                    message, error = telemetry.decode(parsed[1] if parsed else "", payload), None
                except (telemetry.DecodeError, KeyError) as exc:
                    message, error = None, getattr(exc, "reason", "unknown_key")
            try:
                reply = server(key, message, error)
            except Exception:
                log.exception("query server failed")
                return
            query.reply(query.key_expr, telemetry.encode(reply))

        queryable = self.session.declare_queryable(key_expr, on_query)
        return self._keep(queryable.undeclare)

    def request(self, key: str, message: dict, timeout_s: float) -> dict | None:
        try:
            replies = self.session.get(key, payload=telemetry.encode(message), timeout=timeout_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                return telemetry.decode("command/reply", reply.ok.payload.to_bytes())
        except telemetry.DecodeError as exc:
            self.dropped[f"reply_{exc.reason}"] += 1
        except zenoh.ZError as exc:
            log.warning("request on %s failed: %s", key, exc)
        return None

    def declare_alive(self, key: str) -> _Closer:
        token = self.session.liveliness().declare_token(key)
        return self._keep(token.undeclare)

    def watch_alive(self, key_expr: str, handler) -> _Closer:
        def on_sample(sample: zenoh.Sample):
            alive = sample.kind == zenoh.SampleKind.PUT
            self._queue.put(lambda k=str(sample.key_expr): handler(k, alive))

        sub = self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return self._keep(sub.undeclare)

    def _keep(self, undeclare) -> _Closer:
        def close():
            try:
                undeclare()
            except zenoh.ZError:
                pass
        handle = _Closer(close)
        self._handles.append(handle)
        return handle

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for handle in self._handles:
            handle.close()
        for publisher in self._publishers.values():
            try:
                publisher.undeclare()
            except zenoh.ZError:
                pass
        self._publishers.clear()
        for keyexpr in self._expected.values():
            try:
                self.session.undeclare(keyexpr)
            except zenoh.ZError:
                pass
        self._expected.clear()
