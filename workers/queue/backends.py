"""Which backend carries a submitted job to a worker: RQ on Redis, or the embedded one.

A backend is anything with ``enqueue(job)`` (:class:`Backend`), registered by name in
:data:`BACKENDS`; ``WorkerSettings.backend`` names the one in use. The embedded backend
needs no message: its workers poll the ``jobs`` table for queued rows. RQ gets one
message per (re)queue (:mod:`workers.queue.rq`).
"""

from __future__ import annotations

import logging
import time
from typing import Any, Protocol

from redis.exceptions import RedisError

from store.models import Job
from workers.config import WorkerSettings, worker_settings
from workers.queue import rq

log = logging.getLogger("paintlab.workers")
HEALTH_CACHE_S = 5.0  # how long the queue's health answer is kept


class Backend(Protocol):
    def enqueue(self, job: Job, settings: WorkerSettings) -> str | None:
        """Hand the queued ``job`` to the workers; None, or why it could not be sent now (the row stays queued)."""

    def health(self, settings: WorkerSettings) -> dict[str, Any]:
        """``{"backend", "reachable", "message"}``: whether it can take jobs now."""


class Embedded:
    """The embedded workers poll the ``jobs`` table: nothing to send."""

    def enqueue(self, job: Job, settings: WorkerSettings) -> str | None:
        return None

    def health(self, settings: WorkerSettings) -> dict[str, Any]:
        return {"backend": "embedded", "reachable": True, "message": None}  # the jobs table: with the database


class RQ:
    """One RQ message per (re)queue. If Redis is unreachable the row stays queued; a worker's reaper
    re-sends it once Redis is back (:func:`workers.queue.rq.resend_orphans`)."""

    def enqueue(self, job: Job, settings: WorkerSettings) -> str | None:
        try:
            rq.enqueue(job, settings)
        except RedisError as error:
            log.warning("job %s stays queued until Redis answers again: %s", job.id, error)
            return f"Redis is unreachable ({error}): the job stays queued and is sent when Redis answers again"
        return None

    def __init__(self) -> None:
        self._checked: dict[str, tuple[float, dict[str, Any]]] = {}  # Redis URL -> (monotonic time, answer)

    def health(self, settings: WorkerSettings) -> dict[str, Any]:
        """One PING (at most about 1 s: :func:`workers.queue.rq.health_connection`), its answer kept for
        :data:`HEALTH_CACHE_S`: a monitor polling ``/health`` while Redis is down costs one PING per period,
        and its warning is logged once per period, not per request."""
        now = time.monotonic()
        checked = self._checked.get(settings.redis_url)
        if checked is not None and now - checked[0] < HEALTH_CACHE_S:
            return checked[1]
        try:
            rq.health_connection(settings.redis_url).ping()
            answer = {"backend": "rq", "reachable": True, "message": None}
        except RedisError as error:
            log.warning("the job queue's Redis is unreachable: %s", error)
            answer = {"backend": "rq", "reachable": False,
                      "message": "Redis is unreachable: jobs stay queued in the database until it answers"}
        self._checked[settings.redis_url] = (time.monotonic(), answer)
        return answer


BACKENDS: dict[str, Backend] = {"embedded": Embedded(), "rq": RQ()}


def enqueue(job: Job) -> str | None:
    """Hand a queued job to the backend of this process's settings; None, or why it could not be sent now."""
    settings = worker_settings()
    return BACKENDS[settings.backend].enqueue(job, settings)


def queue_health() -> dict[str, Any]:
    """The backend in use and whether it can take jobs now: ``{"backend", "reachable", "message"}``."""
    settings = worker_settings()
    return BACKENDS[settings.backend].health(settings)
