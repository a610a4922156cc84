"""Engine, sessions and schema versioning: SQLite (WAL) by default, PostgreSQL in production, same code.

The schema is owned by the Alembic migrations in ``migrations/``; :func:`upgrade` applies
them and :func:`check_schema` refuses a database whose revision is not the latest
(after tiled's ``catalog/core.py``).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import TypeVar

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import DateTime, Engine, MetaData, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.types import TypeDecorator

MIGRATIONS_DIR = Path(__file__).resolve().parents[1] / "migrations"

# Constraint names that Alembic can find again on every backend.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class SchemaError(RuntimeError):
    """The database's schema is not the one this code was written for."""


class UTCDateTime(TypeDecorator[dt.datetime]):
    """A timezone-aware UTC datetime on every backend (SQLite keeps no offset, so store naive UTC)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given; use an aware one (datetime.now(datetime.UTC))")
        value = value.astimezone(dt.UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: dt.datetime | None, dialect) -> dt.datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


RowT = TypeVar("RowT")


class NoFreeVersion(Exception):
    """Every try at the next version number lost a race with another writer."""


def insert_next_version(session: Session, latest: Callable[[], int | None], make_row: Callable[[int], RowT], *,
                        tries: int = 5) -> RowT:
    """Insert and commit ``make_row(version)`` as the version after ``latest()`` (1 for the first).

    The version is the column of a unique constraint: two writers racing for the same number
    both insert, one commit fails, and the loser takes the number after. Raises
    :class:`NoFreeVersion` after ``tries`` lost races."""
    for _attempt in range(tries):
        row = make_row((latest() or 0) + 1)
        session.add(row)
        try:
            session.commit()
        except IntegrityError:
            session.rollback()
            continue
        return row
    raise NoFreeVersion(f"no free version after {tries} tries")


def _sqlite_pragmas(dbapi_connection, connection_record) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")  # readers do not block the writer
    cursor.execute("PRAGMA synchronous=NORMAL")  # durable at checkpoints; safe with WAL
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=5000")
    cursor.close()


# Connections per process: more than the requests the app runs at once (server.limits), so
# that a request waiting for a connection always gets one (see server/limits.py).
POOL_SIZE = 20
POOL_OVERFLOW = 10


def make_engine(url: str, *, connect_timeout_s: float = 5.0) -> Engine:
    """An engine for ``url``. SQLite gets WAL and foreign keys on every connection; PostgreSQL a connect timeout."""
    parsed = make_url(url)
    pool = {"pool_size": POOL_SIZE, "max_overflow": POOL_OVERFLOW}
    if parsed.get_backend_name() == "sqlite":
        if parsed.database in (None, "", ":memory:"):
            pool = {}  # one in-memory database per connection: SQLAlchemy's own pool choice
        engine = create_engine(parsed, connect_args={"check_same_thread": False, "timeout": connect_timeout_s},
                               **pool)
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    if parsed.get_backend_name() == "postgresql" and parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")  # the driver we ship
    return create_engine(parsed, pool_pre_ping=True, connect_args={"connect_timeout": max(1, round(connect_timeout_s))},
                         **pool)


def ensure_sqlite_dir(url: str) -> None:
    """Create the directory of a SQLite database file (the embedded default must work on a fresh machine)."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite" and parsed.database and parsed.database != ":memory:":
        Path(parsed.database).expanduser().parent.mkdir(parents=True, exist_ok=True)


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def session_scope(engine: Engine) -> Iterator[Session]:
    """A session that commits on success and rolls back on error (for commands and scripts)."""
    with session_factory(engine)() as session:
        try:
            yield session
            session.commit()
        except BaseException:
            session.rollback()
            raise


def alembic_config(url: str) -> Config:
    """The Alembic configuration for ``url``, without an ini file (``migrations/alembic.ini`` is for the CLI)."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


@cache
def _scripts() -> ScriptDirectory:
    """The migration scripts (read once per process: they do not change under a running server)."""
    return ScriptDirectory.from_config(alembic_config("sqlite://"))


def head_revision() -> str:
    heads = _scripts().get_heads()
    if len(heads) != 1:
        raise SchemaError(f"the migrations have {len(heads)} heads ({', '.join(heads)}); merge them")
    return heads[0]


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def upgrade(url: str, revision: str = "head") -> None:
    """Apply the migrations up to ``revision`` (``paintlab db upgrade``)."""
    ensure_sqlite_dir(url)
    command.upgrade(alembic_config(url), revision)


def downgrade(url: str, revision: str) -> None:
    command.downgrade(alembic_config(url), revision)


def sqlite_file_missing(url: str) -> Path | None:
    """The path of a SQLite database file that does not exist yet (connecting would create it empty)."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite" or not parsed.database or parsed.database == ":memory:" \
            or parsed.database.startswith("file:"):
        return None
    path = Path(parsed.database).expanduser()
    return None if path.exists() else path


def check_schema(engine: Engine) -> str:
    """The current revision if it is the latest; else :class:`SchemaError` saying how to upgrade."""
    head = head_revision()
    missing = sqlite_file_missing(engine.url.render_as_string(hide_password=False))
    if missing is not None:
        raise SchemaError(f"there is no database at {missing} yet: run `paintlab db upgrade` to create it")
    current = current_revision(engine)
    where = engine.url.render_as_string(hide_password=True)
    if current == head:
        return current
    if current is None:
        raise SchemaError(f"the database {where} has no paintlab schema (latest is {head}): "
                          f"run `paintlab db upgrade`")
    known = {script.revision for script in _scripts().walk_revisions()}
    if current not in known:
        raise SchemaError(f"the database {where} is at revision {current}, which this version of paintlab does not "
                          f"know (latest is {head}): the database is newer than the code; upgrade paintlab")
    raise SchemaError(f"the database {where} is at revision {current}, behind the latest {head}: "
                      f"run `paintlab db upgrade`")
