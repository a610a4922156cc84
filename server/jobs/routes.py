"""Routes of jobs, under ``/api/v1/jobs``: every reader sees them; ``jobs:run`` retries and cancels."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query

from server.deps import MAX_ID, Reader, SessionDep, requires
from server.errors import error_responses
from server.jobs import service
from server.jobs.schemas import JobDetail, JobPage, JobPublic
from store.enums import JobState

router = APIRouter(prefix="/jobs", tags=["jobs"])

READ = requires("materials:read")
RUN = requires("jobs:run")
JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="job id")]


@router.get("", summary="List jobs, newest first", responses=error_responses(401, 403, 422), **READ)
def list_jobs(
    session: SessionDep,
    state: Annotated[JobState | None, Query(description="only jobs in this state")] = None,
    kind: Annotated[str | None, Query(max_length=32, description="only this stage, e.g. fit")] = None,
    measurement_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    material_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
) -> JobPage:
    rows, total = service.list_jobs(session, state=state, kind=kind, measurement_id=measurement_id,
                                    material_id=material_id, limit=limit, offset=offset)
    return JobPage(items=[JobPublic.from_row(j) for j in rows], total=total, limit=limit, offset=offset)


@router.get("/{job_id}", summary="A job with its payload, result, log and error",
            responses=error_responses(401, 403, 404), **READ)
def get_job(job_id: JobId, session: SessionDep, principal: Reader) -> JobDetail:
    detail = JobDetail.from_row(service.get_job(session, job_id=job_id))
    if "jobs:run" not in principal.scopes:  # tracebacks (code, paths) are for those who run jobs
        detail = detail.model_copy(update={"log": without_tracebacks(detail.log)})
    return detail


def without_tracebacks(log: str) -> str:
    """``log`` with each Python traceback replaced by one line (the exception's own line is kept)."""
    out, inside = [], False
    for line in log.splitlines(keepends=True):
        if line.startswith("Traceback (most recent call last):"):
            inside = True
            out.append("(a traceback: shown to technicians and admins)\n")
        elif inside and (line.startswith((" ", "\t")) or not line.strip()):
            continue
        else:
            inside = False
            out.append(line)
    return "".join(out)


@router.post("/{job_id}/retry", summary="Run a failed or cancelled job again (same row, attempts reset)",
             responses=error_responses(401, 403, 404, 409), **RUN)
def retry_job(job_id: JobId, session: SessionDep) -> JobDetail:
    return JobDetail.from_row(service.retry_job(session, job_id=job_id))


@router.post("/{job_id}/cancel", summary="Cancel a queued or running job",
             description="A running job stops at its next progress report or heartbeat.",
             responses=error_responses(401, 403, 404, 409), **RUN)
def cancel_job(job_id: JobId, session: SessionDep) -> JobDetail:
    return JobDetail.from_row(service.cancel_job(session, job_id=job_id))
