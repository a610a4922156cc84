"""Response bodies of jobs."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field, JsonValue

from server.pages import Page
from store.enums import JobState
from store.models import Job


class JobPublic(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 12, "kind": "fit", "state": "failed", "progress": 0.4, "attempts": 1, "max_attempts": 3,
        "timeout_s": 3600, "measurement_id": 5, "material_id": 7, "parent_id": None, "worker": "embedded-host-123",
        "error": "the bundle has no valid pixels", "created_at": "2025-12-13T10:00:00Z",
        "started_at": "2025-12-13T10:00:02Z", "heartbeat_at": "2025-12-13T10:00:09Z",
        "finished_at": "2025-12-13T10:00:10Z"}]})

    id: int
    kind: str = Field(description="the pipeline stage, e.g. merge, rectify, fit")
    state: JobState
    progress: float = Field(ge=0, le=1)
    attempts: int
    max_attempts: int
    timeout_s: int
    measurement_id: int | None
    material_id: int | None
    parent_id: int | None = Field(description="the job that fanned this one out")
    worker: str | None = Field(description="the worker that runs or ran it")
    error: str | None = Field(description="why it failed, in one sentence")
    created_at: dt.datetime
    started_at: dt.datetime | None
    heartbeat_at: dt.datetime | None
    finished_at: dt.datetime | None

    @classmethod
    def fields_of(cls, row: Job) -> dict:
        return {name: getattr(row, name) for name in cls.model_fields}

    @classmethod
    def from_row(cls, row: Job) -> JobPublic:
        return cls(**cls.fields_of(row))


class JobDetail(JobPublic):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        **JobPublic.model_config["json_schema_extra"]["examples"][0],  # type: ignore[index]
        "payload": {"measurement_id": 5, "stage": "fit"}, "result": None,
        "log": "[2025-12-13 10:00:02] started on embedded-host-123\n"}]})

    payload: dict[str, JsonValue] = Field(description="the job's inputs (its identity)")
    result: dict[str, JsonValue] | None
    log: str = Field(description="the job's log, oldest line first")

    @classmethod
    def from_row(cls, row: Job) -> JobDetail:
        return cls(**JobPublic.fields_of(row), payload=row.payload, result=row.result, log=row.log)


class JobPage(Page[JobPublic]):
    """Jobs that match the filters."""
