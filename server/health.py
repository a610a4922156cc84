"""``GET /api/v1/health`` (no credential) and ``GET /api/v1/me`` (any valid key)."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from server import __version__
from server.deps import CurrentPrincipal
from server.errors import error_responses

router = APIRouter(tags=["service"])


class DatabaseHealth(BaseModel):
    reachable: bool
    backend: str
    schema_revision: str | None = None
    message: str | None = None


class Health(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "status": "ok", "version": "0.1.0",
        "database": {"reachable": True, "backend": "sqlite", "schema_revision": "0001"}}]})

    status: Literal["ok", "unavailable"]
    version: str
    database: DatabaseHealth


@router.get("/health", summary="Is the service up and its database reachable (no credential needed)",
            responses={503: {"model": Health, "description": "the database is unreachable"}},
            openapi_extra={"x-public": True})
def health(request: Request) -> Health:
    engine = request.app.state.engine
    backend = engine.dialect.name
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
            revision = connection.execute(text("SELECT version_num FROM alembic_version")).scalar()
    except SQLAlchemyError as error:
        reason = (str(getattr(error, "orig", None) or error).strip().splitlines() or ["unreachable"])[0]
        body = Health(status="unavailable", version=__version__,
                      database=DatabaseHealth(reachable=False, backend=backend, message=reason[:200]))
        return JSONResponse(body.model_dump(), status_code=503)  # type: ignore[return-value]
    return Health(status="ok", version=__version__,
                  database=DatabaseHealth(reachable=True, backend=backend, schema_revision=revision))


class Me(BaseModel):
    user: str
    role: str
    scopes: list[str] = Field(description="what the presented key may do")


@router.get("/me", summary="Who the presented credential belongs to and what it may do",
            responses=error_responses(401), openapi_extra={"x-required-scopes": []})
def me(principal: CurrentPrincipal) -> Me:
    return Me(user=principal.user_name, role=principal.role, scopes=sorted(principal.scopes))
