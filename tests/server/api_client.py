"""The API test client with one API key per role (the ``api`` fixture of tests/server/conftest.py)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

# Starlette 1.x prefers the httpx2 fork for its test client; httpx (the client we depend on) still works.
warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient` is deprecated")
from fastapi.testclient import TestClient  # noqa: E402
from sqlalchemy import Engine  # noqa: E402

from server import auth  # noqa: E402
from store import db  # noqa: E402
from store.settings import Settings  # noqa: E402

ROLES = auth.ROLES


@dataclass
class Api:
    """A test client and one API key per role (``api.headers("viewer")``)."""

    client: TestClient
    keys: dict[str, str]
    settings: Settings

    def headers(self, role: str, **extra: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[role]}", **extra}

    def as_admin(self) -> dict[str, str]:
        return self.headers("admin")


def make_keys(engine: Engine) -> dict[str, str]:
    keys = {}
    with db.session_scope(engine) as session:
        for role in ROLES:
            user = auth.get_or_create_user(session, name=f"{role}-user", role=role)
            keys[role] = auth.create_api_key(session, owner=user, name="test")[1]
    return keys
