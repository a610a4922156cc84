"""The job interface: submit, retry, cancel. The same calls whichever backend runs the jobs.

A job's record is its row in the ``jobs`` table, the record of truth on both backends.
Its ``key`` is the SHA-256 of the kind and the canonical JSON of its payload (its
inputs), unique in the table: submitting the same work again returns the existing row
and enqueues nothing, even when two processes submit at once (the loser of the insert
race reads the winner's row). Whatever determines a job's output belongs in its payload.

Backends (:mod:`workers.queue.backends`): with ``PAINTLAB_REDIS_URL`` set, a submitted job is
also put on the RQ queue; without it, the embedded workers find it in the table.

A job that raises fails at once (its error says why; :func:`retry` runs it again). A job
whose worker dies (no heartbeat for ``PAINTLAB_JOB_STALE_S``) is requeued by the reaper
until it has had ``max_attempts`` attempts.
"""

from __future__ import annotations

import hashlib
import json
import logging
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from store.db import utcnow
from store.enums import FINAL_STATES, JobState, MeasurementState
from store.models import Job, Measurement
from workers.events import job_event
from workers.queue.backends import enqueue
from workers.registry import get_kind

log = logging.getLogger("paintlab.workers")


class JobError(ValueError):
    """A request the queue refuses (unknown kind, retry of a job that has not failed, ...); the message says why."""


class JobNotFound(JobError):
    """No job has that id."""


def canonical_json(value: Any) -> str:
    """Sorted keys, no spaces, no NaN: the same inputs always give the same text."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def job_key(kind: str, payload: dict) -> str:
    """The job's identity: SHA-256 of its kind and the canonical JSON of its payload."""
    return hashlib.sha256(f"{kind}\n{canonical_json(payload)}".encode()).hexdigest()


def get_job(session: Session, job_id: int) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise JobNotFound(f"there is no job {job_id}")
    return job


def find_job(session: Session, kind: str, payload: dict) -> Job | None:
    """The job of ``kind`` with these inputs, if it was ever submitted."""
    return session.scalar(select(Job).where(Job.key == job_key(kind, payload)))


def submit(session: Session, kind: str, payload: dict, *, measurement_id: int | None = None,
           material_id: int | None = None, parent_id: int | None = None, timeout_s: int | None = None,
           max_attempts: int = 3) -> Job:
    """The job doing ``kind`` on ``payload``: the existing row if this work was submitted before,
    else a new queued row (committed, then enqueued). ``timeout_s`` defaults to the kind's."""
    spec = _kind(kind)
    try:
        key = job_key(kind, payload)
    except (TypeError, ValueError) as error:
        raise JobError(f"the payload of a {kind} job must be plain JSON: {error}") from None
    existing = session.scalar(select(Job).where(Job.key == key))
    if existing is not None:
        return existing
    if max_attempts < 1:
        raise JobError("max_attempts must be at least 1")
    timeout = int(timeout_s if timeout_s is not None else spec.timeout_s)
    if timeout < 1:
        raise JobError("timeout_s must be at least 1 second")
    job = Job(key=key, kind=kind, state=JobState.queued, payload=payload, measurement_id=measurement_id,
              material_id=material_id, parent_id=parent_id, timeout_s=timeout, max_attempts=max_attempts,
              attempts=0, progress=0.0, log="", heartbeat_at=utcnow())
    session.add(job)
    try:
        session.flush()
        job_event(session, job, message="queued")
        session.commit()
    except IntegrityError:  # a concurrent submit of the same work won the insert
        session.rollback()
        existing = session.scalar(select(Job).where(Job.key == key))
        if existing is None:
            raise
        return existing
    enqueue(job)
    return job


def retry(session: Session, job_id: int) -> Job:
    """Run a failed (or cancelled) job again, in its same row; its measurement goes back to processing.

    One conditional UPDATE makes the transition: of ten simultaneous retries exactly one
    succeeds, and the others are refused naming the state they found.
    """
    job = get_job(session, job_id)
    now = utcnow()
    retried = session.execute(
        update(Job).where(Job.id == job_id, Job.state.in_((JobState.failed, JobState.cancelled)))
        .values(state=JobState.queued, error=None, result=None, progress=0.0, attempts=0, worker=None, finished_at=None,
                heartbeat_at=now, log=func.coalesce(Job.log, "") + f"[{now:%Y-%m-%d %H:%M:%S}] retried (was: "
                + func.coalesce(Job.error, "") + ")\n")
        .execution_options(synchronize_session=False))
    if retried.rowcount != 1:
        session.rollback()
        raise JobError(f"job {job_id} is {get_job(session, job_id).state}; only a failed or cancelled job can be "
                       f"retried")
    session.refresh(job)
    if job.measurement_id is not None:
        session.execute(update(Measurement)
                        .where(Measurement.id == job.measurement_id, Measurement.state == MeasurementState.failed)
                        .values(state=MeasurementState.processing, error=None, finished_at=None)
                        .execution_options(synchronize_session=False))
        measurement = session.get(Measurement, job.measurement_id)
        if measurement is not None:
            session.refresh(measurement)  # the caller's copy of the row shows the new state
    job_event(session, job, message="retried")
    session.commit()
    problem = enqueue(job)
    if problem:  # said in the job's log and its events, not only in the server's log
        job.log = (job.log or "") + f"[{utcnow():%Y-%m-%d %H:%M:%S}] {problem}\n"
        job_event(session, job, message=problem)
        session.commit()
    return job


def cancel(session: Session, job_id: int) -> Job:
    """Cancel a queued or running job (a running one stops at its next progress report or heartbeat).

    One conditional UPDATE: a job that has finished, even a moment before, is never changed
    (its result stays), and the cancel is refused naming its state.
    """
    job = get_job(session, job_id)
    cancelled = session.execute(
        update(Job).where(Job.id == job_id, Job.state.not_in(FINAL_STATES))
        .values(state=JobState.cancelled, finished_at=utcnow(), error="cancelled on request")
        .execution_options(synchronize_session=False))
    if cancelled.rowcount != 1:
        session.rollback()
        raise JobError(f"job {job_id} has already {get_job(session, job_id).state}")
    session.refresh(job)
    job_event(session, job, message="cancelled")
    session.commit()
    return job


def _kind(kind: str):
    try:
        return get_kind(kind)
    except KeyError as error:
        raise JobError(str(error.args[0])) from None
