"""Server fixtures: every API test runs on SQLite (a temporary file) and on the real PostgreSQL.

PostgreSQL is the server at 127.0.0.1:5432 (``PAINTLAB_TEST_POSTGRES_URL`` overrides the
admin URL). Each test session creates its own databases there and drops them at the end,
so runs do not interfere; the schema always comes from the Alembic migrations. Each
test starts from empty tables. Without PostgreSQL its variants skip, except under CI
(``CI`` set), where they fail.
"""

from __future__ import annotations

import os
import secrets
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest

# Starlette 1.x prefers the httpx2 fork for its test client; httpx (the client we depend on) still works.
warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient` is deprecated")
from fastapi.testclient import TestClient  # noqa: E402
from sqlalchemy import Engine, create_engine, text  # noqa: E402
from sqlalchemy.exc import OperationalError  # noqa: E402

from server import auth  # noqa: E402
from server.app import create_app  # noqa: E402
from store import db  # noqa: E402
from store.models import Base  # noqa: E402
from store.settings import Settings, get_settings  # noqa: E402

BACKENDS = ("sqlite", "postgresql")
ROLES = auth.ROLES
PG_ADMIN_URL = os.environ.get("PAINTLAB_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


@pytest.fixture(scope="session")
def pg_admin() -> Iterator[Engine | None]:
    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
    except OperationalError as error:
        engine.dispose()
        if os.environ.get("CI"):
            pytest.fail(f"PostgreSQL at {PG_ADMIN_URL} is required under CI: {error}")
        yield None
        return
    yield engine
    engine.dispose()


@pytest.fixture(scope="session")
def new_database(pg_admin, tmp_path_factory) -> Iterator[Callable[[str], str]]:
    """new_database(backend) -> URL of a new, empty database (dropped at the end of the session)."""
    created: list[str] = []

    def make(backend: str) -> str:
        if backend == "sqlite":
            return f"sqlite:///{tmp_path_factory.mktemp('db') / 'paintlab.db'}"
        if pg_admin is None:
            pytest.skip(f"PostgreSQL is not reachable at {PG_ADMIN_URL}")
        name = f"paintlab_test_{os.getpid()}_{secrets.token_hex(3)}"
        with pg_admin.connect() as connection:
            connection.execute(text(f'CREATE DATABASE "{name}"'))
        created.append(name)
        return pg_admin.url.set(database=name).render_as_string(hide_password=False)

    yield make
    if pg_admin is not None:
        with pg_admin.connect() as connection:
            for name in created:
                connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))


@pytest.fixture(scope="session", params=BACKENDS)
def backend(request) -> str:
    return request.param


@pytest.fixture(scope="session")
def migrated_url(backend, new_database) -> str:
    """One database per backend per session, created by the migrations."""
    url = new_database(backend)
    db.upgrade(url)
    return url


@pytest.fixture(scope="session")
def shared_engine(migrated_url) -> Iterator[Engine]:
    engine = db.make_engine(migrated_url)
    yield engine
    engine.dispose()


def _empty_tables(engine: Engine) -> None:
    # DELETE, not TRUNCATE: on a handful of rows it is ten times faster on PostgreSQL. Ids are not reset.
    with engine.begin() as connection:
        for table in reversed(Base.metadata.sorted_tables):
            connection.execute(table.delete())


@pytest.fixture
def settings(migrated_url, tmp_path) -> Settings:
    # auth_cache_s=0: a key revoked or a user demoted in a test counts from the next request
    # (test_server_auth.py tests the cache itself).
    return get_settings(environment="test", data_dir=tmp_path, database_url=migrated_url,
                        blob_dir=tmp_path / "blobs", auth_cache_s=0)


@pytest.fixture
def engine(shared_engine) -> Engine:
    _empty_tables(shared_engine)
    return shared_engine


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


@pytest.fixture
def api(settings, engine) -> Iterator[Api]:
    app = create_app(settings, engine=engine)
    with TestClient(app) as client:
        yield Api(client=client, keys=make_keys(engine), settings=settings)


SAMPLE_MATERIALS = {
    "silver": {"name": "Silver metallic, panel 3", "paint_code": "LY7W", "manufacturer": "Reflex",
               "tags": ["metallic", "silver"], "notes": "fine aluminium flakes"},
    "pearl": {"name": "Green-blue pearl", "paint_code": "GBP1", "manufacturer": "Chroma",
              "tags": ["pearl", "colour-shift"], "notes": "interference mica, strong flop"},
    "red": {"name": "Candy red", "paint_code": "R900", "manufacturer": "Reflex", "tags": ["solid", "red"],
            "notes": "no flakes; 100% solid tint"},
}


def _fit_body(kd: float = 0.05, *, pipeline: str = "0.1.0", bundle_sha: str = "a" * 64) -> dict:
    return {"parameters": {"kd": [kd, kd, kd], "lobes": [{"ks": 0.4, "m": 0.3, "f0": 0.9}]},
            "diagnostics": {"relative_rms": 0.03},
            "pipeline_version": pipeline,
            "provenance": {"inputs": [{"role": "bundle", "sha256": bundle_sha}], "options": {"method": "sr1"},
                           "producer": "test"}}


@pytest.fixture
def sample_materials() -> dict[str, dict]:
    """Three material bodies: silver (metallic), pearl, red (solid)."""
    return {name: dict(body) for name, body in SAMPLE_MATERIALS.items()}


@pytest.fixture
def fit_body() -> Callable[..., dict]:
    """fit_body(kd=0.05, *, pipeline="0.1.0", bundle_sha="a"*64) -> body of POST .../models."""
    return _fit_body
