"""At most ``MAX_CONCURRENT_REQUESTS`` requests inside the app at once; the rest wait at the door.

Why: the routes and their dependencies are sync functions that FastAPI runs on a pool of
40 threads, and a request's database session holds a connection from one thread to the
next (the dependency that opens it, the route, the dependency's exit). Under load, all 40
threads can sit waiting for a connection while every connection belongs to a request that
waits for a thread: a deadlock until the pool's 30 s timeout (``bench/api.py`` ran into it at
200 requests/s; ``tests/server/test_server_limits.py`` reproduces it with a burst of 150
requests). With fewer requests inside than connections in the pool
(:data:`store.db.POOL_SIZE`), every request that asks for a connection gets one.

A Server-Sent Events stream gives its place back when its response starts: by then it
has released its session, and it may stay open for hours.
"""

from __future__ import annotations

import anyio

from store.db import POOL_SIZE

# Connections kept out of the requests' reach, for the rest of the process: the event hub's poller and
# the rig monitor (its lock holds one for good, on PostgreSQL), with room to spare.
RESERVED_CONNECTIONS = 4
MAX_CONCURRENT_REQUESTS = POOL_SIZE - RESERVED_CONNECTIONS
assert MAX_CONCURRENT_REQUESTS > 0


class ConcurrencyLimit:
    """Pure ASGI middleware (so that streaming responses pass through untouched)."""

    def __init__(self, app, limit: int = MAX_CONCURRENT_REQUESTS, *, release_on_start: tuple[str, ...] = ()):
        self.app = app
        self.limit = limit
        self.release_on_start = release_on_start
        self._semaphore: anyio.Semaphore | None = None

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self._semaphore is None:  # created in the server's event loop
            self._semaphore = anyio.Semaphore(self.limit)
        semaphore = self._semaphore
        await semaphore.acquire()
        held = True

        def release() -> None:
            nonlocal held
            if held:
                held = False
                semaphore.release()

        streaming = scope["path"] in self.release_on_start

        async def send_through(message) -> None:
            if streaming and message["type"] == "http.response.start":
                release()
            await send(message)

        try:
            await self.app(scope, receive, send_through)
        finally:
            release()
