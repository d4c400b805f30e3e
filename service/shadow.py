"""The shadow lane of a diagnosis: the registry's `shadow` version of the model served, run
on the same messages as production, in the same order, its decisions compared with
production's and stored, its commands never sent and its alerts never in the `alerts` table.

What is compared, per sample both decided: the sensors each has an open alert for after that
sample (an alert wants its sensor out of the estimator, so this is what each would have the
satellite do). A sample agrees when the two sets are equal; otherwise production alarmed and
the shadow did not (`production_only`), the reverse (`shadow_only`), or both alarmed on
different sensors (`different_sensors`). Consecutive disagreeing samples of one satellite
where each side says the same thing (and production serves the same model) make one run, one
row in `shadow_disagreements`, from its first sample to its last.

The lane's pipeline is a second DiagnosisPipeline with its own sender, so that production's
events, sequences and commands are those of a diagnosis without a shadow. Production's path
only appends the message (and, when it decided a sample, its open sensors) to `pending`,
under the service's lock; the service drains `pending` through the lane after production's
commands and watermark are out, under the lock again, so the lane sees every message in
production's order and production's latency does not include the shadow's model. A lane
starts with fresh features and joins: its first sample is the first step all of whose
messages arrived after it started.

Counters, runs and the shadow's `opened` events are kept in memory and written by `flush`
(the service calls it with its counters, about once a second, and on close); a row per
(model, version) accumulates over every time that version was the shadow.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field, fields

from .pipeline import DiagnosisPipeline
from .store import utc_now

log = logging.getLogger("fdir.diagnose")
KINDS = ("production_only", "shadow_only", "different_sensors")
RUN_COLUMNS = ("id", "name", "version", "satellite", "kind", "production_model",
               "production_sensors", "shadow_sensors", "start_t_s", "end_t_s", "start_time",
               "end_time", "source_session", "start_sequence", "end_sequence", "samples",
               "ongoing")
# a run going on is written again, whole, by every flush until it ends
RUN_UPSERT = (f"INSERT INTO shadow_disagreements ({', '.join(RUN_COLUMNS)})"
              f" VALUES ({', '.join('?' for _ in RUN_COLUMNS)}) ON CONFLICT (id) DO UPDATE SET "
              + ", ".join(f"{c} = excluded.{c}" for c in RUN_COLUMNS[1:]))


def disagreement(production: frozenset, shadow: frozenset) -> str | None:
    """The kind of disagreement between two sets of alarmed sensors (None: they agree)."""
    if production == shadow:
        return None
    if not shadow:
        return "production_only"
    if not production:
        return "shadow_only"
    return "different_sensors"


@dataclass
class Counts:
    samples: int = 0
    agreed: int = 0
    production_opened: int = 0
    shadow_opened: int = 0
    commands_withheld: int = 0

    def minus(self, other: "Counts") -> "Counts":
        return Counts(*(getattr(self, f.name) - getattr(other, f.name) for f in fields(self)))


@dataclass
class Run:
    """Consecutive samples of one satellite on which the two said the same different things."""
    satellite: str
    production_model: str
    production: tuple
    shadow: tuple
    source_session: str
    start_t_s: float
    start_time: str
    start_sequence: int
    end_t_s: float = 0.0
    end_time: str = ""
    end_sequence: int = 0
    samples: int = 0
    id: str = field(default_factory=lambda: uuid.uuid4().hex)

    @property
    def kind(self) -> str:
        return disagreement(frozenset(self.production), frozenset(self.shadow))

    def extend(self, stamp: dict):
        self.end_t_s, self.end_time = stamp["t_s"], stamp["time"]
        self.end_sequence = stamp["source"]["sequence"]
        self.samples += 1


class Lane:
    """One shadow version's pipeline and what it saw."""

    def __init__(self, name: str, version: int, factory, needs: tuple):
        self.name, self.version = name, version
        self.pipeline = DiagnosisPipeline(factory)
        if self.pipeline.needs != needs:
            raise ValueError(f"{self.pipeline.model_version} needs "
                             f"{', '.join(self.pipeline.needs)}; production needs "
                             f"{', '.join(needs)}")
        self.counts = Counts()
        self.saved = Counts()  # what flush has written of `counts`
        self.runs: dict[str, Run] = {}  # the run going on, by satellite
        self.ended: list[Run] = []
        self.opened: list[dict] = []  # the shadow's `opened` events not written yet

    @property
    def label(self) -> str:
        return f"{self.name}@{self.version}"

    def compare(self, satellite: str, stamp: dict, production_model: str,
                production: frozenset, shadow: frozenset):
        self.counts.samples += 1
        run = self.runs.get(satellite)
        said = (production_model, tuple(sorted(production)), tuple(sorted(shadow)),
                stamp["source"]["session"])
        if run is not None and said != (run.production_model, run.production, run.shadow,
                                        run.source_session):
            self.ended.append(self.runs.pop(satellite))
            run = None
        if disagreement(production, shadow) is None:
            self.counts.agreed += 1
            return
        if run is None:
            run = self.runs[satellite] = Run(satellite, *said, stamp["t_s"], stamp["time"],
                                             stamp["source"]["sequence"])
        run.extend(stamp)

    def end(self):
        """End the runs going on (the lane stops)."""
        self.ended += self.runs.values()
        self.runs.clear()


def _opened(events: list) -> list:
    return [e for e in events if e["event"] == "opened" and e.get("kind", "sensor") == "sensor"]


class Shadow:
    """The shadow lane of the diagnosis serving `name`. `start`, `stop` and `saw`/`drain`
    are called under the service's lock; `flush` without it."""

    def __init__(self, name: str, store=None, clock=time.perf_counter):
        self.name = name
        self.store = store
        self.clock = clock
        self.lane: Lane | None = None
        self.pending: deque = deque()
        self.stopped: list[Lane] = []  # lanes whose last figures flush has not written
        self.fed = 0  # messages fed to a lane
        self.cost_s = 0.0  # the time spent feeding them and comparing
        self.failures: list[dict] = []  # lanes stopped by an error in their model
        self._flushing = threading.Lock()

    @property
    def label(self) -> str | None:
        return None if self.lane is None else self.lane.label

    def start(self, factory, label: str, production: DiagnosisPipeline) -> dict:
        """Shadow `label` (name@version) from the next message on, in place of the lane
        running (which stops). ValueError if it needs other messages than production."""
        name, version = label.rsplit("@", 1)
        lane = Lane(name, int(version), factory, production.needs)
        before = self.stop(production)
        self.lane = lane
        # the lane's features start afresh for every satellite production knows
        return {"from": before, "to": label, "carried": [],
                "rebuilt": sorted(production.satellites)}

    def stop(self, production: DiagnosisPipeline) -> str | None:
        """Stop the lane (the alias cleared or moved); returns the label it shadowed."""
        self.drain(production)
        return self._end()

    def _end(self) -> str | None:
        self.pending.clear()
        if self.lane is None:
            return None
        lane, self.lane = self.lane, None
        lane.end()
        self.stopped.append(lane)
        log.info("shadow %s stopped after %d samples", lane.label, lane.counts.samples)
        return lane.label

    def saw(self, key: str, message: dict, out, production: DiagnosisPipeline,
            decided: bool):
        """Production was fed `message` (and decided a sample of it if `decided`): queue it
        for the lane, with what production said."""
        if self.lane is None:
            return
        said = None
        if decided:
            satellite = out.diagnosed["satellite"]
            said = (frozenset(production.satellites[satellite].machine.open),
                    len(_opened(out.events)), production.model_version)
        self.pending.append((key, message, said))

    def drain(self, production: DiagnosisPipeline):
        """Feed the lane what production was fed since the last drain, in that order."""
        lane = self.lane
        if lane is None:
            self.pending.clear()
            return
        started = self.clock()
        while self.pending:
            key, message, said = self.pending.popleft()
            self.fed += 1
            samples = lane.pipeline.samples
            try:
                out = lane.pipeline.feed(key, message)
            except Exception as exc:  # a broken candidate must not take production down
                log.exception("shadow %s failed on %s; it stops until its alias names "
                              "another version", lane.label, key)
                self.failures.append({"label": lane.label, "reason": repr(exc)})
                self._end()
                break
            if lane.pipeline.samples == samples or said is None:
                continue  # no sample decided by both (the lane started within a step)
            opened = _opened(out.events)
            satellite = out.diagnosed["satellite"]
            lane.counts.production_opened += said[1]
            lane.counts.shadow_opened += len(opened)
            lane.counts.commands_withheld += len(out.commands)
            lane.opened += opened
            lane.compare(satellite, out.diagnosed, said[2], said[0],
                         frozenset(lane.pipeline.satellites[satellite].machine.open))
        self.cost_s += self.clock() - started

    def take(self) -> list[tuple[Lane, Counts, list, list]]:
        """Under the lock: what flush has to write, per lane: the counts not written yet,
        the rows of the runs ended and of those going on (as they are now), the shadow's
        opened events."""
        lanes = self.stopped + ([self.lane] if self.lane is not None else [])
        self.stopped = []
        out = []
        for lane in lanes:
            delta = lane.counts.minus(lane.saved)
            lane.saved = Counts(**vars(lane.counts))
            rows = [_run_row(lane, r, False) for r in lane.ended] + \
                [_run_row(lane, r, True) for r in lane.runs.values()]
            out.append((lane, delta, rows, lane.opened))
            lane.ended, lane.opened = [], []
        return out

    def flush(self, lock):
        """Write what the lanes saw since the last flush to the store. Flushes are written
        one at a time, in the order taken, so a run going on is never written back older."""
        if self.store is None:
            return
        with self._flushing:
            with lock:
                taken = self.take()
            if taken:
                write(self.store, taken)


def _run_row(lane: Lane, run: Run, ongoing: bool) -> tuple:
    return (run.id, lane.name, lane.version, run.satellite, run.kind, run.production_model,
            json.dumps(run.production), json.dumps(run.shadow), run.start_t_s, run.end_t_s,
            run.start_time, run.end_time, run.source_session, run.start_sequence,
            run.end_sequence, run.samples, int(ongoing))


def write(store, taken) -> None:
    """One transaction: counts added to each version's row, runs written (a run going on
    is written again, whole, until it ends), the shadow's opened events."""
    now = utc_now()
    with store.transaction() as db:
        for lane, delta, runs, opened in taken:
            db.execute(
                "INSERT INTO shadow_versions VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)"
                " ON CONFLICT (name, version) DO UPDATE SET"
                " samples = samples + excluded.samples, agreed = agreed + excluded.agreed,"
                " production_opened = production_opened + excluded.production_opened,"
                " shadow_opened = shadow_opened + excluded.shadow_opened,"
                " commands_withheld = commands_withheld + excluded.commands_withheld,"
                " last_seen_at = excluded.last_seen_at",
                (lane.name, lane.version, delta.samples, delta.agreed, delta.production_opened,
                 delta.shadow_opened, delta.commands_withheld, now, now))
            db.executemany(RUN_UPSERT, runs)
            db.executemany("INSERT INTO shadow_alerts VALUES (?, ?, ?, ?, ?, ?, ?)"
                           " ON CONFLICT (alert_id) DO NOTHING",
                           [(e["alert_id"], lane.name, lane.version, e["satellite"],
                             e["sensor"], e["t_s"], json.dumps(e)) for e in opened])


def _disagreement(row) -> dict:
    return {"id": row["id"], "satellite": row["satellite"], "kind": row["kind"],
            "production_model": row["production_model"],
            "production_sensors": json.loads(row["production_sensors"]),
            "shadow_sensors": json.loads(row["shadow_sensors"]),
            "start": {"t_s": row["start_t_s"], "time": row["start_time"],
                      "sequence": row["start_sequence"]},
            "end": {"t_s": row["end_t_s"], "time": row["end_time"],
                    "sequence": row["end_sequence"]},
            "source_session": row["source_session"], "samples": row["samples"],
            "ongoing": bool(row["ongoing"])}


def report(store, name: str, limit: int = 100) -> list[dict]:
    """Per version of `name` that ran as the shadow: its counters, agreement (the fraction
    of samples that agreed; None before any), and its last `limit` disagreement runs and
    opened alerts, oldest first, with how many there are in all."""
    out = []
    for row in store.query("SELECT * FROM shadow_versions WHERE name = ? ORDER BY version",
                           (name,)):
        key = (name, row["version"])
        runs = store.query("SELECT * FROM shadow_disagreements WHERE name = ? AND version = ?"
                           " ORDER BY start_t_s DESC, rowid DESC LIMIT ?", (*key, limit))
        alerts = store.query("SELECT payload FROM shadow_alerts WHERE name = ? AND version = ?"
                             " ORDER BY t_s DESC, rowid DESC LIMIT ?", (*key, limit))
        totals = store.query(
            "SELECT (SELECT COUNT(*) FROM shadow_disagreements WHERE name = ? AND version = ?)"
            " AS runs, (SELECT COUNT(*) FROM shadow_alerts WHERE name = ? AND version = ?)"
            " AS alerts", (*key, *key))[0]
        samples = row["samples"]
        out.append({
            "version": row["version"], "samples": samples, "agreed": row["agreed"],
            "agreement": row["agreed"] / samples if samples else None,
            "alerts_opened": {"production": row["production_opened"],
                              "shadow": row["shadow_opened"]},
            "commands_withheld": row["commands_withheld"],
            "first_seen_at": row["first_seen_at"], "last_seen_at": row["last_seen_at"],
            "disagreements": {"total": totals["runs"],
                              "items": [_disagreement(r) for r in reversed(runs)]},
            "shadow_alerts": {"total": totals["alerts"],
                              "items": [json.loads(a["payload"]) for a in reversed(alerts)]}})
    return out
