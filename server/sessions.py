"""Browser sessions: the signed cookie that ``POST /api/v1/login`` sets (:mod:`server.login`).

The cookie ``paintlab_session`` is HttpOnly, SameSite=Strict, Secure in production, and
lives 12 hours. Its value is ``<payload>.<signature>``: the payload (base64url JSON) holds
the user id, the expiry and a fingerprint of the user's password hash; the signature is
HMAC-SHA256 under ``PAINTLAB_SECRET_KEY``. Nothing is stored on the server, so:

- changing a user's password, disabling the user, or rotating the secret key ends every
  session of theirs (or everyone's) at once;
- logging out clears the cookie in that browser; a copy of the cookie taken before stays
  valid until it expires (12 h). Rotate the secret key to end all sessions now.

A session has the scopes of the user's role now (as API keys do). Requests that change
something (POST, PUT, PATCH, DELETE) with the cookie must also send
``X-Requested-With`` (any value; the dashboard sends ``paintlab``): a cross-site form or
image cannot set that header, so together with SameSite=Strict this stops cross-site
request forgery (:func:`server.deps.authenticate` checks it). API keys need no such header.
"""

from __future__ import annotations

import base64
import datetime as dt
import functools
import hashlib
import hmac
import json

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.auth import ROLE_SCOPES, Principal, hash_password, verify_password
from store.db import utcnow
from store.models import User

COOKIE_NAME = "paintlab_session"
SESSION_MAX_AGE_S = 12 * 3600
CSRF_HEADER = "X-Requested-With"


@functools.cache
def _dummy_hash() -> str:
    """A hash to check against for unknown users, so they cost as much time as known ones."""
    return hash_password("not a password anyone has")


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def _fingerprint(password_hash: str | None) -> str:
    return hashlib.sha256((password_hash or "").encode()).hexdigest()[:16]


def _signature(secret: str, payload: str) -> str:
    return _b64(hmac.new(secret.encode(), payload.encode(), hashlib.sha256).digest())


def sign_session(secret: str, *, user: User, now: dt.datetime | None = None,
                 max_age_s: int = SESSION_MAX_AGE_S) -> str:
    """The cookie value of a new session of ``user``."""
    expires = int((now or utcnow()).timestamp()) + max_age_s
    payload = _b64(json.dumps({"u": user.id, "e": expires, "p": _fingerprint(user.password_hash)},
                              separators=(",", ":")).encode())
    return f"{payload}.{_signature(secret, payload)}"


def read_session(session: Session, secret: str, token: str, *, now: dt.datetime | None = None) -> Principal | None:
    """The principal of a valid, unexpired session cookie whose user is enabled and has the same password; else None."""
    payload, _, signature = token.partition(".")
    if not token.isascii():  # a signed token is base64url; compare_digest refuses other text
        return None
    if not payload or not signature or not hmac.compare_digest(signature, _signature(secret, payload)):
        return None
    try:
        data = json.loads(_unb64(payload))
        user_id, expires, fingerprint = int(data["u"]), int(data["e"]), str(data["p"])
    except (ValueError, KeyError, TypeError):
        return None
    if expires <= (now or utcnow()).timestamp():
        return None
    user = session.get(User, user_id)
    if user is None or user.disabled or not hmac.compare_digest(fingerprint, _fingerprint(user.password_hash)):
        return None
    return Principal(user_id=user.id, user_name=user.name, role=user.role, key_id=None,
                     scopes=ROLE_SCOPES.get(user.role, frozenset()))


def check_login(session: Session, *, name: str, password: str) -> User | None:
    """The user if ``password`` is theirs and they may log in; else None (in about the same time)."""
    user = session.scalar(select(User).where(User.name == name))
    stored = user.password_hash if user is not None and user.password_hash else _dummy_hash()
    ok = verify_password(password, stored)
    if user is None or not user.password_hash or user.disabled or not ok:
        return None
    return user
