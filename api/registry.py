"""The model registry's endpoints (service/registry.py), added to the app by `add_routes`.

Reading needs no token: `GET /models`, `GET /models/{name}` (versions and aliases),
`GET /models/{name}/versions/{version}` (the card), `GET /models/{name}/aliases/{alias}/history`,
`GET /models/{name}/shadow` (per version that ran as the shadow: samples, agreement with
production, alerts each opened, the last `limit` runs of disagreement; service/shadow.py).
Writing needs the bearer token: `POST /models/{name}/versions` takes the bundle as the raw
request body, a tar (`Content-Type: application/x-tar`, or `application/gzip` compressed) or
a zip (`application/zip`) of the bundle's files, flat or in one top folder, and answers 201
with the new version; `PUT /models/{name}/aliases/{alias}` (JSON `{"version", "reason",
"by"}`) moves an alias; `POST /models/{name}/aliases/{alias}/rollback` moves it back to where
its last move came from; `DELETE /models/{name}/aliases/shadow?reason=...` clears the shadow.
A refusal is a JSON `{"detail", "reason"}`, `reason` being the registry's code (`pickle`,
`not_onnx`, `bad_archive`, `too_large`, `unknown_model`, ...): 400 for a refused bundle or
request, 404 for an unknown model or version, 409 for an alias that cannot move so, 413 for
too large.
"""

from __future__ import annotations

from typing import Literal

from fastapi import Depends, FastAPI, Path as PathParam, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from fdir.service.bundle_archive import MEDIA_TYPES, unpack
from fdir.service.registry import NAME, TEXT_MAX, Registry, RegistryError
from fdir.service.shadow import KINDS, report as shadow_report

from .auth import json_body_only

ARCHIVE_OVERHEAD_BYTES = 2**20  # tar headers and padding, zip directories
VERSION_MAX = 2**63 - 1
NOT_FOUND = ("unknown_model", "unknown_version")
CONFLICT = ("no_previous", "not_set", "alias_moved")
Alias = Literal["production", "shadow"]
Kind = Literal["production_only", "shadow_only", "different_sensors"]
assert tuple(Kind.__args__) == KINDS
MEDIA = ", ".join(MEDIA_TYPES)


class SampleAt(BaseModel):
    t_s: float
    time: str
    sequence: int = Field(description="The satellite's sensor sample sequence")


class Disagreement(BaseModel):
    """A run of consecutive samples of one satellite on which production and the shadow
    said the same different things."""
    id: str
    satellite: str
    kind: Kind
    production_model: str = Field(description="The production version serving then")
    production_sensors: list[str] = Field(description="Sensors production alarmed on")
    shadow_sensors: list[str] = Field(description="Sensors the shadow alarmed on")
    start: SampleAt
    end: SampleAt
    source_session: str
    samples: int
    ongoing: bool = Field(description="The run had not ended at the last write")


class Disagreements(BaseModel):
    total: int
    items: list[Disagreement]


class ShadowAlerts(BaseModel):
    total: int
    items: list[dict] = Field(description="The `opened` events of the shadow's alerts")


class AlertsOpened(BaseModel):
    production: int
    shadow: int


class ShadowVersion(BaseModel):
    """What one version did as the shadow, over every time it was."""
    version: int
    samples: int = Field(description="Samples both production and the shadow decided")
    agreed: int = Field(description="Samples on which both alarmed on the same sensors, "
                                    "or neither alarmed")
    agreement: float | None = Field(description="agreed / samples (null before a sample)")
    alerts_opened: AlertsOpened
    commands_withheld: int = Field(description="Commands the shadow would have sent")
    first_seen_at: str
    last_seen_at: str
    disagreements: Disagreements
    shadow_alerts: ShadowAlerts


class ShadowReport(BaseModel):
    name: str
    items: list[ShadowVersion]


class Refused(BaseModel):
    """The body of a refusal: what is wrong, and the registry's reason code."""
    detail: str
    reason: str | None = None


class AliasMove(BaseModel):
    version: int = Field(ge=1, le=VERSION_MAX, description="The version to point at")
    reason: str = Field(min_length=1, max_length=TEXT_MAX, description="Why (recorded)")
    by: str = Field(default="operator", min_length=1, max_length=100,
                    description="Who moves it (recorded)")


class Rollback(BaseModel):
    reason: str = Field(default="rollback to the version before", min_length=1,
                        max_length=TEXT_MAX, description="Why (recorded)")
    by: str = Field(default="operator", min_length=1, max_length=100,
                    description="Who rolls back (recorded)")


def _responses(*codes: int) -> dict:
    described = {400: "Refused: the reason says why", 401: "Missing or wrong API token",
                 404: "No such model or version", 409: "The alias cannot move so",
                 413: "The archive or the bundle is too large",
                 415: f"The body is not one of {MEDIA} (or, for JSON bodies, not JSON)"}
    return {c: {"model": Refused, "description": described[c]} for c in codes}


def _refused(exc: RegistryError) -> JSONResponse:
    status = 404 if exc.reason in NOT_FOUND else 409 if exc.reason in CONFLICT else \
        413 if exc.reason == "too_large" else 400
    return JSONResponse({"detail": str(exc), "reason": exc.reason}, status_code=status)


def _model_name():
    return PathParam(min_length=1, max_length=64, pattern=f"^{NAME.pattern}$",
                     description="Model name")


def add_routes(app: FastAPI, registry: Registry, require_token) -> None:
    archive_max_bytes = registry.max_bundle_bytes + ARCHIVE_OVERHEAD_BYTES
    app.add_exception_handler(RegistryError, lambda request, exc: _refused(exc))
    upload = {"requestBody": {"required": True, "description": "The bundle's files as a tar "
                              "(gzip or not) or a zip, flat or in one top folder",
                              "content": {m: {"schema": {"type": "string", "format": "binary"}}
                                          for m in MEDIA_TYPES}}}

    @app.get("/models", tags=["models"])
    def models():
        return {"items": registry.models()}

    @app.get("/models/{name}", tags=["models"], responses=_responses(404))
    def model(name: str = _model_name()):
        return registry.model(name)

    @app.get("/models/{name}/versions/{version}", tags=["models"], responses=_responses(404))
    def card(name: str = _model_name(), version: int = PathParam(ge=1, le=VERSION_MAX)):
        return registry.card(name, version)

    @app.post("/models/{name}/versions", tags=["models"], status_code=201,
              responses=_responses(400, 401, 413, 415), openapi_extra=upload,
              dependencies=[Depends(require_token)])
    async def register(request: Request, name: str = _model_name(),
                       by: str = Query("operator", min_length=1, max_length=100,
                                       description="Who registers it (recorded)")):
        media = (request.headers.get("content-type") or "").split(";", 1)[0].strip().lower()
        if media not in MEDIA_TYPES:
            return JSONResponse({"detail": f"the body must be a bundle archive ({MEDIA}), not "
                                           f"{media or 'an empty type'}",
                                 "reason": "bad_media_type"}, status_code=415)
        too_large = RegistryError("too_large", f"the archive is larger than "
                                  f"{archive_max_bytes} bytes")
        declared = request.headers.get("content-length", "")
        if declared.isdigit() and int(declared) > archive_max_bytes:
            return _refused(too_large)
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > archive_max_bytes:
                return _refused(too_large)

        def vet_and_store():
            files = unpack(bytes(body), media, registry.max_bundle_bytes)
            return registry.register_files(files, name, by)

        return JSONResponse(await run_in_threadpool(vet_and_store), status_code=201)

    @app.put("/models/{name}/aliases/{alias}", tags=["models"],
             responses=_responses(400, 401, 404, 415),
             dependencies=[Depends(require_token), Depends(json_body_only)])
    def move(body: AliasMove, alias: Alias, name: str = _model_name()):
        return registry.move(name, alias, body.version, body.by, body.reason)

    @app.post("/models/{name}/aliases/{alias}/rollback", tags=["models"],
              responses=_responses(400, 401, 404, 409, 415),
              dependencies=[Depends(require_token), Depends(json_body_only)])
    def rollback(alias: Alias, name: str = _model_name(), body: Rollback | None = None):
        body = body or Rollback()
        return registry.rollback(name, alias, body.by, body.reason)

    @app.get("/models/{name}/aliases/{alias}/history", tags=["models"],
             responses=_responses(404))
    def history(alias: Alias, name: str = _model_name()):
        return {"items": registry.history(name, alias)}

    @app.get("/models/{name}/swaps", tags=["models"], responses=_responses(404))
    def swaps(name: str = _model_name(),
              limit: int = Query(100, ge=1, le=1000, description="The last records listed")):
        """What the diagnoses serving this model did when its aliases moved: swapped (from,
        to, milliseconds, the satellites whose features carried over or started afresh),
        refused a version (why) or stopped serving a cleared shadow."""
        registry.versions(name)
        return {"name": name, "items": registry.store.model_swaps(name, limit)}

    @app.get("/models/{name}/shadow", tags=["models"], response_model=ShadowReport,
             responses=_responses(404))
    def shadow(name: str = _model_name(),
               limit: int = Query(100, ge=1, le=1000, description="The last runs and alerts "
                                  "listed per version")):
        registry.versions(name)
        return {"name": name, "items": shadow_report(registry.store, name, limit)}

    @app.delete("/models/{name}/aliases/shadow", tags=["models"],
                responses=_responses(400, 401, 404, 409), dependencies=[Depends(require_token)])
    def clear_shadow(name: str = _model_name(),
                     reason: str = Query(min_length=1, max_length=TEXT_MAX,
                                         description="Why (recorded)"),
                     by: str = Query("operator", min_length=1, max_length=100,
                                     description="Who clears it (recorded)")):
        return registry.clear(name, "shadow", by, reason)
