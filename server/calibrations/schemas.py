"""Response bodies of calibrations, and the summary extracted from a calibration file."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field, JsonValue

from server.pages import Page
from store.calibrations import CalibrationKind
from store.models import Calibration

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
