"""One satellite's step, joined: its sensor sample, the actuators and the estimate computed
from it, matched on the sample's session and sequence (the sensors message's own, the
others' `source`), whatever order they arrive in. Bounded: at most `max_pending` steps wait
for their parts; the oldest incomplete one beyond that is dropped and counted by what it
lacked (`join_missing_<kind>`). The bound, 1024 steps, is for bursts: zenoh-python hands
each subscription's samples over on a Python thread of its own, and in a busy process the
GIL's turns let one stream run hundreds of steps ahead of another (a replay at full speed
into a diagnosis serving a model; tests/test_streams_and_bus.py measures it). Parts of a step
already completed (or refused) are ignored (`join_late`), so a lock-step resend does not
start a step again.
"""

from __future__ import annotations

from collections import Counter, OrderedDict, deque


def step_key(kind: str, message: dict) -> tuple[str, int]:
    """The sensor sample a message belongs to."""
    if kind == "sensors":
        return message["session"], message["sequence"]
    return message["source"]["session"], message["source"]["sequence"]


class StepJoin:
    def __init__(self, needs: tuple[str, ...], dropped: Counter, max_pending: int = 1024):
        self.needs = tuple(needs)
        self.dropped = dropped
        self.max_pending = max_pending
        self._pending: OrderedDict = OrderedDict()
        self._settled: deque = deque(maxlen=4 * max_pending)
        self._settled_set: set = set()

    def settle(self, key: tuple[str, int]) -> None:
        """The step `key` is done with (completed or refused): later parts are ignored."""
        self._pending.pop(key, None)
        if len(self._settled) == self._settled.maxlen:
            self._settled_set.discard(self._settled[0])
        self._settled.append(key)
        self._settled_set.add(key)

    def add(self, kind: str, message: dict) -> dict | None:
        """Take one part; the whole step {kind: message} once its last part is in."""
        key = step_key(kind, message)
        if key in self._settled_set:
            self.dropped["join_late"] += 1
            return None
        parts = self._pending.setdefault(key, {})
        parts[kind] = message
        if all(k in parts for k in self.needs):
            self.settle(key)
            return parts
        while len(self._pending) > self.max_pending:
            old, lacking = self._pending.popitem(last=False)
            for k in self.needs:
                if k not in lacking:
                    self.dropped[f"join_missing_{k}"] += 1
            self.settle(old)
        return None
