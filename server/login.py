"""``POST /api/v1/login`` (name and password) sets the session cookie; ``POST /api/v1/logout`` clears it.

The cookie and its CSRF rule are described in :mod:`server.sessions`.
"""

from __future__ import annotations

import datetime as dt

from fastapi import APIRouter, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from server.auth import ROLE_SCOPES
from server.deps import SessionDep, SettingsDep
from server.errors import ApiError, error_responses
from server.sessions import COOKIE_NAME, CSRF_HEADER, SESSION_MAX_AGE_S, check_login, sign_session
from server.throttle import retry_after
from store.db import utcnow

router = APIRouter(tags=["service"])


class LoginRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"name": "alice",
                                                                               "password": "correct horse"}]})

    name: str = Field(min_length=1, max_length=100)
    password: str = Field(min_length=1, max_length=1024)


class LoginReply(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "user": "alice", "role": "technician", "scopes": ["jobs:run", "materials:read", "materials:write",
                                                          "rig:control"],
        "expires_at": "2025-12-13T22:00:00Z", "csrf_header": CSRF_HEADER}]})

    user: str
    role: str
    scopes: list[str]
    expires_at: dt.datetime = Field(description="when the session cookie expires")
    csrf_header: str = Field(description="send this header (any value) on every POST, PUT, PATCH and DELETE")


@router.post("/login", summary="Log in with a user name and password: sets the session cookie",
             description=f"Sets `{COOKIE_NAME}` (HttpOnly, SameSite=Strict, Secure in production, 12 h). Requests "
                         f"that change something with the cookie must send `{CSRF_HEADER}`. Users get passwords "
                         f"with `paintlab user create NAME --role ROLE`.",
             responses=error_responses(401, 422, 429), openapi_extra={"x-public": True})
def login(data: LoginRequest, request: Request, session: SessionDep, settings: SettingsDep,
          response: Response) -> LoginReply:
    throttle = request.app.state.login_throttle
    client = request.client.host if request.client else "unknown"
    wait = throttle.wait_s(data.name, client)
    if wait > 0:
        raise ApiError(429, f"too many failed logins: try again in {retry_after(wait)} s",
                       headers={"Retry-After": retry_after(wait)})
    user = check_login(session, name=data.name, password=data.password)
    if user is None:
        throttle.failed(data.name, client)
        raise ApiError(401, "wrong user name or password", code="unauthenticated")
    throttle.succeeded(data.name, client)
    now = utcnow()
    response.set_cookie(COOKIE_NAME, sign_session(settings.secret_key.get_secret_value(), user=user, now=now),
                        max_age=SESSION_MAX_AGE_S, httponly=True, samesite="strict",
                        secure=settings.environment == "production", path="/")
    return LoginReply(user=user.name, role=user.role, scopes=sorted(ROLE_SCOPES.get(user.role, ())),
                      expires_at=now + dt.timedelta(seconds=SESSION_MAX_AGE_S), csrf_header=CSRF_HEADER)


@router.post("/logout", status_code=204, summary="Log out: clears the session cookie",
             openapi_extra={"x-public": True})
def logout(settings: SettingsDep) -> Response:
    response = Response(status_code=204)
    response.delete_cookie(COOKIE_NAME, path="/", httponly=True, samesite="strict",
                           secure=settings.environment == "production")
    return response
