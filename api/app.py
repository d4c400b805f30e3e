"""FastAPI app: health, alert history (filtered, paginated), one alert with its events and
commands, acknowledgement. It holds no diagnosis logic: it reads and annotates the store the
diagnosis process writes. OpenAPI at /docs and /openapi.json."""

from __future__ import annotations

from typing import Literal

from fastapi import FastAPI, HTTPException, Query
from pydantic import BaseModel, Field

from fdir.service.store import AlertStore
from fdir.telemetry import SEVERITIES

Severity = Literal["WATCH", "WARNING", "DISTRESS", "CRITICAL"]
assert tuple(Severity.__args__) == SEVERITIES


class Ack(BaseModel):
    by: str = Field(default="operator", min_length=1, max_length=100)


def create_app(db_path: str) -> FastAPI:
    store = AlertStore(db_path)
    app = FastAPI(title="fdir", version="1",
                  description="Alert history of the streaming FDIR service")

    @app.get("/health")
    def health():
        counters = store.counters()
        _, open_alerts = store.alerts(status="open", limit=1)
        return {"status": "ok", "store": db_path, "open_alerts": open_alerts,
                "counters": counters}

    @app.get("/alerts")
    def alerts(satellite: str | None = None, sensor: str | None = None,
               severity: Severity | None = None,
               status: Literal["open", "closed"] | None = None,
               since_t_s: float | None = None, until_t_s: float | None = None,
               limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0)):
        items, total = store.alerts(satellite, sensor, severity, status, since_t_s, until_t_s,
                                    limit, offset)
        return {"total": total, "limit": limit, "offset": offset, "items": items}

    @app.get("/alerts/{alert_id}")
    def alert(alert_id: str):
        found = store.alert(alert_id)
        if found is None:
            raise HTTPException(status_code=404, detail=f"no alert {alert_id}")
        return found

    @app.post("/alerts/{alert_id}/ack")
    def ack(alert_id: str, body: Ack | None = None):
        found = store.ack(alert_id, (body or Ack()).by)
        if found is None:
            raise HTTPException(status_code=404, detail=f"no alert {alert_id}")
        return found

    return app
