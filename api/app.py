"""FastAPI app: health, alert history (filtered, paginated), one alert with its events and
commands, acknowledgement, Prometheus metrics, and the model registry (`/models`, see
`fdir.api.registry`). It holds no diagnosis logic: it reads and annotates the store the
diagnosis process writes.

`create_app(db_path, token=None, token_file=None, create=False, stale_after_s=5.0,
registry_root=None, max_bundle_bytes=64 MiB, bus=None)`:

- `db_path` is a SQLite file or a `postgresql://user@host:port/dbname` URL; the store must
  exist unless `create` (a mistyped path is refused with `fdir.service.store.StoreMissing`,
  a FileNotFoundError);
- the registry's files are under `registry_root`, by default `<db stem>.models/` beside the
  store (`<dbname>.models/` in the current folder for PostgreSQL), its index in the store;
- mutating endpoints (`POST /alerts/{id}/ack`, the registry's POST, PUT and DELETE) need
  `Authorization: Bearer <token>`, the token being `token`, else $FDIR_API_TOKEN, else the
  content of `token_file` (default `<db_path>.token`), created with a random token and mode
  0600 on the first start, its path logged (see `fdir.api.auth`; an empty token raises
  `fdir.api.auth.TokenError`, a ValueError). There is no cookie authentication, hence no
  CSRF, and bodies that are not JSON (form posts), or for an upload not an archive type, are
  refused with 415;
- `/health` answers 200 when the store is readable and writable and the diagnosis process's
  snapshot in the store is younger than `stale_after_s` and reports no problem, else 503 with
  the problems (see `fdir.api.health`);
- `/metrics` is the Prometheus exposition of the store's contents and of the requests served,
  from a registry of this app's own (see `fdir.api.metrics`);
- `/` is the operator's dashboard (see `fdir.api.dashboard`), `/fleet` its fleet view, and
  given a `bus` (a Zenoh session's, service/zenoh_io.py) `/live` streams what the page plots
  (`fdir.api.live`);
- `/docs` is Swagger UI served from files installed with the package (no CDN), the document at
  `/openapi.json` declares every status the app answers.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Literal

from fastapi import Depends, FastAPI, HTTPException, Path as PathParam, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from fastapi_offline import FastAPIOffline
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, ConfigDict, Field

from fdir.service.registry import MAX_BUNDLE_BYTES, Registry, default_root
from fdir.service.store import AlertStore
from fdir.telemetry import ALERT_KINDS, SEVERITIES

from . import dashboard
from . import health as health_check
from . import registry as registry_routes
from .auth import bearer_check, json_body_only, resolve_token
from .live import LiveFeed
from .metrics import RequestCounting, registry_for

Severity = Literal["WATCH", "WARNING", "DISTRESS", "CRITICAL"]
assert tuple(Severity.__args__) == SEVERITIES
AlertKind = Literal["sensor", "telemetry_gap", "process_lost"]
assert tuple(AlertKind.__args__) == ALERT_KINDS
SQL_INTEGER_MAX = 2**63 - 1  # OFFSET is a signed 64-bit integer in SQLite and PostgreSQL
TEXT_MAX = 200
# PostgreSQL text cannot hold NUL: refused on both backends, so that both answer the same
NO_NUL = r"^[^\x00]*$"

log = logging.getLogger("fdir.api")


class Ack(BaseModel):
    by: str = Field(default="operator", min_length=1, max_length=100, pattern=NO_NUL,
                    description="Who acknowledges (recorded with the alert)")


class Alert(BaseModel):
    """One alert of the history; the store's other columns (times as text, the source
    sample, the acknowledgement's author and time, ...) come along as they are."""
    model_config = ConfigDict(extra="allow")
    id: str
    satellite: str
    sensor: str
    kind: AlertKind
    detector: str
    severity: Severity = Field(description="What the alert is now (its last event's "
                                           "severity): it falls as its statistic does")
    peak_severity: Severity = Field(description="The worst severity the alert reached, the "
                                                "one the operator was paged for")
    status: Literal["open", "closed"]
    opened_t_s: float
    updated_t_s: float
    closed_t_s: float | None
    acked: bool


class AlertPage(BaseModel):
    total: int = Field(description="How many alerts match the filters")
    limit: int
    offset: int
    items: list[Alert] = Field(description="The page, oldest opened first")


class Problem(BaseModel):
    """The body of the 400, 401, 404 and 415 answers."""
    detail: str


def _errors(*codes: int) -> dict:
    described = {400: "The body could not be parsed", 401: "Missing or wrong API token",
                 404: "No such alert", 415: "The body is not JSON"}
    return {c: {"model": Problem, "description": described[c]} for c in codes}


def known_query_only(request: Request) -> None:
    """422, in the form of FastAPI's own validation errors, for a query parameter the
    endpoint does not take: a misspelt filter (?satelite=) would otherwise be ignored, and
    the whole history answered as if it had matched."""
    taken, dependants = set(), [request.scope["route"].dependant]
    while dependants:
        dependant = dependants.pop()
        taken.update(p.alias for p in dependant.query_params)
        dependants += dependant.dependencies
    unknown = sorted(set(request.query_params) - taken)
    if unknown:
        raise RequestValidationError([
            {"type": "extra_forbidden", "loc": ("query", name),
             "input": request.query_params[name],
             "msg": f"unknown query parameter; {request.url.path} takes "
                    f"{', '.join(sorted(taken))}"} for name in unknown])


def create_app(db_path: str | Path, token: str | None = None,
               token_file: str | Path | None = None, create: bool = False,
               stale_after_s: float = 5.0, registry_root: str | Path | None = None,
               max_bundle_bytes: int = MAX_BUNDLE_BYTES, bus=None) -> FastAPI:
    store = AlertStore(db_path, create=create)
    try:
        token = resolve_token(db_path, token, token_file)
    except (OSError, ValueError):
        store.close()
        raise
    registry, requests_counter = registry_for(store)
    models = Registry(default_root(db_path) if registry_root is None else registry_root, store,
                      max_bundle_bytes=max_bundle_bytes)

    feed = LiveFeed(bus) if bus is not None else None

    @asynccontextmanager
    async def lifespan(_app):
        yield
        if feed is not None:
            feed.close()
        store.close()

    app = FastAPIOffline(title="fdir", version="1", redoc_url=None, lifespan=lifespan,
                         description="Alert history of the streaming FDIR service",
                         # the validator badge would fetch an image from the internet
                         swagger_ui_parameters={"validatorUrl": None})
    app.add_middleware(RequestCounting, counter=requests_counter)
    require_token = bearer_check(token)
    log.info("api over the store %s, model registry %s", store.path, models.root)

    @app.get("/health", response_model=health_check.Health,
             responses={503: {"model": health_check.Health,
                              "description": "Degraded: the problems are listed"}})
    def health():
        report = health_check.check(store, stale_after_s)
        return Response(report.model_dump_json(), media_type="application/json",
                        status_code=200 if report.status == "ok" else 503)

    @app.get("/alerts", response_model=AlertPage, dependencies=[Depends(known_query_only)])
    def alerts(satellite: str | None = Query(None, max_length=TEXT_MAX, pattern=NO_NUL),
               sensor: str | None = Query(None, max_length=TEXT_MAX, pattern=NO_NUL),
               severity: Severity | None = Query(
                   None, description="alerts whose current severity is this one (an alert "
                                     "paged CRITICAL and lowered since is not among the "
                                     "CRITICAL ones: see peak_severity)"),
               peak_severity: Severity | None = Query(
                   None, description="alerts whose worst severity reached is this one, "
                                     "whatever they are now (the count /metrics' "
                                     "fdir_alerts gives)"),
               status: Literal["open", "closed"] | None = None,
               kind: AlertKind | None = Query(
                   None, description="sensor (a sensor at fault), telemetry_gap or "
                                     "process_lost (operational alerts)"),
               model: str | None = Query(
                   None, max_length=TEXT_MAX, pattern=NO_NUL,
                   description="the model version that raised them: a registered name@n, "
                               "or the alert's whole `detector` field"),
               since_t_s: float | None = Query(None, allow_inf_nan=False),
               until_t_s: float | None = Query(None, allow_inf_nan=False),
               limit: int = Query(100, ge=1, le=1000),
               offset: int = Query(0, ge=0, le=SQL_INTEGER_MAX)):
        """The alert history by the filters given (all of them together), paginated."""
        if since_t_s is not None and until_t_s is not None and since_t_s > until_t_s:
            raise RequestValidationError([{
                "type": "value_error", "loc": ("query", "since_t_s"), "input": since_t_s,
                "msg": f"since_t_s {since_t_s:g} is after until_t_s {until_t_s:g}: no time is "
                       f"both"}])
        items, total = store.alerts(satellite, sensor, severity, status, since_t_s, until_t_s,
                                    limit, offset, kind, model, peak_severity)
        return {"total": total, "limit": limit, "offset": offset, "items": items}

    @app.get("/alerts/{alert_id}", responses=_errors(404))
    def alert(alert_id: str = PathParam(max_length=TEXT_MAX, pattern=NO_NUL)):
        found = store.alert(alert_id)
        if found is None:
            raise HTTPException(status_code=404, detail=f"no alert {alert_id}")
        return found

    @app.post("/alerts/{alert_id}/ack", responses=_errors(400, 401, 404, 415),
              dependencies=[Depends(require_token), Depends(json_body_only)])
    def ack(alert_id: str = PathParam(max_length=TEXT_MAX, pattern=NO_NUL),
            body: Ack | None = None):
        found = store.ack(alert_id, (body or Ack()).by)
        if found is None:
            raise HTTPException(status_code=404, detail=f"no alert {alert_id}")
        return found

    @app.get("/metrics", response_class=Response,
             responses={200: {"content": {CONTENT_TYPE_LATEST: {}},
                              "description": "Prometheus text exposition"}})
    def metrics():
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    registry_routes.add_routes(app, models, require_token)
    dashboard.add_routes(app, store, feed)
    return app
