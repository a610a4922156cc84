"""Which backend carries a submitted job to a worker: RQ on Redis, or the embedded one.

The embedded backend needs no message: its workers poll the ``jobs`` table for queued
rows. RQ gets one message per (re)queue (:mod:`workers.rq_backend`).
"""

from __future__ import annotations

import logging

from store.models import Job
from workers.config import worker_settings

log = logging.getLogger("paintlab.workers")


def enqueue(job: Job) -> None:
    """Hand a queued job to the backend. If Redis is unreachable the row stays queued; a worker's
    reaper re-sends it once Redis is back (:func:`workers.rq_backend.resend_orphans`)."""
    settings = worker_settings()
    if settings.backend != "rq":
        return
    from redis.exceptions import RedisError

    from workers import rq_backend

    try:
        rq_backend.enqueue(job, settings)
    except RedisError as error:
        log.warning("job %s stays queued until Redis answers again: %s", job.id, error)
