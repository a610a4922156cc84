"""HEAD and OPTIONS on every route, and a true ``Allow``: a pure ASGI middleware in front of the routes.

FastAPI routes answer only the methods they declare, so ``HEAD`` on a download was 405,
and ``OPTIONS`` was 405 with an ``Allow`` that named one route's methods where a path has
several (``GET`` and ``POST /api/v1/materials`` are two routes). Here:

- ``HEAD`` runs the ``GET`` route and sends its status and headers without the body;
- ``OPTIONS`` answers 204 with ``Allow``: every method of every route matching the path;
- a 405's ``Allow`` is the same list.
"""

from __future__ import annotations

import re


def _path_table(app) -> list[tuple[re.Pattern, set[str]]]:
    """(path pattern, methods) of every route in the OpenAPI schema: the API's own routes, however they nest."""
    table = []
    for template, operations in app.openapi().get("paths", {}).items():
        pattern = re.compile(re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)))
        table.append((pattern, {method.upper() for method in operations if method.upper() in METHODS}))
    return table


METHODS = {"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"}


def allowed_methods(table, path: str) -> list[str]:
    """The methods the routes offer at ``path`` (HEAD with GET; OPTIONS always), sorted; [] if none."""
    methods: set[str] = set()
    for pattern, route_methods in table:
        if pattern.fullmatch(path):
            methods |= route_methods
    if not methods:
        return []
    if "GET" in methods:
        methods.add("HEAD")
    return sorted(methods | {"OPTIONS"})


class MethodHandling:
    def __init__(self, app, *, api):
        self.app = app
        self.api = api  # the FastAPI app, whose schema names the routes (read once, on first use)
        self._table = None

    def allowed(self, scope) -> list[str]:
        if self._table is None:
            self._table = _path_table(self.api)
        return allowed_methods(self._table, scope["path"])

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith(("/api/", "/openapi.json", "/docs")):
            await self.app(scope, receive, send)
            return
        method = scope["method"]
        if method == "OPTIONS":
            allow = self.allowed(scope)
            if allow:
                await send({"type": "http.response.start", "status": 204,
                            "headers": [(b"allow", ", ".join(allow).encode()), (b"content-length", b"0")]})
                await send({"type": "http.response.body", "body": b""})
                return
        if method == "HEAD":
            scope = {**scope, "method": "GET"}

            async def send_without_body(message) -> None:
                if message["type"] == "http.response.body":
                    message = {**message, "body": b""}
                await send(message)

            await self.app(scope, receive, send_without_body)
            return

        async def send_with_allow(message) -> None:
            if message["type"] == "http.response.start" and message["status"] == 405:
                allow = ", ".join(self.allowed(scope)).encode()
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"allow"]
                message = {**message, "headers": headers + [(b"allow", allow)]}
            await send(message)

        await self.app(scope, receive, send_with_allow)

