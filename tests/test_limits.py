"""The bus's limits over real Zenoh sessions: an oversize payload is dropped before it is
decoded, a flood beyond the dispatcher's queue is dropped and counted, and everything sent
is either delivered or counted."""

from __future__ import annotations

import threading

import zenoh

from fdir import telemetry
from zenoh_helpers import buses, until

# the sender waits rather than drops when the link is full: what the receiver counts is then
# what it was sent (Zenoh's default for a put drops under congestion)
BLOCK = zenoh.CongestionControl.BLOCK


def _diagnosed(i: int, session: str = "flood") -> bytes:
    return telemetry.encode({
        "satellite": "sat-l", "time": "2026-03-20T00:00:00Z", "t_s": float(i),
        "session": session, "sequence": i, "source": {"session": "s", "sequence": i},
        "commands": 0})


def _routed(sender, key: str, probes: list) -> bool:
    """Send a probe; true once one arrived (the subscription reached the sender: from then
    on every message arrives, in order)."""
    sender.session.put(key, _diagnosed(0, "probe"))
    return bool(probes)


def test_oversize_payloads_are_counted_and_never_reach_a_handler():
    with buses(2) as (sender, receiver):
        got = []
        receiver.subscribe(telemetry.all_satellites("diagnosed"),
                           lambda k, m: got.append(m["session"]))
        key = telemetry.key("sat-l", "diagnosed")
        until(lambda: _routed(sender, key, got), 10, "subscription routed")
        big = b" " * receiver.max_payload_bytes + _diagnosed(1)
        for _ in range(50):
            sender.session.put(key, big, congestion_control=BLOCK)
        sender.session.put(key, _diagnosed(2), congestion_control=BLOCK)
        until(lambda: "flood" in got, 10, "the message after the flood")
        assert receiver.dropped["oversize"] == 50
        assert set(got) == {"probe", "flood"} and receiver.queued_bytes == 0


def test_a_flood_beyond_the_queue_is_dropped_counted_and_the_rest_delivered():
    with buses(2) as (sender, receiver):
        receiver.max_queued_bytes = 20_000
        release = threading.Event()
        seen, probes = [], []

        def slow(key, message):
            if message["session"] == "probe":
                probes.append(message)
                return
            release.wait(10)  # the first message holds the dispatcher: the queue fills
            seen.append(message["sequence"])

        receiver.subscribe(telemetry.all_satellites("diagnosed"), slow)
        key = telemetry.key("sat-l", "diagnosed")
        until(lambda: _routed(sender, key, probes), 10, "subscription routed")
        until(lambda: receiver.idle(), 10, "probes handled")
        sent = 200
        for i in range(sent):
            message = _diagnosed(i)
            sender.session.put(key, b" " * (1000 - len(message)) + message,
                               congestion_control=BLOCK)
        until(lambda: receiver.dropped["queue_full"] + receiver._queue.qsize() >= sent - 1,
              10, "every payload queued or counted")
        release.set()
        until(lambda: receiver.idle(), 10, "queue drained")
        assert receiver.dropped["queue_full"] >= sent - 20_000 // 1000 - 1
        assert len(seen) + receiver.dropped["queue_full"] == sent
        assert seen == sorted(seen) and receiver.queued_bytes == 0
