"""The event bus: :func:`publish` appends an event row, streams read them back by id.

Any process publishes (workers, the rig monitor, the scheduler, the API itself): an
event is a row of ``events`` and becomes visible to every stream when the publisher's
transaction commits, so an event commits together with the state change it reports.
The row id is the SSE event id; a client that reconnects with ``Last-Event-ID`` gets
every later event of its channels (:func:`events_after`).

Channels: ``rig:<id>``, ``measurement:<id>``, ``jobs``, ``schedules`` (any lower-case
name, optionally ``:`` and a key). A subscriber may ask for ``rig:*``: every ``rig:`` channel.
"""

from __future__ import annotations

import datetime as dt
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, func, or_, select
from sqlalchemy.orm import Session

from store.db import utcnow
from store.models import Event

CHANNEL_RE = re.compile(r"^[a-z][a-z0-9_-]{0,31}(:[A-Za-z0-9_.-]{1,31})?$")
PATTERN_RE = re.compile(r"^[a-z][a-z0-9_-]{0,31}(:[A-Za-z0-9_.-]{1,31}|:\*)?$")
# The channels a client may subscribe to, and whether they take an id: a stream of anything
# else would stay open and never deliver.
STREAMS = {"rig": True, "measurement": True, "jobs": False, "schedules": False}
_STREAMS_TEXT = "rig:<id>, measurement:<id> (or rig:*, measurement:*), jobs, schedules"
TYPE_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_.-]{0,31}$")
MAX_CHANNELS = 20


class EventError(ValueError):
    """A bad channel, type or payload given to :func:`publish`, or a bad channel list to subscribe to."""


@dataclass(frozen=True, slots=True)
class EventRecord:
    """An event as streams see it, detached from any session."""

    id: int
    channel: str
    type: str
    data: dict[str, Any]
    created_at: dt.datetime

    @classmethod
    def from_row(cls, row: Event) -> EventRecord:
        return cls(id=row.id, channel=row.channel, type=row.type, data=row.data, created_at=row.created_at)


def validate_channel(channel: str) -> str:
    if not isinstance(channel, str) or not CHANNEL_RE.match(channel):
        raise EventError(f"bad channel {channel!r}: a lower-case name, optionally ':' and a key "
                         f"(e.g. rig:1, measurement:5, jobs)")
    return channel


def publish(session: Session, channel: str, type: str, data: Mapping[str, Any] | None = None, *,
            commit: bool = False) -> Event:
    """Append an event to ``channel``; it reaches the streams when ``session`` commits (now, with ``commit``).

    ``type`` is the SSE event name (``progress``, ``state``, ...); ``data`` a JSON object
    (finite numbers only). Raises :class:`EventError` on a bad channel, type or payload.
    """
    validate_channel(channel)
    if not isinstance(type, str) or not TYPE_RE.match(type):
        raise EventError(f"bad event type {type!r}: a name of at most 32 letters, digits, '_', '.', '-'")
    payload = dict(data or {})
    try:
        json.dumps(payload, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise EventError(f"event data must be a JSON object with finite numbers: {error}") from None
    row = Event(channel=channel, type=type, data=payload, created_at=utcnow())
    session.add(row)
    session.flush()
    if commit:
        session.commit()
    return row


def parse_channels(text: str | Iterable[str]) -> tuple[str, ...]:
    """``"rig:1,jobs"`` (or a list of names) as a deduplicated tuple; ``rig:*`` means every ``rig:`` channel."""
    items = text.split(",") if isinstance(text, str) else list(text)
    channels = tuple(dict.fromkeys(item.strip() for item in items if item.strip()))
    if not channels:
        raise EventError("give at least one channel, e.g. channels=rig:1,measurement:5,jobs")
    if len(channels) > MAX_CHANNELS:
        raise EventError(f"at most {MAX_CHANNELS} channels per stream, got {len(channels)}")
    for channel in channels:
        kind, colon, key = channel.partition(":")
        if not PATTERN_RE.match(channel) or kind not in STREAMS:
            raise EventError(f"bad channel {channel!r}: one of {_STREAMS_TEXT}")
        if STREAMS[kind] and not (key == "*" or (key.isdigit() and key.isascii())):
            raise EventError(f"bad channel {channel!r}: {kind}:<id> takes a number or '*'")
        if not STREAMS[kind] and colon:
            raise EventError(f"bad channel {channel!r}: {kind} has no key")
    return channels


def matcher(channels: Sequence[str]):
    """A predicate ``channel -> bool`` for a parsed channel list."""
    exact = frozenset(c for c in channels if not c.endswith(":*"))
    prefixes = tuple(c[:-1] for c in channels if c.endswith(":*"))
    return lambda channel: channel in exact or (bool(prefixes) and channel.startswith(prefixes))


def _channel_clause(channels: Sequence[str]):
    exact = [c for c in channels if not c.endswith(":*")]
    prefixes = [c[:-1] for c in channels if c.endswith(":*")]
    clauses = ([Event.channel.in_(exact)] if exact else []) + [Event.channel.startswith(p, autoescape=True)
                                                              for p in prefixes]
    return or_(*clauses)


def events_after(session: Session, *, after_id: int, channels: Sequence[str] | None = None,
                 limit: int = 500) -> list[EventRecord]:
    """Events with id above ``after_id`` (of ``channels``, if given), oldest first, at most ``limit``."""
    query = select(Event).where(Event.id > after_id).order_by(Event.id).limit(limit)
    if channels is not None:
        query = query.where(_channel_clause(channels))
    return [EventRecord.from_row(row) for row in session.scalars(query)]


def last_event_id(session: Session) -> int:
    """The highest event id now committed (0 for none)."""
    return session.scalar(select(func.max(Event.id))) or 0


def prune_events(session: Session, *, older_than: dt.timedelta, now: dt.datetime | None = None) -> int:
    """Delete events older than ``older_than``; return how many. Commits.

    The newest event is always kept, so ids keep counting up on every backend (SQLite
    would otherwise reuse ids after an empty table, and clients would miss events).
    """
    cutoff = (now or utcnow()) - older_than
    newest = last_event_id(session)
    result = session.execute(delete(Event).where(Event.created_at < cutoff, Event.id < newest))
    session.commit()
    return result.rowcount or 0
