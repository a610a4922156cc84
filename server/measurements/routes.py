"""Routes of measurements, under ``/api/v1/measurements``: ``rig:control`` starts and controls, readers watch."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Path, Query, Response

from server.auth import Principal
from server.deps import MAX_ID, Reader, SessionDep, SettingsDep, guard, requires
from server.errors import ApiError, error_responses
from server.jobs.schemas import JobPublic
from server.measurements import service
from server.measurements.schemas import (
    ControlReply,
    MeasurementCreate,
    MeasurementDetail,
    MeasurementPage,
    MeasurementPublic,
)
from store.enums import MeasurementState
from store.models import Measurement

router = APIRouter(prefix="/measurements", tags=["measurements"])

READ = requires("materials:read")
CONTROL = requires("rig:control")
Controller = Annotated[Principal, Depends(guard("rig:control"))]
RIG_ERRORS = error_responses(401, 403, 404, 409, 503, 504)


def get_measurement(session: SessionDep, measurement_id: Annotated[int, Path(ge=1, le=MAX_ID,
                                                                            description="measurement id")]
                    ) -> Measurement:
    row = session.get(Measurement, measurement_id)
    if row is None:
        raise ApiError(404, f"no measurement with id {measurement_id}")
    return row


MeasurementDep = Annotated[Measurement, Depends(get_measurement)]


def _public(session, row: Measurement, principal: Principal | None = None) -> MeasurementPublic:
    return _for(principal, MeasurementPublic.from_row(row, service.operator_names(session, [row]).get(row.operator_id)))


def _for(principal: Principal | None, public: MeasurementPublic) -> MeasurementPublic:
    """The capture's path on the rig's machine is for those who run the rig (rig:control), not every reader."""
    if principal is not None and "rig:control" not in principal.scopes:
        return public.model_copy(update={"capture_path": None})
    return public


@router.post("", status_code=201, summary="Start a measurement on a rig",
             description="Records the measurement, then sends `start` to the rig daemon with the capture name "
                         "`m-<id>`. A daemon that is down answers 503 (`rig_unreachable`; the measurement is kept, "
                         "failed, with the reason), one that does not reply in time 504 (`rig_timeout`; it stays "
                         "pending); a busy rig 409.",
             responses=error_responses(401, 403, 409, 422, 503, 504), **CONTROL)
def start_measurement(data: MeasurementCreate, session: SessionDep, settings: SettingsDep, principal: Controller,
                      response: Response) -> MeasurementPublic:
    row = service.create_measurement(session, data=data, operator_id=principal.user_id,
                                     timeout_s=settings.rig_timeout_s)
    response.headers["Location"] = f"/api/v1/measurements/{row.id}"
    return _public(session, row)


@router.get("", summary="List measurements, newest first", responses=error_responses(401, 403, 422), **READ)
def list_measurements(
    session: SessionDep,
    principal: Reader,
    state: Annotated[MeasurementState | None, Query(description="only measurements in this state")] = None,
    material_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    rig_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    calibration_id: Annotated[int | None, Query(ge=1, le=MAX_ID, description="only measurements whose processing "
                                                                              "used this calibration version (in "
                                                                              "force, or computed from their "
                                                                              "session)")] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
) -> MeasurementPage:
    rows, total = service.list_measurements(session, state=state, material_id=material_id, rig_id=rig_id,
                                            calibration_id=calibration_id, limit=limit, offset=offset)
    names = service.operator_names(session, rows)
    return MeasurementPage(items=[_for(principal, MeasurementPublic.from_row(r, names.get(r.operator_id)))
                                  for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{measurement_id}", summary="A measurement with its manifest and jobs",
            responses=error_responses(401, 403, 404), **READ)
def get_measurement_route(measurement: MeasurementDep, session: SessionDep, principal: Reader) -> MeasurementDetail:
    base = _public(session, measurement, principal)
    return MeasurementDetail(**base.model_dump(), manifest=measurement.manifest or {},
                             jobs=[JobPublic.from_row(j) for j in service.jobs_of(session,
                                                                                  measurement_id=measurement.id)])


def _control(command: Literal["pause", "resume", "abort"], measurement: Measurement, session, settings) -> ControlReply:
    rig_state = service.control(session, measurement=measurement, command=command, timeout_s=settings.rig_timeout_s)
    return ControlReply(command=command, rig_state=rig_state, measurement=_public(session, measurement))


@router.post("/{measurement_id}/pause", status_code=202, summary="Pause at the next step boundary",
             responses=RIG_ERRORS, **CONTROL)
def pause(measurement: MeasurementDep, session: SessionDep, settings: SettingsDep) -> ControlReply:
    return _control("pause", measurement, session, settings)


@router.post("/{measurement_id}/resume", status_code=202, summary="Resume a paused measurement, or continue a "
                                                                  "failed capture from its journal",
             responses=RIG_ERRORS, **CONTROL)
def resume(measurement: MeasurementDep, session: SessionDep, settings: SettingsDep) -> ControlReply:
    return _control("resume", measurement, session, settings)


@router.post("/{measurement_id}/abort", status_code=202, summary="Abort at the next step boundary",
             description="The rig is left safe (flash disarmed, LED board off); the captured steps are kept.",
             responses=RIG_ERRORS, **CONTROL)
def abort(measurement: MeasurementDep, session: SessionDep, settings: SettingsDep) -> ControlReply:
    return _control("abort", measurement, session, settings)
