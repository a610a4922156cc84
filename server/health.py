"""``GET /api/v1/health`` (no credential) and ``GET /api/v1/me`` (any valid key)."""

from __future__ import annotations

import logging
from typing import Literal

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from server import __version__
from server.deps import CurrentPrincipal
from server.errors import error_responses
from workers.queue import queue_health

router = APIRouter(tags=["service"])
log = logging.getLogger("paintlab.server")


class DatabaseHealth(BaseModel):
    reachable: bool
    backend: str
    schema_revision: str | None = None
    message: str | None = None


class QueueHealth(BaseModel):
    backend: Literal["embedded", "rq"]
    reachable: bool
    message: str | None = None


class Health(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "status": "ok", "version": "0.1.0",
        "database": {"reachable": True, "backend": "sqlite", "schema_revision": "0001"},
        "queue": {"backend": "rq", "reachable": True}}]})

    status: Literal["ok", "degraded", "unavailable"] = Field(
        description="ok; degraded: the API works but jobs cannot reach workers (Redis down); unavailable: no database")
    version: str
    database: DatabaseHealth
    queue: QueueHealth


@router.get("/health", summary="Is the service up and its database reachable (no credential needed)",
            responses={503: {"model": Health, "description": "the database is unreachable"}},
            openapi_extra={"x-public": True})
def health(request: Request) -> Health:
    engine = request.app.state.engine
    backend = engine.dialect.name
    queue = QueueHealth(**queue_health())
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
            revision = connection.execute(text("SELECT version_num FROM alembic_version")).scalar()
    except SQLAlchemyError as error:
        # The reason names the database's host, port and name: for the server's log, not for anyone who asks.
        reason = (str(getattr(error, "orig", None) or error).strip().splitlines() or ["unreachable"])[0]
        log.warning("health: the database is unreachable: %s", reason)
        body = Health(status="unavailable", version=__version__, queue=queue,
                      database=DatabaseHealth(reachable=False, backend=backend,
                                              message="the database is unreachable; the reason is in the server log"))
        return JSONResponse(body.model_dump(), status_code=503)  # type: ignore[return-value]
    return Health(status="ok" if queue.reachable else "degraded", version=__version__, queue=queue,
                  database=DatabaseHealth(reachable=True, backend=backend, schema_revision=revision))


class Me(BaseModel):
    user: str
    role: str
    scopes: list[str] = Field(description="what the presented key may do")


@router.get("/me", summary="Who the presented credential belongs to and what it may do",
            responses=error_responses(401), openapi_extra={"x-required-scopes": []})
def me(principal: CurrentPrincipal) -> Me:
    return Me(user=principal.user_name, role=principal.role, scopes=sorted(principal.scopes))
