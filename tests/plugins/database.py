"""The test database, one fixture set for every suite (a pytest plugin: ``-p plugins.database`` in pyproject.toml).

A test that asks for ``engine`` runs twice: on SQLite (a temporary file) and on the real
PostgreSQL at 127.0.0.1:5432 (``PAINTLAB_TEST_POSTGRES_URL`` overrides the admin URL).
Each test session creates its own databases there and drops them at the end, so runs do
not interfere; the schema always comes from the Alembic migrations. Each test starts
from empty tables. Without PostgreSQL its variants skip, except under CI (``CI`` set),
where they fail. ``@pytest.mark.parametrize("backend", [...], indirect=True)`` picks backends.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable, Iterator

import pytest
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.exc import OperationalError

from store import db
from store.models import Base

BACKENDS = ("sqlite", "postgresql")
PG_ADMIN_URL = os.environ.get("PAINTLAB_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def unavailable(what: str, error: object) -> None:
    """Skip the test because ``what`` is not reachable; under CI, fail it."""
    if os.environ.get("CI"):
        pytest.fail(f"{what} is required under CI: {error}")
    pytest.skip(f"{what} is not reachable: {error}")


@pytest.fixture(scope="session")
def pg_admin() -> Iterator[Engine | OperationalError]:
    """An AUTOCOMMIT engine on the PostgreSQL admin database, or the error that says why there is none."""
    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
    except OperationalError as error:
        engine.dispose()
        yield error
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
        if isinstance(pg_admin, Exception):
            unavailable(f"PostgreSQL at {PG_ADMIN_URL}", pg_admin)
        name = f"paintlab_test_{os.getpid()}_{secrets.token_hex(3)}"
        with pg_admin.connect() as connection:
            connection.execute(text(f'CREATE DATABASE "{name}"'))
        created.append(name)
        return pg_admin.url.set(database=name).render_as_string(hide_password=False)

    yield make
    if not isinstance(pg_admin, Exception):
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


def empty_tables(engine: Engine) -> None:
    # DELETE, not TRUNCATE: on a handful of rows it is ten times faster on PostgreSQL. Ids are not reset.
    with engine.begin() as connection:
        for table in reversed(Base.metadata.sorted_tables):
            connection.execute(table.delete())


@pytest.fixture
def engine(shared_engine) -> Engine:
    """The session's engine of this backend, its tables emptied."""
    empty_tables(shared_engine)
    return shared_engine
