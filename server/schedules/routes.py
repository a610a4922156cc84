"""Routes of schedules (``/api/v1/schedules``) and their runs (``/api/v1/schedule-runs``).

Writing a schedule needs the scope ``admin``; reading schedules and runs, and running a
schedule now, ``jobs:run``. A run is done by the scheduler process (``paintlab scheduler``):
``POST /schedules/{id}/run`` queues one and answers 202 with it.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Response

from server.deps import MAX_ID, Limit, Offset, SessionDep, requires
from server.errors import error_responses
from server.schedules import service
from server.schedules.schemas import (
    ScheduleCreate,
    SchedulePage,
    SchedulePublic,
    ScheduleRunPage,
    ScheduleRunPublic,
    ScheduleRunSummary,
    ScheduleUpdate,
)
from store.models import Schedule

router = APIRouter(tags=["schedules"])

ADMIN = requires("admin")
RUN = requires("jobs:run")


def get_schedule(session: SessionDep,
                 schedule_id: Annotated[int, Path(ge=1, le=MAX_ID, description="schedule id")]) -> Schedule:
    return service.get_schedule(session, schedule_id=schedule_id)


ScheduleDep = Annotated[Schedule, Depends(get_schedule)]


@router.post("/schedules", status_code=201, summary="Create a schedule",
             responses=error_responses(401, 403, 409, 422), **ADMIN)
def create_schedule(data: ScheduleCreate, session: SessionDep, response: Response) -> SchedulePublic:
    row = service.create_schedule(session, data=data)
    response.headers["Location"] = f"/api/v1/schedules/{row.id}"
    return SchedulePublic.from_row(row)


@router.get("/schedules", summary="The schedules, by id", responses=error_responses(401, 403, 422), **RUN)
def list_schedules(session: SessionDep, limit: Limit = 50, offset: Offset = 0) -> SchedulePage:
    rows, total = service.list_schedules(session, limit=limit, offset=offset)
    return SchedulePage(items=[SchedulePublic.from_row(row) for row in rows], total=total, limit=limit, offset=offset)


@router.get("/schedules/{schedule_id}", summary="One schedule", responses=error_responses(401, 403, 404), **RUN)
def read_schedule(schedule: ScheduleDep) -> SchedulePublic:
    return SchedulePublic.from_row(schedule)


@router.patch("/schedules/{schedule_id}", summary="Change a schedule (cron, stage, filter, enabled, name)",
              responses=error_responses(401, 403, 404, 409, 422), **ADMIN)
def update_schedule(schedule: ScheduleDep, data: ScheduleUpdate, session: SessionDep) -> SchedulePublic:
    return SchedulePublic.from_row(service.update_schedule(session, schedule=schedule, data=data))


@router.delete("/schedules/{schedule_id}", status_code=204, summary="Delete a schedule (its runs are kept)",
               responses=error_responses(401, 403, 404), **ADMIN)
def delete_schedule(schedule: ScheduleDep, session: SessionDep) -> None:
    service.delete_schedule(session, schedule=schedule)


@router.get("/schedules/{schedule_id}/runs", summary="A schedule's runs, newest first",
            responses=error_responses(401, 403, 404, 422), **RUN)
def list_runs(schedule: ScheduleDep, session: SessionDep, limit: Limit = 50, offset: Offset = 0) -> ScheduleRunPage:
    rows, total = service.list_runs(session, schedule_id=schedule.id, limit=limit, offset=offset)
    return ScheduleRunPage(items=[ScheduleRunSummary.from_row(row) for row in rows], total=total, limit=limit,
                           offset=offset)


@router.post("/schedules/{schedule_id}/run", status_code=202, summary="Run a schedule now (queued for the scheduler)",
             responses=error_responses(401, 403, 404), **RUN)
def run_now(schedule: ScheduleDep, session: SessionDep, response: Response) -> ScheduleRunPublic:
    run = service.queue_run(session, schedule=schedule)
    response.headers["Location"] = f"/api/v1/schedule-runs/{run.id}"
    return ScheduleRunPublic.from_row(run)


@router.get("/schedule-runs/{run_id}", summary="One run with its report: per material, before and after",
            responses=error_responses(401, 403, 404), **RUN)
def read_run(run_id: Annotated[int, Path(ge=1, le=MAX_ID, description="run id")],
             session: SessionDep) -> ScheduleRunPublic:
    return ScheduleRunPublic.from_row(service.get_run(session, run_id=run_id))
