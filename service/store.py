"""Alert and command history in SQL: SQLite in WAL mode, one file, shared by the diagnosis
process (writer) and the API (reader, plus acknowledgements)."""

from __future__ import annotations

import json
import sqlite3
import threading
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
"""


def _now() -> str:
    return datetime.now(timezone.utc).isoformat().replace("+00:00", "Z")


class AlertStore:
    def __init__(self, path: str | Path):
        self.path = str(path)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=10.0)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(SCHEMA)
        self._db.commit()

    def close(self):
        with self._lock:
            self._db.close()

    def record_event(self, event: dict):
        with self._lock, self._db:
            self._db.execute("INSERT INTO alert_events VALUES (?, ?, ?, ?)",
                             (event["alert_id"], event["event"], event["t_s"],
                              json.dumps(event)))
            if event["event"] == "opened":
                self._db.execute(
                    "INSERT OR REPLACE INTO alerts (id, satellite, sensor, severity, status,"
                    " detector, opened_t_s, updated_t_s, opened_sequence, peak_statistic,"
                    " threshold, reason, created_at) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                    (event["alert_id"], event["satellite"], event["sensor"], event["severity"],
                     "open", event["detector"], event["t_s"], event["t_s"], event["sequence"],
                     event["statistic"], event["threshold"], event["reason"], _now()))
            else:
                self._db.execute(
                    "UPDATE alerts SET severity = ?, status = ?, updated_t_s = ?,"
                    " peak_statistic = MAX(peak_statistic, ?),"
                    " closed_t_s = CASE WHEN ? = 'closed' THEN ? ELSE closed_t_s END"
                    " WHERE id = ?",
                    (event["severity"], event["status"], event["t_s"], event["statistic"],
                     event["status"], event["t_s"], event["alert_id"]))

    def record_command(self, command: dict):
        with self._lock, self._db:
            self._db.execute(
                "INSERT OR REPLACE INTO commands (id, alert_id, satellite, sensor, action,"
                " issued_at, payload) VALUES (?,?,?,?,?,?,?)",
                (command["command_id"], command["alert_id"], command["satellite"],
                 command["sensor"], command["action"], command["issued_at"], json.dumps(command)))

    def record_reply(self, command_id: str, status: str, reason: str, latency_ms: float | None):
        with self._lock, self._db:
            self._db.execute("UPDATE commands SET reply_status = ?, reply_reason = ?,"
                             " latency_ms = ? WHERE id = ?",
                             (status, reason, latency_ms, command_id))

    def set_counters(self, counters: dict):
        with self._lock, self._db:
            self._db.executemany("INSERT OR REPLACE INTO counters VALUES (?, ?)",
                                 list(counters.items()))

    def counters(self) -> dict:
        with self._lock:
            return {r["name"]: r["value"] for r in self._db.execute("SELECT * FROM counters")}

    def alerts(self, satellite=None, sensor=None, severity=None, status=None, since_t_s=None,
               until_t_s=None, limit=100, offset=0) -> tuple[list[dict], int]:
        where, args = [], []
        for column, value in (("satellite", satellite), ("sensor", sensor),
                              ("severity", severity), ("status", status)):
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
                " acked_by = COALESCE(acked_by, ?) WHERE id = ?", (_now(), by, alert_id)).rowcount
        return self.alert(alert_id) if changed else None

    def commands(self) -> list[dict]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM commands ORDER BY issued_at").fetchall()
        return [{k: r[k] for k in r.keys() if k != "payload"} for r in rows]


def _alert(row) -> dict:
    out = {k: row[k] for k in row.keys()}
    out["acked"] = bool(out["acked"])
    return out
