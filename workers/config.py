"""Worker configuration, read from ``PAINTLAB_*`` environment variables beside the server's settings.

``PAINTLAB_REDIS_URL`` picks the backend: set, jobs go through RQ on that Redis; unset,
through the embedded backend (worker processes that claim rows of the ``jobs`` table).
"""

from __future__ import annotations

from functools import cache

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class WorkerSettings(BaseSettings):
    """Queue settings. Each field is read from ``PAINTLAB_<FIELD>`` (upper case)."""

    model_config = SettingsConfigDict(env_prefix="PAINTLAB_", extra="ignore", frozen=True)

    redis_url: str = Field(default="", description="redis://host:port/db for RQ; empty: the embedded backend")
    queue_name: str = Field(default="paintlab", description="the RQ queue")
    job_heartbeat_s: float = Field(default=5.0, gt=0, description="how often a running job proves it is alive")
    job_stale_s: float = Field(default=30.0, gt=0, description="a running job silent this long has lost its worker")
    job_poll_s: float = Field(default=0.5, gt=0, description="how often an idle embedded worker looks for work")
    progress_interval_s: float = Field(default=0.5, ge=0, description="progress writes at most this often per job")

    @property
    def backend(self) -> str:
        return "rq" if self.redis_url else "embedded"


@cache
def worker_settings() -> WorkerSettings:
    """The process's worker settings (read once)."""
    return WorkerSettings()
