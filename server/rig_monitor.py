"""The rig monitor: one connection to each rig daemon, its events into the database.

An asyncio task of the server (started in the app's lifespan when ``PAINTLAB_RIG_MONITOR=1``);
one per deployment: the process holding :class:`MonitorLock` watches, the others stand by.
Every few seconds it reads the rig list and keeps one watcher per rig (and per daemon
address: changing a rig's address restarts its watcher). A watcher connects, applies
each event the daemon sends (:func:`server.measurements.service.apply_rig_event`: event
rows for the live stream, the measurement's state and progress, the processing queued
when a capture completes), and sends ``status`` every ``heartbeat_s`` so that a daemon
that stops answering is noticed within ``timeout_s + heartbeat_s`` even when it has no
news. A daemon that is down or silent is recorded once as
``{"event": "connection", "state": "unreachable", "message": ...}`` on ``rig:<id>`` (and
the active measurement's channel); the watcher reconnects with exponential backoff, and
the state the daemon replays on connect catches up on what was missed. The measurement
itself is never changed by a lost connection: the capture goes on in the daemon.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import logging
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from server.measurements.service import apply_rig_event
from server.rig_client import MAX_LINE_BYTES, decode, encode
from store.models import Rig

if TYPE_CHECKING:
    from fastapi import FastAPI
    from sqlalchemy.engine import Engine

log = logging.getLogger("paintlab.server.rig_monitor")


class DaemonSilent(Exception):
    """The daemon closed the connection or sent nothing in time."""


MONITOR_LOCK_ID = 0x7061696E  # "pain": the PostgreSQL advisory lock of the deployment's one rig monitor


class MonitorLock:
    """At most one rig monitor per deployment, however many server processes enable it: on
    PostgreSQL a session advisory lock held on a connection of its own, on SQLite an exclusive
    ``flock`` of a file beside the database. Both are released by the operating system or the
    database when the holder dies, so another process takes over at its next try. Blocking calls:
    run them in a thread."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self._connection = None
        self._file = None

    @property
    def held(self) -> bool:
        return self._connection is not None or self._file is not None

    def try_acquire(self) -> bool:
        """True while this process holds the lock (checking that a held lock is still good)."""
        if self.engine.dialect.name == "postgresql":
            if self._connection is not None:
                try:
                    self._connection.exec_driver_sql("SELECT 1")
                    return True
                except SQLAlchemyError:  # the connection, and with it the lock, is gone
                    self.release()
            connection = self.engine.connect()
            try:
                got = connection.exec_driver_sql(f"SELECT pg_try_advisory_lock({MONITOR_LOCK_ID})").scalar()
                connection.commit()
            except SQLAlchemyError:
                connection.close()
                raise
            if got:
                self._connection = connection
                return True
            connection.close()
            return False
        if self._file is not None:
            return True
        database = self.engine.url.database
        if not database or database == ":memory:":
            return True  # a private in-memory database: nobody else can watch its rigs
        handle = open(f"{database}.rig-monitor.lock", "a")  # noqa: SIM115 - held while the lock is
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            return False
        self._file = handle
        return True

    def release(self) -> None:
        if self._connection is not None:
            with contextlib.suppress(SQLAlchemyError):
                self._connection.invalidate()  # closed, not pooled: the session ends and with it the lock
                self._connection.close()
            self._connection = None
        if self._file is not None:
            self._file.close()  # closing the descriptor releases the flock
            self._file = None


class RigMonitor:
    """Watches every rig daemon; :meth:`start` in a running event loop, :meth:`stop` to end."""

    def __init__(self, sessions: sessionmaker[Session], *, lock: MonitorLock | None = None, timeout_s: float = 3.0,
                 heartbeat_s: float = 2.0, refresh_s: float = 5.0, min_backoff_s: float = 0.5,
                 max_backoff_s: float = 10.0):
        self.sessions = sessions
        self.lock = lock
        self.timeout_s = timeout_s
        self.heartbeat_s = heartbeat_s
        self.refresh_s = refresh_s
        self.min_backoff_s = min_backoff_s
        self.max_backoff_s = max_backoff_s
        self._watchers: dict[int, tuple[tuple[str, int], asyncio.Task]] = {}
        self._task: asyncio.Task | None = None
        self.reachable: dict[int, bool] = {}  # rig id -> did its last connection attempt succeed

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="rig-monitor")

    async def stop(self) -> None:
        tasks = [task for _, task in self._watchers.values()] + ([self._task] if self._task else [])
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._watchers.clear()
        if self.lock is not None:
            await asyncio.to_thread(self.lock.release)

    async def _holds_lock(self) -> bool:
        """Whether this monitor is the deployment's one (always, without a lock); logs changes."""
        if self.lock is None:
            return True
        was = self.lock.held
        try:
            holds = await asyncio.to_thread(self.lock.try_acquire)
        except SQLAlchemyError as error:
            log.warning("rig monitor cannot take its lock: %s", error)
            holds = False
        if holds and not was:
            log.info("rig monitor: this process watches the rigs")
        elif was and not holds:
            log.warning("rig monitor: lost its lock; another process watches the rigs")
        return holds

    # ---------------------------------------------------------------- the rig list

    def _rigs(self) -> dict[int, tuple[str, int]]:
        with self.sessions() as session:
            return {rig.id: (rig.daemon_host, rig.daemon_port) for rig in session.scalars(select(Rig))}

    async def _run(self) -> None:
        while True:
            if not await self._holds_lock():  # another process is the monitor: stand by, try again later
                for _, task in self._watchers.values():
                    task.cancel()
                self._watchers.clear()
                await asyncio.sleep(self.refresh_s)
                continue
            try:
                rigs = await asyncio.to_thread(self._rigs)
            except SQLAlchemyError as error:
                log.warning("rig monitor cannot read the rigs: %s", error)
                rigs = {rig_id: where for rig_id, (where, _) in self._watchers.items()}
            for rig_id in list(self._watchers):
                where, task = self._watchers[rig_id]
                if rigs.get(rig_id) != where:
                    task.cancel()
                    del self._watchers[rig_id]
            for rig_id, where in rigs.items():
                if rig_id not in self._watchers:
                    task = asyncio.get_running_loop().create_task(self._watch(rig_id, *where), name=f"rig-{rig_id}")
                    self._watchers[rig_id] = (where, task)
            await asyncio.sleep(self.refresh_s)

    # ---------------------------------------------------------------- one daemon

    def _apply(self, rig_id: int, event: dict, replayed: bool) -> None:
        try:
            with self.sessions() as session:
                apply_rig_event(session, rig_id=rig_id, event=event, replayed=replayed)
        except SQLAlchemyError as error:  # the database is down: the daemon replays its state on reconnect
            log.warning("rig %s: event %s not recorded (database: %s)", rig_id, event.get("event"), error)
        except Exception:  # one bad event must not end the watch of a rig
            log.exception("rig %s: event %r not applied", rig_id, event)

    async def _record_reachability(self, rig_id: int, where: str, *, reachable: bool, reason: str = "") -> None:
        if self.reachable.get(rig_id) == reachable:
            return
        self.reachable[rig_id] = reachable
        if reachable:
            event = {"event": "connection", "state": "connected", "daemon": where}
            log.info("rig %s: connected to its daemon at %s", rig_id, where)
        else:
            event = {"event": "connection", "state": "unreachable", "daemon": where,
                     "message": f"the rig daemon at {where} does not answer: {reason}"}
            log.warning("rig %s: %s", rig_id, event["message"])
        await asyncio.to_thread(self._apply, rig_id, event, False)

    async def _ping(self, writer: asyncio.StreamWriter) -> None:
        while True:
            writer.write(encode({"cmd": "status", "id": "monitor"}))
            await writer.drain()
            await asyncio.sleep(self.heartbeat_s)

    async def _follow(self, rig_id: int, reader: asyncio.StreamReader) -> None:
        replayed = True  # the first event of a connection is the daemon's current state, replayed
        while True:
            try:
                line = await asyncio.wait_for(reader.readline(), self.timeout_s + self.heartbeat_s)
            except TimeoutError:
                raise DaemonSilent(f"no reply to status within {self.timeout_s + self.heartbeat_s:g} s") from None
            if not line:
                raise DaemonSilent("it closed the connection")
            message = decode(line)
            if message is None or "event" not in message:
                continue  # a reply to our status pings: it answered, which is all we wanted
            await asyncio.to_thread(self._apply, rig_id, message, replayed)
            replayed = False

    async def _watch(self, rig_id: int, host: str, port: int) -> None:
        where = f"{host}:{port}"
        backoff = self.min_backoff_s
        while True:
            writer = pinger = None
            reason = "the connection ended"
            try:
                reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port, limit=MAX_LINE_BYTES),
                                                        self.timeout_s)
                await self._record_reachability(rig_id, where, reachable=True)
                backoff = self.min_backoff_s
                pinger = asyncio.create_task(self._ping(writer))
                await self._follow(rig_id, reader)
            except TimeoutError:
                reason = f"no connection within {self.timeout_s:g} s"
            except (OSError, DaemonSilent, ValueError) as error:  # ValueError: a line over the limit
                reason = getattr(error, "strerror", None) or str(error) or type(error).__name__
            finally:
                if pinger is not None:
                    pinger.cancel()
                if writer is not None:
                    writer.close()
            await self._record_reachability(rig_id, where, reachable=False, reason=reason)
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self.max_backoff_s)


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Run a :class:`RigMonitor` for the app's lifetime when its settings enable it (``PAINTLAB_RIG_MONITOR=1``)."""
    settings = app.state.settings
    monitor = None
    if settings.rig_monitor:
        monitor = RigMonitor(app.state.sessions, lock=MonitorLock(app.state.engine),
                             timeout_s=settings.rig_timeout_s,
                             heartbeat_s=max(0.2, min(2.0, settings.rig_timeout_s / 2)),
                             refresh_s=max(0.2, min(5.0, settings.rig_timeout_s)))
        monitor.start()
    app.state.rig_monitor = monitor
    try:
        yield
    finally:
        if monitor is not None:
            await monitor.stop()
