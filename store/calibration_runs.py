"""Calibrations of a rig under way outside the pipeline (:class:`store.models.CalibrationRun`): stored
uploads complete them, silence times them out, so none stays "in progress" for ever.

A client that renders and fits a calibration in processes of its own (``paintlab demo``; a lab's own
script) announces it (``POST /api/v1/rigs/{id}/calibration-runs``) and reports its stage and progress;
the server learns of nothing else until the files are uploaded. Every change is an event on ``rig:<id>``
(type ``calibration``), so the rig's page follows it live.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from store.db import utcnow
from store.enums import CalibrationRunState
from store.events import publish
from store.models import Calibration, CalibrationRun


def announce(session: Session, run: CalibrationRun) -> None:
    """Publish the run's state on its rig's channel (sent when ``session`` commits)."""
    publish(session, f"rig:{run.rig_id}", "calibration",
            {"run_id": run.id, "state": run.state, "stage": run.stage, "progress": run.progress})


def set_if(session: Session, run: CalibrationRun, *conditions, **values) -> bool:
    """One conditional UPDATE of the run (only while ``conditions`` hold): whether it applied; the row is
    re-read either way (a race lost leaves the winner's state)."""
    done = session.execute(update(CalibrationRun).where(CalibrationRun.id == run.id, *conditions).values(**values)
                           .execution_options(synchronize_session=False)).rowcount == 1
    session.flush()
    session.refresh(run)
    return done


def expire_stale(session: Session, *, rig_id: int | None = None, now: dt.datetime | None = None) -> int:
    """Time out the running calibrations (of one rig, or all) not heard from before their ``expires_at``;
    commits and returns how many."""
    now = now or utcnow()
    late = [CalibrationRun.state == CalibrationRunState.running, CalibrationRun.expires_at < now]
    query = select(CalibrationRun).where(*late)
    if rig_id is not None:
        query = query.where(CalibrationRun.rig_id == rig_id)
    expired = 0
    for run in list(session.scalars(query)):
        message = (f"nothing was heard from the client for {run.timeout_s} s (its last stage: {run.stage or 'none'});"
                   " it may have stopped")
        if set_if(session, run, *late, state=CalibrationRunState.timed_out, finished_at=run.expires_at,
                   message=message):
            announce(session, run)
            expired += 1
    session.commit()
    return expired


def note_calibration(session: Session, calibration: Calibration, *, tries: int = 5) -> CalibrationRun | None:
    """A calibration was stored: the rig's running calibration that announced its kind records it, and is
    completed once every kind it announced is stored. Commits; returns that run, if there was one.

    Two uploads at once (both kinds) must not lose one: each writes only if the run is as it read it
    (its ``updated_at``), else reads it again."""
    expire_stale(session, rig_id=calibration.rig_id)
    for _attempt in range(tries):
        run = session.scalar(select(CalibrationRun)
                             .where(CalibrationRun.rig_id == calibration.rig_id,
                                    CalibrationRun.state == CalibrationRunState.running)
                             .order_by(CalibrationRun.id.desc()).limit(1))
        if run is None or calibration.kind not in run.kinds:
            return None
        now = utcnow()
        stored = {**run.calibrations, calibration.kind: calibration.id}
        values = dict(calibrations=stored, updated_at=now, expires_at=now + dt.timedelta(seconds=run.timeout_s))
        if set(run.kinds) <= set(stored):
            values.update(state=CalibrationRunState.completed, progress=1.0, finished_at=now,
                          stage=f"stored ({', '.join(f'{k} #{cid}' for k, cid in sorted(stored.items()))})")
        if set_if(session, run, CalibrationRun.state == CalibrationRunState.running,
                   CalibrationRun.updated_at == run.updated_at, **values):
            announce(session, run)
            session.commit()
            return run
        session.rollback()
    return None
