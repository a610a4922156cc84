"""``GET /api/v1/events``: the Server-Sent Events stream of one or more channels, with replay.

Each event is ``id:`` (the event's row id), ``event:`` (its type) and ``data:`` (its JSON
object, with ``channel`` and ``at`` added: its channel, and when it was published, ISO 8601
in UTC, so a replayed log line shows its own time). A client that reconnects with
``Last-Event-ID`` (the header browsers send on reconnecting, or ``?last_event_id=`` on a
first connect) first gets every later event of its channels, then the live ones. A comment line is sent after
``keepalive_s`` of silence, so proxies keep the connection open.

The router has its own lifespan: it puts the :class:`server.events.hub.EventHub` on
``app.state.events`` and ends every stream when the server shuts down.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Annotated

import anyio.to_thread
from fastapi import APIRouter, Depends, FastAPI, Header, Query, Request
from fastapi.sse import EventSourceResponse, ServerSentEvent

from server.deps import SessionDep, guard
from server.errors import ApiError, error_responses
from server.events.hub import EventHub, HubClosed
from store.event_settings import EventSettings
from store.events import EventError, EventRecord, events_after, parse_channels

REPLAY_CHUNK = 500
RETRY_MS = 2000  # how long a browser waits before it reconnects


@asynccontextmanager
async def events_lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings = getattr(app.state, "event_settings", None) or EventSettings()
    hub = EventHub(app.state.sessions, settings)
    app.state.events = hub
    hub.bind_loop()
    restore_signals = hub.close_on_signals()
    try:
        yield
    finally:
        restore_signals()
        await hub.aclose()


router = APIRouter(prefix="/events", tags=["events"], lifespan=events_lifespan)


def _release_session(session: SessionDep) -> None:
    """Give the request's database connection back once the caller is known: a stream may stay open for hours."""
    session.close()


def _last_event_id(header: str | None, query: int | None) -> int | None:
    if header is None or not header.strip():
        return query
    try:
        value = int(header.strip())
    except ValueError:
        raise ApiError(422, f"the Last-Event-ID header must be an event id (an integer), got {header[:40]!r}",
                       code="validation_error") from None
    if value < 0:
        raise ApiError(422, "the Last-Event-ID header must not be negative", code="validation_error")
    return value


def _sse(record: EventRecord) -> ServerSentEvent:
    data = {"channel": record.channel, "at": record.created_at.isoformat(), **record.data}
    return ServerSentEvent(id=str(record.id), event=record.type, data=data)


def _channels(channels: Annotated[str, Query(min_length=1, max_length=1400, examples=["rig:1,jobs"],
                                              description="comma-separated channels: rig:<id>, measurement:<id>, "
                                                          "jobs, schedules; rig:* for every rig")]) -> tuple[str, ...]:
    try:
        return parse_channels(channels)
    except EventError as error:
        raise ApiError(422, str(error), code="validation_error") from None


def _replay_from(
    last_event_id: Annotated[int | None, Query(ge=0, le=2**63 - 1, description="replay the events after this id "
                                               "(for clients that cannot send the header)")] = None,
    last_event_id_header: Annotated[str | None, Header(alias="Last-Event-ID", description="replay the events "
                                                       "after this id (browsers send it on reconnecting)")] = None,
) -> int | None:
    return _last_event_id(last_event_id_header, last_event_id)


def _open_hub(request: Request) -> EventHub:
    hub: EventHub | None = getattr(request.app.state, "events", None)
    if hub is None:  # an app served without its lifespan (which starts the hub)
        raise ApiError(503, "live events are not running on this server (its lifespan did not start)")
    if hub.closing:
        raise ApiError(503, "the server is shutting down; reconnect in a moment")
    return hub


# Everything that can fail with an error response is a dependency: once the generator runs, the 200 is sent.
@router.get("", response_class=EventSourceResponse, summary="Live events of channels (Server-Sent Events)",
            dependencies=[Depends(guard("materials:read")), Depends(_release_session)],
            openapi_extra={"x-required-scopes": ["materials:read"]},
            responses=error_responses(401, 403, 422, 503))
async def stream_events(names: Annotated[tuple[str, ...], Depends(_channels)],
                        after: Annotated[int | None, Depends(_replay_from)],
                        hub: Annotated[EventHub, Depends(_open_hub)]) -> AsyncIterator[ServerSentEvent]:
    try:
        subscription = await hub.subscribe(names)
    except HubClosed:
        return
    settings = hub.settings
    try:
        yield ServerSentEvent(comment=f"streaming {','.join(names)}", retry=RETRY_MS)
        replayed: set[int] = set()
        if after is not None:
            while True:
                rows = await anyio.to_thread.run_sync(_replay_chunk, hub, after, names)
                for record in rows:
                    replayed.add(record.id)
                    yield _sse(record)
                if len(rows) < REPLAY_CHUNK:
                    break
                after = rows[-1].id
                if len(replayed) >= settings.replay_limit:
                    yield ServerSentEvent(event="reset", data={"reason": f"more than {settings.replay_limit} "
                                                                         f"events to replay; reload the state"})
                    break
        while True:
            batch = await subscription.next_batch(settings.keepalive_s)
            if batch is None:  # shutdown, or the client fell too far behind (it replays on reconnect)
                return
            if not batch:
                yield ServerSentEvent(comment="keep-alive")
                continue
            for record in batch:
                if record.id not in replayed:
                    yield _sse(record)
    finally:
        hub.unsubscribe(subscription)


def _replay_chunk(hub: EventHub, after: int, names: tuple[str, ...]) -> list[EventRecord]:
    with hub.sessions() as session:
        return events_after(session, after_id=after, channels=names, limit=REPLAY_CHUNK)
