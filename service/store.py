"""Alert and command history in SQL: SQLite in WAL mode, one file, shared by the diagnosis
process (writer) and the API (reader, plus acknowledgements). A file written by an earlier
version gains the newer columns when opened (PRAGMA user_version numbers the schema).

Besides alerts and commands the store holds each process's latest health snapshot (the
`health` table, one row a component), the diagnosis counters, and the model registry's index
(service/registry.py: `model_versions`, `model_aliases`, `alias_moves`; versions and alias
moves are never updated nor deleted, triggers refuse it), and what the shadow lane of a
diagnosis saw (service/shadow.py: `shadow_versions`, `shadow_disagreements`,
`shadow_alerts`; a shadow's alerts are never in `alerts`), and what each diagnosis did when
a model alias moved (service/model_watch.py: `model_swaps`). Closing checkpoints the
write-ahead log into the main file, so a closed `alerts.db` copied alone is complete."""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS alerts (
    id TEXT PRIMARY KEY, satellite TEXT NOT NULL, sensor TEXT NOT NULL,
    severity TEXT NOT NULL, status TEXT NOT NULL, detector TEXT NOT NULL,
    opened_t_s REAL NOT NULL, updated_t_s REAL NOT NULL, closed_t_s REAL,
    opened_sequence INTEGER NOT NULL, peak_statistic REAL NOT NULL, threshold REAL NOT NULL,
    reason TEXT NOT NULL, created_at TEXT NOT NULL,
    acked INTEGER NOT NULL DEFAULT 0, acked_at TEXT, acked_by TEXT);
CREATE INDEX IF NOT EXISTS alerts_by_time ON alerts (satellite, opened_t_s);
CREATE TABLE IF NOT EXISTS alert_events (
    alert_id TEXT NOT NULL, event TEXT NOT NULL, t_s REAL NOT NULL, payload TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS commands (
    id TEXT PRIMARY KEY, alert_id TEXT, satellite TEXT NOT NULL, sensor TEXT NOT NULL,
    action TEXT NOT NULL, issued_at TEXT NOT NULL, payload TEXT NOT NULL,
    reply_status TEXT, reply_reason TEXT, latency_ms REAL);
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS health (
    component TEXT PRIMARY KEY, payload TEXT NOT NULL, updated_at REAL NOT NULL);
CREATE TABLE IF NOT EXISTS model_versions (
    name TEXT NOT NULL, version INTEGER NOT NULL, bundle TEXT NOT NULL,
    card_sha256 TEXT NOT NULL, files TEXT NOT NULL, bytes INTEGER NOT NULL,
    registered_at TEXT NOT NULL, registered_by TEXT NOT NULL, PRIMARY KEY (name, version));
CREATE TABLE IF NOT EXISTS model_aliases (
    name TEXT NOT NULL, alias TEXT NOT NULL, version INTEGER NOT NULL,
    move_id INTEGER NOT NULL, PRIMARY KEY (name, alias));
CREATE TABLE IF NOT EXISTS alias_moves (
    id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL, alias TEXT NOT NULL,
    from_version INTEGER, to_version INTEGER, moved_by TEXT NOT NULL, moved_at TEXT NOT NULL,
    reason TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS shadow_versions (
    name TEXT NOT NULL, version INTEGER NOT NULL, samples INTEGER NOT NULL,
    agreed INTEGER NOT NULL, production_opened INTEGER NOT NULL,
    shadow_opened INTEGER NOT NULL, commands_withheld INTEGER NOT NULL,
    first_seen_at TEXT NOT NULL, last_seen_at TEXT NOT NULL, PRIMARY KEY (name, version));
CREATE TABLE IF NOT EXISTS shadow_disagreements (
    id TEXT PRIMARY KEY, name TEXT NOT NULL, version INTEGER NOT NULL,
    satellite TEXT NOT NULL, kind TEXT NOT NULL, production_model TEXT NOT NULL,
    production_sensors TEXT NOT NULL, shadow_sensors TEXT NOT NULL,
    start_t_s REAL NOT NULL, end_t_s REAL NOT NULL, start_time TEXT NOT NULL,
    end_time TEXT NOT NULL, source_session TEXT NOT NULL, start_sequence INTEGER NOT NULL,
    end_sequence INTEGER NOT NULL, samples INTEGER NOT NULL, ongoing INTEGER NOT NULL);
CREATE INDEX IF NOT EXISTS shadow_disagreements_by_version
    ON shadow_disagreements (name, version, start_t_s);
CREATE TABLE IF NOT EXISTS shadow_alerts (
    alert_id TEXT PRIMARY KEY, name TEXT NOT NULL, version INTEGER NOT NULL,
    satellite TEXT NOT NULL, sensor TEXT NOT NULL, t_s REAL NOT NULL, payload TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS shadow_alerts_by_version ON shadow_alerts (name, version, t_s);
CREATE TABLE IF NOT EXISTS model_swaps (
    id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL, role TEXT NOT NULL,
    outcome TEXT NOT NULL, from_model TEXT, to_model TEXT, reason TEXT NOT NULL,
    swap_ms REAL, carried TEXT NOT NULL, rebuilt TEXT NOT NULL, at TEXT NOT NULL,
    diagnosis_session TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS model_swaps_by_name ON model_swaps (name, id);
CREATE TRIGGER IF NOT EXISTS model_versions_not_updated BEFORE UPDATE ON model_versions
    BEGIN SELECT RAISE(ABORT, 'model versions are immutable'); END;
CREATE TRIGGER IF NOT EXISTS model_versions_not_deleted BEFORE DELETE ON model_versions
    BEGIN SELECT RAISE(ABORT, 'model versions are immutable'); END;
CREATE TRIGGER IF NOT EXISTS alias_moves_not_updated BEFORE UPDATE ON alias_moves
    BEGIN SELECT RAISE(ABORT, 'the alias history is append-only'); END;
CREATE TRIGGER IF NOT EXISTS alias_moves_not_deleted BEFORE DELETE ON alias_moves
    BEGIN SELECT RAISE(ABORT, 'the alias history is append-only'); END;
"""
# Columns added since the first release of the store, added in place to an older file.
COLUMNS_ADDED = {
    "alerts": [("opened_time", "TEXT"), ("updated_time", "TEXT"), ("source_session", "TEXT"),
               ("source_sequence", "INTEGER"), ("close_reason", "TEXT"),
               ("kind", "TEXT NOT NULL DEFAULT 'sensor'")],
    "commands": [("expires_at", "TEXT"), ("source_sequence", "INTEGER"),
                 ("attempts", "INTEGER NOT NULL DEFAULT 0"), ("replied_at", "TEXT")],
}
SCHEMA_VERSION = 6  # 4: the model registry's tables; 5: the shadow lane's; 6: model swaps
REPLY_STATUSES = ("ack", "refused", "no_reply")
BUSY_TIMEOUT_S = 10.0

log = logging.getLogger("fdir.store")


def utc_now() -> str:
    """The time now, UTC, as the store writes it (ISO 8601 with Z)."""
    return datetime.now(timezone.utc).isoformat().replace("+00:00", "Z")


class StoreMissing(FileNotFoundError):
    """The store file does not exist and creating it was not asked for."""


class AlertStore:
    def __init__(self, path: str | Path, create: bool = True):
        """Open the store at `path`; with create=False a missing file raises StoreMissing and
        nothing is created (a mistyped path must not become a new, empty store)."""
        self.path = str(path)
        if not create and not Path(self.path).is_file():
            raise StoreMissing(f"no alert store at {self.path}: check the path, or pass"
                               " --create-db to start with an empty one")
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=BUSY_TIMEOUT_S)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(SCHEMA)
        self._migrate()
        self._db.commit()

    def _migrate(self):
        if self._db.execute("PRAGMA user_version").fetchone()[0] >= SCHEMA_VERSION:
            return
        for table, columns in COLUMNS_ADDED.items():
            have = {r["name"] for r in self._db.execute(f"PRAGMA table_info({table})")}
            for name, kind in columns:
                if name not in have:
                    self._db.execute(f"ALTER TABLE {table} ADD COLUMN {name} {kind}")
        self._db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")

    def close(self):
        """Checkpoint the write-ahead log into the main file, then close. SQLite does this by
        itself only when the last connection to the file closes, and the API or a second
        process often still holds one."""
        with self._lock:
            try:
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            except sqlite3.Error as e:
                log.warning("store %s: checkpoint on close failed: %s", self.path, e)
            self._db.close()

    @contextmanager
    def transaction(self):
        """The connection inside one write transaction, committed at the end and rolled back
        on an exception. BEGIN IMMEDIATE takes the write lock at once, so that what is read
        in it cannot be changed by another process before it is written."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.rollback()
                raise
            self._db.commit()

    def query(self, sql: str, args=()) -> list[sqlite3.Row]:
        """The rows of one read-only statement."""
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    def record_event(self, event: dict):
        """One alert event. An alert row is created once, by its `opened` event, and never
        replaced (alert ids are unique), so its acknowledgement is never lost."""
        with self._lock, self._db:
            self._db.execute("INSERT INTO alert_events VALUES (?, ?, ?, ?)",
                             (event["alert_id"], event["event"], event["t_s"],
                              json.dumps(event)))
            if event["event"] == "opened":
                self._db.execute(
                    "INSERT INTO alerts (id, satellite, sensor, severity, status, detector,"
                    " opened_t_s, updated_t_s, opened_time, updated_time, opened_sequence,"
                    " source_session, source_sequence, peak_statistic, threshold, reason,"
                    " created_at, kind) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)"
                    " ON CONFLICT (id) DO NOTHING",
                    (event["alert_id"], event["satellite"], event["sensor"], event["severity"],
                     "open", event["detector"], event["t_s"], event["t_s"], event["time"],
                     event["time"], event["source"]["sequence"], event["source"]["session"],
                     event["source"]["sequence"], event["statistic"], event["threshold"],
                     event["reason"], utc_now(), event.get("kind", "sensor")))
            else:
                closed = event["event"] == "closed"
                self._db.execute(
                    "UPDATE alerts SET severity = ?, status = ?, updated_t_s = ?,"
                    " updated_time = ?, source_session = ?, source_sequence = ?,"
                    " peak_statistic = MAX(peak_statistic, ?),"
                    " closed_t_s = CASE WHEN ? THEN ? ELSE closed_t_s END,"
                    " close_reason = CASE WHEN ? THEN ? ELSE close_reason END WHERE id = ?",
                    (event["severity"], event["status"], event["t_s"], event["time"],
                     event["source"]["session"], event["source"]["sequence"],
                     event["statistic"], closed, event["t_s"], closed, event["reason"],
                     event["alert_id"]))

    def record_command(self, command: dict):
        """A command as sent; sending it again (same id) changes nothing here."""
        with self._lock, self._db:
            self._db.execute(
                "INSERT INTO commands (id, alert_id, satellite, sensor, action, issued_at,"
                " expires_at, source_sequence, payload) VALUES (?,?,?,?,?,?,?,?,?)"
                " ON CONFLICT (id) DO NOTHING",
                (command["command_id"], command["alert_id"], command["satellite"],
                 command["sensor"], command["action"], command["issued_at"],
                 command["expires_at"], command["source"]["sequence"], json.dumps(command)))

    def record_reply(self, command_id: str, status: str, reason: str, latency_ms: float | None):
        """The outcome of one attempt: ack, refused, or no_reply (nothing came back)."""
        if status not in REPLY_STATUSES:
            raise ValueError(f"reply status must be one of {REPLY_STATUSES}")
        with self._lock, self._db:
            self._db.execute("UPDATE commands SET reply_status = ?, reply_reason = ?,"
                             " latency_ms = ?, attempts = attempts + 1, replied_at = ?"
                             " WHERE id = ?",
                             (status, reason, latency_ms, utc_now(), command_id))

    def record_model_swap(self, name: str, session: str, record: dict):
        """One thing a diagnosis did about a model alias (service/model_watch.py's record):
        swapped to a version, refused one (its reason), or stopped serving a cleared one."""
        with self._lock, self._db:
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

    def set_counters(self, counters: dict):
        with self._lock, self._db:
            self._db.executemany("INSERT OR REPLACE INTO counters VALUES (?, ?)",
                                 list(counters.items()))

    def counters(self) -> dict:
        with self._lock:
            return {r["name"]: r["value"] for r in self._db.execute("SELECT * FROM counters")}

    def write_health(self, component: str, payload: dict):
        """Replace `component`'s health snapshot, stamped with the current Unix time."""
        with self._lock, self._db:
            self._upsert_health(component, payload)

    def _upsert_health(self, component: str, payload: dict):
        self._db.execute("INSERT INTO health VALUES (?, ?, ?) ON CONFLICT (component)"
                         " DO UPDATE SET payload = excluded.payload,"
                         " updated_at = excluded.updated_at",
                         (component, json.dumps(payload), time.time()))

    def read_health(self) -> dict[str, dict]:
        """{component: {"payload": its last snapshot, "updated_at": Unix time in s}}."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM health").fetchall()
        return {r["component"]: {"payload": json.loads(r["payload"]),
                                 "updated_at": r["updated_at"]} for r in rows}

    def check_writable(self, component: str, payload: dict, timeout_s: float = 1.0):
        """Write `component`'s heartbeat row, waiting at most timeout_s for another writer's
        lock; raises sqlite3.Error when the store cannot be written. A committed row, since
        BEGIN IMMEDIATE alone succeeds on a read-only file."""
        with self._lock:
            self._db.execute(f"PRAGMA busy_timeout = {int(timeout_s * 1e3)}")
            try:
                with self._db:
                    self._upsert_health(component, payload)
            finally:
                self._db.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1e3)}")

    def alert_counts(self) -> dict[tuple[str, str], int]:
        """{(severity, status): number of alerts}."""
        with self._lock:
            rows = self._db.execute("SELECT severity, status, COUNT(*) AS n FROM alerts"
                                    " GROUP BY severity, status").fetchall()
        return {(r["severity"], r["status"]): r["n"] for r in rows}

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
               until_t_s=None, limit=100, offset=0, kind=None,
               model=None) -> tuple[list[dict], int]:
        """(alerts, how many match) by the given filters; `model` is the version that raised
        them as alerts name it: a registered `name@n` (whatever its content version), or the
        whole `detector` field."""
        where, args = [], []
        if model is not None:
            where.append("(detector = ? OR substr(detector, 1, ?) = ?)")
            args += [model, len(model) + 2, model + " ("]
        for column, value in (("satellite", satellite), ("sensor", sensor),
                              ("severity", severity), ("status", status), ("kind", kind)):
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
        with self._lock:
            total = self._db.execute(f"SELECT COUNT(*) FROM alerts{clause}", args).fetchone()[0]
            rows = self._db.execute(
                f"SELECT * FROM alerts{clause} ORDER BY opened_t_s, id LIMIT ? OFFSET ?",
                args + [limit, offset]).fetchall()
        return [_alert(r) for r in rows], total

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
        out["commands"] = [{k: c[k] for k in c.keys() if k != "payload"} for c in commands]
        return out

    def ack(self, alert_id: str, by: str) -> dict | None:
        with self._lock, self._db:
            changed = self._db.execute(
                "UPDATE alerts SET acked = 1, acked_at = COALESCE(acked_at, ?),"
                " acked_by = COALESCE(acked_by, ?) WHERE id = ?", (utc_now(), by, alert_id)).rowcount
        return self.alert(alert_id) if changed else None

    def commands(self) -> list[dict]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM commands ORDER BY issued_at, rowid").fetchall()
        return [{k: r[k] for k in r.keys() if k != "payload"} for r in rows]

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
