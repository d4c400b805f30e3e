"""Zenoh sessions for the tests: a router on a free loopback port and client sessions of it
(all traffic through one routing table, as `fdir demo` runs), and waiting on a condition."""

from __future__ import annotations

import time
from contextlib import contextmanager

from fdir.service import zenoh_io


@contextmanager
def buses(n: int):
    """A router and n client buses (zenoh_io.ZenohBus); everything closed afterwards."""
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    router = zenoh_io.open_session(listen=[hub], mode="router")
    sessions = [zenoh_io.open_session(connect=[hub], mode="client") for _ in range(n)]
    made = [zenoh_io.ZenohBus(s) for s in sessions]
    try:
        yield made
    finally:
        for bus in made:
            bus.close()
        for s in sessions + [router]:
            s.close()


def until(predicate, timeout_s: float = 10.0, what: str = "condition") -> None:
    """Poll until predicate() is true; AssertionError naming `what` after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout_s:g} s")
        time.sleep(0.02)


def wait_alive(bus, key_expr: str, timeout_s: float = 10.0) -> None:
    """Until a liveliness token matching key_expr is seen on `bus` (a process declares its
    token after its subscriptions and queryables, so through a router they are in place)."""
    seen = []
    handle = bus.watch_alive(key_expr, lambda key, alive: seen.append(alive))
    try:
        until(lambda: any(seen), timeout_s, f"{key_expr} alive")
    finally:
        handle.close()
