"""The RQ backend: one RQ message per (re)queue of a job; the ``jobs`` row stays the record of truth.

An RQ job only carries our job's id to a worker, which claims the row as on the embedded
backend (:func:`workers.execute.run_job`, through :mod:`workers.queue.rq_entry`): a message
for a job that another worker already runs, or that has ended, does nothing. That makes every way RQ may deliver a
message twice harmless.

A worker killed mid-job (kill -9, the machine lost): RQ 2.x leaves the job's entry in the
queue's ``StartedJobRegistry`` until its heartbeat TTL (the job monitoring interval plus
60 s) runs out; the next registry cleanup (``StartedJobRegistry.cleanup``, run by a
worker's maintenance every ``maintenance_interval``) raises ``AbandonedJobError`` and
re-enqueues the job if its ``Retry`` has retries left, else moves it to the
``FailedJobRegistry``. We enqueue with ``Retry(max=max_attempts - 1)`` so RQ's own path
re-delivers, and our reaper (:mod:`workers.reaper`, on the ``jobs`` table's heartbeats)
requeues sooner, after ``PAINTLAB_JOB_STALE_S``; whichever message comes first claims
the row. RQ's own timeout (``job_timeout``) is a backstop 60 s beyond ours.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import secrets
from functools import cache

from redis import Redis
from redis.backoff import NoBackoff
from redis.retry import Retry
from sqlalchemy import select, update

from store.db import utcnow
from store.enums import JobState
from store.models import Job
from workers.config import WorkerSettings, worker_settings

log = logging.getLogger("paintlab.workers")

RQ_TIMEOUT_GRACE_S = 60
MESSAGE_PREFIX = "pl-"
# What an RQ work horse runs (its own module, so that this one imports no job code). Messages queued before the
# move name workers.rq_backend.perform, which re-exports it.
ENTRY_POINT = "workers.queue.rq_entry.perform"


# rq is imported where it is used: a process on the embedded backend, or one that only submits (the API),
# does not load it until it first sends a message.


@cache
def connection(url: str) -> Redis:
    return Redis.from_url(url, socket_connect_timeout=3, socket_timeout=10)


HEALTH_TIMEOUT_S = 0.5


@cache
def health_connection(url: str) -> Redis:
    """A connection for the health check's PING only: half a second to connect and to answer, no retries
    (redis-py retries a failed command three times by default), so a Redis that is down or silent costs
    ``/health`` at most about a second, not the 3 s connect and 10 s read of :func:`connection`."""
    return Redis.from_url(url, socket_connect_timeout=HEALTH_TIMEOUT_S, socket_timeout=HEALTH_TIMEOUT_S,
                          retry=Retry(NoBackoff(), 0))


def queue(settings: WorkerSettings):
    from rq import Queue

    return Queue(settings.queue_name, connection=connection(settings.redis_url))


def enqueue(job: Job, settings: WorkerSettings) -> str:
    """Put a message for ``job`` on the RQ queue; returns the RQ job id."""
    from rq import Retry

    message_id = f"{MESSAGE_PREFIX}{job.id}-{secrets.token_hex(4)}"
    retry = Retry(max=job.max_attempts - 1) if job.max_attempts > 1 else None
    queue(settings).enqueue(ENTRY_POINT, job.id, job_id=message_id,
                            job_timeout=job.timeout_s + RQ_TIMEOUT_GRACE_S, retry=retry, result_ttl=3600,
                            failure_ttl=7 * 24 * 3600, description=f"paintlab job {job.id} ({job.kind})")
    return message_id


def pending_message_job_ids(settings: WorkerSettings) -> set[int]:
    """Our job ids that have a message waiting or running in RQ."""
    from rq.registry import StartedJobRegistry

    q = queue(settings)
    ids = q.get_job_ids() + StartedJobRegistry(queue=q).get_job_ids(cleanup=False)
    found = set()
    for message_id in ids:
        head = message_id.split(":", 1)[0]
        if head.startswith(MESSAGE_PREFIX):
            number = head[len(MESSAGE_PREFIX):].split("-", 1)[0]
            if number.isdigit():
                found.add(int(number))
    return found


def resend_orphans(sessions, settings: WorkerSettings | None = None) -> list[int]:
    """Re-send queued jobs that have waited longer than the stale time with no RQ message
    (submitted while Redis was down, or the message was lost with a Redis restart)."""
    settings = settings or worker_settings()
    cutoff = utcnow() - dt.timedelta(seconds=settings.job_stale_s)
    with sessions() as session:
        waiting = list(session.scalars(select(Job).where(Job.state == JobState.queued, Job.heartbeat_at < cutoff)))
        if not waiting:
            return []
        pending = pending_message_job_ids(settings)
        sent = []
        for job in waiting:
            if job.id in pending:
                continue
            if session.execute(update(Job)
                               .where(Job.id == job.id, Job.state == JobState.queued, Job.heartbeat_at < cutoff)
                               .values(heartbeat_at=utcnow())).rowcount == 1:
                session.commit()
                enqueue(job, settings)
                sent.append(job.id)
        return sent


def work(settings: WorkerSettings, *, burst: bool) -> None:
    """Run one RQ worker on our queue until stopped (or, with ``burst``, until the queue is empty)."""
    from rq import Worker

    name = f"paintlab-{os.uname().nodename}-{os.getpid()}-{secrets.token_hex(2)}"
    worker = Worker([queue(settings)], connection=connection(settings.redis_url), name=name,
                    job_monitoring_interval=max(1, int(settings.job_heartbeat_s)))
    worker.work(burst=burst, logging_level="WARNING", with_scheduler=False)
