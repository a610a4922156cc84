"""Job events for the live stream: one event per change (:func:`store.events.publish`), on the
``jobs`` channel and, for a job of a measurement, on ``measurement:<id>``.

The rows are added to the caller's session; they are committed with the change they report.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from store.events import publish
from store.models import Job


def job_event(session: Session, job: Job, *, message: str | None = None, state: str | None = None,
              progress: float | None = None) -> None:
    """Add the events saying ``job`` is now in ``state`` at ``progress`` (its own, unless given)."""
    data = {"job_id": job.id, "kind": job.kind, "state": state or job.state,
            "progress": round(float(job.progress if progress is None else progress), 4), "message": message}
    if job.measurement_id is not None:
        data["measurement_id"] = job.measurement_id
    channels = ["jobs"] + ([f"measurement:{job.measurement_id}"] if job.measurement_id is not None else [])
    for channel in channels:
        publish(session, channel, "job", data)
