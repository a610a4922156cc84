"""Request and response bodies of rigs and their live status."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field, JsonValue

from server.pages import Page
from store.models import Rig
from store.types import Text

HOST_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9.\-:]*$"  # a host name, IPv4 or IPv6 address; no scheme, no port


class RigBase(BaseModel):
    name: Text = Field(min_length=1, max_length=100, description="what the lab calls the dome")
    daemon_host: str = Field(min_length=1, max_length=255, pattern=HOST_PATTERN,
                             description="host of its `paintlab rig daemon`")
    daemon_port: int = Field(ge=1, le=65535, description="the daemon's --listen port")
    simulated: bool = Field(default=False, description="the simulated dome (`paintlab rig sim`)")
    notes: Text = Field(default="", max_length=20000)


class RigCreate(RigBase):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "name": "dome-1", "daemon_host": "127.0.0.1", "daemon_port": 7020, "simulated": True,
        "notes": "the simulated dome of the demo"}]})


class RigUpdate(BaseModel):
    """Only the fields given change."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"daemon_port": 7021}]})

    name: Text | None = Field(default=None, min_length=1, max_length=100)
    daemon_host: str | None = Field(default=None, min_length=1, max_length=255, pattern=HOST_PATTERN)
    daemon_port: int | None = Field(default=None, ge=1, le=65535)
    simulated: bool | None = None
    notes: Text | None = Field(default=None, max_length=20000)


class RigPublic(RigBase):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 1, "name": "dome-1", "daemon_host": "127.0.0.1", "daemon_port": 7020, "simulated": True,
        "notes": "", "created_at": "2025-12-13T10:00:00Z"}]})

    id: int
    created_at: dt.datetime

    @classmethod
    def from_row(cls, rig: Rig) -> RigPublic:
        return cls(id=rig.id, name=rig.name, daemon_host=rig.daemon_host, daemon_port=rig.daemon_port,
                   simulated=rig.simulated, notes=rig.notes, created_at=rig.created_at)


class RigPage(Page[RigPublic]):
    """The rigs, by id."""


class RigStatus(BaseModel):
    """What the rig daemon says now (``status``), with the interlocks that hold a capture."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "rig_id": 1, "daemon": "127.0.0.1:7020", "state": "suspended", "done": None, "total": None,
        "interlocks": ["DOOR_OPEN"], "message": None,
        "last_event": {"event": "state", "state": "suspended", "reason": "DOOR_OPEN"},
        "last_report": None}]})

    rig_id: int
    daemon: str = Field(description="host:port that answered")
    state: str = Field(description="idle, running, paused, suspended, complete, aborted or failed")
    done: int | None = Field(description="steps of the current or last capture done")
    total: int | None = Field(description="steps of the current or last capture planned")
    interlocks: list[str] = Field(description="what holds the capture while suspended (DOOR_OPEN, "
                                              "OVER_TEMPERATURE, a controller fault); empty otherwise")
    message: str | None = Field(description="the daemon's message of the last state change (failures)")
    last_event: dict[str, JsonValue] = Field(description="the daemon's last state event, as it sent it")
    last_report: dict[str, JsonValue] | None = Field(description="how the last capture run ended")
