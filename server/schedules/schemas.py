"""Request and response bodies of schedules and their runs (Base / Create / Update / Public)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints, WithJsonSchema

from server.pages import Page
from store.cron import CronError, validate_cron
from store.models import Schedule, ScheduleRun
from store.schedules import STAGE_NAMES, MaterialFilter
from store.types import Text


def _cron(value: str) -> str:
    try:
        return validate_cron(value)
    except CronError as error:
        raise ValueError(str(error)) from None


def _stage(value: str) -> str:
    if value not in STAGE_NAMES:
        raise ValueError(f"unknown stage {value!r}; valid stages: {', '.join(STAGE_NAMES)}")
    return value


# The syntax, in the OpenAPI schema only: validation (croniter: syntax, ranges, that it ever fires) gives
# messages that say what is wrong, where a pattern mismatch would not.
_FIELD = r"(\*|\d{1,2}|[A-Za-z]{3})(-(\d{1,2}|[A-Za-z]{3}))?(/\d{1,2})?"
_LIST = rf"{_FIELD}(,{_FIELD})*"
CRON_PATTERN = rf"^\s*(@[A-Za-z]+|{_LIST}(\s+{_LIST}){{4}})\s*$"
Cron = Annotated[str, StringConstraints(min_length=1, max_length=100), AfterValidator(_cron),
                 WithJsonSchema({"type": "string", "minLength": 1, "maxLength": 100, "pattern": CRON_PATTERN})]
Stage = Annotated[str, StringConstraints(min_length=1, max_length=32), AfterValidator(_stage)]


class ScheduleBase(BaseModel):
    name: Text = Field(min_length=1, max_length=100, description="unique")
    cron: Cron = Field(description="five-field cron expression or @daily-style nickname, in UTC")
    stage: Stage = Field(default="fit", description=f"the stage to re-run: {', '.join(STAGE_NAMES)}")
    filter: MaterialFilter = Field(default_factory=MaterialFilter)
    enabled: bool = True


class ScheduleCreate(ScheduleBase):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "name": "nightly re-fit of old pipelines", "cron": "0 3 * * *", "stage": "fit",
        "filter": {"pipeline_version_below": "0.2.0"}, "enabled": True}]})


class ScheduleUpdate(BaseModel):
    """The fields to change; the others stay as they are."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"enabled": False}]})

    name: Text | None = Field(default=None, min_length=1, max_length=100)
    cron: Cron | None = None
    stage: Stage | None = None
    filter: MaterialFilter | None = None
    enabled: bool | None = None


class SchedulePublic(ScheduleBase):
    id: int
    created_at: dt.datetime
    last_run_at: dt.datetime | None = Field(description="when it last started a run")
    next_run_at: dt.datetime | None = Field(description="when it runs next (null while disabled)")

    @classmethod
    def from_row(cls, row: Schedule) -> SchedulePublic:
        return cls(id=row.id, name=row.name, cron=row.cron, stage=row.stage,
                   filter=MaterialFilter.model_validate(row.filter or {}), enabled=row.enabled,
                   created_at=row.created_at, last_run_at=row.last_run_at, next_run_at=row.next_run_at)


RUN_STATES = "queued | running | succeeded | partial (some materials failed) | failed"


class SchedulePage(Page[SchedulePublic]):
    """The schedules, by id."""


class ScheduleRunSummary(BaseModel):
    id: int
    schedule_id: int | None = Field(description="null for a one-off run (paintlab reprocess) or a deleted schedule")
    stage: str
    filter: dict[str, Any]
    state: str = Field(description=RUN_STATES)
    started_at: dt.datetime
    finished_at: dt.datetime | None
    summary: dict[str, int] = Field(description="how many materials matched, got a new version, stayed the same, "
                                                "failed")

    @classmethod
    def from_row(cls, row: ScheduleRun) -> ScheduleRunSummary:
        return cls(id=row.id, schedule_id=row.schedule_id, stage=row.stage, filter=row.filter or {},
                   state=row.state, started_at=row.started_at, finished_at=row.finished_at,
                   summary=(row.report or {}).get("summary", {}))


class ScheduleRunPage(Page[ScheduleRunSummary]):
    """A schedule's runs, newest first."""


class JobRef(BaseModel):
    id: int
    kind: str
    state: str


class MaterialChange(BaseModel):
    """What a run did to one material."""

    material_id: int
    name: str
    outcome: str = Field(description="refitted | unchanged | failed | skipped")
    job_id: int | None = Field(description="the stage's first job")
    job_state: str | None = Field(description="of the stage's whole chain of jobs: running, succeeded or failed")
    jobs: list[JobRef] = Field(default_factory=list, description="the chain of jobs the stage ran")
    before: dict[str, Any] | None = Field(description="version, pipeline_version, fit_error before the run")
    after: dict[str, Any] | None = Field(description="the same after the run")
    change: str = Field(description="what changed, in words")
    error: str | None = None


class ScheduleRunPublic(ScheduleRunSummary):
    materials: list[MaterialChange] = Field(description="per material: version and fit error before and after")
    error: str | None = Field(default=None, description="why the run as a whole failed")

    @classmethod
    def from_row(cls, row: ScheduleRun) -> ScheduleRunPublic:
        report = row.report or {}
        return cls(**ScheduleRunSummary.from_row(row).model_dump(),
                   materials=[MaterialChange.model_validate(m) for m in report.get("materials", [])],
                   error=report.get("error"))
