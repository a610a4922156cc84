"""Calibrations of a rig: the file formats and their summaries, the next version of a kind, the one in force.

The file is committed to the blob store before its record. The API (uploads) and the
pipeline's calibrate stage (calibrations it computed) both store through :func:`add_calibration`.
"""

from __future__ import annotations

import datetime as dt
import enum
import json
import math
import statistics

from pydantic import JsonValue
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from store.blobs import BlobStore
from store.calibration_runs import note_calibration
from store.db import NoFreeVersion, insert_next_version
from store.errors import Conflict, Invalid
from store.models import Calibration, Rig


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



def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a JSON number")


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text} is not a finite number")
    return value


def parse_file(*, kind: CalibrationKind, content: bytes) -> dict:
    """The summary of an uploaded calibration file, or a 422 saying what is wrong with it."""
    try:
        document = json.loads(content, parse_constant=_no_constant, parse_float=_finite)
    except (ValueError, UnicodeDecodeError) as error:
        raise Invalid(f"the calibration file is not JSON: {error}") from None
    try:
        return summarise(kind, document)
    except CalibrationFileError as error:
        raise Invalid(f"not a {kind.value} calibration: {error}") from None


def add_calibration(session: Session, *, blobs: BlobStore, rig: Rig, kind: CalibrationKind, content: bytes,
                    valid_from: dt.datetime, job_id: int | None = None) -> Calibration:
    """Store a calibration file as the rig's next version of ``kind``; earlier versions are kept."""
    summary = parse_file(kind=kind, content=content)
    blob = blobs.put(content)
    rig_id = rig.id
    try:
        row = insert_next_version(
            session, lambda: session.scalar(select(func.max(Calibration.version))
                                            .where(Calibration.rig_id == rig_id, Calibration.kind == kind.value)),
            lambda version: Calibration(rig_id=rig_id, kind=kind.value, version=version, valid_from=valid_from,
                                        sha256=blob.sha256, summary=summary, job_id=job_id))
    except NoFreeVersion:
        raise Conflict(f"could not allocate the next {kind.value} calibration version of rig {rig_id}: too "
                       f"many concurrent uploads; try again") from None
    note_calibration(session, row)  # the calibration under way that announced this kind has it
    return row



def in_force(session: Session, *, rig_id: int, kind: CalibrationKind, at: dt.datetime) -> Calibration | None:
    """The calibration in force at ``at``: the latest ``valid_from`` not after it (the newer version on a tie)."""
    return session.scalar(select(Calibration)
                          .where(Calibration.rig_id == rig_id, Calibration.kind == kind.value,
                                 Calibration.valid_from <= at)
                          .order_by(Calibration.valid_from.desc(), Calibration.version.desc()).limit(1))
