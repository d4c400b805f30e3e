"""What `/health` reports: the store (reachable, and writable: the API commits its own
heartbeat row), the diagnosis process (its snapshot present in the store and updated within
`stale_after_s`), and from that snapshot the satellites (age of the last sample) and the
processes it watches. Any problem makes the status "degraded" (HTTP 503)."""

from __future__ import annotations

import os
import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fdir.service.store import AlertStore

API_COMPONENT = "api"
DIAGNOSE_COMPONENT = "diagnose"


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


class DiagnoseSnapshot(BaseModel):
    """The snapshot the diagnosis process writes to the store about once a second."""
    model_config = SNAPSHOT_CONFIG
    status: Literal["ok", "degraded"]
    problems: list[str] = []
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
    updated_at_unix_s: float | None = None
    age_s: float | None = None
    status: str | None = None
    counters: dict[str, Any] = {}


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    problems: list[str]
    checked_at_unix_s: float
    store: StoreHealth
    diagnose: DiagnoseHealth
    satellites: dict[str, SatelliteHealth]
    processes: dict[str, ProcessHealth]
    counters: dict[str, int | float] = Field(
        description="The diagnosis counters saved in the store")


def check(store: AlertStore, stale_after_s: float) -> Health:
    """The health of the store and of what the diagnosis process last reported."""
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

    diagnose = DiagnoseHealth(present=False, fresh=False, stale_after_s=stale_after_s)
    snapshot = None
    row = rows.get(DIAGNOSE_COMPONENT)
    if row is None:
        if store_health.reachable:
            problems.append("no health report from the diagnosis process in the store"
                            " (is `fdir diagnose` running on this --db?)")
    else:
        diagnose.present = True
        diagnose.updated_at_unix_s = row["updated_at"]
        diagnose.age_s = now - row["updated_at"]
        diagnose.fresh = diagnose.age_s <= stale_after_s
        if not diagnose.fresh:
            problems.append(f"the diagnosis process last reported {diagnose.age_s:.1f} s ago"
                            f" (stale after {stale_after_s:g} s)")
        try:
            snapshot = DiagnoseSnapshot.model_validate(row["payload"])
        except ValidationError as e:
            problems.append(f"the diagnosis health report cannot be read: "
                            f"{e.error_count()} error(s), first: {e.errors()[0]['msg']}")
    satellites, processes = {}, {}
    if snapshot is not None:
        diagnose.status = snapshot.status
        diagnose.counters = snapshot.counters
        reported = [f"diagnose: {p}" for p in snapshot.problems]
        reported += [f"process {name} is not alive" for name, process
                     in snapshot.processes.items()
                     if not process.alive and not any(name in p for p in snapshot.problems)]
        if snapshot.status != "ok" and not reported:
            reported.append(f"diagnose reports {snapshot.status}")
        problems += reported
        processes = snapshot.processes
        satellites = {sat: _aged(s, now, diagnose.age_s) for sat, s in snapshot.satellites.items()}
    return Health(status="degraded" if problems else "ok", problems=problems,
                  checked_at_unix_s=now, store=store_health, diagnose=diagnose,
                  satellites=satellites, processes=processes, counters=counters)


def _aged(satellite: SatelliteHealth, now: float, snapshot_age_s: float) -> SatelliteHealth:
    """The sample age as of now, not as of the snapshot (which may itself be old)."""
    aged = satellite.model_copy()
    if satellite.last_sample_unix_s is not None:
        aged.last_sample_age_s = now - satellite.last_sample_unix_s
    elif satellite.last_sample_age_s is not None:
        aged.last_sample_age_s = satellite.last_sample_age_s + snapshot_age_s
    return aged
