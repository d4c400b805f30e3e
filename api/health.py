"""What `/health` reports: the store (reachable, and writable: the API commits its own
heartbeat row), every diagnosis process (its snapshot present in the store and updated within
`stale_after_s`), and from those snapshots the satellites (age of the last sample) and the
processes they watch. Any problem makes the status "degraded" (HTTP 503).

A diagnosis process writes its snapshot under its own component (`diagnose`, or
`diagnose/<I>of<N>` for shard I of N: service/shard.py), and removes it when it stops
cleanly; a killed one's stays and goes stale. So `/health` reads every `diagnose*` row:
`diagnoses` has each worker, `diagnose` all of them together, and

* a stale or unreadable worker is a problem naming it;
* a shard of N that has not reported is a problem while a fresh worker of the same N still
  counts it a member (its satellites are assigned to it, so their diagnosis is not seen
  here); once the survivors have taken its satellites over (service/shard.py's membership)
  it is not, since every satellite is served again. A shard that stopped cleanly or never
  started thus degrades `/health` for the survivors' `--takeover-s`, a killed one for as long
  as its stale row stays (until a worker of that shard writes it again);
* workers of different deployments (shard counts, or sharded beside unsharded) fresh at once
  are a problem: satellites are then diagnosed twice or missed;
* `satellites` is the union of the snapshots' (each satellite from the freshest snapshot
  that holds it), `processes` the merge (each process as the freshest snapshot says);
* `counters` are the store's, summed over every diagnosis process that saved some (a stopped
  one's last counts included).
"""

from __future__ import annotations

import os
import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fdir.service.shard import HEALTH_COMPONENT, Shard, parse_health_component
from fdir.service.store import AlertStore

API_COMPONENT = "api"
DIAGNOSE_COMPONENT = HEALTH_COMPONENT


# Read from another process's snapshot: fields beyond these are kept, and a NaN or an infinity
# makes the snapshot unreadable (it is no age).
SNAPSHOT_CONFIG = ConfigDict(extra="allow", allow_inf_nan=False)


class SatelliteHealth(BaseModel):
    model_config = SNAPSHOT_CONFIG
    last_sample_age_s: float | None = Field(
        None, description="Seconds since the satellite's last sample, at the time of this answer")
    last_sample_unix_s: float | None = None


class ProcessHealth(BaseModel):
    model_config = SNAPSHOT_CONFIG
    alive: bool


class ShardSnapshot(BaseModel):
    model_config = SNAPSHOT_CONFIG
    shard: str = Field(description="I/N")
    members: list[int] = Field([], description="The shards this worker counts as live")
    satellites: list[str] = Field([], description="The satellites it serves")


class DiagnoseSnapshot(BaseModel):
    """The snapshot a diagnosis process writes to the store about once a second."""
    model_config = SNAPSHOT_CONFIG
    status: Literal["ok", "degraded"]
    problems: list[str] = []
    session: str | None = None
    model_version: str | None = None
    shadow_version: str | None = None
    shard: ShardSnapshot | None = None
    satellites: dict[str, SatelliteHealth] = {}
    processes: dict[str, ProcessHealth] = {}
    counters: dict[str, int | float] = {}


class StoreHealth(BaseModel):
    path: str
    reachable: bool
    writable: bool
    open_alerts: int | None = None


class DiagnoseHealth(BaseModel):
    present: bool
    fresh: bool
    stale_after_s: float
    updated_at_unix_s: float | None = Field(
        None, description="When the snapshot was written (all workers: the oldest)")
    age_s: float | None = Field(None, description="Its age (all workers: the oldest's)")
    status: str | None = Field(None, description="ok or degraded (all workers: the worst)")
    counters: dict[str, Any] = Field({}, description="The snapshot's counters (all workers: "
                                                     "summed over the snapshots read)")
    shard: str | None = Field(None, description="I/N of a sharded worker")
    session: str | None = None
    model_version: str | None = Field(
        None, description="The model it serves (all workers: the one they all serve; None if "
                          "they differ)")
    shadow_version: str | None = Field(None, description="The model it runs in shadow, if any "
                                                         "(all workers: as model_version)")
    members: list[int] | None = Field(None, description="The shards a sharded worker counts "
                                                        "as live")
    workers: int = Field(1, description="How many diagnosis processes reported (1 for one)")


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    problems: list[str]
    checked_at_unix_s: float
    store: StoreHealth
    diagnose: DiagnoseHealth = Field(description="Every diagnosis process together: present "
                                                 "if any reported, fresh if all are")
    diagnoses: dict[str, DiagnoseHealth] = Field(
        {}, description="Each diagnosis process by its component: `diagnose` unsharded, "
                        "`diagnose/<I>of<N>` for shard I of N")
    satellites: dict[str, SatelliteHealth]
    processes: dict[str, ProcessHealth]
    counters: dict[str, int | float] = Field(
        description="The diagnosis counters saved in the store, summed over every diagnosis "
                    "process that saved some")


class _Worker:
    """One diagnosis process's row as read: its health, its snapshot (None if unreadable)."""

    def __init__(self, component: str, row: dict, now: float, stale_after_s: float):
        self.component = component
        self.shard: Shard | None = parse_health_component(component)[1]
        self.updated_at = row["updated_at"]
        age_s = now - row["updated_at"]
        self.health = DiagnoseHealth(present=True, fresh=age_s <= stale_after_s,
                                     stale_after_s=stale_after_s,
                                     updated_at_unix_s=row["updated_at"], age_s=age_s,
                                     shard=None if self.shard is None else str(self.shard))
        self.snapshot: DiagnoseSnapshot | None = None
        self.error: ValidationError | None = None
        try:
            self.snapshot = DiagnoseSnapshot.model_validate(row["payload"])
        except ValidationError as e:
            self.error = e
            return
        self.health.status = self.snapshot.status
        self.health.counters = self.snapshot.counters
        self.health.session = self.snapshot.session
        self.health.model_version = self.snapshot.model_version
        self.health.shadow_version = self.snapshot.shadow_version
        if self.snapshot.shard is not None:
            self.health.members = self.snapshot.shard.members

    @property
    def unsharded(self) -> bool:
        return self.component == DIAGNOSE_COMPONENT

    @property
    def name(self) -> str:
        """How a problem names it."""
        if self.unsharded:
            return "the diagnosis process"
        if self.shard is not None:
            return f"diagnosis shard {self.shard}"
        return f"diagnosis worker {self.component}"

    @property
    def prefix(self) -> str:
        """What its own problems are prefixed with."""
        return "diagnose" if self.unsharded else \
            f"diagnose {self.shard if self.shard is not None else self.component}"

    def problems(self) -> list[str]:
        out = []
        h = self.health
        if not h.fresh:
            out.append(f"{self.name} last reported {h.age_s:.1f} s ago"
                       f" (stale after {h.stale_after_s:g} s)")
        if self.error is not None:
            what = "the diagnosis health report" if self.unsharded else \
                f"the health report of {self.name}"
            out.append(f"{what} cannot be read: {self.error.error_count()} error(s), first: "
                       f"{self.error.errors()[0]['msg']}")
        elif self.snapshot.problems:
            out += [f"{self.prefix}: {p}" for p in self.snapshot.problems]
        elif self.snapshot.status != "ok" and all(
                p.alive for p in self.snapshot.processes.values()):  # else that is the why
            out.append(f"{self.prefix} reports {self.snapshot.status}")
        return out


def diagnosis_rows(rows: dict[str, dict]) -> list[tuple[str, dict]]:
    """The health rows (store.read_health()) the diagnosis processes wrote, as (component,
    row), the freshest first."""
    return sorted(((c, r) for c, r in rows.items() if parse_health_component(c)[0]),
                  key=lambda item: (-item[1]["updated_at"], item[0]))


def check(store: AlertStore, stale_after_s: float) -> Health:
    """The health of the store and of what the diagnosis processes last reported."""
    now = time.time()
    problems: list[str] = []
    store_health = StoreHealth(path=store.path, reachable=False, writable=False)
    rows, counters = {}, {}
    try:
        rows = store.read_health()
        counters = store.counters()
        store_health.open_alerts = store.alerts(status="open", limit=1)[1]
        store_health.reachable = True
    except store.errors as e:
        problems.append(f"store {store.path} cannot be read: {e}")
    if store_health.reachable:
        try:
            store.check_writable(API_COMPONENT, {"pid": os.getpid(), "checked_unix_s": now})
            store_health.writable = True
        except store.errors as e:
            problems.append(f"store {store.path} cannot be written: {e}")

    workers = [_Worker(c, r, now, stale_after_s) for c, r in diagnosis_rows(rows)]
    if not workers and store_health.reachable:
        problems.append("no health report from the diagnosis process in the store"
                        " (is `fdir diagnose` running on this --db?)")
    for worker in workers:
        problems += worker.problems()
    problems += _deployment_problems(workers)
    read = [w for w in workers if w.snapshot is not None]  # the freshest first
    satellites: dict[str, SatelliteHealth] = {}
    processes: dict[str, ProcessHealth] = {}
    for worker in read:
        for sat, s in worker.snapshot.satellites.items():
            satellites.setdefault(sat, _aged(s, now, worker.health.age_s))
        for name, process in worker.snapshot.processes.items():
            processes.setdefault(name, process)
    reported = [p for w in read for p in w.snapshot.problems]
    problems += [f"process {name} is not alive" for name, process in processes.items()
                 if not process.alive and not any(name in p for p in reported)]
    return Health(status="degraded" if problems else "ok", problems=problems,
                  checked_at_unix_s=now, store=store_health,
                  diagnose=_together(workers, stale_after_s),
                  diagnoses={w.component: w.health for w in workers},
                  satellites=dict(sorted(satellites.items())), processes=processes,
                  counters=counters)


def _deployment_problems(workers: list[_Worker]) -> list[str]:
    """Shards that have not reported while a fresh worker of their N counts them members, and
    fresh workers of different deployments."""
    problems = []
    fresh = [w for w in workers if w.health.fresh and w.snapshot is not None]
    deployments = sorted({"unsharded" if w.unsharded else f"{w.shard.count} shards"
                          for w in fresh if w.unsharded or w.shard is not None})
    if len(deployments) > 1:
        problems.append(f"diagnosis workers of different deployments report at once "
                        f"({', '.join(deployments)}): satellites are diagnosed twice or "
                        "missed; give every worker the same --shard I/N, or run one unsharded")
    for count in sorted({w.shard.count for w in workers if w.shard is not None}):
        reported = {w.shard.index for w in workers
                    if w.shard is not None and w.shard.count == count}
        for index in range(1, count + 1):
            if index in reported:
                continue
            counting = [str(w.shard) for w in fresh if w.shard is not None
                        and w.shard.count == count and w.snapshot.shard is not None
                        and index in w.snapshot.shard.members]
            if counting:
                problems.append(
                    f"diagnosis shard {index}/{count} has not reported ({len(reported)} of "
                    f"{count} shards did), yet shard {', '.join(counting)} counts it a "
                    "member: its satellites' diagnosis is not seen here (is it running on "
                    "this --db?)")
    return problems


def _together(workers: list[_Worker], stale_after_s: float) -> DiagnoseHealth:
    """Every worker as one: present if any, fresh if all, the worst status, the oldest
    report, the counters summed, the model versions where all serve the same."""
    together = DiagnoseHealth(present=bool(workers), fresh=bool(workers),
                              stale_after_s=stale_after_s, workers=len(workers))
    if not workers:
        return together
    together.fresh = all(w.health.fresh for w in workers)
    oldest = min(workers, key=lambda w: w.updated_at)
    together.updated_at_unix_s, together.age_s = \
        oldest.health.updated_at_unix_s, oldest.health.age_s
    statuses = [w.snapshot.status for w in workers if w.snapshot is not None]
    if statuses:
        together.status = "degraded" if "degraded" in statuses else "ok"
    counters: dict[str, Any] = {}
    for worker in workers:
        for name, value in worker.health.counters.items():
            counters[name] = counters.get(name, 0) + value
    together.counters = counters
    for field in ("model_version", "shadow_version"):
        served = {getattr(w.health, field) for w in workers if w.snapshot is not None}
        setattr(together, field, served.pop() if len(served) == 1 else None)
    if len(workers) == 1:
        only = workers[0].health
        together.shard, together.session, together.members = \
            only.shard, only.session, only.members
    return together


def _aged(satellite: SatelliteHealth, now: float, snapshot_age_s: float) -> SatelliteHealth:
    """The sample age as of now, not as of the snapshot (which may itself be old)."""
    aged = satellite.model_copy()
    if satellite.last_sample_unix_s is not None:
        aged.last_sample_age_s = now - satellite.last_sample_unix_s
    elif satellite.last_sample_age_s is not None:
        aged.last_sample_age_s = satellite.last_sample_age_s + snapshot_age_s
    return aged
