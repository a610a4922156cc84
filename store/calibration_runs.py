"""Calibrations of a rig under way outside the pipeline (:class:`store.models.CalibrationRun`): stored
uploads complete them, silence times them out, so none stays "in progress" for ever.

A client that renders and fits a calibration in processes of its own (``paintlab demo``; a lab's own
script) announces it (``POST /api/v1/rigs/{id}/calibration-runs``) and reports its stage and progress;
the server learns of nothing else until the files are uploaded. Every change is an event on ``rig:<id>``
(type ``calibration``), so the rig's page follows it live.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import select
from sqlalchemy.orm import Session

from store.db import utcnow
from store.enums import CalibrationRunState
from store.events import publish
from store.models import Calibration, CalibrationRun


def announce(session: Session, run: CalibrationRun) -> None:
    """Publish the run's state on its rig's channel (sent when ``session`` commits)."""
    publish(session, f"rig:{run.rig_id}", "calibration",
            {"run_id": run.id, "state": run.state, "stage": run.stage, "progress": run.progress})


def expire_stale(session: Session, *, rig_id: int | None = None, now: dt.datetime | None = None) -> int:
    """Time out the running calibrations (of one rig, or all) not heard from before their ``expires_at``;
    commits and returns how many."""
    now = now or utcnow()
    query = select(CalibrationRun).where(CalibrationRun.state == CalibrationRunState.running,
                                         CalibrationRun.expires_at < now)
    if rig_id is not None:
        query = query.where(CalibrationRun.rig_id == rig_id)
    stale = list(session.scalars(query))
    for run in stale:
        run.state, run.finished_at = CalibrationRunState.timed_out, run.expires_at
        run.message = (f"nothing was heard from the client for {run.timeout_s} s (its last stage: "
                       f"{run.stage or 'none'}); it may have stopped")
        announce(session, run)
    if stale:
        session.commit()
    return len(stale)


def note_calibration(session: Session, calibration: Calibration) -> CalibrationRun | None:
    """A calibration was stored: the rig's running calibration that announced its kind records it, and is
    completed once every kind it announced is stored. Commits; returns that run, if there was one."""
    expire_stale(session, rig_id=calibration.rig_id)
    run = session.scalar(select(CalibrationRun)
                         .where(CalibrationRun.rig_id == calibration.rig_id,
                                CalibrationRun.state == CalibrationRunState.running)
                         .order_by(CalibrationRun.id.desc()).limit(1))
    if run is None or calibration.kind not in run.kinds:
        return None
    now = utcnow()
    run.calibrations = {**run.calibrations, calibration.kind: calibration.id}  # a new dict: the JSON is saved
    run.updated_at = now
    run.expires_at = now + dt.timedelta(seconds=run.timeout_s)
    if set(run.kinds) <= set(run.calibrations):
        run.state, run.progress, run.finished_at = CalibrationRunState.completed, 1.0, now
        run.stage = f"stored ({', '.join(f'{kind} #{cid}' for kind, cid in sorted(run.calibrations.items()))})"
    announce(session, run)
    session.commit()
    return run
