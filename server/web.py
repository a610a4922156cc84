"""The dashboard's built files (``web/dist``), served by the API app at ``/`` as a single-page app.

Every path that is not the API's (``/api/...``, ``/openapi.json``, ``/docs``) is the
dashboard's: a file of the build when one exists at that path (``/assets/...`` are
content-hashed, so cached for good), else ``index.html``, whose router draws the page
(``/materials/7`` opened directly or reloaded works). API paths never reach this route,
so an unknown one still answers the API's JSON ``404`` and a wrong method its ``405``.

Without a build (``web/dist/index.html`` missing: a checkout where node was not there
at set-up) ``/`` answers ``503`` with a page saying how to build it; the API works as
always. ``PAINTLAB_WEB_DIST`` points at another build directory (a deployment's image).
"""

from __future__ import annotations

import os
from pathlib import Path

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import Request
from starlette.routing import Match, Route
from starlette.types import Scope

from server.errors import ApiError

DEFAULT_DIST = Path(__file__).resolve().parent.parent / "web" / "dist"
API_PATHS = ("/api/", "/openapi.json", "/docs")  # the API's; never the dashboard's
ALL_METHODS = ["GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"]  # others: the API's "no route" 404
IMMUTABLE = "public, max-age=31536000, immutable"  # Vite's hashed assets never change under one name

NOT_BUILT = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>paintlab: dashboard not built</title></head>
<body style="font-family: sans-serif; max-width: 40em; margin: 3em auto">
<h1>The dashboard is not built</h1>
<p>The API is running (<a href="/docs">/docs</a>, <a href="/api/v1/health">/api/v1/health</a>), but this
server found no dashboard build at <code>{dist}</code>.</p>
<p>Build it (needs Node.js 20 and npm) with <code>bash scripts/setup.sh</code>, or by hand:</p>
<pre>cd web &amp;&amp; npm ci &amp;&amp; npm run build</pre>
<p>then reload this page (no restart needed). <code>PAINTLAB_WEB_DIST</code> points the server at a build
elsewhere.</p>
</body></html>
"""


def dist_dir() -> Path:
    """The build directory: ``PAINTLAB_WEB_DIST`` if set, else ``web/dist`` of this checkout."""
    configured = os.environ.get("PAINTLAB_WEB_DIST")
    return Path(configured).resolve() if configured else DEFAULT_DIST


class _DashboardRoute(Route):
    """A catch-all route that does not match the API's paths, so their 404 and 405 answers stay the API's."""

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        if scope["type"] == "http" and scope["path"].startswith(API_PATHS):
            return Match.NONE, {}
        return super().matches(scope)


def _file_in(dist: Path, path: str) -> Path | None:
    """The build's file at the URL path, if it is one and inside the build (no ``..`` escapes)."""
    if not path:
        return None
    candidate = (dist / path).resolve()
    if not candidate.is_relative_to(dist) or not candidate.is_file():
        return None
    return candidate


DOCS_ASSETS = ("swagger-ui-bundle.js", "swagger-ui.css", "favicon-32x32.png")


def mount_docs(app: FastAPI, *, dist: Path | None = None) -> None:
    """``/docs``, Swagger UI, from the build's own copy (``web/scripts/docs-assets.mjs``): a lab PC
    without internet shows it too. Without a build, from the CDN FastAPI names by default."""
    assets = (dist or dist_dir()).resolve() / "docs-assets"

    async def docs(request: Request) -> HTMLResponse:
        local = all((assets / name).is_file() for name in DOCS_ASSETS)
        urls = ({"swagger_js_url": "/docs/assets/swagger-ui-bundle.js",
                 "swagger_css_url": "/docs/assets/swagger-ui.css",
                 "swagger_favicon_url": "/docs/assets/favicon-32x32.png"} if local else {})
        return get_swagger_ui_html(openapi_url=app.openapi_url or "/openapi.json", title=f"{app.title} - API",
                                   **urls)

    async def asset(request: Request) -> FileResponse:
        name = request.path_params["name"]
        if name not in DOCS_ASSETS or not (assets / name).is_file():
            raise ApiError(404, f"no documentation asset {name}")
        return FileResponse(assets / name, headers={"Cache-Control": "public, max-age=86400"})

    app.add_route("/docs", docs, methods=["GET"], include_in_schema=False)
    app.add_route("/docs/assets/{name}", asset, methods=["GET"], include_in_schema=False)


def mount_dashboard(app: FastAPI, *, dist: Path | None = None) -> None:
    """Serve the dashboard at ``/``; register after the API routers (their routes are matched first)."""
    root = (dist or dist_dir()).resolve()

    async def dashboard(request: Request) -> FileResponse | HTMLResponse:
        if request.method not in ("GET", "HEAD"):
            raise StarletteHTTPException(404)  # the API's "no route" answer
        index = root / "index.html"
        if not index.is_file():
            return HTMLResponse(NOT_BUILT.format(dist=root), status_code=503, headers={"Cache-Control": "no-store"})
        path = request.path_params["path"]
        if "\x00" in path:
            raise ApiError(400, "the path contains a NUL character (%00)")
        found = _file_in(root, path)
        if found is None:
            if path.startswith("assets/"):
                raise ApiError(404, f"no dashboard file /{path}: the page is older than the build; reload it")
            return FileResponse(index, headers={"Cache-Control": "no-cache"})
        cache = IMMUTABLE if path.startswith("assets/") else "no-cache"
        return FileResponse(found, headers={"Cache-Control": cache})

    app.router.routes.append(_DashboardRoute("/{path:path}", dashboard, methods=ALL_METHODS,
                                          include_in_schema=False))
