"""Request and response bodies of measurements."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, JsonValue, model_validator

from rig_driver.plan import PLANS
from server.jobs.schemas import JobPublic
from server.pages import Page
from store.enums import MeasurementState
from store.models import Measurement

PlanName = Literal[tuple(PLANS)]  # the rig daemon's plans, by name
EXAMPLE_TIMES = {"created_at": "2025-12-13T10:00:00Z", "started_at": "2025-12-13T10:00:01Z", "captured_at": None,
                 "finished_at": None}


class Plan(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: PlanName = Field(default="measurement", description="the capture plan the rig daemon runs")
    lights: list[Annotated[int, Field(ge=0, le=9999)]] | None = Field(default=None, min_length=1, max_length=1000,
                                     description="light indices to measure (measurement plan only); default all")
    resolution: int | None = Field(default=None, ge=8, le=2048,
                                   description="rectified texels per side of the sample for processing; default "
                                               "32 (suits the simulated dome's 160 x 120 frames; the paper's "
                                               "dome: about 700)")

    @model_validator(mode="after")
    def _lights(self) -> Plan:
        if self.lights is not None:
            if self.name != "measurement":
                raise ValueError("lights are for the measurement plan only")
            if len(set(self.lights)) != len(self.lights):
                raise ValueError("lights are distinct light indices")
        return self


class MeasurementCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "material_id": 7, "rig_id": 1, "plan": {"name": "measurement", "lights": [0, 1, 2]}}]})

    material_id: int = Field(ge=1, le=2**31 - 1, description="the sample on the rig")
    rig_id: int = Field(ge=1, le=2**31 - 1)
    plan: Plan = Field(default_factory=Plan)


class MeasurementPublic(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 5, "material_id": 7, "material_name": "Silver metallic 7", "rig_id": 1, "rig_name": "dome-1",
        "plan": {"name": "measurement", "lights": [0, 1, 2]},
        "state": "capturing", "progress": 0.25, "operator": "alice", "capture_path": "/data/captures/m-5",
        "error": None, "fitted_model_id": None, **EXAMPLE_TIMES}]})

    id: int
    material_id: int
    material_name: str = Field(description="the material's name, for a list that names the sample")
    rig_id: int | None
    rig_name: str | None = Field(description="the rig's name (none once the rig is deleted)")
    plan: dict[str, JsonValue]
    state: MeasurementState = Field(description="pending -> capturing (paused) -> processing -> completed, or "
                                                "failed / aborted")
    progress: float = Field(ge=0, le=1, description="steps captured / steps planned")
    operator: str | None = Field(description="who started it")
    capture_path: str | None = Field(description="the raw capture directory, on the rig daemon's machine")
    error: str | None = Field(description="why it failed or was aborted, or a warning about the rig")
    fitted_model_id: int | None = Field(description="the fitted model its processing produced")
    created_at: dt.datetime
    started_at: dt.datetime | None = Field(description="when the rig began capturing")
    captured_at: dt.datetime | None = Field(description="when the capture completed")
    finished_at: dt.datetime | None = Field(description="when processing completed, or it failed or was aborted")

    @classmethod
    def fields_of(cls, row: Measurement, operator: str | None) -> dict:
        named = {"operator": operator, "material_name": row.material.name,
                 "rig_name": row.rig.name if row.rig is not None else None}
        return {**{name: getattr(row, name) for name in cls.model_fields if name not in named}, **named}

    @classmethod
    def from_row(cls, row: Measurement, operator: str | None) -> MeasurementPublic:
        return cls(**cls.fields_of(row, operator))


class MeasurementDetail(MeasurementPublic):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        **MeasurementPublic.model_config["json_schema_extra"]["examples"][0],  # type: ignore[index]
        "manifest": {}, "jobs": []}]})

    manifest: dict[str, JsonValue] = Field(description="the capture's manifest.json once the capture has ended "
                                                       "(docs/capture-format.md), when the server can read it")
    jobs: list[JobPublic] = Field(description="its processing jobs, oldest first")


class MeasurementPage(Page[MeasurementPublic]):
    """Measurements that match the filters, newest first."""


class ControlReply(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "command": "pause", "rig_state": "running",
        "measurement": MeasurementPublic.model_config["json_schema_extra"]["examples"][0]}]})  # type: ignore[index]

    command: Literal["pause", "resume", "abort"]
    rig_state: str = Field(description="the engine's state as the daemon replied; pause and abort take effect at "
                                       "the next step boundary, which the measurement's state then shows")
    measurement: MeasurementPublic
