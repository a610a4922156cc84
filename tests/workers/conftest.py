"""Worker fixtures: the real Redis and real ``paintlab worker`` processes, on the database plugin's
SQLite and PostgreSQL (tests/plugins/database.py).

Redis is at 127.0.0.1:6379 (``PAINTLAB_TEST_REDIS_URL``). Without it the RQ variants skip,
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
from plugins.database import unavailable
from polling import wait_until

from store import db
from workers.config import worker_settings

REDIS_URL = os.environ.get("PAINTLAB_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
PAINTLAB = str(Path(sys.executable).with_name("paintlab"))
FAST = {"PAINTLAB_JOB_HEARTBEAT_S": "0.3", "PAINTLAB_JOB_STALE_S": "2.5", "PAINTLAB_JOB_POLL_S": "0.1",
        "PAINTLAB_PROGRESS_INTERVAL_S": "0.1"}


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
def engine(engine, env):
    """The database plugin's engine (tables emptied), with this test's environment set."""
    return engine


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
        unavailable(f"Redis at {REDIS_URL}", error)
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
