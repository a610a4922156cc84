"""The job interface, the one part of ``workers`` the API imports: submit, retry, cancel, submit a measurement.

The same calls whichever backend runs the jobs (:mod:`workers.queue.backends`); the
details are in :mod:`workers.queue.jobs` and :mod:`workers.queue.measurements`.
"""

from __future__ import annotations

from store.enums import FINAL_STATES
from workers.queue.backends import queue_health
from workers.queue.jobs import (
    JobError,
    JobNotFound,
    cancel,
    canonical_json,
    find_job,
    get_job,
    job_key,
    retry,
    submit,
)
from workers.queue.measurements import submit_measurement

__all__ = ["FINAL_STATES", "JobError", "JobNotFound", "canonical_json", "cancel", "find_job", "get_job", "job_key",
           "queue_health", "retry", "submit", "submit_measurement"]
