"""The stored kinds and states, one StrEnum each: the models' columns, the API's schemas and the code use these."""

from __future__ import annotations

from enum import StrEnum


class ArtifactKind(StrEnum):
    """What an artifact is. New kinds are added here (and nowhere else)."""

    bundle = "bundle"  # a rectified BTF bundle, as a tar
    fit_json = "fit-json"  # FIT.json of paintlab fit
    exr = "exr"
    capture_manifest = "capture-manifest"
    quality_report = "quality-report"
    compressed_btf = "compressed-btf"
    render = "render"
    other = "other"


class JobState(StrEnum):
    """A job's state (``jobs.state``)."""

    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


FINAL_STATES = frozenset({JobState.succeeded, JobState.failed, JobState.cancelled})  # a job in one never runs again
OPEN_STATES = frozenset({JobState.queued, JobState.running})  # a job in one may still run


class MeasurementState(StrEnum):
    """A measurement's state (``measurements.state``): pending -> capturing (paused) -> processing -> completed,
    or failed / aborted."""

    pending = "pending"
    capturing = "capturing"
    paused = "paused"
    processing = "processing"
    completed = "completed"
    failed = "failed"
    aborted = "aborted"


ENDED_MEASUREMENT_STATES = frozenset({MeasurementState.completed, MeasurementState.failed,
                                      MeasurementState.aborted})  # nothing changes it after


class CalibrationRunState(StrEnum):
    """A rig calibration under way (``calibration_runs.state``), as the client computing it reports it:
    running -> completed (every kind it announced was stored), or failed / cancelled / timed_out."""

    running = "running"
    completed = "completed"
    failed = "failed"  # the client said so, with a message
    cancelled = "cancelled"  # the client stopped it
    timed_out = "timed_out"  # no word from the client within its timeout_s


class ScheduleRunState(StrEnum):
    """A scheduled reprocessing run's state (``schedule_runs.state``)."""

    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    partial = "partial"  # some materials failed
    failed = "failed"


class Role(StrEnum):
    """A user's role; it decides their scopes (``server.auth.ROLE_SCOPES``)."""

    viewer = "viewer"
    designer = "designer"
    technician = "technician"
    admin = "admin"
