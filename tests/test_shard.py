"""Sharded diagnosis, in process: the assignment (rendezvous hashing of the satellite id,
BLAKE2b as documented) gives every satellite to exactly one shard and moves only a removed
member's satellites; the membership rule's timing; two DiagnoseService workers on one bus and
one SQLite store split the satellites, and the survivor of a worker that stops takes its
satellites over with their open alert resumed, not opened again, and gives them back (and
only them) when it returns; bad --shard input."""

from __future__ import annotations

import hashlib
import random
from collections import Counter

import pytest

from fdir import telemetry
from fdir.service.bus import InMemoryBus
from fdir.service.diagnose import DiagnoseService
from fdir.service.shard import Membership, Shard, owner, parse, token_key, weight
from fdir.service.store import AlertStore

from cli_helpers import fdir, one_line_error
from shard_helpers import estimate

IDS = [f"sat-{random.Random(7).getrandbits(40):x}-{i}" for i in range(3000)]


def owned(shard: Shard, members, ids=IDS) -> set[str]:
    """The ids a worker of `shard` serves when the members are `members`."""
    membership = Membership(shard, 1.0, 0.0)
    for j in members:
        membership.token(token_key(shard.count, j, f"session-{j}"), True, 0.0)
    membership.update(1.0)
    assert membership.members == set(members) | {shard.index}
    return {s for s in ids if membership.owns(s)}


@pytest.mark.parametrize("count", [1, 2, 3, 5, 8, 13])
def test_every_satellite_goes_to_exactly_one_shard(count):
    shares = [owned(Shard(i, count), range(1, count + 1)) for i in range(1, count + 1)]
    served = Counter(s for share in shares for s in share)
    assert set(served) == set(IDS)
    assert set(served.values()) == {1}
    # and fairly: every share within 25 % of an even split of 3000
    assert all(abs(len(share) - len(IDS) / count) < 0.25 * len(IDS) / count for share in shares)


def test_the_weight_is_blake2b_of_the_id_and_the_shard_as_documented():
    for satellite, index in (("cubesat-1", 1), ("cubesat-1", 2), ("sat-z", 7)):
        digest = hashlib.blake2b(f"{satellite}/{index}".encode(), digest_size=8).digest()
        assert weight(satellite, index) == int.from_bytes(digest, "big")
    assert owner("cubesat-1", [1, 2]) == max((1, 2), key=lambda j: weight("cubesat-1", j))


@pytest.mark.parametrize("count", [2, 3, 5, 8])
def test_removing_a_member_moves_its_satellites_only_and_adding_it_back_restores_them(count):
    everyone = set(range(1, count + 1))
    before = {i: owned(Shard(i, count), everyone) for i in everyone}
    for gone in everyone:
        after = {i: owned(Shard(i, count), everyone - {gone}) for i in everyone - {gone}}
        for i in after:
            assert before[i] <= after[i]  # nobody loses a satellite
        assert set().union(*after.values()) == set(IDS)  # the gone one's are all served
        assert sum(map(len, after.values())) == len(IDS)  # once each
        moved = set().union(*(after[i] - before[i] for i in after))
        assert moved == before[gone]


def test_a_shard_counts_until_absent_for_takeover_s_since_the_start_or_since_it_went():
    m = Membership(Shard(1, 3), takeover_s=3.0, now_s=100.0)
    assert m.members == {1, 2, 3}
    m.token(token_key(3, 2, "s2"), True, 101.0)
    assert m.update(102.9) is None  # 3 never seen, but not for 3 s yet
    assert m.update(103.0) == ({1, 2, 3}, {1, 2})
    m.token(token_key(3, 2, "s2"), False, 110.0)
    assert m.update(112.9) is None
    assert m.update(113.0) == ({1, 2}, {1})
    assert all(m.owns(s) for s in IDS[:50])
    m.token(token_key(3, 3, "s3"), True, 120.0)
    assert m.update(120.0) == ({1}, {1, 3})
    assert {s for s in IDS if m.owns(s)} == owned(Shard(1, 3), {1, 3})


def test_bad_shard_input_is_one_line_and_exit_2(tmp_path):
    one_line_error(fdir("diagnose", "--shard", "3/2"), "--shard", "3/2", "1 <= I <= N")
    one_line_error(fdir("diagnose", "--shard", "x"), "--shard", "'x'", "I/N")
    one_line_error(fdir("diagnose", "--shard", "1/2", "--from", tmp_path / "pass.mcap"),
                   "--shard", "--from")


class _Clock:
    def __init__(self):
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


def test_the_survivor_takes_a_stopped_workers_satellites_over_and_resumes_its_alert(tmp_path):
    bus, clock = InMemoryBus(), _Clock()
    store = AlertStore(tmp_path / "alerts.db")
    satellites = [f"sat-{i}" for i in range(8)]
    first = [s for s in satellites if owner(s, [1, 2]) == 1]
    second = [s for s in satellites if owner(s, [1, 2]) == 2]
    assert first and second
    faulty = second[0]
    diagnosed: dict[str, list[str]] = {s: [] for s in satellites}
    bus.subscribe(telemetry.all_satellites("diagnosed"),
                  lambda key, m: diagnosed[m["satellite"]].append(m["session"]))
    workers = [DiagnoseService(bus, store, shard=Shard(i, 2), takeover_s=3.0, clock=clock,
                               measure_latency=False) for i in (1, 2)]
    k = 0

    def step(n: int):
        nonlocal k
        for _ in range(n):
            for s in satellites:
                bus.publish(telemetry.key(s, "estimate"),
                            estimate(s, k, "est", "sat", "sun_sensor" if s == faulty else None))
            k += 1
    try:
        step(5)
        sessions = [w.session for w in workers]
        for s in satellites:
            assert set(diagnosed[s]) == {sessions[0] if s in first else sessions[1]}, s
        assert workers[1].held == set(second) and workers[0].held == set(first)
        opened = [e for e in store.events() if e["event"] == "opened"]
        assert [(e["satellite"], e["sensor"]) for e in opened] == [(faulty, "sun_sensor")]

        workers[1].close()  # its token goes
        step(1)  # before takeover_s the survivor still keeps to its share
        assert workers[0].held == set(first)
        clock.now_s += 3.0
        workers[0].tick()
        for s in satellites:
            diagnosed[s].clear()
        step(5)
        for s in satellites:
            assert set(diagnosed[s]) == {sessions[0]}, s
        events = [e for e in store.events() if e["satellite"] == faulty]
        assert [e["event"] for e in events if e["event"] != "updated"] == ["opened", "resumed"]
        assert events[-1]["session"] == sessions[0]
        assert {e["alert_id"] for e in events} == {opened[0]["alert_id"]}
        assert [a["id"] for a in store.open_alerts()] == [opened[0]["alert_id"]]
        # a worker of another shard count is refused a say in the membership
        stray = bus.declare_alive(token_key(3, 2, "stray"))
        clock.now_s += 10.0
        workers[0].tick()
        assert workers[0].membership.members == {1}
        stray.close()

        # shard 2 comes back: exactly its satellites move back, its alert resumed again
        workers.append(DiagnoseService(bus, store, shard=Shard(2, 2), takeover_s=3.0,
                                       clock=clock, measure_latency=False))
        assert workers[0].held == set(first)  # released at once, before any message
        for s in satellites:
            diagnosed[s].clear()
        step(3)
        for s in satellites:
            assert set(diagnosed[s]) == {sessions[0] if s in first else workers[2].session}, s
        events = [e for e in store.events()
                  if e["satellite"] == faulty and e["sensor"] == "sun_sensor"]
        assert [e["event"] for e in events if e["event"] != "updated"] == \
            ["opened", "resumed", "resumed"]
        assert events[-1]["session"] == workers[2].session
        assert {e["alert_id"] for e in events} == {opened[0]["alert_id"]}
    finally:
        for w in workers:
            w.close()
        store.close()


def test_a_shard_closes_the_open_alerts_of_its_own_satellites_that_never_come_back(tmp_path):
    bus, clock = InMemoryBus(), _Clock()
    store = AlertStore(tmp_path / "alerts.db")
    mine = next(s for s in (f"sat-{i}" for i in range(20)) if owner(s, [1, 2]) == 1)
    theirs = next(s for s in (f"sat-{i}" for i in range(20)) if owner(s, [1, 2]) == 2)
    # a previous diagnosis left an alert open on each
    previous = DiagnoseService(bus, store, measure_latency=False)
    for k in range(3):
        for s in (mine, theirs):
            bus.publish(telemetry.key(s, "estimate"), estimate(s, k, "est", "sat", "sun_sensor"))
    previous.close()
    assert sorted(a["satellite"] for a in store.open_alerts()) == sorted([mine, theirs])
    workers = [DiagnoseService(bus, store, shard=Shard(i, 2), resume_timeout_s=60.0,
                               clock=clock, measure_latency=False) for i in (1, 2)]
    try:
        clock.now_s += 59.0
        workers[0].tick()
        assert len(store.open_alerts()) == 2
        clock.now_s += 2.0
        workers[0].tick()
        assert [a["satellite"] for a in store.open_alerts()] == [theirs]
        closed = store.alerts(satellite=mine)[0][0]
        assert closed["close_reason"] == (f"no estimate from {mine} within 60 s of the "
                                          "diagnosis restarting")
    finally:
        for w in workers:
            w.close()
        store.close()
