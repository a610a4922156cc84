"""Response bodies of calibrations, and the summary extracted from a calibration file."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, JsonValue

from server.pages import Page
from store.calibrations import CalibrationKind
from store.enums import CalibrationRunState
from store.models import Calibration, CalibrationRun
from store.types import Text

EXAMPLE_SHA = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"


class CalibrationPublic(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 3, "rig_id": 1, "kind": "geometric", "version": 2, "valid_from": "2025-12-14T08:00:00Z",
        "sha256": EXAMPLE_SHA, "job_id": None, "created_at": "2025-12-14T08:05:00Z",
        "summary": {"format": "paintlab-geometry", "version": 1, "cameras": 151, "failed_cameras": [],
                    "flagged_cameras": ["c017"], "median_reprojection_rms_px": 0.21,
                    "max_reprojection_rms_px": 0.88, "image_size": [2448, 2048]}}]})

    id: int
    rig_id: int
    kind: CalibrationKind
    version: int = Field(description="1, 2, ... per rig and kind; a new calibration adds a version")
    valid_from: dt.datetime = Field(description="in force from this time until the next version's valid_from")
    sha256: str = Field(description="SHA-256 of the calibration file in the blob store")
    summary: dict[str, JsonValue] = Field(description="headline figures extracted from the file")
    job_id: int | None = Field(description="the job that computed it, if the pipeline did")
    created_at: dt.datetime

    @classmethod
    def from_row(cls, row: Calibration) -> CalibrationPublic:
        return cls(id=row.id, rig_id=row.rig_id, kind=CalibrationKind(row.kind), version=row.version,
                   valid_from=row.valid_from, sha256=row.sha256, summary=row.summary, job_id=row.job_id,
                   created_at=row.created_at)


class CalibrationPage(Page[CalibrationPublic]):
    """A rig's calibration versions, by kind and version."""


class CalibrationRunCreate(BaseModel):
    """A calibration of the rig begins outside the pipeline (the client renders or fits it itself)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "kinds": ["geometric", "radiometric"], "stage": "rendering the calibration captures", "progress": 0.0,
        "timeout_s": 600}]})

    kinds: list[CalibrationKind] = Field(default=[CalibrationKind.geometric, CalibrationKind.radiometric],
                                         min_length=1, max_length=2,
                                         description="the kinds it will upload; it is completed when each is")
    stage: Text = Field(default="starting", max_length=200, description="what it does now, in words")
    progress: float = Field(default=0.0, ge=0.0, le=1.0, description="the share done, 0 to 1")
    timeout_s: int = Field(default=600, ge=10, le=86400,
                           description="timed out when nothing is heard from the client for this long")


class CalibrationRunUpdate(BaseModel):
    """Only the fields given change; any change counts as word from the client (its timeout starts again)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"stage": "the geometric calibration", "progress": 0.6}, {"state": "failed",
                                                                  "message": "calibrate-geometry exited with 1"}]})

    stage: Text | None = Field(default=None, max_length=200)
    progress: float | None = Field(default=None, ge=0.0, le=1.0)
    state: Literal["failed", "cancelled"] | None = Field(
        default=None, description="how it ended, if it did not upload (uploads complete it)")
    message: Text | None = Field(default=None, max_length=20000, description="why it failed or was cancelled")
    timeout_s: int | None = Field(default=None, ge=10, le=86400)


class CalibrationRunPublic(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 2, "rig_id": 1, "kinds": ["geometric", "radiometric"], "state": "running",
        "stage": "the geometric calibration", "progress": 0.6, "message": None, "calibrations": {},
        "operator": "demo", "timeout_s": 600, "started_at": "2025-12-14T08:00:00Z",
        "updated_at": "2025-12-14T08:03:00Z", "expires_at": "2025-12-14T08:13:00Z", "finished_at": None}]})

    id: int
    rig_id: int
    kinds: list[CalibrationKind] = Field(description="the kinds it will upload")
    state: CalibrationRunState = Field(description="running, completed (every kind uploaded), failed, cancelled "
                                                   "or timed_out (nothing heard within timeout_s)")
    stage: str = Field(description="what it does now (the last stage reported)")
    progress: float = Field(description="the share done, 0 to 1")
    message: str | None = Field(description="why it failed, was cancelled or timed out")
    calibrations: dict[str, int] = Field(description="kind -> id of the calibration version uploaded for it")
    operator: str | None = Field(description="who announced it")
    timeout_s: int
    started_at: dt.datetime
    updated_at: dt.datetime = Field(description="when the client was last heard from")
    expires_at: dt.datetime = Field(description="timed out at this time unless the client is heard from")
    finished_at: dt.datetime | None

    @classmethod
    def from_row(cls, row: CalibrationRun, operator: str | None) -> CalibrationRunPublic:
        return cls(id=row.id, rig_id=row.rig_id, kinds=[CalibrationKind(k) for k in row.kinds],
                   state=CalibrationRunState(row.state), stage=row.stage, progress=row.progress, message=row.message,
                   calibrations={str(k): int(v) for k, v in row.calibrations.items()}, operator=operator,
                   timeout_s=row.timeout_s, started_at=row.started_at, updated_at=row.updated_at,
                   expires_at=row.expires_at, finished_at=row.finished_at)


class CalibrationRunPage(Page[CalibrationRunPublic]):
    """A rig's calibrations under way and past, newest first."""
