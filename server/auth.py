"""Roles, scopes, API keys and passwords.

An API key reads ``pl_<prefix>_<secret>``: the 8-hex-digit prefix finds the row, the
secret (32 random bytes) is checked against its SHA-256 (a fast hash is right for a
high-entropy secret, as GitHub's tokens do; passwords get scrypt). The plain key is
shown once, at creation, and never stored.

A key's effective scopes are those it was created with, intersected with the scopes
of its owner's role now: demoting a user narrows all their keys at once.
"""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from store.db import utcnow
from store.enums import Role
from store.models import ApiKey, User

SCOPES: dict[str, str] = {
    "materials:read": "read materials, fitted models and artifacts",
    "materials:write": "create materials, add fitted-model versions and artifacts",
    "variants:write": "save edited colour tables and combinations as variants",
    "jobs:run": "start, retry and cancel processing jobs",
    "rig:control": "start, pause, resume and abort measurements on a rig",
    "admin": "manage users and API keys",
}

ROLE_SCOPES: dict[str, frozenset[str]] = {
    Role.viewer: frozenset({"materials:read"}),
    Role.designer: frozenset({"materials:read", "variants:write"}),
    Role.technician: frozenset({"materials:read", "materials:write", "jobs:run", "rig:control"}),
    Role.admin: frozenset(SCOPES),
}
ROLES = tuple(ROLE_SCOPES)

KEY_PREFIX = "pl"


class AuthError(ValueError):
    """A bad role, scope or user name given to a command (not a failed login)."""


@dataclass(frozen=True, slots=True)
class Principal:
    """Who is calling: the key's owner and what the key may do."""

    user_id: int
    user_name: str
    role: str
    key_id: int | None
    scopes: frozenset[str]
    expires_at: dt.datetime | None = None  # the key's expiry (None: it does not expire)


def validate_role(role: str) -> str:
    if role not in ROLE_SCOPES:
        raise AuthError(f"unknown role {role!r}; valid roles: {', '.join(ROLES)}")
    return role


def validate_scopes(scopes: list[str] | tuple[str, ...]) -> list[str]:
    unknown = sorted(set(scopes) - set(SCOPES))
    if unknown:
        raise AuthError(f"unknown scope(s) {', '.join(unknown)}; valid scopes: {', '.join(SCOPES)}")
    return sorted(set(scopes))


def _secret_sha256(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def split_key(key: str) -> tuple[str, str] | None:
    """``(prefix, secret)`` of a well-formed key, else None."""
    head, sep, rest = key.partition("_")
    prefix, sep2, secret = rest.partition("_")
    if head != KEY_PREFIX or not sep or not sep2 or len(prefix) != 8 or not secret:
        return None
    if any(c not in "0123456789abcdef" for c in prefix):
        return None
    return prefix, secret


def get_or_create_user(session: Session, *, name: str, role: str) -> User:
    validate_role(role)
    if not 1 <= len(name) <= 100 or "\x00" in name:
        raise AuthError("a user name is 1 to 100 characters")
    user = session.scalar(select(User).where(User.name == name))
    if user is None:
        user = User(name=name, role=role)
        session.add(user)
        session.flush()
    return user


def create_api_key(session: Session, *, owner: User, name: str, scopes: list[str] | None = None,
                   expires_at: dt.datetime | None = None) -> tuple[ApiKey, str]:
    """Create a key for ``owner`` (default scopes: all of the owner's role). Returns the row and the plain key."""
    if not 1 <= len(name) <= 100:
        raise AuthError("a key's name (label) is 1 to 100 characters")
    role_scopes = ROLE_SCOPES[validate_role(owner.role)]
    wanted = validate_scopes(scopes) if scopes is not None else sorted(role_scopes)
    beyond = sorted(set(wanted) - role_scopes)
    if beyond:
        raise AuthError(f"role {owner.role!r} does not have scope(s) {', '.join(beyond)}")
    while True:
        prefix = secrets.token_hex(4)
        if session.scalar(select(ApiKey.id).where(ApiKey.prefix == prefix)) is None:
            break
    secret = secrets.token_urlsafe(32)
    row = ApiKey(prefix=prefix, secret_sha256=_secret_sha256(secret), name=name, scopes=wanted, owner=owner,
                 expires_at=expires_at)
    session.add(row)
    session.flush()
    return row, f"{KEY_PREFIX}_{prefix}_{secret}"


def authenticate_key(session: Session, key: str, *, now: dt.datetime | None = None) -> Principal | None:
    """The principal of a valid, unrevoked, unexpired key whose owner is enabled; else None."""
    parts = split_key(key)
    if parts is None:
        return None
    prefix, secret = parts
    row = session.scalar(select(ApiKey).where(ApiKey.prefix == prefix))
    if row is None or not hmac.compare_digest(row.secret_sha256, _secret_sha256(secret)):
        return None
    now = now or utcnow()
    if row.revoked_at is not None or (row.expires_at is not None and row.expires_at <= now) or row.owner.disabled:
        return None
    scopes = frozenset(row.scopes) & ROLE_SCOPES.get(row.owner.role, frozenset())
    return Principal(user_id=row.owner.id, user_name=row.owner.name, role=row.owner.role, key_id=row.id,
                     scopes=scopes, expires_at=row.expires_at)


class KeyCache:
    """The principals of API keys checked in the last ``ttl_s`` seconds, so that a script's
    requests do not each read its key and owner from the database (two queries of every
    request). The price: a key revoked, or an owner demoted or disabled, in another process
    (``paintlab apikey revoke``) keeps working here for up to ``ttl_s``. An entry never outlives its
    key's expiry. Only valid keys are kept, under the SHA-256 of the whole key; ``ttl_s`` 0 turns
    the cache off."""

    def __init__(self, ttl_s: float, *, max_entries: int = 10_000, clock=time.monotonic):
        self.ttl_s = ttl_s
        self.max_entries = max_entries
        self.clock = clock
        self._entries: dict[str, tuple[float, Principal]] = {}
        self._lock = threading.Lock()

    @staticmethod
    def _slot(key: str) -> str:
        return hashlib.sha256(key.encode()).hexdigest()

    def get(self, key: str) -> Principal | None:
        if self.ttl_s <= 0:
            return None
        entry = self._entries.get(self._slot(key))
        if entry is None or entry[0] <= self.clock():
            return None
        principal = entry[1]
        if principal.expires_at is not None and principal.expires_at <= utcnow():
            return None
        return principal

    def put(self, key: str, principal: Principal) -> None:
        if self.ttl_s <= 0:
            return
        with self._lock:
            if len(self._entries) >= self.max_entries:
                self._entries.clear()  # many keys at once: start over rather than track ages
            self._entries[self._slot(key)] = (self.clock() + self.ttl_s, principal)


    def forget(self, *, key_id: int | None = None, user_id: int | None = None) -> None:
        """Drop the entries of a key (revoked) or of a user (changed, disabled) from this process's cache."""
        with self._lock:
            for slot, (_, principal) in list(self._entries.items()):
                if principal.key_id == key_id or principal.user_id == user_id:
                    self._entries.pop(slot, None)


def revoke_api_key(session: Session, *, prefix: str) -> ApiKey:
    row = session.scalar(select(ApiKey).where(ApiKey.prefix == prefix))
    if row is None:
        raise AuthError(f"no API key with prefix {prefix!r}")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
    return row


# Passwords, for the browser login that comes next: scrypt (stdlib), parameters stored with the hash.
_SCRYPT_N, _SCRYPT_R, _SCRYPT_P = 2**14, 8, 1


def hash_password(password: str) -> str:
    salt = secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, n=_SCRYPT_N, r=_SCRYPT_R, p=_SCRYPT_P, dklen=32)
    b64 = base64.b64encode
    return f"scrypt${_SCRYPT_N}${_SCRYPT_R}${_SCRYPT_P}${b64(salt).decode()}${b64(digest).decode()}"


def verify_password(password: str, stored: str) -> bool:
    try:
        scheme, n, r, p, salt, digest = stored.split("$")
        if scheme != "scrypt":
            return False
        expected = base64.b64decode(digest)
        actual = hashlib.scrypt(password.encode(), salt=base64.b64decode(salt), n=int(n), r=int(r), p=int(p),
                                dklen=len(expected))
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(actual, expected)
