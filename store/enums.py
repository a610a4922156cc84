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
