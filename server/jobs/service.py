"""Service functions of jobs: queries here; retry and cancel are the queue's (:mod:`workers.queue`)."""

from __future__ import annotations

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from server.errors import ApiError
from store.models import Job
from workers import queue


def _filtered(query: Select, *, state: str | None, kind: str | None, measurement_id: int | None,
              material_id: int | None) -> Select:
    for column, value in ((Job.state, state), (Job.kind, kind), (Job.measurement_id, measurement_id),
                          (Job.material_id, material_id)):
        if value is not None:
            query = query.where(column == value)
    return query


def list_jobs(session: Session, *, state: str | None = None, kind: str | None = None,
              measurement_id: int | None = None, material_id: int | None = None, limit: int = 50,
              offset: int = 0) -> tuple[list[Job], int]:
    """Jobs matching every filter, newest first, and their total count."""
    filters = dict(state=state, kind=kind, measurement_id=measurement_id, material_id=material_id)
    total = session.scalar(_filtered(select(func.count(Job.id)), **filters)) or 0
    rows = session.scalars(_filtered(select(Job), **filters).order_by(Job.created_at.desc(), Job.id.desc())
                           .limit(limit).offset(offset))
    return list(rows), total


def get_job(session: Session, *, job_id: int) -> Job:
    row = session.get(Job, job_id)
    if row is None:
        raise ApiError(404, f"no job with id {job_id}")
    return row


def retry_job(session: Session, *, job_id: int) -> Job:
    """Queue a failed or cancelled job again (:func:`workers.queue.retry`); 409 for a job in another state."""
    get_job(session, job_id=job_id)
    try:
        return queue.retry(session, job_id)
    except queue.JobNotFound as error:
        raise ApiError(404, str(error)) from None
    except queue.JobError as error:
        raise ApiError(409, str(error)) from None


def cancel_job(session: Session, *, job_id: int) -> Job:
    """Cancel a queued or running job (:func:`workers.queue.cancel`); 409 for one that has finished."""
    get_job(session, job_id=job_id)
    try:
        return queue.cancel(session, job_id)
    except queue.JobNotFound as error:
        raise ApiError(404, str(error)) from None
    except queue.JobError as error:
        raise ApiError(409, str(error)) from None
