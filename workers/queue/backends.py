"""Which backend carries a submitted job to a worker: RQ on Redis, or the embedded one.

A backend is anything with ``enqueue(job)`` (:class:`Backend`), registered by name in
:data:`BACKENDS`; ``WorkerSettings.backend`` names the one in use. The embedded backend
needs no message: its workers poll the ``jobs`` table for queued rows. RQ gets one
message per (re)queue (:mod:`workers.queue.rq`).
"""

from __future__ import annotations

import logging
from typing import Protocol

from redis.exceptions import RedisError

from store.models import Job
from workers.config import WorkerSettings, worker_settings
from workers.queue import rq

log = logging.getLogger("paintlab.workers")


class Backend(Protocol):
    def enqueue(self, job: Job, settings: WorkerSettings) -> None:
        """Hand the queued ``job`` to the workers; a backend that is away leaves the row queued."""


class Embedded:
    """The embedded workers poll the ``jobs`` table: nothing to send."""

    def enqueue(self, job: Job, settings: WorkerSettings) -> None:
        return None


class RQ:
    """One RQ message per (re)queue. If Redis is unreachable the row stays queued; a worker's reaper
    re-sends it once Redis is back (:func:`workers.queue.rq.resend_orphans`)."""

    def enqueue(self, job: Job, settings: WorkerSettings) -> None:
        try:
            rq.enqueue(job, settings)
        except RedisError as error:
            log.warning("job %s stays queued until Redis answers again: %s", job.id, error)


BACKENDS: dict[str, Backend] = {"embedded": Embedded(), "rq": RQ()}


def enqueue(job: Job) -> None:
    """Hand a queued job to the backend of this process's settings."""
    settings = worker_settings()
    BACKENDS[settings.backend].enqueue(job, settings)
