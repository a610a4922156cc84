"""Routes of rigs, under ``/api/v1/rigs``: admins create and change them, every reader sees them and their status."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Response

from server.deps import MAX_ID, Limit, Offset, SessionDep, SettingsDep, requires
from server.errors import ApiError, error_responses
from server.rigs import service
from server.rigs.schemas import RigCreate, RigPage, RigPublic, RigStatus, RigUpdate
from store.models import Rig

router = APIRouter(prefix="/rigs", tags=["rigs"])

READ = requires("materials:read")
ADMIN = requires("admin")


def get_rig(session: SessionDep, rig_id: Annotated[int, Path(ge=1, le=MAX_ID, description="rig id")]) -> Rig:
    rig = session.get(Rig, rig_id)
    if rig is None:
        raise ApiError(404, f"no rig with id {rig_id}")
    return rig


RigDep = Annotated[Rig, Depends(get_rig)]


@router.post("", status_code=201, summary="Register a rig (its daemon's address)",
             responses=error_responses(401, 403, 409, 422), **ADMIN)
def create_rig(data: RigCreate, session: SessionDep, response: Response) -> RigPublic:
    rig = service.create_rig(session, data=data)
    response.headers["Location"] = f"/api/v1/rigs/{rig.id}"
    return RigPublic.from_row(rig)


@router.get("", summary="The rigs, by id", responses=error_responses(401, 403, 422), **READ)
def list_rigs(session: SessionDep, limit: Limit = 50, offset: Offset = 0) -> RigPage:
    rows, total = service.list_rigs(session, limit=limit, offset=offset)
    return RigPage(items=[RigPublic.from_row(r) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{rig_id}", summary="One rig", responses=error_responses(401, 403, 404), **READ)
def get_rig_route(rig: RigDep) -> RigPublic:
    return RigPublic.from_row(rig)


@router.patch("/{rig_id}", summary="Change a rig (name, daemon address, notes)",
              responses=error_responses(401, 403, 404, 409, 422), **ADMIN)
def update_rig(rig: RigDep, data: RigUpdate, session: SessionDep) -> RigPublic:
    return RigPublic.from_row(service.update_rig(session, rig=rig, data=data))


@router.delete("/{rig_id}", status_code=204, summary="Delete a rig that has no calibrations or measurements",
               responses=error_responses(401, 403, 404, 409), **ADMIN)
def delete_rig(rig: RigDep, session: SessionDep) -> Response:
    service.delete_rig(session, rig=rig)
    return Response(status_code=204)


@router.get("/{rig_id}/status", summary="The rig daemon's state and interlocks, asked now",
            description="Asks the daemon (`status`) with a deadline of `PAINTLAB_RIG_TIMEOUT_S` (3 s): a daemon that "
                        "is down answers 503 `rig_unreachable`, one that hangs 504 `rig_timeout`.",
            responses=error_responses(401, 403, 404, 503, 504), **READ)
def rig_status(rig: RigDep, settings: SettingsDep) -> RigStatus:
    return service.rig_status(rig=rig, timeout_s=settings.rig_timeout_s)
