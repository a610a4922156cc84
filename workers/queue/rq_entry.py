"""RQ's entry point: what an RQ work horse runs for one of our messages (:data:`workers.queue.rq.ENTRY_POINT`)."""

from __future__ import annotations

from workers.execute import run_job, worker_name
from workers.runtime import runtime


def perform(job_id: int) -> bool:
    """Claim and run our job ``job_id``."""
    sessions, data_dir = runtime()
    return run_job(sessions, job_id, worker=worker_name("rq"), data_dir=data_dir)
