"""The operator's dashboard, added to the app by `add_routes`: the page at `/` (static files
installed with the package, the charting library uPlot vendored under
`static/vendor/uplot/`, no external request), `GET /fleet` (every satellite's state, for
the fleet view) and `GET /live`, a server-sent event stream of the live feed (api/live.py;
absent when the API has no Zenoh session).

A satellite's state is the worst of: the severity of its open sensor alerts (nominal when
none), and `telemetry gap` when an operational alert of it is open (a telemetry gap or a lost
process) or its last sample is older than `gap_s`. States rank nominal < watch < warning <
telemetry gap < distress < critical: a satellite that stopped talking outranks a warning on
one of its sensors, not a sensor already in distress.

The stream sends `snapshot` (every satellite's points kept) first and again whenever the
reader fell behind what the feed keeps, then `points` (a list) and `alert` (one alert event)
as they come, polled every `POLL_S`; `retry` tells the browser to reconnect within a second
when the connection drops, and the new connection starts with a snapshot.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from pathlib import Path
from typing import Literal

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from fdir.service.store import AlertStore
from fdir.telemetry import SEVERITIES

from .health import diagnosis_rows
from .live import LiveFeed

STATIC = Path(__file__).parent / "static"
UPLOT_VERSION = "1.6.32"
POLL_S = 0.1
RETRY_MS = 1000
GAP_S = 5.0
STATES = ("nominal", "watch", "warning", "telemetry gap", "distress", "critical")
State = Literal["nominal", "watch", "warning", "telemetry gap", "distress", "critical"]
assert tuple(State.__args__) == STATES
OPEN_ALERTS_READ = 10_000
# the browser itself refuses any request beyond this server (the favicon is an empty data:
# URL; the charts' inline styles are the library's)
CSP = ("default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; "
       "script-src 'self'; connect-src 'self'; frame-ancestors 'none'; form-action 'none'")


class OpenAlert(BaseModel):
    id: str
    kind: str
    sensor: str
    severity: str = Field(description="What the alert is now")
    peak_severity: str = Field(description="The worst severity it reached")
    opened_time: str | None
    acked: bool


class SatelliteState(BaseModel):
    satellite: str
    state: State
    rank: int = Field(description="The state's index in nominal .. critical")
    excluded: list[str] | None = Field(description="Sensors the estimator leaves out, from its "
                                                   "last estimate (null without the live feed)")
    last_sample_age_s: float | None
    mode: str | None
    model_version: str | None = Field(description="The model the diagnosis serves")
    open_alerts: list[OpenAlert]


class Fleet(BaseModel):
    live: bool = Field(description="The API has a Zenoh session feeding /live")
    checked_at_unix_s: float
    model_version: str | None
    satellites: list[SatelliteState] = Field(description="Worst state first")
    history_only: list[str] = Field(
        description="Satellites with alerts in the store that are neither live, reported by "
                    "a diagnosis nor with an alert open: their history is under /alerts")


def state_of(open_alerts: list[dict], age_s: float | None, gap_s: float = GAP_S) -> str:
    """The state of a satellite from its open alerts and the age of its last sample."""
    rank = 0
    for alert in open_alerts:
        if alert["kind"] == "sensor":
            rank = max(rank, STATES.index(alert["severity"].lower()))
        else:
            rank = max(rank, STATES.index("telemetry gap"))
    if age_s is not None and age_s > gap_s:
        rank = max(rank, STATES.index("telemetry gap"))
    return STATES[rank]


def fleet(store: AlertStore, feed: LiveFeed | None, gap_s: float = GAP_S) -> Fleet:
    """Every satellite the store, the diagnosis processes' snapshots (every worker's of a
    sharded diagnosis: a satellite's age and model from the freshest snapshot holding it;
    the fleet's model from the freshest snapshot) or the live feed knows of."""
    now = time.time()
    reported: dict[str, dict] = {}  # satellite -> what the freshest snapshot holding it says
    model_of: dict[str, str | None] = {}  # satellite -> the model its worker serves
    model_version = None
    for position, (_, row) in enumerate(diagnosis_rows(store.read_health())):
        snapshot = row["payload"] if isinstance(row["payload"], dict) else {}
        served = snapshot.get("model_version")
        served = served if isinstance(served, str) else None
        if position == 0:
            model_version = served
        satellites = snapshot.get("satellites")
        for sat, health in (satellites if isinstance(satellites, dict) else {}).items():
            if sat not in reported and isinstance(health, dict):
                reported[sat], model_of[sat] = health, served
    latest = feed.latest() if feed is not None else {}
    by_satellite: dict[str, list[dict]] = {}
    for alert in store.alerts(status="open", limit=OPEN_ALERTS_READ)[0]:
        by_satellite.setdefault(alert["satellite"], []).append(alert)
    rows = []
    for sat in sorted(set(reported) | set(latest) | set(by_satellite)):
        live = latest.get(sat)
        age_s = None
        if live is not None and live["seen_unix_s"] is not None:
            age_s = now - live["seen_unix_s"]
        elif sat in reported and reported[sat].get("last_sample_unix_s") is not None:
            age_s = now - reported[sat]["last_sample_unix_s"]
        alerts = by_satellite.get(sat, [])
        state = state_of(alerts, age_s, gap_s)
        rows.append(SatelliteState(
            satellite=sat, state=state, rank=STATES.index(state),
            excluded=None if live is None else live["excluded"], last_sample_age_s=age_s,
            mode=None if live is None else live["mode"],
            model_version=model_of.get(sat, model_version),
            open_alerts=[OpenAlert(id=a["id"], kind=a["kind"], sensor=a["sensor"],
                                   severity=a["severity"],
                                   peak_severity=a["peak_severity"],
                                   opened_time=a["opened_time"],
                                   acked=a["acked"]) for a in alerts]))
    rows.sort(key=lambda r: (-r.rank, -max((SEVERITIES.index(a.severity)
                                            for a in r.open_alerts), default=-1), r.satellite))
    shown = {r.satellite for r in rows}
    return Fleet(live=feed is not None, checked_at_unix_s=now, model_version=model_version,
                 satellites=rows,
                 history_only=[sat for sat in store.satellites() if sat not in shown])


def _event(kind: str, data, number: int) -> str:
    return f"id: {number}\nevent: {kind}\ndata: {json.dumps(data, allow_nan=False)}\n\n"


async def stream(request: Request, feed: LiveFeed, stopping: threading.Event):
    """The server-sent events of one reader, until it goes away or the server stops."""
    number, points = feed.snapshot()
    yield f"retry: {RETRY_MS}\n" + _event("snapshot", points, number)
    while not stopping.is_set() and not await request.is_disconnected():
        await asyncio.sleep(POLL_S)
        last, after = feed.since(number)
        if after is None:
            number, points = feed.snapshot()
            yield _event("snapshot", points, number)
            continue
        batch = [data for kind, data in after if kind == "point"]
        out = [_event("alert", data, last) for kind, data in after if kind == "alert"]
        if batch:
            out.insert(0, _event("points", batch, last))
        number = last
        if out:
            yield "".join(out)


def add_routes(app: FastAPI, store: AlertStore, feed: LiveFeed | None) -> None:
    """The routes; `app.state.stop_streams()` ends every event stream (a server about to
    stop calls it: it waits for the responses under way, and a stream never ends)."""
    stopping = threading.Event()
    app.state.stop_streams = stopping.set
    app.mount("/dashboard", StaticFiles(directory=STATIC), name="dashboard")

    @app.get("/", include_in_schema=False)
    def page():
        return FileResponse(STATIC / "index.html", media_type="text/html",
                            headers={"Content-Security-Policy": CSP})

    @app.get("/fleet", response_model=Fleet, tags=["dashboard"])
    def fleet_view():
        """Every satellite's state, excluded sensors, last sample age, the model the
        diagnosis serves and its open alerts, the worst state first."""
        return fleet(store, feed)

    # a stream that never ends is not something an OpenAPI client can be generated for
    @app.get("/live", include_in_schema=False)
    def live(request: Request):
        if feed is None:
            return StreamingResponse(iter([f"retry: {RETRY_MS * 10}\n" + _event(
                "unavailable", "the API has no Zenoh session: start it with --connect "
                               "<the router's endpoint> for the live feed", 0)]),
                media_type="text/event-stream")
        return StreamingResponse(stream(request, feed, stopping), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store",
                                          "X-Accel-Buffering": "no"})
