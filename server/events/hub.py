"""The event hub: one poller per server process reads new events and fans them out to the open streams.

Fifty dashboards cost one indexed query every ``poll_s`` (not fifty): the poller runs
while at least one stream is open and hands each stream the events of its channels.

Ids are handed out when a row is inserted, but rows become visible when their
transaction commits, which on PostgreSQL need not be in id order. The poller therefore
remembers the ids it skipped ("gaps") and asks for them again until ``gap_timeout_s``
has passed (a rolled-back insert leaves a gap for good), so an event that commits late
still reaches the live streams, after the ones that overtook it.

On shutdown (:meth:`EventHub.begin_shutdown`, also hooked to SIGINT and SIGTERM where the
server runs in the main thread) every stream ends, so the server is not kept waiting by
clients that would never hang up.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

import anyio.to_thread
from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from store.event_settings import EventSettings
from store.events import EventRecord, events_after, last_event_id, matcher
from store.models import Event

log = logging.getLogger("paintlab.server.events")

BATCH = 1000
MAX_GAPS = 1000


class HubClosed(RuntimeError):
    """The server is shutting down: no new streams."""


class Subscription:
    """One open stream's inbox: the poller appends matching events, the stream drains them."""

    def __init__(self, channels: Sequence[str], *, buffer: int):
        self.channels = tuple(channels)
        self.accepts = matcher(channels)
        self.overflowed = False
        self.closed = False
        self._buffer = buffer
        self._items: deque[EventRecord] = deque()
        self._wake = asyncio.Event()

    def offer(self, record: EventRecord) -> None:
        if self.closed or not self.accepts(record.channel):
            return
        if len(self._items) >= self._buffer:  # a client that does not read: drop it; it replays on reconnect
            self.overflowed = True
        else:
            self._items.append(record)
        self._wake.set()

    def close(self) -> None:
        self.closed = True
        self._wake.set()

    async def next_batch(self, timeout_s: float) -> list[EventRecord] | None:
        """The events queued since the last call ([] after ``timeout_s`` idle); None once the stream must end."""
        if not self._items and not self.closed and not self.overflowed:
            try:
                await asyncio.wait_for(self._wake.wait(), timeout_s)
            except TimeoutError:
                return []
        self._wake.clear()
        if self.closed or self.overflowed:
            return None
        items = list(self._items)
        self._items.clear()
        return items


class EventHub:
    """The process's shared poller and its subscriptions (``app.state.events``)."""

    def __init__(self, sessions: sessionmaker[Session], settings: EventSettings | None = None):
        self.sessions = sessions
        self.settings = settings or EventSettings()
        self.closing = False
        self._subscribers: set[Subscription] = set()
        self._task: asyncio.Task | None = None
        self._start_lock = asyncio.Lock()
        self._high = 0  # the highest id handed out
        self._gaps: dict[int, float] = {}  # ids skipped below _high -> when first missed (monotonic s)
        self._failing = False
        self._loop: asyncio.AbstractEventLoop | None = None

    def bind_loop(self) -> None:
        """Remember the server's event loop (call from it), for :meth:`shutdown_threadsafe`."""
        self._loop = asyncio.get_running_loop()

    def shutdown_threadsafe(self) -> None:
        """:meth:`begin_shutdown` from another thread (a server run in a thread has no signals)."""
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self.begin_shutdown)

    @property
    def subscriber_count(self) -> int:
        return len(self._subscribers)

    @property
    def polling(self) -> bool:
        return self._task is not None and not self._task.done()

    async def subscribe(self, channels: Sequence[str]) -> Subscription:
        """A new subscription to ``channels``; it gets every event committed from now on."""
        if self.closing:
            raise HubClosed("the server is shutting down")
        subscription = Subscription(channels, buffer=self.settings.client_buffer)
        async with self._start_lock:
            self._subscribers.add(subscription)
            if not self.polling:
                self._high = await anyio.to_thread.run_sync(self._read_last_id)
                self._gaps.clear()
                self._task = asyncio.create_task(self._run(), name="paintlab-event-poller")
        return subscription

    def unsubscribe(self, subscription: Subscription) -> None:
        subscription.close()
        self._subscribers.discard(subscription)

    def begin_shutdown(self) -> None:
        """End every stream now and refuse new ones (safe to call twice)."""
        self.closing = True
        for subscription in list(self._subscribers):
            subscription.close()

    async def aclose(self) -> None:
        self.begin_shutdown()
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - the poller logs its own failures
                pass
            self._task = None

    def close_on_signals(self) -> Callable[[], None]:
        """Chain SIGINT and SIGTERM to :meth:`begin_shutdown` before the server's own handlers.

        Uvicorn waits for open responses before it shuts the app down, and a stream never
        ends by itself; so the streams must end when the signal comes. Only in the main
        thread (signals go nowhere else) and only over a Python handler (the server's).
        Returns a function that puts the previous handlers back.
        """
        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        self.bind_loop()
        installed: dict[int, tuple[Callable, Callable]] = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous = signal.getsignal(sig)
            if not callable(previous) or previous in (signal.default_int_handler,):
                continue

            def handler(signum, frame, previous=previous):
                self.shutdown_threadsafe()
                previous(signum, frame)

            signal.signal(sig, handler)
            installed[sig] = (handler, previous)

        def restore() -> None:
            for sig, (handler, previous) in installed.items():
                if signal.getsignal(sig) is handler:
                    signal.signal(sig, previous)

        return restore

    # ------------------------------------------------------------------ the poller

    def _read_last_id(self) -> int:
        with self.sessions() as session:
            return last_event_id(session)

    def _fetch(self, high: int, gap_ids: list[int]) -> tuple[list[EventRecord], list[EventRecord]]:
        with self.sessions() as session:
            new = events_after(session, after_id=high, limit=BATCH)
            late = []
            if gap_ids:
                rows = session.scalars(select(Event).where(Event.id.in_(gap_ids)).order_by(Event.id))
                late = [EventRecord.from_row(row) for row in rows]
            return new, late

    async def _run(self) -> None:
        while self._subscribers and not self.closing:
            try:
                new, late = await anyio.to_thread.run_sync(self._fetch, self._high, sorted(self._gaps))
            except SQLAlchemyError as error:
                if not self._failing:
                    log.warning("event poller cannot read the database (retrying): %s",
                                str(getattr(error, "orig", None) or error).strip().splitlines()[0])
                    self._failing = True
                await asyncio.sleep(max(1.0, self.settings.poll_s))
                continue
            if self._failing:
                log.info("event poller reads the database again")
                self._failing = False
            self._dispatch(new, late)
            if len(new) < BATCH:
                await asyncio.sleep(self.settings.poll_s)

    def _dispatch(self, new: list[EventRecord], late: list[EventRecord]) -> None:
        now = time.monotonic()
        for record in late:
            if self._gaps.pop(record.id, None) is not None:
                self._deliver(record)
        for record in new:
            if record.id <= self._high:
                continue
            for missing in range(max(self._high + 1, record.id - MAX_GAPS), record.id):
                self._gaps[missing] = now
            self._high = record.id
            self._deliver(record)
        expired = [i for i, since in self._gaps.items() if now - since > self.settings.gap_timeout_s]
        for i in expired:
            del self._gaps[i]
        if len(self._gaps) > MAX_GAPS:
            for i in sorted(self._gaps)[:len(self._gaps) - MAX_GAPS]:
                del self._gaps[i]

    def _deliver(self, record: EventRecord) -> None:
        for subscription in list(self._subscribers):
            subscription.offer(record)
