"""Alert and command history in SQL, shared by the diagnosis process (writer) and the API
(reader, plus acknowledgements): a SQLite file in WAL mode, or a PostgreSQL database when the
store is given as `postgresql://user@host:port/dbname` (service/store_backends.py). The schema
is the same on both, built by the numbered migrations of service/migrations.py: a store
written by an earlier version gains what is newer when opened.

Besides alerts and commands the store holds each process's latest health snapshot (the
`health` table, one row a component: `diagnose`, or `diagnose/<I>of<N>` for each shard of a
sharded diagnosis, removed when its process stops cleanly), the diagnosis counters (one set a
diagnosis process, under the same component), and the model registry's index
(service/registry.py: `model_versions`, `model_aliases`, `alias_moves`; versions and alias
moves are never updated nor deleted, triggers refuse it), and what the shadow lane of a
diagnosis saw (service/shadow.py: `shadow_versions`, `shadow_disagreements`,
`shadow_alerts`; a shadow's alerts are never in `alerts`), and what each diagnosis did when
a model alias moved (service/model_watch.py: `model_swaps`). Closing a SQLite store
checkpoints the write-ahead log into the main file, so a closed `alerts.db` copied alone is
complete."""

from __future__ import annotations

import json
import logging
import threading
import time
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

from fdir.telemetry import SEVERITIES

from .migrations import SCHEMA_VERSION, TALLIES_REBUILT, TALLY_COLUMNS
from .store_backends import (BadStoreUrl, StoreMissing, StoreUnavailable, is_url, local_name,
                             migrate, open_backend)

REPLY_STATUSES = ("ack", "refused", "no_reply")
NOT_SENT = "not_sent"
"""The reply status of a command decided on replayed telemetry: stored, never sent."""

__all__ = ["AlertStore", "BadStoreUrl", "NOT_SENT", "REPLY_STATUSES", "SCHEMA_VERSION",
           "StoreMissing", "StoreUnavailable", "is_url", "local_name", "utc_now"]

log = logging.getLogger("fdir.store")


def utc_now() -> str:
    """The time now, UTC, as the store writes it (ISO 8601 with Z)."""
    return datetime.now(timezone.utc).isoformat().replace("+00:00", "Z")


class AlertStore:
    def __init__(self, path: str | Path, create: bool = True):
        """Open the store at `path` (a SQLite file, or a postgresql:// URL); with
        create=False a missing store raises StoreMissing and nothing is created (a mistyped
        path must not become a new, empty store). A URL that is not one raises BadStoreUrl,
        a server that cannot be reached StoreUnavailable."""
        self._backend = open_backend(path, create)
        self.path = self._backend.where
        self.dialect = self._backend.dialect
        self.errors = self._backend.errors
        self._lock = threading.Lock()
        try:
            migrate(self._backend)
        except BaseException:
            self._backend.close()
            raise

    @property
    def _db(self):
        return self._backend.db

    def close(self):
        with self._lock:
            self._backend.close()

    @contextmanager
    def _write(self):
        with self._lock, self._backend.write() as db:
            yield db

    @contextmanager
    def transaction(self):
        """The connection inside one write transaction, committed at the end and rolled back
        on an exception, which no other writer of the store can interleave with: what is
        read in it cannot be changed by another process before it is written. Its
        `execute(sql, args)` takes `?` placeholders on both backends."""
        with self._lock, self._backend.exclusive() as db:
            yield db

    def query(self, sql: str, args=()) -> list:
        """The rows of one read-only statement (read by column name)."""
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    def record_event(self, event: dict):
        """One alert event. An alert row is created once, by its `opened` event, and never
        replaced (alert ids are unique), so its acknowledgement is never lost. Its `severity`
        is the event's, its `peak_severity` the worst of every event's; the tallies follow
        both and the status in the same transaction."""
        with self._write() as db:
            db.execute("INSERT INTO alert_events (alert_id, event, t_s, payload)"
                       " VALUES (?, ?, ?, ?)",
                       (event["alert_id"], event["event"], event["t_s"], json.dumps(event)))
            if event["event"] == "opened":
                kind = event.get("kind", "sensor")
                created = db.execute(
                    "INSERT INTO alerts (id, satellite, sensor, severity, status, detector,"
                    " opened_t_s, updated_t_s, opened_time, updated_time, opened_sequence,"
                    " source_session, source_sequence, peak_statistic, threshold, reason,"
                    " created_at, kind, peak_severity)"
                    " VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)"
                    " ON CONFLICT (id) DO NOTHING",
                    (event["alert_id"], event["satellite"], event["sensor"], event["severity"],
                     "open", event["detector"], event["t_s"], event["t_s"], event["time"],
                     event["time"], event["source"]["sequence"], event["source"]["session"],
                     event["source"]["sequence"], event["statistic"], event["threshold"],
                     event["reason"], utc_now(), kind, event["severity"])).rowcount
                if created:
                    _tally(db, {"satellite": event["satellite"], "sensor": event["sensor"],
                                "severity": event["severity"],
                                "peak_severity": event["severity"], "status": "open",
                                "kind": kind, "detector": event["detector"]}, 1)
            else:
                before = db.execute(f"SELECT {', '.join(TALLY_COLUMNS)} FROM alerts"
                                    " WHERE id = ?", (event["alert_id"],)).fetchone()
                closed = event["event"] == "closed"
                was = None if before is None else {c: before[c] for c in TALLY_COLUMNS}
                peak = event["severity"] if was is None else \
                    max(was["peak_severity"], event["severity"], key=SEVERITIES.index)
                db.execute(
                    "UPDATE alerts SET severity = ?, peak_severity = ?, status = ?,"
                    " updated_t_s = ?, updated_time = ?, source_session = ?, source_sequence = ?,"
                    " peak_statistic = CASE WHEN ? > peak_statistic THEN ?"
                    " ELSE peak_statistic END,"
                    " closed_t_s = CASE WHEN ? THEN ? ELSE closed_t_s END,"
                    " close_reason = CASE WHEN ? THEN ? ELSE close_reason END WHERE id = ?",
                    (event["severity"], peak, event["status"], event["t_s"], event["time"],
                     event["source"]["session"], event["source"]["sequence"],
                     event["statistic"], event["statistic"], closed, event["t_s"], closed,
                     event["reason"], event["alert_id"]))
                if was is not None:
                    now = {**was, "severity": event["severity"], "peak_severity": peak,
                           "status": event["status"]}
                    if now != was:
                        _tally(db, was, -1)
                        _tally(db, now, 1)

    def rebuild_tallies(self):
        """Count the alerts into the tallies again (after alerts were written around
        record_event, as a bulk load does)."""
        with self._write() as db:
            for sql in TALLIES_REBUILT:
                db.execute(sql)

    def record_command(self, command: dict, sent: bool = True):
        """A command as sent (or, `sent` false, decided and never sent: its reply status is
        NOT_SENT); sending it again (same id) changes nothing here."""
        with self._write():
            self._db.execute(
                "INSERT INTO commands (id, alert_id, satellite, sensor, action, issued_at,"
                " expires_at, source_sequence, payload, reply_status)"
                " VALUES (?,?,?,?,?,?,?,?,?,?) ON CONFLICT (id) DO NOTHING",
                (command["command_id"], command["alert_id"], command["satellite"],
                 command["sensor"], command["action"], command["issued_at"],
                 command["expires_at"], command["source"]["sequence"], json.dumps(command),
                 None if sent else NOT_SENT))

    def record_reply(self, command_id: str, status: str, reason: str, latency_ms: float | None):
        """The outcome of one attempt: ack, refused, or no_reply (nothing came back)."""
        if status not in REPLY_STATUSES:
            raise ValueError(f"reply status must be one of {REPLY_STATUSES}")
        with self._write():
            self._db.execute("UPDATE commands SET reply_status = ?, reply_reason = ?,"
                             " latency_ms = ?, attempts = attempts + 1, replied_at = ?"
                             " WHERE id = ?",
                             (status, reason, latency_ms, utc_now(), command_id))

    def record_model_swap(self, name: str, session: str, record: dict):
        """One thing a diagnosis did about a model alias (service/model_watch.py's record):
        swapped to a version, refused one (its reason), or stopped serving a cleared one."""
        with self._write():
            self._db.execute(
                "INSERT INTO model_swaps (name, role, outcome, from_model, to_model, reason,"
                " swap_ms, carried, rebuilt, at, diagnosis_session)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (name, record["role"], record["outcome"], record.get("from"),
                 record.get("to"), record.get("reason", ""), record.get("swap_ms"),
                 json.dumps(record.get("carried", [])), json.dumps(record.get("rebuilt", [])),
                 utc_now(), session))

    def model_swaps(self, name: str, limit: int = 100) -> list[dict]:
        """The last `limit` swap records of a model, oldest first."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM model_swaps WHERE name = ? ORDER BY id DESC"
                                    " LIMIT ?", (name, limit)).fetchall()
        out = [dict(r) for r in reversed(rows)]
        for row in out:
            row["carried"], row["rebuilt"] = json.loads(row["carried"]), json.loads(row["rebuilt"])
        return out

    def set_counters(self, counters: dict, component: str = "diagnose"):
        """Replace the named counters of one diagnosis process (`component`, as its health
        row is named); the other processes' are left as they are."""
        with self._write():
            self._db.executemany("INSERT INTO counters (component, name, value) VALUES (?, ?, ?)"
                                 " ON CONFLICT (component, name)"
                                 " DO UPDATE SET value = excluded.value",
                                 [(component, name, value) for name, value in counters.items()])

    def counters(self) -> dict:
        """{name: value summed over every diagnosis process that saved counters here}: each
        process's are those of its latest run (a stopped one's last counts stay in)."""
        with self._lock:
            rows = self._db.execute("SELECT name, CAST(SUM(value) AS BIGINT) AS value"
                                    " FROM counters GROUP BY name").fetchall()
        return {r["name"]: r["value"] for r in rows}

    def write_health(self, component: str, payload: dict):
        """Replace `component`'s health snapshot, stamped with the current Unix time."""
        with self._write():
            self._upsert_health(component, payload)

    def _upsert_health(self, component: str, payload: dict):
        self._db.execute("INSERT INTO health VALUES (?, ?, ?) ON CONFLICT (component)"
                         " DO UPDATE SET payload = excluded.payload,"
                         " updated_at = excluded.updated_at",
                         (component, json.dumps(payload), time.time()))

    def remove_health(self, component: str, session: str | None = None) -> bool:
        """Delete `component`'s health snapshot (a process stopping cleanly); given
        `session`, only if the snapshot is that session's, so that a process stopping does
        not remove the row a successor under the same component already wrote. Whether a
        row went."""
        with self._lock, self._backend.exclusive() as db:
            row = db.execute("SELECT payload FROM health WHERE component = ?",
                             (component,)).fetchone()
            if row is None:
                return False
            if session is not None:
                try:
                    written_by = json.loads(row["payload"]).get("session")
                except (ValueError, AttributeError):
                    written_by = None
                if written_by != session:
                    return False
            db.execute("DELETE FROM health WHERE component = ?", (component,))
            return True

    def read_health(self) -> dict[str, dict]:
        """{component: {"payload": its last snapshot, "updated_at": Unix time in s}}."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM health").fetchall()
        return {r["component"]: {"payload": json.loads(r["payload"]),
                                 "updated_at": r["updated_at"]} for r in rows}

    def check_writable(self, component: str, payload: dict, timeout_s: float = 1.0):
        """Write `component`'s heartbeat row, waiting at most timeout_s for another writer's
        locks; raises one of `errors` when the store cannot be written. A committed row,
        since on SQLite BEGIN IMMEDIATE alone succeeds on a read-only file."""
        with self._lock, self._backend.write_within(timeout_s):
            self._upsert_health(component, payload)

    def alert_counts(self) -> dict[tuple[str, str], int]:
        """{(peak severity, status): number of alerts}: an alert counts under the worst
        severity it reached (the one it was paged as), whatever it is now."""
        with self._lock:
            rows = self._db.execute("SELECT peak_severity, status, CAST(SUM(n) AS BIGINT) AS n"
                                    " FROM alert_tallies GROUP BY peak_severity, status"
                                    " HAVING SUM(n) > 0").fetchall()
        return {(r["peak_severity"], r["status"]): r["n"] for r in rows}

    def command_counts(self) -> dict[str | None, int]:
        """{reply status (None: no reply recorded yet): number of commands}."""
        with self._lock:
            rows = self._db.execute("SELECT reply_status, COUNT(*) AS n FROM commands"
                                    " GROUP BY reply_status").fetchall()
        return {r["reply_status"]: r["n"] for r in rows}

    def command_latencies_ms(self) -> list[tuple[str, float]]:
        """(reply status, latency in ms) of every command whose latency was measured."""
        with self._lock:
            rows = self._db.execute("SELECT reply_status, latency_ms FROM commands"
                                    " WHERE latency_ms IS NOT NULL").fetchall()
        return [(r["reply_status"], r["latency_ms"]) for r in rows]

    def alerts(self, satellite=None, sensor=None, severity=None, status=None, since_t_s=None,
               until_t_s=None, limit=100, offset=0, kind=None, model=None,
               peak_severity=None) -> tuple[list[dict], int]:
        """(alerts, how many match) by the given filters; `severity` is what an alert is now,
        `peak_severity` the worst it reached; `model` is the version that raised them as
        alerts name it: a registered `name@n` (whatever its content version), or the whole
        `detector` field."""
        where, args = [], []
        if model is not None:
            where.append("(detector = ? OR substr(detector, 1, ?) = ?)")
            args += [model, len(model) + 2, model + " ("]
        for column, value in (("satellite", satellite), ("sensor", sensor),
                              ("severity", severity), ("peak_severity", peak_severity),
                              ("status", status), ("kind", kind)):
            if value is not None:
                where.append(f"{column} = ?")
                args.append(value)
        if since_t_s is not None:
            where.append("opened_t_s >= ?")
            args.append(since_t_s)
        if until_t_s is not None:
            where.append("opened_t_s <= ?")
            args.append(until_t_s)
        clause = (" WHERE " + " AND ".join(where)) if where else ""
        # the tallies have every column filtered on but the time
        counted = "alert_tallies" if since_t_s is None and until_t_s is None else "alerts"
        summed = "CAST(COALESCE(SUM(n), 0) AS BIGINT)" if counted == "alert_tallies" \
            else "COUNT(*)"
        with self._lock:
            total = self._db.execute(f"SELECT {summed} AS n FROM {counted}{clause}",
                                     args).fetchone()["n"]
            if offset >= total:
                return [], total
            # the ids first, from an index alone, then only the page's rows: the rows
            # skipped by the offset are never read
            rows = self._db.execute(
                f"SELECT * FROM alerts WHERE id IN (SELECT id FROM alerts{clause}"
                " ORDER BY opened_t_s, id LIMIT ? OFFSET ?) ORDER BY opened_t_s, id",
                args + [limit, offset]).fetchall()
        return [_alert(r) for r in rows], total

    def satellites(self) -> list[str]:
        """Every satellite with an alert in the store, sorted: one index probe a satellite
        (alerts_by_satellite leads with it), not a scan of the alerts."""
        with self._lock:
            rows = self._db.execute(
                "WITH RECURSIVE s(satellite) AS (SELECT MIN(satellite) FROM alerts UNION ALL"
                " SELECT (SELECT MIN(satellite) FROM alerts WHERE satellite > s.satellite)"
                " FROM s WHERE s.satellite IS NOT NULL)"
                " SELECT satellite FROM s WHERE satellite IS NOT NULL").fetchall()
        return [r["satellite"] for r in rows]

    def open_alerts(self) -> list[dict]:
        """Every alert still open (what a restarted diagnosis takes over)."""
        return self.alerts(status="open", limit=1_000_000)[0]

    def alert(self, alert_id: str) -> dict | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM alerts WHERE id = ?", (alert_id,)).fetchone()
            if row is None:
                return None
            events = self._db.execute("SELECT payload FROM alert_events WHERE alert_id = ?"
                                      " ORDER BY t_s, rowid", (alert_id,)).fetchall()
            commands = self._db.execute("SELECT * FROM commands WHERE alert_id = ?"
                                        " ORDER BY issued_at", (alert_id,)).fetchall()
        out = _alert(row)
        out["events"] = [json.loads(e["payload"]) for e in events]
        out["commands"] = [_command(c) for c in commands]
        return out

    def ack(self, alert_id: str, by: str) -> dict | None:
        with self._write():
            changed = self._db.execute(
                "UPDATE alerts SET acked = 1, acked_at = COALESCE(acked_at, ?),"
                " acked_by = COALESCE(acked_by, ?) WHERE id = ?", (utc_now(), by, alert_id)).rowcount
        return self.alert(alert_id) if changed else None

    def commands(self) -> list[dict]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM commands ORDER BY issued_at, rowid").fetchall()
        return [_command(r) for r in rows]

    def events(self) -> list[dict]:
        """Every alert event, in the order they were recorded."""
        with self._lock:
            rows = self._db.execute("SELECT payload FROM alert_events ORDER BY rowid").fetchall()
        return [json.loads(r["payload"]) for r in rows]


def _alert(row) -> dict:
    out = {k: row[k] for k in row.keys()}
    out["acked"] = bool(out["acked"])
    out["source"] = {"session": out.pop("source_session"), "sequence": out.pop("source_sequence")}
    return out


def _command(row) -> dict:
    """A command row without its payload nor PostgreSQL's ordering column."""
    return {k: row[k] for k in row.keys() if k not in ("payload", "rowid")}


def _tally(db, key: dict, change: int) -> None:
    """Add `change` to the tally of the alerts whose TALLY_COLUMNS are `key`."""
    db.execute(f"INSERT INTO alert_tallies ({', '.join(TALLY_COLUMNS)}, n)"
               f" VALUES ({', '.join('?' for _ in TALLY_COLUMNS)}, ?)"
               f" ON CONFLICT ({', '.join(TALLY_COLUMNS)})"
               " DO UPDATE SET n = alert_tallies.n + excluded.n",
               (*(key[c] for c in TALLY_COLUMNS), change))
