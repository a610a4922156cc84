"""Service functions of calibrations: listing and reading here; storing a file and the one in force are the
store's (:mod:`store.calibrations`)."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.calibrations.schemas import CalibrationRunCreate, CalibrationRunPublic, CalibrationRunUpdate
from server.errors import ApiError
from store.calibration_runs import announce, expire_stale, set_if
from store.calibrations import CalibrationKind, add_calibration, in_force, parse_file
from store.db import utcnow
from store.enums import CalibrationRunState
from store.models import Calibration, CalibrationRun, User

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


# ------------------------------------------------------------------ calibrations under way (store.calibration_runs)


def run_public(session: Session, row: CalibrationRun) -> CalibrationRunPublic:
    operator = session.get(User, row.operator_id) if row.operator_id is not None else None
    return CalibrationRunPublic.from_row(row, operator.name if operator is not None else None)


def start_run(session: Session, *, rig_id: int, data: CalibrationRunCreate, operator_id: int | None
              ) -> CalibrationRun:
    """Record a calibration of the rig under way; 409 while another one runs there (one at a time per rig)."""
    expire_stale(session, rig_id=rig_id)
    running = session.scalar(select(CalibrationRun).where(CalibrationRun.rig_id == rig_id,
                                                          CalibrationRun.state == CalibrationRunState.running)
                             .limit(1))
    if running is not None:
        raise ApiError(409, f"rig {rig_id} is being calibrated already (calibration run {running.id}, "
                            f"{running.stage or 'no stage yet'}); it ends when its files are uploaded, or cancel it "
                            f"(PATCH /api/v1/calibration-runs/{running.id} with state cancelled), or it times out "
                            f"at {running.expires_at.isoformat()}")
    now = utcnow()
    run = CalibrationRun(rig_id=rig_id, kinds=sorted({kind.value for kind in data.kinds}), stage=data.stage,
                         progress=data.progress, operator_id=operator_id, timeout_s=data.timeout_s, started_at=now,
                         updated_at=now, expires_at=now + dt.timedelta(seconds=data.timeout_s), calibrations={})
    session.add(run)
    try:
        session.flush()
    except IntegrityError:  # another client announced one in the meantime (the partial unique index)
        session.rollback()
        raise ApiError(409, f"rig {rig_id} is being calibrated already (announced just now by another client)") \
            from None
    announce(session, run)
    session.commit()
    return run


def get_run(session: Session, *, run_id: int) -> CalibrationRun:
    row = session.get(CalibrationRun, run_id)
    if row is None:
        raise ApiError(404, f"no calibration run with id {run_id}")
    expire_stale(session, rig_id=row.rig_id)
    return row


def update_run(session: Session, *, run: CalibrationRun, data: CalibrationRunUpdate) -> CalibrationRun:
    """The client's report: stage, progress, or how it ended; 409 once it has ended (completed, failed, ...)."""
    if run.state != CalibrationRunState.running:
        raise ApiError(409, f"calibration run {run.id} has ended ({run.state}"
                            f"{': ' + run.message if run.message else ''}); start another one")
    changes = data.model_dump(exclude_unset=True)
    for field, value in changes.items():
        if value is None:
            raise ApiError(422, f"{field} cannot be null", code="validation_error")
    now = utcnow()
    values = {field: changes[field] for field in ("stage", "progress", "message", "timeout_s") if field in changes}
    if "state" in changes:
        values.update(state=changes["state"], finished_at=now)
    values.update(updated_at=now, expires_at=now + dt.timedelta(seconds=changes.get("timeout_s", run.timeout_s)))
    # one conditional UPDATE: a report racing the upload that completes the run (or its time-out) loses
    if not set_if(session, run, CalibrationRun.state == CalibrationRunState.running, **values):
        session.rollback()
        raise ApiError(409, f"calibration run {run.id} has ended ({run.state}); start another one")
    announce(session, run)
    session.commit()
    return run


def list_runs(session: Session, *, rig_id: int | None, state: CalibrationRunState | None, limit: int = 50,
              offset: int = 0) -> tuple[list[CalibrationRun], int]:
    """A page of the calibration runs (of one rig, in one state, if given), newest first, and how many."""
    expire_stale(session, rig_id=rig_id)
    where = ([CalibrationRun.rig_id == rig_id] if rig_id is not None else []) + \
        ([CalibrationRun.state == state.value] if state is not None else [])
    total = session.scalar(select(func.count(CalibrationRun.id)).where(*where)) or 0
    rows = session.scalars(select(CalibrationRun).where(*where).order_by(CalibrationRun.id.desc())
                           .limit(limit).offset(offset))
    return list(rows), total
