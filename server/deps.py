"""Request dependencies: the session, the caller and the scope a route needs, the material of a path.

Routes declare ``**requires("materials:read")`` in their decorator: the scope check runs
before anything else of the route (so an unauthenticated caller learns nothing, not even
whether an id exists) and is listed in the OpenAPI operation as ``x-required-scopes``.
"""

from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Path, Query, Request, Response, Security
from fastapi.security import APIKeyCookie, APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel
from sqlalchemy.orm import Session

from server import sessions
from server.auth import SCOPES, Principal, authenticate_key
from server.errors import ApiError
from store.blobs import BlobStore
from store.models import Material
from store.settings import Settings
from store.types import MAX_ID  # ids are 32-bit integers on every backend


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.sessions() as session:
        yield session


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


def get_blobs(request: Request) -> BlobStore:
    return request.app.state.blobs


SessionDep = Annotated[Session, Depends(get_session)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
BlobsDep = Annotated[BlobStore, Depends(get_blobs)]
Limit = Annotated[int, Query(ge=1, le=200, description="at most this many items (one page)")]
Offset = Annotated[int, Query(ge=0, le=MAX_ID, description="skip this many items")]

_api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, scheme_name="ApiKeyHeader",
                               description="an API key `pl_<prefix>_<secret>` (`paintlab apikey create`)")
_bearer = HTTPBearer(auto_error=False, scheme_name="BearerKey",
                     description="the same API key as `Authorization: Bearer pl_<prefix>_<secret>`")

_session_cookie = APIKeyCookie(name=sessions.COOKIE_NAME, auto_error=False, scheme_name="SessionCookie",
                               description="the browser session set by `POST /api/v1/login`; requests that change "
                                           f"something must also send `{sessions.CSRF_HEADER}`")

_UNAUTHENTICATED = ("this route needs a credential: send an API key as 'Authorization: Bearer pl_...' or "
                    "'X-API-Key: pl_...' (create one with `paintlab apikey create`), or log in (POST /api/v1/login)")
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def _from_cookie(request: Request, session: Session, token: str) -> Principal:
    principal = sessions.read_session(session, request.app.state.settings.secret_key.get_secret_value(), token)
    if principal is None:
        raise ApiError(401, "the session has expired or ended: log in again (POST /api/v1/login)",
                       headers={"WWW-Authenticate": "Bearer"})
    if request.method not in SAFE_METHODS and not request.headers.get(sessions.CSRF_HEADER):
        raise ApiError(403, f"a browser session must send the header {sessions.CSRF_HEADER} (e.g. "
                            f"'{sessions.CSRF_HEADER}: paintlab') with {request.method} requests, against cross-site "
                            f"request forgery; scripts should use an API key", code="csrf")
    return principal


def authenticate(request: Request, session: SessionDep,
                 header_key: Annotated[str | None, Security(_api_key_header)] = None,
                 bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)] = None,
                 cookie: Annotated[str | None, Security(_session_cookie)] = None) -> Principal:
    """The caller, by API key (header or bearer) or else by session cookie; 401 without either."""
    key = header_key or (bearer.credentials if bearer is not None else None)
    if not key and cookie:
        return _from_cookie(request, session, cookie)
    if not key:
        raise ApiError(401, _UNAUTHENTICATED, headers={"WWW-Authenticate": "Bearer"})
    cache = request.app.state.key_cache
    principal = cache.get(key)
    if principal is None:
        principal = authenticate_key(session, key)
        if principal is None:
            raise ApiError(401, "the API key is not valid: unknown, revoked or expired",
                           headers={"WWW-Authenticate": "Bearer"})
        cache.put(key, principal)
    return principal


CurrentPrincipal = Annotated[Principal, Depends(authenticate)]


class RequireScope:
    """A dependency that returns the caller if their key has ``scope``, else 403."""

    def __init__(self, scope: str):
        if scope not in SCOPES:
            raise ValueError(f"unknown scope {scope!r}; valid scopes: {', '.join(SCOPES)}")
        self.scope = scope

    async def __call__(self, principal: CurrentPrincipal) -> Principal:  # no I/O: on the event loop, no thread
        if self.scope not in principal.scopes:
            have = ", ".join(sorted(principal.scopes)) or "none"
            raise ApiError(403, f"this route needs the scope {self.scope!r}; the key of {principal.user_name!r} "
                                f"(role {principal.role}) has: {have}")
        return principal


_GUARDS = {scope: RequireScope(scope) for scope in SCOPES}  # one instance per scope, so FastAPI caches it


def guard(scope: str) -> RequireScope:
    try:
        return _GUARDS[scope]
    except KeyError:
        raise ValueError(f"unknown scope {scope!r}; valid scopes: {', '.join(SCOPES)}") from None


def requires(scope: str) -> dict[str, object]:
    """Keyword arguments for a route decorator that enforce ``scope`` and document it."""
    return {"dependencies": [Depends(guard(scope))], "openapi_extra": {"x-required-scopes": [scope]}}


Reader = Annotated[Principal, Depends(guard("materials:read"))]
Writer = Annotated[Principal, Depends(guard("materials:write"))]



def get_material(session: SessionDep,
                 material_id: Annotated[int, Path(ge=1, le=MAX_ID, description="material id")]) -> Material:
    material = session.get(Material, material_id)
    if material is None:
        raise ApiError(404, f"no material with id {material_id}")
    return material


MaterialDep = Annotated[Material, Depends(get_material)]


def utc_query(value: dt.datetime | None) -> dt.datetime | None:
    """Query datetimes without an offset are taken as UTC; 422 for one that is not a UTC time (year 0 or 10000)."""
    if value is None:
        return None
    try:
        return (value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value).astimezone(dt.UTC)
    except OverflowError:
        raise ApiError(422, f"{value.isoformat()} is out of range in UTC", code="validation_error") from None


def etag_matches(if_none_match: str, etag: str) -> bool:
    """Whether an If-None-Match header names ``etag`` (weak comparison, as RFC 9110 says for GET)."""
    tags = [t.strip() for t in if_none_match.split(",")]
    return "*" in tags or any(t.removeprefix("W/") == etag for t in tags)


def cached_json(model: BaseModel, if_none_match: str | None, *, immutable: bool) -> Response:
    """``model`` with a strong ETag (a hash of its JSON) and its caching rule; 304 when the client's copy is it.

    A fitted-model version never changes (``immutable``: cached for a year); anything else is
    revalidated on each use (``no-cache``), cheaply, by the ETag. ``private``: the answers are
    per credential.
    """
    body = model.model_dump_json()
    etag = f'"{hashlib.sha256(body.encode()).hexdigest()[:32]}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=31536000, immutable" if immutable
               else "private, no-cache"}
    if if_none_match is not None and etag_matches(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    return Response(body, media_type="application/json", headers=headers)


def json_response(model: BaseModel, status_code: int = 200, headers: dict[str, str] | None = None) -> Response:
    """``model`` serialised once: for large answers (a fitted model, a colour table), which FastAPI would
    otherwise dump and then validate again against the response model."""
    return Response(model.model_dump_json(), status_code=status_code, media_type="application/json",
                    headers=headers)
