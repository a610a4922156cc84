"""One database engine and session factory per worker process (made after the fork, never shared)."""

from __future__ import annotations

import os
from pathlib import Path

from sqlalchemy.orm import Session, sessionmaker

from store.db import make_engine, session_factory
from store.settings import get_settings

_RUNTIME: dict[int, tuple[sessionmaker[Session], Path]] = {}


def runtime() -> tuple[sessionmaker[Session], Path]:
    """This process's session factory and data directory, from the server's settings."""
    pid = os.getpid()
    if pid not in _RUNTIME:
        settings = get_settings()
        engine = make_engine(settings.database_url, connect_timeout_s=settings.db_connect_timeout_s)
        _RUNTIME.clear()  # an inherited parent's entry must not be used after a fork
        _RUNTIME[pid] = (session_factory(engine), settings.data_dir)
    return _RUNTIME[pid]
