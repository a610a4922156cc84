"""A worker that dies between finishing a stage and submitting the next leaves a measurement
``processing`` with nothing queued; the supervisors' sweep replays the ended jobs' hooks."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import select

from store.db import utcnow
from store.models import Job, Material, Measurement
from workers import pipeline, queue


def _stalled_after_calibration(session, *, state="succeeded", error=None) -> tuple[Measurement, Job]:
    """The rows as a worker leaves them when killed right after committing the calibrate job's end."""
    material = Material(name="stalled", tags=[])
    session.add(material)
    session.flush()
    measurement = Measurement(material_id=material.id, state="processing", capture_path="/nowhere/session")
    session.add(measurement)
    session.flush()
    payload = {"measurement_id": measurement.id, "capture": "/nowhere/session", "rig_id": None,
               "resolution": [16, 16], "fit_options": {}, "pipeline": pipeline.PIPELINE_VERSION}
    ended = utcnow() - dt.timedelta(minutes=5)
    job = Job(key=queue.job_key("pipeline.calibrate", payload), kind="pipeline.calibrate", state=state,
              payload=payload, measurement_id=measurement.id, material_id=material.id, attempts=1, error=error,
              result={"geometry_sha256": "a" * 64, "response_sha256": "b" * 64} if state == "succeeded" else None,
              started_at=ended, finished_at=ended, heartbeat_at=ended, log="")
    session.add(job)
    session.commit()
    return measurement, job


def test_a_stalled_measurement_gets_its_next_stage(sessions):
    with sessions() as session:
        measurement, calibrate = _stalled_after_calibration(session)
        assert pipeline.resume_stalled(session, quiet_s=60) == [measurement.id]
        prepare = session.scalar(select(Job).where(Job.kind == "pipeline.prepare"))
        assert prepare.state == "queued" and prepare.parent_id == calibrate.id
        assert prepare.payload["geometry_sha256"] == "a" * 64 and prepare.measurement_id == measurement.id
        assert pipeline.resume_stalled(session, quiet_s=60) == []  # it is no longer stalled: a job is queued
        assert len(session.scalars(select(Job)).all()) == 2


def test_a_stalled_failure_fails_the_measurement_and_a_recent_end_is_left_alone(sessions):
    with sessions() as session:
        measurement, job = _stalled_after_calibration(session, state="failed", error="ValueError: no boards")
        assert pipeline.resume_stalled(session, quiet_s=3600) == []  # ended 5 minutes ago: not yet stalled
        assert session.get(Measurement, measurement.id).state == "processing"
        assert pipeline.resume_stalled(session, quiet_s=60) == [measurement.id]
        failed = session.get(Measurement, measurement.id)
        assert failed.state == "failed"
        assert failed.error == (f"pipeline.calibrate failed (job {job.id}): ValueError: no boards; retry job {job.id} "
                                f"to run it again")
