"""Service functions of calibrations: listing and reading here; storing a file and the one in force are the
store's (:mod:`store.calibrations`)."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.errors import ApiError
from store.calibrations import CalibrationKind, add_calibration, in_force, parse_file
from store.models import Calibration

__all__ = ["add_calibration", "in_force", "parse_file"]  # the store's, used through this module too


def list_calibrations(session: Session, *, rig_id: int, kind: CalibrationKind | None, limit: int = 50,
                      offset: int = 0) -> tuple[list[Calibration], int]:
    """A page of a rig's calibration versions (of one kind if given), by kind and version, and how many."""
    where = [Calibration.rig_id == rig_id] + ([Calibration.kind == kind.value] if kind is not None else [])
    total = session.scalar(select(func.count(Calibration.id)).where(*where)) or 0
    rows = session.scalars(select(Calibration).where(*where).order_by(Calibration.kind, Calibration.version)
                           .limit(limit).offset(offset))
    return list(rows), total


def get_calibration(session: Session, *, calibration_id: int) -> Calibration:
    row = session.get(Calibration, calibration_id)
    if row is None:
        raise ApiError(404, f"no calibration with id {calibration_id}")
    return row
