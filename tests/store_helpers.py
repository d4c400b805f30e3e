"""Alert events and commands as the diagnosis process stores them, for filling a real store
in the store and API tests."""

from __future__ import annotations

from fdir.service.store import AlertStore


def event(alert_id: str, kind: str = "opened", severity: str = "WARNING", t_s: float = 60.0,
          satellite: str = "sat-1", sensor: str = "sun_sensor") -> dict:
    return {"alert_id": alert_id, "event": kind, "satellite": satellite, "sensor": sensor,
            "severity": severity, "status": "closed" if kind == "closed" else "open",
            "detector": "test", "t_s": t_s, "time": f"2026-06-21T00:{int(t_s) // 60:02d}:00Z",
            "source": {"session": "s1", "sequence": int(t_s)}, "statistic": 40.0,
            "threshold": 25.9, "reason": f"test {kind}"}


def command(command_id: str, alert_id: str, satellite: str = "sat-1",
            sensor: str = "sun_sensor") -> dict:
    return {"command_id": command_id, "alert_id": alert_id, "satellite": satellite,
            "sensor": sensor, "action": "exclude", "issued_at": "2026-06-21T00:01:00Z",
            "expires_at": "2026-06-21T00:02:00Z", "source": {"sequence": 60}}


def fill(store: AlertStore) -> None:
    """Four alerts (two closed), four commands: two acked, one refused, one not replied to."""
    store.record_event(event("sat-1-1", severity="WARNING", t_s=60.0))
    store.record_event(event("sat-1-2", severity="CRITICAL", t_s=120.0, sensor="magnetometer"))
    store.record_event(event("sat-2-1", severity="WATCH", t_s=180.0, satellite="sat-2"))
    store.record_event(event("sat-2-2", severity="DISTRESS", t_s=240.0, satellite="sat-2"))
    store.record_event(event("sat-1-1", kind="closed", severity="WARNING", t_s=300.0))
    store.record_event(event("sat-2-1", kind="closed", severity="WATCH", t_s=360.0,
                             satellite="sat-2"))
    for cid, alert_id, reply, latency_ms in (("c1", "sat-1-1", "ack", 3.5),
                                              ("c2", "sat-1-2", "ack", 42.0),
                                              ("c3", "sat-2-2", "refused", 7.0),
                                              ("c4", "sat-2-2", None, None)):
        store.record_command(command(cid, alert_id))
        if reply is not None:
            store.record_reply(cid, reply, "test", latency_ms)
    store.set_counters({"samples": 1234, "dropped_schema": 5, "dropped_stale": 2,
                        "commands_ack": 2})
