"""Measurement events: a measurement's state change and the event saying so, committed together.

The pipeline's stages move a measurement through ``processing`` to ``completed`` or
``failed`` with :func:`set_state`; the event (type ``measurement`` on ``measurement:<id>``)
goes through :func:`store.events.publish` and its validation.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from store.db import utcnow
from store.enums import MeasurementState
from store.events import publish
from store.models import Measurement


def set_state(session: Session, measurement: Measurement, state: str, *, stage: str,
              progress: float | None = None, error: str | None = None) -> None:
    """Put ``measurement`` in ``state`` (at ``stage``, ``progress``), publish the event and commit."""
    measurement.state = state
    if progress is not None:
        measurement.progress = max(0.0, min(1.0, progress))
    if state == MeasurementState.failed:
        measurement.error = error
        measurement.finished_at = utcnow()
    elif state == MeasurementState.completed:
        measurement.error, measurement.finished_at, measurement.progress = None, utcnow(), 1.0
    publish(session, f"measurement:{measurement.id}", "measurement",
            {"measurement_id": measurement.id, "state": state, "stage": stage,
             "progress": round(measurement.progress, 4), "error": error})
    session.commit()
