"""HEAD and OPTIONS on every route, a true ``Allow``, and unknown query parameters refused: a pure ASGI
middleware in front of the API's routes.

FastAPI routes answer only the methods they declare, so ``HEAD`` on a download was 405,
and ``OPTIONS`` was 405 with an ``Allow`` that named one route's methods where a path has
several (``GET`` and ``POST /api/v1/materials`` are two routes). Here:

- ``HEAD`` runs the ``GET`` route and sends its status and headers without the body;
- ``OPTIONS`` answers 204 with ``Allow``: every method of every route matching the path;
- a 405's ``Allow`` is the same list;
- a query parameter that the route does not declare is a 422 naming it (``?manufacturor=x``
  used to be ignored, and the client's typo silently returned everything).
"""

from __future__ import annotations

import functools
import re
from urllib.parse import parse_qsl

from server.errors import error_json


def _path_table(app) -> list[tuple[re.Pattern, dict[str, set[str]]]]:
    """(path pattern, {method: its query parameters}) of every route in the OpenAPI schema: the API's own
    routes, however they nest."""
    table = []
    for template, operations in app.openapi().get("paths", {}).items():
        pattern = re.compile(re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)))
        table.append((pattern, {method.upper(): {p["name"] for p in operation.get("parameters", [])
                                                 if p.get("in") == "query"}
                                for method, operation in operations.items() if method.upper() in METHODS}))
    return table


def unknown_query(table, path: str, method: str, query_string: bytes) -> list[str]:
    """The query parameters of a request that its route does not declare (none where no route matches)."""
    declared, matched = set(), False
    for pattern, operations in table:
        if method in operations and pattern.fullmatch(path):
            matched = True
            declared |= operations[method]
    if not matched:
        return []
    names = dict.fromkeys(name for name, _ in parse_qsl(query_string.decode("latin-1"), keep_blank_values=True))
    return [name for name in names if name not in declared]


METHODS = {"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"}


def allowed_methods(table, path: str) -> list[str]:
    """The methods the routes offer at ``path`` (HEAD with GET; OPTIONS always), sorted; [] if none."""
    methods: set[str] = set()
    for pattern, operations in table:
        if pattern.fullmatch(path):
            methods |= set(operations)
    if not methods:
        return []
    if "GET" in methods:
        methods.add("HEAD")
    return sorted(methods | {"OPTIONS"})


class MethodHandling:
    def __init__(self, app, *, api):
        self.app = app
        self.api = api  # the FastAPI app, whose schema names the routes (read once, on first use)

    @functools.cached_property
    def table(self) -> list[tuple[re.Pattern, dict[str, set[str]]]]:
        return _path_table(self.api)

    def allowed(self, scope) -> list[str]:
        return allowed_methods(self.table, scope["path"])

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
        unknown = unknown_query(self.table, scope["path"], "GET" if method == "HEAD" else method,
                                scope.get("query_string", b""))
        if unknown:
            response = error_json(422, "validation_error", f"unknown query parameter(s): {', '.join(unknown)}",
                                  details=[{"field": f"query.{name}", "message": "not a parameter of this route",
                                            "type": "extra_forbidden"} for name in unknown])
            await response(scope, receive, send)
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

