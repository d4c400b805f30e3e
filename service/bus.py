"""The small bus the processes are written against, and its in-memory implementation (the
Zenoh one is zenoh_io.ZenohBus).

A bus carries decoded messages (dicts that follow fdir.telemetry's schemas) on key
expressions: `publish` and `subscribe`, `serve` and `request` for the exclusion commands
(a query with one reply), and liveliness tokens. Messages are never changed once published.
Over Zenoh the codec runs at the edge (encode on publish; decode, validate and count what is
dropped on arrival); in memory nothing is encoded, which gives the same numbers, since JSON
carries every float exactly.

The in-memory bus delivers synchronously, in the publisher's thread, depth first: when
`publish` returns, every subscriber has handled the message and everything it published in
turn. That is lock-step by construction, which is what in-process runs need.
"""

from __future__ import annotations

from collections import Counter
from typing import Callable, Protocol

Handler = Callable[[str, dict], None]
Server = Callable[[str, "dict | None", "str | None"], dict]
"""server(key, message, error): the reply to one query; message is None when the payload could
not be decoded, and error then names why (a telemetry.DecodeError reason)."""


def key_matches(expr: str, key: str) -> bool:
    """Zenoh key-expression matching for the forms used here: `*` is one chunk, `**` any
    number of chunks (none included)."""
    return _match(expr.split("/"), key.split("/"))


def _match(pattern: list[str], chunks: list[str]) -> bool:
    if not pattern:
        return not chunks
    head = pattern[0]
    if head == "**":
        return any(_match(pattern[1:], chunks[i:]) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    return (head == "*" or head == chunks[0]) and _match(pattern[1:], chunks[1:])


class Handle(Protocol):
    def close(self) -> None: ...


class Bus(Protocol):
    dropped: Counter  # messages that arrived undecodable, by reason (telemetry.DecodeError)

    def publish(self, key: str, message: dict) -> None: ...

    def wants(self, key: str) -> bool:
        """Might anyone receive a message on `key`? (False only when certainly nobody.)"""

    def prepare(self, keys) -> None:
        """Get ready to publish on `keys` (before a fleet's first step)."""

    def expect(self, keys) -> None:
        """Get ready to receive on `keys`, which a wildcard subscription or a server covers
        (a fleet's satellites as they appear)."""

    @property
    def expected(self) -> set[str]:
        """The keys `expect` was given."""

    def subscribe(self, key_expr: str, handler: Handler,
                  accept: Callable[[str], bool] | None = None) -> Handle:
        """handler(key, message) for every message on a matching key; with `accept`, only
        for the keys it accepts, judged on arrival before the message is decoded (a shard
        skips the other shards' satellites at no cost)."""

    def serve(self, key_expr: str, server: Server) -> Handle: ...

    def request(self, key: str, message: dict, timeout_s: float) -> dict | None:
        """The one reply to a query, or None when nobody answered in time."""

    def declare_alive(self, key: str) -> Handle: ...

    def watch_alive(self, key_expr: str, handler: Callable[[str, bool], None]) -> Handle:
        """handler(key, alive) for every token matching, those alive now included."""

    def close(self) -> None: ...


class _Entry:
    def __init__(self, registry: list, expr: str, target, changed: Callable[[], None]):
        self.registry, self.expr, self.target, self.changed = registry, expr, target, changed
        registry.append(self)
        changed()

    def close(self):
        if self in self.registry:
            self.registry.remove(self)
            self.changed()


class _Token:
    def __init__(self, bus: "InMemoryBus", key: str):
        self.bus, self.key = bus, key
        bus._tokens[key] = bus._tokens.get(key, 0) + 1
        bus._announce(key, True)

    def close(self):
        if self.bus is None:
            return
        bus, self.bus = self.bus, None
        bus._tokens[self.key] -= 1
        if not bus._tokens[self.key]:
            del bus._tokens[self.key]
            bus._announce(self.key, False)


class InMemoryBus:
    """Synchronous, single-threaded delivery in one process."""

    def __init__(self):
        self.dropped: Counter = Counter()
        self._expected: set[str] = set()
        self._subscribers: list[_Entry] = []
        self._servers: list[_Entry] = []
        self._watchers: list[_Entry] = []
        self._tokens: dict[str, int] = {}
        self._routes: dict[str, list] = {}  # key -> the subscribers it reaches

    def _changed(self):
        self._routes.clear()

    def _route(self, key: str) -> list:
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = [e for e in self._subscribers
                                         if key_matches(e.expr, key)]
        return route

    def publish(self, key: str, message: dict) -> None:
        for entry in self._route(key):
            entry.target(key, message)

    def wants(self, key: str) -> bool:
        return bool(self._route(key))

    def prepare(self, keys) -> None:
        pass  # nothing is declared in memory

    def expect(self, keys) -> None:
        self._expected.update(keys)  # nothing to declare in memory; kept for `expected`

    @property
    def expected(self) -> set[str]:
        return set(self._expected)

    def subscribe(self, key_expr: str, handler: Handler,
                  accept: Callable[[str], bool] | None = None) -> _Entry:
        if accept is not None:
            def target(key: str, message: dict):
                if accept(key):
                    handler(key, message)
        else:
            target = handler
        return _Entry(self._subscribers, key_expr, target, self._changed)

    def serve(self, key_expr: str, server: Server) -> _Entry:
        return _Entry(self._servers, key_expr, server, self._changed)

    def request(self, key: str, message: dict, timeout_s: float = 0.0) -> dict | None:
        for entry in self._servers:
            if key_matches(entry.expr, key):
                return entry.target(key, message, None)
        return None

    def declare_alive(self, key: str) -> _Token:
        return _Token(self, key)

    def watch_alive(self, key_expr: str, handler: Callable[[str, bool], None]) -> _Entry:
        entry = _Entry(self._watchers, key_expr, handler, self._changed)
        for key in list(self._tokens):
            if key_matches(key_expr, key):
                handler(key, True)
        return entry

    def _announce(self, key: str, alive: bool):
        for entry in list(self._watchers):
            if key_matches(entry.expr, key):
                entry.target(key, alive)

    def close(self) -> None:
        self._subscribers.clear()
        self._servers.clear()
        self._watchers.clear()
