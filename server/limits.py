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

from server.errors import CODES, error_json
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


# Request bodies. The JSON routes' bodies are read here, before the concurrency limit and
# before the app, so that a client that sends a few bytes and then nothing holds no place
# inside (16 such connections without a credential used to stop the whole API), and a body
# over its limit is refused with 413 while it streams, not after it was read into memory.
# The upload routes (artifacts, calibrations) stream their bodies themselves, after their
# credential was checked, and enforce their own limits.
BODY_LIMIT_BYTES = 1 * 2**20  # a JSON request with a credential; the fitted model's route has its own
MODEL_BODY_LIMIT_BYTES = 16 * 2**20  # POST /materials/{id}/models: a fitted model (FIT.json and its colour table)
ANONYMOUS_BODY_LIMIT_BYTES = 16 * 2**10  # without any credential only POST /login has a use for a body


def _has_credential(headers: dict[bytes, bytes]) -> bool:
    return (b"authorization" in headers or b"x-api-key" in headers
            or b"paintlab_session=" in headers.get(b"cookie", b""))


class BodyGuard:
    """Pure ASGI middleware: reads (and limits, and times out) the body of every JSON request before the app.

    ``streamed`` are path patterns (compiled regular expressions) whose bodies the route streams
    itself; they pass through untouched.
    """

    def __init__(self, app, *, streamed: tuple = (), large: tuple = (), timeout_s: float):
        self.app = app
        self.streamed = streamed
        self.large = large
        self.timeout_s = timeout_s

    def limit(self, scope, headers) -> int:
        if not _has_credential(headers):
            return ANONYMOUS_BODY_LIMIT_BYTES
        if any(p.fullmatch(scope["path"]) for p in self.large):
            return MODEL_BODY_LIMIT_BYTES
        return BODY_LIMIT_BYTES

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS") \
                or any(p.fullmatch(scope["path"]) for p in self.streamed):
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        limit = self.limit(scope, headers)
        try:
            declared = int(headers[b"content-length"]) if b"content-length" in headers else None
        except ValueError:
            await _refuse(scope, send, 400, "the Content-Length header is not a number")
            return
        if declared is not None and declared > limit:
            await _refuse(scope, send, 413, _too_large(limit, headers))
            return
        chunks, size, more = [], 0, True
        try:
            with anyio.fail_after(self.timeout_s):
                while more:
                    message = await receive()
                    if message["type"] == "http.disconnect":
                        return  # the client left: nothing to answer, nothing to log
                    chunk = message.get("body", b"")
                    size += len(chunk)
                    if size > limit:
                        await _refuse(scope, send, 413, _too_large(limit, headers))
                        return
                    chunks.append(chunk)
                    more = message.get("more_body", False)
        except TimeoutError:
            await _refuse(scope, send, 408, f"the request body did not arrive within {self.timeout_s:g} s")
            return
        body = b"".join(chunks)
        delivered = False

        async def replay():
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: the disconnect, when it comes

        await self.app(scope, replay, send)


def _too_large(limit: int, headers) -> str:
    if not _has_credential(headers):
        return (f"a request without a credential may carry at most {limit} bytes; send an API key or log in "
                f"first")
    return f"the request body is over this route's limit of {limit} bytes"


async def _refuse(scope, send, status: int, message: str) -> None:
    """The API's error shape, with Connection: close (the rest of the body is never read)."""
    response = error_json(status, CODES[status], message, headers={"Connection": "close"})

    async def nothing():
        return {"type": "http.disconnect"}

    await response(scope, nothing, send)


# Security headers on every response. The dashboard's policy allows only its own origin
# (inline style attributes are set by the pages' code); /docs, Swagger UI, starts with an
# inline script, and loads from a CDN where the dashboard build has no copy of it.
DASHBOARD_CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
                 "img-src 'self' data: blob:; connect-src 'self'; object-src 'none'; base-uri 'self'; "
                 "form-action 'self'; frame-ancestors 'none'")
DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
            "style-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
            "img-src 'self' data: https://fastapi.tiangolo.com; connect-src 'self'; object-src 'none'; "
            "frame-ancestors 'none'")  # the CDN only where the build has no copy of Swagger UI (server/web.py)
HSTS = "max-age=31536000; includeSubDomains"


class SecurityHeaders:
    """Pure ASGI middleware: nosniff, no framing, no referrer, a Content-Security-Policy; HSTS in production."""

    def __init__(self, app, *, production: bool):
        self.app = app
        self.production = production

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        policy = DOCS_CSP if scope["path"] == "/docs" else DASHBOARD_CSP
        extra = [(b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"),
                 (b"referrer-policy", b"no-referrer"), (b"content-security-policy", policy.encode())]
        if self.production:
            extra.append((b"strict-transport-security", HSTS.encode()))

        async def send_with_headers(message) -> None:
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", [])}
                message["headers"] = list(message.get("headers", [])) + [h for h in extra if h[0] not in present]
            await send(message)

        await self.app(scope, receive, send_with_headers)
