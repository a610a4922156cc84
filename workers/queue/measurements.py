"""Submitting a captured measurement's processing: the first job of the pipeline (``pipeline.calibrate``).

The API calls :func:`submit_measurement` when a capture completes; the stages that follow
are the pipeline's (:mod:`workers.pipeline`).
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from store.enums import MeasurementState
from store.measurements import set_state
from store.models import Job, Measurement
from workers.queue.jobs import JobError, JobNotFound, find_job, submit

PIPELINE_VERSION = "1"  # bump when a stage's output for the same inputs changes
# Texels per side when the plan names none. Rectify no finer than the cameras resolve: at
# the simulated dome's 160 x 120 frames a 64 x 64 grid put every highlight within a texel
# or two of the invalid border, and extraction then found no usable gloss sample.
DEFAULT_RESOLUTION = (32, 32)


def _plan_resolution(plan: dict) -> tuple[int, int] | None:
    value = plan.get("resolution")
    if value is None:
        return None
    return (int(value), int(value)) if isinstance(value, int) else tuple(value)


def submit_measurement(session: Session, measurement_id: int, *, resolution: tuple[int, int] | None = None,
                       fit_options: dict | None = None) -> Job:
    """Start processing a captured measurement; the measurement goes to ``processing``.
    Submitting it again returns the same job."""
    measurement = session.get(Measurement, measurement_id)
    if measurement is None:
        raise JobNotFound(f"there is no measurement {measurement_id}")
    if not measurement.capture_path:
        raise JobError(f"measurement {measurement_id} has no capture yet (state {measurement.state})")
    plan = measurement.plan or {}
    payload = {"measurement_id": measurement.id, "capture": measurement.capture_path, "rig_id": measurement.rig_id,
               "resolution": list(resolution or _plan_resolution(plan) or DEFAULT_RESOLUTION),
               "fit_options": fit_options if fit_options is not None else dict(plan.get("fit_options") or {}),
               "pipeline": PIPELINE_VERSION}
    existing = find_job(session, "pipeline.calibrate", payload)
    if existing is not None:
        return existing
    if measurement.state not in (MeasurementState.completed,):
        set_state(session, measurement, MeasurementState.processing, stage="queued", progress=0.0)
    return submit(session, "pipeline.calibrate", payload, measurement_id=measurement.id,
                  material_id=measurement.material_id)
