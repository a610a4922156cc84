"""Service functions of calibrations: listing and reading here; storing a file and the one in force are the
store's (:mod:`store.calibrations`)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.errors import ApiError
from store.calibrations import CalibrationKind, add_calibration, in_force, parse_file
from store.models import Calibration

__all__ = ["add_calibration", "in_force", "parse_file"]  # the store's, used through this module too


def list_calibrations(session: Session, *, rig_id: int, kind: CalibrationKind | None) -> list[Calibration]:
    query = select(Calibration).where(Calibration.rig_id == rig_id)
    if kind is not None:
        query = query.where(Calibration.kind == kind.value)
    return list(session.scalars(query.order_by(Calibration.kind, Calibration.version)))


def get_calibration(session: Session, *, calibration_id: int) -> Calibration:
    row = session.get(Calibration, calibration_id)
    if row is None:
        raise ApiError(404, f"no calibration with id {calibration_id}")
    return row
