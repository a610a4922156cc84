"""Service functions of calibrations: the file is committed to the blob store before its record."""

from __future__ import annotations

import datetime as dt
import json
import math

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.calibrations.schemas import CalibrationFileError, CalibrationKind, summarise
from server.errors import ApiError
from store.blobs import BlobStore
from store.db import NoFreeVersion, insert_next_version
from store.models import Calibration, Rig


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
        raise ApiError(422, f"the calibration file is not JSON: {error}", code="validation_error") from None
    try:
        return summarise(kind, document)
    except CalibrationFileError as error:
        raise ApiError(422, f"not a {kind.value} calibration: {error}", code="validation_error") from None


def add_calibration(session: Session, *, blobs: BlobStore, rig: Rig, kind: CalibrationKind, content: bytes,
                    valid_from: dt.datetime, job_id: int | None = None) -> Calibration:
    """Store a calibration file as the rig's next version of ``kind``; earlier versions are kept."""
    summary = parse_file(kind=kind, content=content)
    blob = blobs.put(content)
    rig_id = rig.id
    try:
        return insert_next_version(
            session, lambda: session.scalar(select(func.max(Calibration.version))
                                            .where(Calibration.rig_id == rig_id, Calibration.kind == kind.value)),
            lambda version: Calibration(rig_id=rig_id, kind=kind.value, version=version, valid_from=valid_from,
                                        sha256=blob.sha256, summary=summary, job_id=job_id))
    except NoFreeVersion:
        raise ApiError(409, f"could not allocate the next {kind.value} calibration version of rig {rig_id}: too "
                            f"many concurrent uploads; try again") from None


def list_calibrations(session: Session, *, rig_id: int, kind: CalibrationKind | None) -> list[Calibration]:
    query = select(Calibration).where(Calibration.rig_id == rig_id)
    if kind is not None:
        query = query.where(Calibration.kind == kind.value)
    return list(session.scalars(query.order_by(Calibration.kind, Calibration.version)))


def in_force(session: Session, *, rig_id: int, kind: CalibrationKind, at: dt.datetime) -> Calibration | None:
    """The calibration in force at ``at``: the latest ``valid_from`` not after it (the newer version on a tie)."""
    return session.scalar(select(Calibration)
                          .where(Calibration.rig_id == rig_id, Calibration.kind == kind.value,
                                 Calibration.valid_from <= at)
                          .order_by(Calibration.valid_from.desc(), Calibration.version.desc()).limit(1))


def get_calibration(session: Session, *, calibration_id: int) -> Calibration:
    row = session.get(Calibration, calibration_id)
    if row is None:
        raise ApiError(404, f"no calibration with id {calibration_id}")
    return row
