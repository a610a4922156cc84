"""Response bodies of calibrations, and the summary extracted from a calibration file."""

from __future__ import annotations

import datetime as dt
import enum
import statistics

from pydantic import BaseModel, ConfigDict, Field, JsonValue

from store.models import Calibration

EXAMPLE_SHA = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"


class CalibrationKind(enum.StrEnum):
    geometric = "geometric"  # geometry.json: paintlab calibrate-geometric, format paintlab-geometry
    radiometric = "radiometric"  # response.json: paintlab calibrate-response, format paintlab-response


FORMATS = {CalibrationKind.geometric: ("paintlab-geometry", 1), CalibrationKind.radiometric: ("paintlab-response", 1)}


class CalibrationFileError(ValueError):
    """The uploaded file is not a calibration of the kind named; the message says what is wrong."""


def _geometric_summary(document: dict) -> dict[str, JsonValue]:
    cameras = document.get("cameras")
    if not isinstance(cameras, list) or not all(isinstance(c, dict) and "id" in c for c in cameras):
        raise CalibrationFileError("'cameras' must be a list of camera objects with an 'id'")
    rms = [float(c["rms_px"]) for c in cameras if isinstance(c.get("rms_px"), int | float)]
    flagged = sorted(str(c["id"]) for c in cameras if c.get("status", "ok") != "ok")
    failed = document.get("failed") or []
    if not isinstance(failed, list):
        raise CalibrationFileError("'failed' must be a list")
    return {"cameras": len(cameras), "failed_cameras": sorted(str(f.get("id")) for f in failed if isinstance(f, dict)),
            "flagged_cameras": flagged,
            "median_reprojection_rms_px": round(statistics.median(rms), 4) if rms else None,
            "max_reprojection_rms_px": round(max(rms), 4) if rms else None,
            "image_size": document.get("image_size")}


def _radiometric_summary(document: dict) -> dict[str, JsonValue]:
    cameras = document.get("cameras")
    if not isinstance(cameras, dict) or not all(isinstance(c, dict) for c in cameras.values()):
        raise CalibrationFileError("'cameras' must be an object of camera id -> response curve")
    noise = [float(c["noise_dn"]) for c in cameras.values() if isinstance(c.get("noise_dn"), int | float)]
    saturation = [int(c["saturation_dn"]) for c in cameras.values() if isinstance(c.get("saturation_dn"), int)]
    return {"cameras": len(cameras), "method": document.get("method"),
            "max_noise_dn": max(noise) if noise else None, "min_saturation_dn": min(saturation) if saturation else None}


_SUMMARIES = {CalibrationKind.geometric: _geometric_summary, CalibrationKind.radiometric: _radiometric_summary}


def summarise(kind: CalibrationKind, document: object) -> dict[str, JsonValue]:
    """The headline figures of a calibration file; :class:`CalibrationFileError` if it is not one of ``kind``."""
    expected_format, expected_version = FORMATS[kind]
    if not isinstance(document, dict) or document.get("format") != expected_format:
        found = document.get("format") if isinstance(document, dict) else type(document).__name__
        raise CalibrationFileError(f"a {kind.value} calibration is a {expected_format} file (geometry.json or "
                                   f"response.json as paintlab writes them); this one is {found!r}")
    if document.get("version") != expected_version:
        raise CalibrationFileError(f"{expected_format} version {document.get('version')!r} is not supported "
                                   f"(this server knows version {expected_version})")
    try:
        figures = _SUMMARIES[kind](document)
    except (TypeError, ValueError, OverflowError, AttributeError) as error:
        raise CalibrationFileError(f"malformed {expected_format} file ({error})") from None
    return {"format": expected_format, "version": expected_version, **figures}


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
