"""``create_app(settings)``: the FastAPI application, its routes under ``/api/v1``, OpenAPI at ``/openapi.json``.

The app checks the database schema when it is created and refuses to run on one that
is behind the migrations (:class:`store.db.SchemaError`, saying to run
``paintlab db upgrade``), or on a database it cannot reach (:class:`DatabaseUnreachable`).
"""

from __future__ import annotations

import re
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from sqlalchemy import Engine
from sqlalchemy.exc import SQLAlchemyError

from carpaint import recolour
from server import __version__, rig_monitor
from server.admin.routes import router as admin_router
from server.artifacts.routes import router as artifacts_router
from server.auth import SCOPES, KeyCache
from server.calibrations.routes import router as calibrations_router
from server.errors import Incidents, install_handlers
from server.events.routes import router as events_router
from server.health import router as health_router
from server.jobs.routes import router as jobs_router
from server.limits import BodyGuard, ConcurrencyLimit, SecurityHeaders
from server.login import router as login_router
from server.materials.routes import router as materials_router
from server.measurements.routes import router as measurements_router
from server.methods import MethodHandling
from server.rigs.routes import router as rigs_router
from server.schedules.routes import router as schedules_router
from server.throttle import LoginThrottle
from server.variants.routes import router as variants_router
from server.web import mount_dashboard, mount_docs
from store.blobs import BlobStore
from store.db import check_schema, make_engine, session_factory
from store.settings import Settings, get_settings

API_PREFIX = "/api/v1"

DESCRIPTION = f"""Materials, fitted car-paint models and their artifacts, for material databases and the lab.

Every route except `/api/v1/health` needs an API key, sent as `Authorization: Bearer pl_...`
or `X-API-Key: pl_...`, or a browser session from `POST /api/v1/login` (the cookie, plus the header
`X-Requested-With` on requests that change something); each operation lists the scope it needs as
`x-required-scopes`.
Scopes: {", ".join(f"`{s}` ({d})" for s, d in SCOPES.items())}.

Errors are JSON: `{{"error": {{"code": "...", "message": "..."}}}}`.
"""


class DatabaseUnreachable(RuntimeError):
    """The database could not be reached when the app started."""


def check_database(engine: Engine) -> str:
    """The schema revision, if the database is reachable and current; else a clear error."""
    try:
        return check_schema(engine)
    except SQLAlchemyError as error:
        reason = (str(getattr(error, "orig", None) or error).strip().splitlines() or ["unreachable"])[0]
        where = engine.url.render_as_string(hide_password=True)
        raise DatabaseUnreachable(f"cannot reach the database {where}: {reason}") from None


def create_app(settings: Settings | None = None, *, engine: Engine | None = None) -> FastAPI:
    settings = settings or get_settings()
    engine = engine or make_engine(settings.database_url, connect_timeout_s=settings.db_connect_timeout_s)
    if settings.check_schema:
        check_database(engine)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.openapi()  # built once at start (server.methods reads it), not on the first request's time
        # colour-science for the variants' Delta E, imported beside the first requests instead of within one
        threading.Thread(target=recolour.load_colour_library, name="colour-import", daemon=True).start()
        async with rig_monitor.lifespan(app):
            yield
        app.state.engine.dispose()

    app = FastAPI(title="paintlab", version=__version__, description=DESCRIPTION, openapi_url="/openapi.json",
                  docs_url=None, redoc_url=None, lifespan=lifespan)
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessions = session_factory(engine)
    app.state.blobs = BlobStore(settings.blob_path)
    app.state.key_cache = KeyCache(settings.auth_cache_s)
    app.state.login_throttle = LoginThrottle()
    install_handlers(app)
    app.add_middleware(MethodHandling, api=app)
    app.add_middleware(ConcurrencyLimit, release_on_start=(f"{API_PREFIX}/events",))
    # Added last, so outermost: bodies are read before a request takes a place inside the limit.
    app.add_middleware(BodyGuard,
                       streamed=(re.compile(f"{API_PREFIX}/materials/[^/]+/artifacts"),
                                 re.compile(f"{API_PREFIX}/rigs/[^/]+/calibrations")),
                       large=(re.compile(f"{API_PREFIX}/materials/[^/]+/models"),), timeout_s=settings.body_timeout_s)
    app.add_middleware(SecurityHeaders, production=settings.environment == "production")
    app.add_middleware(Incidents)  # outermost of ours: every error above is answered and logged once

    for router in (admin_router, health_router, materials_router, artifacts_router, events_router, login_router,
                   rigs_router, calibrations_router, measurements_router, jobs_router, schedules_router,
                   variants_router):
        app.include_router(router, prefix=API_PREFIX)
    mount_docs(app)  # Swagger UI at /docs, from the dashboard build's own copy
    mount_dashboard(app)  # last: the API routes above are matched first
    return app
