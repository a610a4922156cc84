"""Service functions of measurements: start and control through the rig daemon, and the daemon's events applied.

The row is written before the daemon is asked, so nothing is lost when the daemon does
not answer: a start the daemon refused or could not receive fails the measurement with
the reason; a start whose reply never came leaves it ``pending`` with a warning (the
daemon may have started it: the monitor attaches its events, or ``abort`` clears it).

Which measurement a daemon event belongs to: the rig's active one (the newest in
``pending``, ``capturing`` or ``paused``). A daemon runs one capture at a time, and
refuses a second ``start``, so there is at most one.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from pathlib import Path

from pydantic import JsonValue
from sqlalchemy import Select, func, or_, select, update
from sqlalchemy.orm import Session, selectinload

from rig_driver.states import RUN_ENDS, RigState
from server import rig_client
from server.errors import ApiError
from server.measurements.schemas import MeasurementCreate
from store.calibrations import CalibrationKind
from store.db import utcnow
from store.enums import JobState, MeasurementState
from store.events import publish
from store.models import Job, Material, Measurement, Rig, User
from workers import queue

log = logging.getLogger("paintlab.server.measurements")

ACTIVE_STATES = (MeasurementState.pending, MeasurementState.capturing, MeasurementState.paused)
ENDED_BY_RIG = {RigState.aborted: MeasurementState.aborted,  # the daemon's end state -> the measurement's
                RigState.failed: MeasurementState.failed}
CONTROL_STATES = {"pause": (MeasurementState.capturing,), "resume": (MeasurementState.paused, MeasurementState.failed),
                  "abort": ACTIVE_STATES}


def capture_name(measurement_id: int) -> str:
    """The capture directory's name on the daemon: ``m-<id>``."""
    return f"m-{measurement_id}"


def active_measurement(session: Session, *, rig_id: int) -> Measurement | None:
    return session.scalar(select(Measurement).where(Measurement.rig_id == rig_id,
                                                    Measurement.state.in_(ACTIVE_STATES))
                          .order_by(Measurement.id.desc()).limit(1))


def operator_names(session: Session, rows: list[Measurement]) -> dict[int, str]:
    ids = {r.operator_id for r in rows if r.operator_id is not None}
    if not ids:
        return {}
    return {user_id: name for user_id, name in session.execute(select(User.id, User.name).where(User.id.in_(ids)))}


def _end(session: Session, measurement: Measurement, *, state: str, error: str) -> None:
    measurement.state, measurement.error, measurement.finished_at = state, error, utcnow()
    session.commit()


def create_measurement(session: Session, *, data: MeasurementCreate, operator_id: int | None,
                       timeout_s: float) -> Measurement:
    """Record the measurement, then send ``start`` to its rig's daemon (capture ``m-<id>``)."""
    if session.get(Material, data.material_id) is None:
        raise ApiError(422, f"material_id: no material with id {data.material_id}", code="validation_error")
    rig = session.get(Rig, data.rig_id)
    if rig is None:
        raise ApiError(422, f"rig_id: no rig with id {data.rig_id}", code="validation_error")
    busy = active_measurement(session, rig_id=rig.id)
    if busy is not None:
        raise ApiError(409, f"rig {rig.id} is busy with measurement {busy.id} ({busy.state}); pause, resume or "
                            f"abort it first")
    plan = data.plan.model_dump(exclude_none=True)
    measurement = Measurement(material_id=data.material_id, rig_id=rig.id, plan=plan, state=MeasurementState.pending,
                              operator_id=operator_id)
    session.add(measurement)
    session.commit()
    try:
        reply = rig_client.command(rig.daemon_host, rig.daemon_port, start_request(measurement), timeout_s=timeout_s)
    except rig_client.RigTimeout as error:
        measurement.error = f"start not confirmed: {error.message}; abort it if the rig did not start"
        session.commit()
        raise
    except rig_client.RigError as error:
        _end(session, measurement, state=MeasurementState.failed, error=f"the rig did not start: {error.message}")
        raise
    # Conditional: the monitor may have applied the capture's first events (or its end) already.
    session.execute(update(Measurement)
                    .where(Measurement.id == measurement.id, Measurement.state == MeasurementState.pending)
                    .values(state=MeasurementState.capturing))
    session.execute(update(Measurement).where(Measurement.id == measurement.id)
                    .values(capture_path=str(reply.get("capture") or "") or None))
    session.commit()
    session.refresh(measurement)
    return measurement


def start_request(measurement: Measurement) -> dict[str, JsonValue]:
    """The daemon's ``start`` for ``measurement``: its plan into capture ``m-<id>`` (which resumes a journal there)."""
    request: dict[str, JsonValue] = {"cmd": "start", "plan": measurement.plan.get("name", "measurement"),
                                     "capture": capture_name(measurement.id)}
    if measurement.plan.get("lights") is not None:
        request["lights"] = measurement.plan["lights"]
    return request


PAST_PARTICIPLES = {"pause": "paused", "resume": "resumed", "abort": "aborted"}  # "can be aborted", not "abortd"


def _rig_runs_a_capture(rig: Rig, *, timeout_s: float) -> bool:
    reply = rig_client.command(rig.daemon_host, rig.daemon_port, {"cmd": "status"}, timeout_s=timeout_s)
    return reply.get("state") in (RigState.running, RigState.paused, RigState.suspended)


def control(session: Session, *, measurement: Measurement, command: str, timeout_s: float) -> str:
    """Relay pause, resume or abort to the measurement's rig; returns the engine state the daemon replied.

    When the daemon runs no capture (it was restarted mid-capture), ``resume`` starts the
    measurement's capture again, which the daemon resumes from its journal at the first
    incomplete step, and ``abort`` ends the measurement here. ``resume`` does the same for
    a measurement whose capture failed on the rig (a link that stayed lost, say).
    """
    allowed = CONTROL_STATES[command]
    if measurement.state not in allowed:
        raise ApiError(409, f"measurement {measurement.id} is {measurement.state}; only a measurement that is "
                            f"{' or '.join(allowed)} can be {PAST_PARTICIPLES[command]}")
    rig = session.get(Rig, measurement.rig_id) if measurement.rig_id is not None else None
    if rig is None:
        raise ApiError(409, f"measurement {measurement.id} has no rig any more")
    if measurement.state == MeasurementState.failed:
        return _resume_failed_capture(session, measurement, rig, timeout_s=timeout_s)
    try:
        reply = rig_client.command(rig.daemon_host, rig.daemon_port, {"cmd": command}, timeout_s=timeout_s)
    except rig_client.RigRefused as error:
        if command == "pause" or _rig_runs_a_capture(rig, timeout_s=timeout_s):
            raise ApiError(409, error.message, code="rig_refused") from None
        if command == "abort":
            _end(session, measurement, state=MeasurementState.aborted,
                 error="aborted; the rig was not running its capture" if measurement.state != MeasurementState.pending
                 else "aborted before the rig started it")
            return RigState.idle
        reply = rig_client.command(rig.daemon_host, rig.daemon_port, start_request(measurement), timeout_s=timeout_s)
        measurement.state, measurement.error = MeasurementState.capturing, None
        measurement.capture_path = str(reply.get("capture") or measurement.capture_path)
        session.commit()
        return RigState.running
    rig_state = str(reply.get("state") or "unknown")
    if command == "resume" and rig_state == RigState.running:
        measurement.state = MeasurementState.capturing
        session.commit()
    return rig_state


def _resume_failed_capture(session: Session, measurement: Measurement, rig: Rig, *, timeout_s: float) -> str:
    """Start a failed measurement's capture again: the daemon continues its journal at the first step not
    yet captured. Only a capture that failed on the rig: one that completed failed in processing."""
    if measurement.captured_at is not None:
        raise ApiError(409, f"measurement {measurement.id} failed in processing, after its capture was complete; "
                            f"retry its failed job instead")
    busy = active_measurement(session, rig_id=rig.id)
    if busy is not None:
        raise ApiError(409, f"rig {rig.id} is busy with measurement {busy.id} ({busy.state})")
    if _rig_runs_a_capture(rig, timeout_s=timeout_s):
        raise ApiError(409, f"rig {rig.id} is running a capture; wait for it to end", code="rig_refused")
    try:
        reply = rig_client.command(rig.daemon_host, rig.daemon_port, start_request(measurement), timeout_s=timeout_s)
    except rig_client.RigRefused as error:  # e.g. the capture directory holds another plan's journal
        raise ApiError(409, f"the rig cannot continue measurement {measurement.id}: {error.message}",
                       code="rig_refused") from None
    measurement.state, measurement.error, measurement.finished_at = MeasurementState.capturing, None, None
    measurement.capture_path = str(reply.get("capture") or measurement.capture_path)
    session.commit()
    return RigState.running


def used_calibration(calibration_id: int):
    """Measurements whose processing used the calibration: its id is in the result of their succeeded
    ``pipeline.calibrate`` job (``{"calibrations": {kind: {"calibration_id": ...}}}``, workers/stages.py),
    whether it was in force or computed from their session."""
    ids = [Job.result[("calibrations", kind.value, "calibration_id")].as_integer() == calibration_id
           for kind in CalibrationKind]
    return Measurement.id.in_(select(Job.measurement_id).where(Job.kind == "pipeline.calibrate",
                                                               Job.state == JobState.succeeded, or_(*ids)))


def _filtered(query: Select, *, state: str | None, material_id: int | None, rig_id: int | None,
              calibration_id: int | None) -> Select:
    for column, value in ((Measurement.state, state), (Measurement.material_id, material_id),
                          (Measurement.rig_id, rig_id)):
        if value is not None:
            query = query.where(column == value)
    if calibration_id is not None:
        query = query.where(used_calibration(calibration_id))
    return query


def list_measurements(session: Session, *, state: str | None = None, material_id: int | None = None,
                      rig_id: int | None = None, calibration_id: int | None = None, limit: int = 50,
                      offset: int = 0) -> tuple[list[Measurement], int]:
    """Measurements matching every filter, newest first, and their total count."""
    filters = dict(state=state, material_id=material_id, rig_id=rig_id, calibration_id=calibration_id)
    total = session.scalar(_filtered(select(func.count(Measurement.id)), **filters)) or 0
    rows = session.scalars(_filtered(select(Measurement), **filters)
                           .options(selectinload(Measurement.material), selectinload(Measurement.rig))  # their names
                           .order_by(Measurement.created_at.desc(), Measurement.id.desc()).limit(limit).offset(offset))
    return list(rows), total


def jobs_of(session: Session, *, measurement_id: int) -> list[Job]:
    return list(session.scalars(select(Job).where(Job.measurement_id == measurement_id).order_by(Job.id)))


# ------------------------------------------------------------------ the daemon's events (the rig monitor)


def read_manifest(capture_path: str | None) -> dict[str, JsonValue]:
    """The capture's manifest.json, when this machine can read the capture directory; else ``{}``."""
    if not capture_path:
        return {}
    try:
        manifest = json.loads((Path(capture_path) / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return manifest if isinstance(manifest, dict) else {}


def _submit_processing(session: Session, measurement: Measurement) -> None:
    """Queue the measurement's processing (:func:`workers.queue.submit_measurement`)."""
    try:
        queue.submit_measurement(session, measurement.id)
    except Exception as error:  # the pipeline's refusal is the measurement's failure, not the monitor's
        log.exception("queueing the processing of measurement %s failed", measurement.id)
        session.rollback()
        _end(session, measurement, state=MeasurementState.failed,
             error=f"the capture completed but its processing could not be queued: {error}")


def _progress(event: dict, current: float) -> float:
    done, total = event.get("done"), event.get("total")
    if isinstance(done, int) and isinstance(total, int) and total > 0:
        return min(1.0, max(0.0, done / total))
    return current


def apply_rig_event(session: Session, *, rig_id: int, event: dict[str, JsonValue], replayed: bool = False,
                    now: dt.datetime | None = None) -> Measurement | None:
    """Record one event of rig ``rig_id``'s daemon and apply it to the rig's active measurement.

    Publishes an event (:func:`store.events.publish`) on ``rig:<id>`` (type ``rig``) and, when a measurement is
    active, on ``measurement:<id>`` (type ``measurement``, with ``measurement_id``).
    ``running`` / ``suspended`` / progress: capturing (``started_at`` set once); ``paused``:
    paused; ``complete``: processing (``captured_at``, the manifest) and the processing
    queued; ``aborted`` / ``failed``: so, with the daemon's message as ``error``; ``idle``
    replayed to a measurement seen capturing (the daemon restarted): paused, with a note.

    ``replayed`` marks the state the daemon sends when a connection opens: an *end* state
    replayed to a measurement never seen capturing is an earlier capture's, and ignored.
    Returns the measurement the event was applied to.
    """
    now = now or utcnow()
    publish(session, f"rig:{rig_id}", "rig", event)
    measurement = active_measurement(session, rig_id=rig_id)
    kind, state = event.get("event"), event.get("state") if event.get("event") == "state" else None
    if measurement is None or kind not in ("state", "progress", "fault", "connection") or \
            (replayed and state in (*RUN_ENDS, RigState.idle) and measurement.started_at is None):
        session.commit()
        return None
    publish(session, f"measurement:{measurement.id}", "measurement", {**event, "measurement_id": measurement.id})
    if kind == "connection":
        session.commit()
        return measurement
    measurement.progress = _progress(event, measurement.progress)
    if kind == "progress" or state in (RigState.running, RigState.suspended):
        measurement.started_at = measurement.started_at or now
        if measurement.state == MeasurementState.pending:
            measurement.error = None  # its start was not confirmed, but here it runs
        if measurement.state == MeasurementState.pending or state == RigState.running:
            measurement.state = MeasurementState.capturing
    if state == RigState.paused:
        measurement.state = MeasurementState.paused
    elif state == RigState.idle and replayed:  # a daemon that restarted mid-capture: the journal on disk is intact
        measurement.state = MeasurementState.paused
        measurement.error = ("the rig daemon restarted and is not running this capture; resume continues it from "
                             "its journal at the first step not yet captured, abort ends it")
    elif state in ENDED_BY_RIG:
        measurement.state, measurement.finished_at = ENDED_BY_RIG[state], now
        measurement.error = str(event.get("message") or f"the capture was {state} on the rig")
    elif state == RigState.complete:
        measurement.state, measurement.captured_at, measurement.progress = MeasurementState.processing, now, 1.0
    if state in RUN_ENDS:  # the daemon writes the manifest before it says so
        measurement.manifest = read_manifest(measurement.capture_path)
    session.commit()
    if state == RigState.complete:
        _submit_processing(session, measurement)
    return measurement
