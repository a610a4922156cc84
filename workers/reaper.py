"""The reaper: a running job whose heartbeat is older than ``PAINTLAB_JOB_STALE_S`` has lost
its worker (killed, out of memory, machine gone). It goes back to the queue, or fails once
it has had ``max_attempts`` attempts. Every worker supervisor runs it; the conditional
UPDATE makes sure that of several reapers only one acts on a job.
"""

from __future__ import annotations

import datetime as dt
import logging

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from store.db import utcnow
from store.enums import JobState
from store.models import Job
from workers.config import worker_settings
from workers.events import job_event
from workers.queue.backends import enqueue
from workers.registry import get_kind

log = logging.getLogger("paintlab.workers")


def reap(sessions: sessionmaker[Session], *, stale_s: float | None = None) -> list[int]:
    """Requeue (or fail) the running jobs that have gone silent; returns their ids."""
    stale_s = worker_settings().job_stale_s if stale_s is None else stale_s
    now = utcnow()
    cutoff = now - dt.timedelta(seconds=stale_s)
    acted = []
    with sessions() as session:
        stale = list(session.scalars(select(Job).where(Job.state == JobState.running, Job.heartbeat_at < cutoff)))
        for job in stale:
            silent = f"worker {job.worker} silent since {job.heartbeat_at:%H:%M:%S}"
            where = (Job.id == job.id, Job.state == JobState.running, Job.heartbeat_at < cutoff)
            if job.attempts >= job.max_attempts:
                why = f"lost its worker on all {job.attempts} attempts (last: {silent})"
                values = {"state": JobState.failed, "error": why, "finished_at": now}
            else:
                why = f"requeued: {silent}"
                values = {"state": JobState.queued, "worker": None, "heartbeat_at": now}
            values["log"] = Job.log + f"[{now:%Y-%m-%d %H:%M:%S}] {why}\n"
            if session.execute(update(Job).where(*where).values(**values)).rowcount != 1:
                session.rollback()
                continue
            session.refresh(job)
            job_event(session, job, message=why)
            session.commit()
            log.warning("job %s (%s): %s", job.id, job.kind, why)
            acted.append(job.id)
            if job.state == JobState.queued:
                enqueue(job)
            else:
                try:
                    spec = get_kind(job.kind)
                except KeyError:  # a kind this version does not know: nothing to chain
                    continue
                if spec.after is not None:
                    spec.after(session, job)
    return acted
