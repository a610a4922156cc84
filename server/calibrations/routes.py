"""Routes of calibrations: upload and list under ``/api/v1/rigs/{id}/calibrations``, one by id, its file."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from server.auth import Principal
from server.calibrations import service
from server.calibrations.schemas import (
    CalibrationKind,
    CalibrationPage,
    CalibrationPublic,
    CalibrationRunCreate,
    CalibrationRunPage,
    CalibrationRunPublic,
    CalibrationRunUpdate,
)
from server.deps import MAX_ID, BlobsDep, Limit, Offset, SessionDep, guard, requires, utc_query
from server.errors import ApiError, error_responses
from server.rigs.routes import RigDep
from store.db import utcnow
from store.enums import CalibrationRunState

router = APIRouter(tags=["calibrations"])

READ = requires("materials:read")
CONTROL = requires("rig:control")
Controller = Annotated[Principal, Depends(guard("rig:control"))]
MAX_CALIBRATION_BYTES = 256 * 2**20  # 151 response curves of 3 x 4096 numbers are ~20 MB
UPLOAD_BODY = {"requestBody": {"required": True, "description": "the calibration file itself: geometry.json "
                                                                "(geometric) or response.json (radiometric)",
                               "content": {"application/json": {"schema": {"type": "object"}, "example": {
                                   "format": "paintlab-response", "version": 1, "method": "debevec",
                                   "cameras": {"c000": {"camera": "c000", "method": "debevec",
                                                        "saturation_dn": 4095, "noise_dn": 2.1,
                                                        "inverse": [[0.0, 0.0, 0.0]]}}}}}}}


@router.post("/rigs/{rig_id}/calibrations", status_code=201, summary="Upload a calibration as the next version",
             description="The body is the file (geometry.json or response.json as `paintlab calibrate-*` writes it). "
                         "It is checked, stored in the blob store, and its headline figures extracted into "
                         "`summary`. It is in force from `valid_from` (default now) until a later version's.",
             responses=error_responses(401, 403, 404, 413, 422, 507),
             dependencies=CONTROL["dependencies"], openapi_extra={**CONTROL["openapi_extra"], **UPLOAD_BODY})
async def upload_calibration(
    request: Request,
    rig: RigDep,
    session: SessionDep,
    blobs: BlobsDep,
    response: Response,
    kind: Annotated[CalibrationKind, Query(description="geometric or radiometric")],
    valid_from: Annotated[dt.datetime | None, Query(description="in force from (ISO 8601; UTC if no offset); "
                                                                "default now")] = None,
    content_length: Annotated[int | None, Header(ge=0)] = None,
) -> CalibrationPublic:
    if content_length is not None and content_length > MAX_CALIBRATION_BYTES:
        raise ApiError(413, f"the file is {content_length} bytes; a calibration is at most {MAX_CALIBRATION_BYTES}")
    content = bytearray()
    async for chunk in request.stream():
        content += chunk
        if len(content) > MAX_CALIBRATION_BYTES:
            raise ApiError(413, f"a calibration file is at most {MAX_CALIBRATION_BYTES} bytes")
    row = await run_in_threadpool(service.add_calibration, session, blobs=blobs, rig=rig, kind=kind,
                                  content=bytes(content), valid_from=utc_query(valid_from) or utcnow())
    response.headers["Location"] = f"/api/v1/calibrations/{row.id}"
    return CalibrationPublic.from_row(row)


@router.get("/rigs/{rig_id}/calibrations", summary="Every calibration version of a rig, by kind and version",
            responses=error_responses(401, 403, 404, 422), **READ)
def list_calibrations(rig: RigDep, session: SessionDep,
                      kind: Annotated[CalibrationKind | None, Query(description="only this kind")] = None,
                      limit: Limit = 50, offset: Offset = 0) -> CalibrationPage:
    rows, total = service.list_calibrations(session, rig_id=rig.id, kind=kind, limit=limit, offset=offset)
    return CalibrationPage(items=[CalibrationPublic.from_row(c) for c in rows], total=total, limit=limit,
                           offset=offset)


@router.get("/rigs/{rig_id}/calibrations/in-force", summary="The calibration in force at a time",
            description="The version with the latest `valid_from` not after `at` (default now); 404 if none was.",
            responses=error_responses(401, 403, 404, 422), **READ)
def calibration_in_force(rig: RigDep, session: SessionDep,
                         kind: Annotated[CalibrationKind, Query(description="geometric or radiometric")],
                         at: Annotated[dt.datetime | None, Query(description="ISO 8601; UTC if no offset; "
                                                                             "default now")] = None,
                         ) -> CalibrationPublic:
    when = utc_query(at) or utcnow()
    row = service.in_force(session, rig_id=rig.id, kind=kind, at=when)
    if row is None:
        raise ApiError(404, f"rig {rig.id} has no {kind.value} calibration in force at {when.isoformat()}")
    return CalibrationPublic.from_row(row)


CalibrationId = Annotated[int, Path(ge=1, le=MAX_ID, description="calibration id")]


@router.get("/calibrations/{calibration_id}", summary="One calibration version",
            responses=error_responses(401, 403, 404), **READ)
def get_calibration(calibration_id: CalibrationId, session: SessionDep) -> CalibrationPublic:
    return CalibrationPublic.from_row(service.get_calibration(session, calibration_id=calibration_id))


@router.get("/calibrations/{calibration_id}/content", summary="Download a calibration file",
            response_class=FileResponse,
            responses={200: {"content": {"application/json": {"schema": {"type": "object"}}},
                             "description": "the calibration file as uploaded"},
                       **error_responses(401, 403, 404, 503)}, **READ)
def download_calibration(calibration_id: CalibrationId, session: SessionDep, blobs: BlobsDep) -> Response:
    row = service.get_calibration(session, calibration_id=calibration_id)
    path = blobs.path_for(row.sha256)
    if not path.is_file():
        raise ApiError(503, f"the file of calibration {row.id} (sha256 {row.sha256}) is missing from the blob store",
                       code="storage_unavailable")
    name = "geometry.json" if row.kind == "geometric" else "response.json"
    return FileResponse(path, media_type="application/json", filename=f"rig{row.rig_id}-v{row.version}-{name}",
                        headers={"ETag": f'"{row.sha256}"'})


# ------------------------------------------------------------------ calibrations under way outside the pipeline

RunState = Annotated[CalibrationRunState | None, Query(description="only runs in this state (running: under way)")]
RUN_DESCRIPTION = ("A client that renders or fits a calibration in processes of its own (`paintlab demo`, a lab's "
                   "script) says so here, so that the rig's page shows it in progress. Its uploads complete it (each "
                   "kind it announced, through `POST /rigs/{id}/calibrations`); it fails or is cancelled by a "
                   "`PATCH`; with no word from the client for `timeout_s` it is `timed_out`. One runs per rig at a "
                   "time: 409 while another does.")


@router.post("/rigs/{rig_id}/calibration-runs", status_code=201,
             summary="Announce a calibration of the rig under way (its stage and progress)",
             description=RUN_DESCRIPTION, responses=error_responses(401, 403, 404, 409, 422), **CONTROL)
def start_calibration_run(rig: RigDep, data: CalibrationRunCreate, session: SessionDep, principal: Controller,
                          response: Response) -> CalibrationRunPublic:
    run = service.start_run(session, rig_id=rig.id, data=data, operator_id=principal.user_id)
    response.headers["Location"] = f"/api/v1/calibration-runs/{run.id}"
    return service.run_public(session, run)


@router.get("/rigs/{rig_id}/calibration-runs", summary="A rig's calibrations under way and past, newest first",
            responses=error_responses(401, 403, 404, 422), **READ)
def list_calibration_runs(rig: RigDep, session: SessionDep, state: RunState = None, limit: Limit = 50,
                          offset: Offset = 0) -> CalibrationRunPage:
    rows, total = service.list_runs(session, rig_id=rig.id, state=state, limit=limit, offset=offset)
    return CalibrationRunPage(items=[service.run_public(session, r) for r in rows], total=total, limit=limit,
                              offset=offset)


@router.get("/calibration-runs", summary="Every rig's calibrations under way and past, newest first",
            description="`?state=running`: what is being calibrated now, on any rig (the dashboard's rig list).",
            responses=error_responses(401, 403, 422), **READ)
def list_all_calibration_runs(session: SessionDep, state: RunState = None,
                              rig_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
                              limit: Limit = 50, offset: Offset = 0) -> CalibrationRunPage:
    rows, total = service.list_runs(session, rig_id=rig_id, state=state, limit=limit, offset=offset)
    return CalibrationRunPage(items=[service.run_public(session, r) for r in rows], total=total, limit=limit,
                              offset=offset)


CalibrationRunId = Annotated[int, Path(ge=1, le=MAX_ID, description="calibration run id")]


@router.get("/calibration-runs/{run_id}", summary="One calibration run", responses=error_responses(401, 403, 404),
            **READ)
def get_calibration_run(run_id: CalibrationRunId, session: SessionDep) -> CalibrationRunPublic:
    return service.run_public(session, service.get_run(session, run_id=run_id))


@router.patch("/calibration-runs/{run_id}", summary="Report a calibration run's stage and progress, or its failure",
              description="Any report counts as word from the client: its timeout starts again. 409 once it has "
                          "ended.", responses=error_responses(401, 403, 404, 409, 422), **CONTROL)
def update_calibration_run(run_id: CalibrationRunId, data: CalibrationRunUpdate, session: SessionDep
                           ) -> CalibrationRunPublic:
    run = service.update_run(session, run=service.get_run(session, run_id=run_id), data=data)
    return service.run_public(session, run)
