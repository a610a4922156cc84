"""Settings of the live-event stream, read from ``PAINTLAB_EVENTS_*`` environment variables."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class EventSettings(BaseSettings):
    """Each field is read from ``PAINTLAB_EVENTS_<FIELD>`` (upper case)."""

    model_config = SettingsConfigDict(env_prefix="PAINTLAB_EVENTS_", extra="ignore", frozen=True)

    poll_s: float = Field(default=0.25, gt=0, le=10, description="how often the shared poller reads new events")
    keepalive_s: float = Field(default=15.0, gt=0, le=300, description="a comment line after this long idle")
    retention_days: float = Field(default=7.0, gt=0, description="events older than this are pruned")
    gap_timeout_s: float = Field(default=10.0, gt=0, description="how long an id gap waits for a late commit")
    client_buffer: int = Field(default=2000, ge=10, description="events queued per client before it is dropped")
    replay_limit: int = Field(default=10000, ge=1, description="most events replayed on one connect")
