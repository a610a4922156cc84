"""``/api/v1/users`` and ``/api/v1/keys``: admins create, list, change and disable users, and create, list
and revoke API keys, as ``paintlab user`` and ``paintlab apikey`` do on the server's machine."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from server.admin.schemas import KeyCreate, KeyCreated, KeyPage, KeyPublic, UserCreate, UserPage, UserPublic, UserUpdate
from server.auth import AuthError, create_api_key, hash_password, revoke_api_key
from server.deps import MAX_ID, SessionDep, requires
from server.errors import ApiError, error_responses
from store.db import utcnow
from store.models import ApiKey, User

router = APIRouter(tags=["admin"])
ADMIN = requires("admin")
UserId = Annotated[int, Path(ge=1, le=MAX_ID, description="user id")]
Limit = Annotated[int, Query(ge=1, le=200)]
Offset = Annotated[int, Query(ge=0, le=MAX_ID)]


def _user(session, user_id: int) -> User:
    user = session.get(User, user_id)
    if user is None:
        raise ApiError(404, f"no user with id {user_id}")
    return user


@router.get("/users", summary="Every user, by name", responses=error_responses(401, 403, 422), **ADMIN)
def list_users(session: SessionDep, limit: Limit = 50, offset: Offset = 0) -> UserPage:
    total = session.scalar(select(func.count(User.id))) or 0
    rows = session.scalars(select(User).order_by(User.name).limit(limit).offset(offset))
    return UserPage(items=[UserPublic.from_row(u) for u in rows], total=total, limit=limit, offset=offset)


@router.post("/users", status_code=201, summary="Create a user (with a password for the browser login, or not)",
             responses=error_responses(401, 403, 409, 422), **ADMIN)
def create_user(data: UserCreate, session: SessionDep, response: Response) -> UserPublic:
    user = User(name=data.name, role=data.role,
                password_hash=hash_password(data.password) if data.password is not None else None)
    session.add(user)
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        raise ApiError(409, f"a user named {data.name!r} exists already") from None
    response.headers["Location"] = f"/api/v1/users/{user.id}"
    return UserPublic.from_row(user)


@router.patch("/users/{user_id}", summary="Change a user's role, or disable or enable them",
              responses=error_responses(401, 403, 404, 422), **ADMIN)
def update_user(user_id: UserId, data: UserUpdate, session: SessionDep, request: Request) -> UserPublic:
    user = _user(session, user_id)
    if data.role is not None:
        user.role = data.role  # narrows (or widens) the user's keys at once: a key's scopes meet its owner's role
    if data.disabled is not None:
        user.disabled = data.disabled
    session.commit()
    request.app.state.key_cache.forget(user_id=user.id)
    return UserPublic.from_row(user)


@router.get("/keys", summary="Every API key (never their secrets), newest first",
            responses=error_responses(401, 403, 422), **ADMIN)
def list_keys(session: SessionDep, limit: Limit = 50, offset: Offset = 0) -> KeyPage:
    total = session.scalar(select(func.count(ApiKey.id))) or 0
    rows = session.scalars(select(ApiKey).order_by(ApiKey.id.desc()).limit(limit).offset(offset))
    return KeyPage(items=[KeyPublic.from_row(k) for k in rows], total=total, limit=limit, offset=offset)


@router.post("/users/{user_id}/keys", status_code=201, summary="Create an API key for a user; the key is in this "
             "answer only", responses=error_responses(401, 403, 404, 422), **ADMIN)
def create_key(user_id: UserId, data: KeyCreate, session: SessionDep) -> KeyCreated:
    user = _user(session, user_id)
    expires = utcnow() + dt.timedelta(days=data.expires_days) if data.expires_days is not None else None
    try:
        row, key = create_api_key(session, owner=user, name=data.label, scopes=data.scopes, expires_at=expires)
    except AuthError as error:
        raise ApiError(422, str(error), code="validation_error") from None
    session.commit()
    return KeyCreated(**KeyPublic.from_row(row).model_dump(), key=key)


@router.delete("/keys/{prefix}", status_code=204, summary="Revoke an API key (at once on this server process)",
               responses=error_responses(401, 403, 404), **ADMIN)
def revoke_key(prefix: Annotated[str, Path(pattern=r"^[0-9a-f]{1,16}$")], session: SessionDep,
               request: Request) -> Response:
    try:
        key_id = revoke_api_key(session, prefix=prefix).id
    except AuthError as error:
        raise ApiError(404, str(error)) from None
    session.commit()
    request.app.state.key_cache.forget(key_id=key_id)
    return Response(status_code=204)
