"""Service functions of schedules and runs (keyword-only, the session first), and the material filter.

A schedule's ``next_run_at`` is set whenever its cron or ``enabled`` changes (null while
disabled); the scheduler process (``workers/scheduler.py``) claims a due schedule by moving
``next_run_at`` on with a conditional UPDATE, so two schedulers never start it twice.
"Run now" queues a run row that a scheduler picks up: numerical work never runs in a request.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.errors import ApiError
from server.schedules.schemas import ScheduleCreate, ScheduleUpdate
from store.cron import next_time
from store.db import utcnow
from store.enums import ScheduleRunState
from store.events import publish
from store.models import Schedule, ScheduleRun
from store.schedules import CHANNEL, fit_error, latest_model, select_materials

__all__ = ["fit_error", "latest_model", "select_materials"]  # the store's, used through this module too



def _next_run(cron: str, enabled: bool, now: dt.datetime | None) -> dt.datetime | None:
    return next_time(cron, now=now) if enabled else None


def _commit_named(session: Session, name: str) -> None:
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        raise ApiError(409, f"there is already a schedule named {name!r}") from None


def create_schedule(session: Session, *, data: ScheduleCreate, now: dt.datetime | None = None) -> Schedule:
    row = Schedule(name=data.name, cron=data.cron, stage=data.stage, filter=data.filter.as_json(),
                   enabled=data.enabled, next_run_at=_next_run(data.cron, data.enabled, now))
    session.add(row)
    _commit_named(session, data.name)
    return row


def update_schedule(session: Session, *, schedule: Schedule, data: ScheduleUpdate,
                    now: dt.datetime | None = None) -> Schedule:
    changes = data.model_dump(exclude_unset=True)
    for field in ("name", "cron", "stage", "enabled"):
        if changes.get(field) is not None:
            setattr(schedule, field, changes[field])
    if data.filter is not None:
        schedule.filter = data.filter.as_json()
    if {"cron", "enabled"} & set(changes):
        schedule.next_run_at = _next_run(schedule.cron, schedule.enabled, now)
    _commit_named(session, schedule.name)
    return schedule


def delete_schedule(session: Session, *, schedule: Schedule) -> None:
    """Delete a schedule; its runs stay, with ``schedule_id`` null."""
    session.delete(schedule)
    session.commit()


def list_schedules(session: Session, *, limit: int = 50, offset: int = 0) -> tuple[list[Schedule], int]:
    """A page of the schedules, by id, and how many there are."""
    total = session.scalar(select(func.count(Schedule.id))) or 0
    return list(session.scalars(select(Schedule).order_by(Schedule.id).limit(limit).offset(offset))), total


def get_schedule(session: Session, *, schedule_id: int) -> Schedule:
    row = session.get(Schedule, schedule_id)
    if row is None:
        raise ApiError(404, f"no schedule with id {schedule_id}")
    return row


def list_runs(session: Session, *, schedule_id: int, limit: int = 50,
              offset: int = 0) -> tuple[list[ScheduleRun], int]:
    """A schedule's runs, newest first, and how many there are."""
    where = ScheduleRun.schedule_id == schedule_id
    total = session.scalar(select(func.count(ScheduleRun.id)).where(where)) or 0
    rows = session.scalars(select(ScheduleRun).where(where).order_by(ScheduleRun.id.desc())
                           .limit(limit).offset(offset))
    return list(rows), total


def get_run(session: Session, *, run_id: int) -> ScheduleRun:
    row = session.get(ScheduleRun, run_id)
    if row is None:
        raise ApiError(404, f"no schedule run with id {run_id}")
    return row


def queue_run(session: Session, *, schedule: Schedule) -> ScheduleRun:
    """A queued run of ``schedule``, for a scheduler process to pick up ("run now")."""
    run = ScheduleRun(schedule_id=schedule.id, stage=schedule.stage, filter=dict(schedule.filter or {}),
                      state=ScheduleRunState.queued, report={}, started_at=utcnow())
    session.add(run)
    session.flush()
    publish(session, CHANNEL, "run", {"run_id": run.id, "schedule_id": schedule.id, "state": ScheduleRunState.queued})
    session.commit()
    return run
