"""Service functions of rigs (keyword-only, the session first) and the daemon's status."""

from __future__ import annotations

from sqlalchemy import delete, exists, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from rig_driver.states import RigState
from server import rig_client
from server.errors import ApiError
from server.rigs.schemas import RigCreate, RigStatus, RigUpdate
from store.models import Calibration, Measurement, Rig


def _commit_unique_name(session: Session, name: str) -> None:
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        raise ApiError(409, f"a rig named {name!r} exists already") from None


def create_rig(session: Session, *, data: RigCreate) -> Rig:
    rig = Rig(**data.model_dump())
    session.add(rig)
    _commit_unique_name(session, data.name)
    return rig


def list_rigs(session: Session, *, limit: int = 50, offset: int = 0) -> tuple[list[Rig], int]:
    """A page of the rigs, by id, and how many there are."""
    total = session.scalar(select(func.count(Rig.id))) or 0
    return list(session.scalars(select(Rig).order_by(Rig.id).limit(limit).offset(offset))), total


def update_rig(session: Session, *, rig: Rig, data: RigUpdate) -> Rig:
    changes = data.model_dump(exclude_unset=True)
    for field, value in changes.items():
        if value is None:
            raise ApiError(422, f"{field} cannot be null", code="validation_error")
        setattr(rig, field, value)
    _commit_unique_name(session, changes.get("name", rig.name))
    return rig


def delete_rig(session: Session, *, rig: Rig) -> None:
    """Delete a rig that has no calibrations and no measurements (their history is kept, so such a rig stays)."""
    has_history = session.scalar(select(exists().where(Calibration.rig_id == rig.id))) or \
        session.scalar(select(exists().where(Measurement.rig_id == rig.id)))
    if has_history:
        raise ApiError(409, f"rig {rig.id} has calibrations or measurements, which are kept; it cannot be deleted "
                            f"(change its daemon address instead)")
    # One DELETE that says whether it deleted: of ten simultaneous deletes one is 204, the rest 404.
    rig_id = rig.id
    deleted = session.execute(delete(Rig).where(Rig.id == rig_id).execution_options(synchronize_session=False))
    if deleted.rowcount != 1:
        session.rollback()
        raise ApiError(404, f"no rig with id {rig_id}")
    session.commit()


def interlocks_of(event: dict) -> list[str]:
    """The interlocks or fault named by a ``suspended`` state event (``reason`` is comma-separated)."""
    if event.get("state") != RigState.suspended:
        return []
    return [part for part in str(event.get("reason") or "").split(",") if part]


def _int_or_none(value: object) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def rig_status(*, rig: Rig, timeout_s: float) -> RigStatus:
    """Ask the rig's daemon for its state (blocking, at most ``timeout_s``); 503/504 if it does not answer."""
    reply = rig_client.command(rig.daemon_host, rig.daemon_port, {"cmd": "status"}, timeout_s=timeout_s)
    last_event = reply.get("last_event") if isinstance(reply.get("last_event"), dict) else {}
    last_report = reply.get("last_report") if isinstance(reply.get("last_report"), dict) else None
    message = last_event.get("message")
    return RigStatus(rig_id=rig.id, daemon=f"{rig.daemon_host}:{rig.daemon_port}",
                     state=str(reply.get("state") or last_event.get("state") or "unknown"),
                     done=_int_or_none(last_event.get("done")), total=_int_or_none(last_event.get("total")),
                     interlocks=interlocks_of(last_event), message=str(message) if message is not None else None,
                     last_event=last_event, last_report=last_report)
