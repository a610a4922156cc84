"""Running one job: claim its row atomically, run its kind with a timeout, record the end.

Both backends call :func:`run_job`. The claim is one conditional UPDATE
(``... SET state='running', attempts=attempts+1 WHERE id=? AND state='queued'``), so of
any number of workers handed the same job, exactly one runs it; on SQLite (WAL) and
PostgreSQL alike.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import traceback
from contextlib import contextmanager

from sqlalchemy import update
from sqlalchemy.orm import Session, sessionmaker

from store.db import utcnow
from store.enums import JobState
from store.models import Job
from workers.config import worker_settings
from workers.context import Heartbeat, JobContext, JobLost
from workers.events import job_event
from workers.queue.backends import enqueue
from workers.registry import get_kind

log = logging.getLogger("paintlab.workers")


class JobTimeout(Exception):
    """The job ran past its ``timeout_s``."""


class UnknownKind(Exception):
    """No worker code for the job's kind (a job submitted by a newer version, or a typo in the table)."""


class WorkerStopping(BaseException):
    """The worker was asked to stop (SIGTERM, Ctrl-C) while running a job: the job goes back to the queue."""


def worker_name(prefix: str = "embedded") -> str:
    return f"{prefix}:{socket.gethostname()}:{os.getpid()}"


@contextmanager
def deadline(seconds: float):
    """Raise :class:`JobTimeout` in this (main) thread after ``seconds``; no limit off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def expired(signum, frame):
        raise JobTimeout(f"timed out after {seconds:g} s (the job's limit)")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def claim(sessions: sessionmaker[Session], job_id: int, worker: str) -> Job | None:
    """Take a queued job for ``worker``; None if another worker has it (or it is no longer queued)."""
    now = utcnow()
    with sessions() as session:
        claimed = session.execute(
            update(Job).where(Job.id == job_id, Job.state == JobState.queued)
            .values(state=JobState.running, worker=worker, attempts=Job.attempts + 1, started_at=now, heartbeat_at=now,
                    progress=0.0, error=None)).rowcount == 1
        if not claimed:
            session.rollback()
            return None
        job = session.get(Job, job_id)
        job.log = (job.log or "") + f"[{now:%Y-%m-%d %H:%M:%S}] attempt {job.attempts} on {worker}\n"
        job_event(session, job, message=f"attempt {job.attempts} on {worker}")
        session.commit()
        return job


def run_job(sessions: sessionmaker[Session], job_id: int, *, worker: str, data_dir, enforce_timeout: bool = True,
            timeout_errors: tuple[type[BaseException], ...] = ()) -> bool:
    """Claim and run job ``job_id``; False if it was not claimable. Never raises for the job's own failure."""
    job = claim(sessions, job_id, worker)
    if job is None:
        return False
    settings = worker_settings()
    context = JobContext(job_id=job.id, kind=job.kind, key=job.key, payload=dict(job.payload or {}),
                         attempt=job.attempts, worker=worker, measurement_id=job.measurement_id,
                         material_id=job.material_id, sessions=sessions, data_dir=data_dir,
                         progress_interval_s=settings.progress_interval_s)
    heartbeat = Heartbeat(context, settings.job_heartbeat_s)
    heartbeat.start()
    state, result, error, trace = JobState.failed, None, None, ""
    try:
        try:
            kind = get_kind(job.kind)
        except KeyError as exc:
            raise UnknownKind(str(exc.args[0])) from None
        with deadline(job.timeout_s) if enforce_timeout else _nothing():
            result = kind.run(context)
        state = JobState.succeeded
        if result is not None and not isinstance(result, dict):
            result = {"value": result}
    except JobLost as lost:
        log.warning("%s", lost)
        heartbeat.stop()
        return True
    except WorkerStopping:
        heartbeat.stop()
        _requeue_own(sessions, context, "the worker stopped; the job goes back to the queue")
        raise
    except JobTimeout as exc:
        error = str(exc)
    except timeout_errors:
        error = f"timed out after {job.timeout_s} s (the job's limit)"
    except UnknownKind as exc:
        error = str(exc)
    except Exception as exc:  # the job's own failure: recorded, never raised into the worker
        error = f"{type(exc).__name__}: {exc}"
        trace = traceback.format_exc()
    finally:
        heartbeat.stop()
    _finish(sessions, context, state=state, result=result, error=error, trace=trace)
    return True


@contextmanager
def _nothing():
    yield


def _finish(sessions, context: JobContext, *, state: str, result, error: str | None, trace: str) -> None:
    with sessions() as session:
        text = context.take_log() + (trace if trace else "")
        if error:
            text += f"[{utcnow():%H:%M:%S}] failed: {error}\n"
        values = {"state": state, "result": result, "error": error, "finished_at": utcnow(),
                  "progress": 1.0 if state == JobState.succeeded else Job.progress, "log": Job.log + text}
        if session.execute(update(Job).where(*context.owned()).values(**values)).rowcount != 1:
            session.rollback()
            log.warning("job %s was cancelled or handed to another worker before it ended", context.job_id)
            return
        job = session.get(Job, context.job_id)
        job_event(session, job, message=error or state)
        session.commit()
        try:
            kind = get_kind(job.kind)
        except KeyError:
            return
        if kind.after is not None:
            try:
                kind.after(session, job)
            except Exception:
                session.rollback()
                log.exception("the after-hook of job %s (%s) failed", job.id, job.kind)


def _requeue_own(sessions, context: JobContext, why: str) -> None:
    with sessions() as session:
        values = {"state": JobState.queued, "worker": None, "attempts": Job.attempts - 1, "heartbeat_at": utcnow(),
                  "log": Job.log + context.take_log() + f"[{utcnow():%H:%M:%S}] {why}\n"}
        if session.execute(update(Job).where(*context.owned()).values(**values)).rowcount == 1:
            job = session.get(Job, context.job_id)
            job_event(session, job, message=why)
            session.commit()
            enqueue(job)
