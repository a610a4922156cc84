"""Worker fixtures: a migrated database on SQLite and on the real PostgreSQL, the real Redis,
and real ``paintlab worker`` processes.

PostgreSQL is the server at 127.0.0.1:5432 (``PAINTLAB_TEST_POSTGRES_URL`` overrides);
Redis at 127.0.0.1:6379 (``PAINTLAB_TEST_REDIS_URL``). Without them their variants skip,
except under CI (``CI`` set), where they fail. Each test gets empty tables, its own data
directory and, on RQ, its own queue name.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from polling import wait_until
from sqlalchemy import create_engine, text
from sqlalchemy.exc import OperationalError

from store import db
from store.models import Base
from workers.config import worker_settings

PG_ADMIN_URL = os.environ.get("PAINTLAB_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
REDIS_URL = os.environ.get("PAINTLAB_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
PAINTLAB = str(Path(sys.executable).with_name("paintlab"))
FAST = {"PAINTLAB_JOB_HEARTBEAT_S": "0.3", "PAINTLAB_JOB_STALE_S": "2.5", "PAINTLAB_JOB_POLL_S": "0.1",
        "PAINTLAB_PROGRESS_INTERVAL_S": "0.1"}


def _unavailable(what: str, error: Exception):
    if os.environ.get("CI"):
        pytest.fail(f"{what} is required under CI: {error}")
    pytest.skip(f"{what} is not reachable: {error}")


@pytest.fixture(scope="session")
def pg_admin():
    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
    except OperationalError as error:
        engine.dispose()
        yield error
        return
    created: list[str] = []
    yield (engine, created)
    with engine.connect() as connection:
        for name in created:
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    engine.dispose()


@pytest.fixture(scope="session", params=("sqlite", "postgresql"))
def migrated_url(request, pg_admin, tmp_path_factory) -> str:
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path_factory.mktemp('db') / 'paintlab.db'}"
    else:
        if isinstance(pg_admin, Exception):
            _unavailable(f"PostgreSQL at {PG_ADMIN_URL}", pg_admin)
        engine, created = pg_admin
        name = f"paintlab_workers_{os.getpid()}_{secrets.token_hex(3)}"
        with engine.connect() as connection:
            connection.execute(text(f'CREATE DATABASE "{name}"'))
        created.append(name)
        url = engine.url.set(database=name).render_as_string(hide_password=False)
    db.upgrade(url)
    return url


@pytest.fixture(scope="session")
def shared_engine(migrated_url):
    engine = db.make_engine(migrated_url)
    yield engine
    engine.dispose()


@pytest.fixture
def env(migrated_url, tmp_path, monkeypatch) -> dict[str, str]:
    """The environment of this test's workers (and of this process: submit reads it too)."""
    values = {"PAINTLAB_ENVIRONMENT": "test", "PAINTLAB_DATABASE_URL": migrated_url,
              "PAINTLAB_DATA_DIR": str(tmp_path / "data"), "PAINTLAB_REDIS_URL": "", **FAST}
    for name, value in values.items():
        monkeypatch.setenv(name, value)
    worker_settings.cache_clear()
    yield values
    worker_settings.cache_clear()


@pytest.fixture
def engine(shared_engine, env):
    with shared_engine.begin() as connection:
        for table in reversed(Base.metadata.sorted_tables):
            connection.execute(table.delete())
    return shared_engine


@pytest.fixture
def sessions(engine):
    return db.session_factory(engine)


@pytest.fixture
def rq_env(env, monkeypatch) -> Iterator[dict[str, str]]:
    """``env`` with the RQ backend on the real Redis, on a queue of this test's own."""
    from redis import Redis
    from redis.exceptions import RedisError

    redis = Redis.from_url(REDIS_URL, socket_connect_timeout=2)
    try:
        redis.ping()
    except RedisError as error:
        _unavailable(f"Redis at {REDIS_URL}", error)
    queue = f"paintlab-test-{secrets.token_hex(4)}"
    monkeypatch.setenv("PAINTLAB_REDIS_URL", REDIS_URL)
    monkeypatch.setenv("PAINTLAB_QUEUE_NAME", queue)
    worker_settings.cache_clear()
    env.update(PAINTLAB_REDIS_URL=REDIS_URL, PAINTLAB_QUEUE_NAME=queue)
    yield env
    for key in redis.scan_iter(f"rq:*{queue}*"):
        redis.delete(key)
    redis.close()


@pytest.fixture
def start_worker(env) -> Iterator[Callable[..., subprocess.Popen]]:
    """start_worker(processes=1, burst=False) -> a ``paintlab worker`` process in its own session."""
    started: list[subprocess.Popen] = []

    def start(processes: int = 1, *, burst: bool = False) -> subprocess.Popen:
        args = [PAINTLAB, "worker", "--processes", str(processes), "--grace", "5"] + (["--burst"] if burst else [])
        proc = subprocess.Popen(args, env={**os.environ, **env}, start_new_session=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


@pytest.fixture
def wait_for() -> Callable[..., object]:
    """wait_for(condition, timeout_s, what): poll until ``condition()`` is true; fail naming ``what``."""
    return wait_until
