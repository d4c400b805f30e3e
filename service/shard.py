"""Sharded diagnosis (`fdir diagnose --shard I/N`): which of N diagnosis workers serves which
satellite, and who the live workers are.

Assignment: rendezvous (highest-random-weight) hashing. The weight of shard J (1..N) for a
satellite is the first 8 bytes, big-endian, of BLAKE2b over `"<satellite id>/<J>"` (UTF-8,
64-bit digest); the satellite goes to the member of highest weight. With every shard a
member this is a fixed function of the id and N (stable across processes, restarts and
machines); when a member leaves, only its satellites move, each to the survivor of next
highest weight, and when it comes back exactly those move back.

Membership: each worker declares a liveliness token `fdir/@v1/alive/shards/diagnose/<N>/<I>/
<session>` and watches those of the other shards of the same N. Shard J counts as a member
unless no token of it has been alive for the last `takeover_s`, counted from this worker's
start for a shard not seen yet and from when its last token went otherwise. A worker is
always a member of its own membership. So a worker alone still takes only its own share for
`takeover_s` after it starts, and a dead worker's satellites move within `takeover_s` of its
token going (Zenoh withdraws the token of a killed process when its link closes, at once on
one host; a silent network loss takes the transport lease, 10 s by default).
"""

from __future__ import annotations

import argparse
import hashlib
import logging
from dataclasses import dataclass
from typing import Iterable

from fdir.telemetry import VERSION

log = logging.getLogger("fdir.diagnose")


@dataclass(frozen=True)
class Shard:
    index: int  # 1..count
    count: int

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def parse(text: str) -> Shard:
    """An argparse type: I/N with 1 <= I <= N."""
    try:
        index, count = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not I/N (e.g. 1/2: the first of two "
                                         "shards)") from None
    if not 1 <= index <= count:
        raise argparse.ArgumentTypeError(f"{text}: I/N needs 1 <= I <= N (shards are "
                                         f"numbered from 1)")
    return Shard(index, count)


def weight(satellite: str, index: int) -> int:
    """Shard `index`'s rendezvous weight for `satellite` (the module's docstring)."""
    digest = hashlib.blake2b(f"{satellite}/{index}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(satellite: str, members: Iterable[int]) -> int:
    """The member that serves `satellite`: the one of highest weight."""
    return max(members, key=lambda index: weight(satellite, index))


def token_key(count: int, index: int | str = "*", session: str = "*") -> str:
    """Liveliness token of one diagnosis shard (`*` for any)."""
    return f"fdir/@{VERSION}/alive/shards/diagnose/{count}/{index}/{session}"


class Membership:
    """The live shards as their tokens say, under the module's rule. Pure: time is the
    caller's monotonic clock in seconds, passed in."""

    def __init__(self, shard: Shard, takeover_s: float, now_s: float):
        if takeover_s <= 0:
            raise ValueError("takeover_s must be > 0")
        self.shard = shard
        self.takeover_s = takeover_s
        self.sessions: dict[int, set[str]] = {j: set() for j in range(1, shard.count + 1)}
        self.absent_since_s = {j: now_s for j in self.sessions if j != shard.index}
        # the members and the ownership judged under them, replaced together: `owns` is
        # also asked from the bus's threads while the members change
        self._view: tuple[frozenset, dict[str, bool]] = (frozenset(self.sessions), {})

    def token(self, key: str, alive: bool, now_s: float) -> None:
        """A shard token (token_key(count)) came or went."""
        index, session = key.split("/")[-2:]
        j = int(index)
        if j not in self.sessions:
            return
        sessions = self.sessions[j]
        (sessions.add if alive else sessions.discard)(session)
        if j == self.shard.index:
            return
        if sessions:
            self.absent_since_s.pop(j, None)
        else:
            self.absent_since_s.setdefault(j, now_s)

    def update(self, now_s: float) -> tuple[frozenset, frozenset] | None:
        """(members before, members now) if the members changed at `now_s`, else None."""
        members = frozenset(j for j in self.sessions
                            if j == self.shard.index or self.sessions[j]
                            or now_s - self.absent_since_s[j] < self.takeover_s)
        before = self._view[0]
        if members == before:
            return None
        self._view = (members, {})
        return before, members

    @property
    def members(self) -> frozenset:
        return self._view[0]

    def owns(self, satellite: str) -> bool:
        """Whether this worker serves `satellite` under the current members (from any
        thread: judged under the members as they are at the call)."""
        members, owned = self._view
        mine = owned.get(satellite)
        if mine is None:
            mine = owned[satellite] = owner(satellite, members) == self.shard.index
        return mine


HEALTH_COMPONENT = "diagnose"


def health_component(shard: Shard | None) -> str:
    """The store's health row (and counters) of one diagnosis worker: `diagnose` unsharded,
    `diagnose/<I>of<N>` for shard I of N, so that no worker overwrites another's."""
    return HEALTH_COMPONENT if shard is None else f"{HEALTH_COMPONENT}/{shard.index}of{shard.count}"


def parse_health_component(component: str) -> tuple[bool, Shard | None]:
    """(whether `component` is a diagnosis worker's health row, its shard: None unsharded or
    when the name after `diagnose/` is not `<I>of<N>`)."""
    if component == HEALTH_COMPONENT:
        return True, None
    prefix, _, name = component.partition("/")
    if prefix != HEALTH_COMPONENT or not name:
        return False, None
    index, of, count = name.partition("of")
    if of and index.isdigit() and count.isdigit() and 1 <= int(index) <= int(count):
        return True, Shard(int(index), int(count))
    return True, None
