"""Which materials a scheduled run re-processes: the material filter, a model's fit error, the selection.

The API validates a schedule's filter with :class:`MaterialFilter`; the scheduler process
(``workers/scheduler.py``) selects with :func:`select_materials`.
"""

from __future__ import annotations

from typing import Annotated, Any

from packaging.version import InvalidVersion, Version
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints
from sqlalchemy import exists, func, or_, select
from sqlalchemy.orm import Session

from store.fitted_models import reported_fit_error
from store.models import FittedModel, Material, MaterialTag
from store.types import Tag, Text

CHANNEL = "schedules"  # the event channel of schedules and their runs
# The stages a schedule can re-run; workers/scheduler.py has one entry per name (STAGES).
STAGE_NAMES = ("fit",)
MAX_ID = 2**31 - 1



def _pep440(value: str) -> str:
    try:
        Version(value)
    except InvalidVersion:
        raise ValueError(f"{value!r} is not a version number (PEP 440, e.g. 0.2.0)") from None
    return value



PipelineVersion = Annotated[str, StringConstraints(min_length=1, max_length=64), AfterValidator(_pep440)]


class MaterialFilter(BaseModel):
    """Which materials a run re-processes: all of the given conditions hold (an empty filter: every material)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"pipeline_version_below": "0.2.0"}, {"tags": ["metallic"], "paint_code": "LY7W"}]})

    material_ids: list[Annotated[int, Field(ge=1, le=MAX_ID)]] | None = Field(
        default=None, max_length=10000, description="only these materials")
    tags: list[Tag] = Field(default_factory=list, max_length=20, description="has every one of these tags")
    paint_code: Text | None = Field(default=None, min_length=1, max_length=64, description="exact, any case")
    manufacturer: Text | None = Field(default=None, min_length=1, max_length=200,
                                      description="a substring of the manufacturer, any case")
    q: Text | None = Field(default=None, min_length=1, max_length=200, description="text in the name or notes")
    pipeline_version_below: PipelineVersion | None = Field(
        default=None, description="the latest fitted model was made by an older pipeline (PEP 440 order); "
                                  "materials without a model match too")
    fit_error_above: float | None = Field(default=None, ge=0, le=1e6,
                                          description="the latest model's fit error is above this")

    def as_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json", exclude_defaults=True)




def fit_error(model: FittedModel | None) -> float | None:
    """The fit error a model reports (:func:`store.fitted_models.reported_fit_error`), if it reports one."""
    return None if model is None else reported_fit_error(model.parameters, model.diagnostics)


def _older(pipeline_version: str, below: str) -> bool:
    try:
        return Version(pipeline_version) < Version(below)
    except InvalidVersion:
        return pipeline_version < below


def latest_model(session: Session, *, material_id: int) -> FittedModel | None:
    return session.scalar(select(FittedModel).where(FittedModel.material_id == material_id)
                          .order_by(FittedModel.version.desc()).limit(1))


def select_materials(session: Session, *, filter: MaterialFilter | dict[str, Any]) -> list[Material]:
    """The materials matching every condition of ``filter``, oldest first."""
    spec = filter if isinstance(filter, MaterialFilter) else MaterialFilter.model_validate(filter)
    query = select(Material).order_by(Material.id)
    if spec.material_ids is not None:
        query = query.where(Material.id.in_(spec.material_ids))
    for tag in dict.fromkeys(spec.tags):
        query = query.where(exists().where(MaterialTag.material_id == Material.id, MaterialTag.tag == tag))
    if spec.paint_code:
        query = query.where(func.lower(Material.paint_code) == spec.paint_code.lower())
    if spec.manufacturer:
        query = query.where(func.lower(Material.manufacturer).contains(spec.manufacturer.lower(), autoescape=True))
    if spec.q:
        needle = spec.q.lower()
        query = query.where(or_(func.lower(Material.name).contains(needle, autoescape=True),
                                func.lower(Material.notes).contains(needle, autoescape=True)))
    materials = list(session.scalars(query))
    if spec.pipeline_version_below is None and spec.fit_error_above is None:
        return materials
    selected = []
    for material in materials:
        model = latest_model(session, material_id=material.id)
        if spec.pipeline_version_below is not None and model is not None \
                and not _older(model.pipeline_version, spec.pipeline_version_below):
            continue
        if spec.fit_error_above is not None:
            error = fit_error(model)
            if error is None or error <= spec.fit_error_above:
                continue
        selected.append(material)
    return selected
