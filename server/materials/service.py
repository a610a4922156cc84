"""Service functions of materials and fitted models (keyword-only, the session first)."""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence

from sqlalchemy import Select, exists, func, or_, select
from sqlalchemy.orm import Session

from server.errors import ApiError
from server.materials.schemas import FittedModelSummary, MaterialCreate
from store.fitted_models import add_fitted_model, canonical_sha256, latest_version
from store.models import FittedModel, Material, MaterialTag

__all__ = ["add_fitted_model", "canonical_sha256", "latest_version"]  # the store's, used through this module too


def create_material(session: Session, *, data: MaterialCreate, created_by: int | None) -> Material:
    material = Material(name=data.name, paint_code=data.paint_code, manufacturer=data.manufacturer,
                        notes=data.notes, created_by=created_by,
                        tags=[MaterialTag(tag=tag) for tag in dict.fromkeys(data.tags)])
    session.add(material)
    session.commit()
    return material


def _latest_versions():
    return (select(FittedModel.material_id, func.max(FittedModel.version).label("latest"))
            .group_by(FittedModel.material_id).subquery())


def _filtered(query: Select, *, q: str | None, tags: Sequence[str], paint_code: str | None,
              manufacturer: str | None, created_after: dt.datetime | None,
              created_before: dt.datetime | None) -> Select:
    if q:
        needle = q.lower()
        query = query.where(or_(func.lower(Material.name).contains(needle, autoescape=True),
                                func.lower(Material.notes).contains(needle, autoescape=True)))
    for tag in dict.fromkeys(t.strip().lower() for t in tags):
        query = query.where(exists().where(MaterialTag.material_id == Material.id, MaterialTag.tag == tag))
    if paint_code:
        query = query.where(func.lower(Material.paint_code) == paint_code.lower())
    if manufacturer:
        query = query.where(func.lower(Material.manufacturer) == manufacturer.lower())
    if created_after is not None:
        query = query.where(Material.created_at >= created_after)
    if created_before is not None:
        query = query.where(Material.created_at < created_before)
    return query


def search_materials(session: Session, *, q: str | None = None, tags: Sequence[str] = (),
                     paint_code: str | None = None, manufacturer: str | None = None,
                     created_after: dt.datetime | None = None, created_before: dt.datetime | None = None,
                     limit: int = 50, offset: int = 0) -> tuple[list[tuple[Material, int | None]], int]:
    """Materials matching every filter, newest first, with their latest model version; and the total count.

    ``q`` matches name or notes (case-insensitive substring); each of ``tags`` must be present;
    ``created_after`` is inclusive, ``created_before`` exclusive.
    """
    filters = dict(q=q, tags=tags, paint_code=paint_code, manufacturer=manufacturer, created_after=created_after,
                   created_before=created_before)
    total = session.scalar(_filtered(select(func.count(Material.id)), **filters)) or 0
    latest = _latest_versions()
    query = (_filtered(select(Material, latest.c.latest), **filters)
             .outerjoin(latest, latest.c.material_id == Material.id)
             .order_by(Material.created_at.desc(), Material.id.desc()).limit(limit).offset(offset))
    rows = [(material, version) for material, version in session.execute(query).all()]
    return rows, total


def list_fitted_models(session: Session, *, material_id: int) -> list[FittedModel]:
    return list(session.scalars(select(FittedModel).where(FittedModel.material_id == material_id)
                                .order_by(FittedModel.version)))


def version_summaries(session: Session, *, material_id: int) -> list[FittedModelSummary]:
    """Every version of a material's fitted model, oldest first, without their parameters (the
    material page lists versions on every read; a version's parameters are most of the ~19 kB that
    bench/api.py's material GET answers)."""
    columns = (FittedModel.version, FittedModel.pipeline_version, FittedModel.parameters_sha256,
               FittedModel.inputs_sha256, FittedModel.created_at)
    rows = session.execute(select(*columns).where(FittedModel.material_id == material_id)
                           .order_by(FittedModel.version))
    return [FittedModelSummary(version=r.version, pipeline_version=r.pipeline_version,
                               parameters_sha256=r.parameters_sha256, inputs_sha256=r.inputs_sha256,
                               created_at=r.created_at) for r in rows]


def get_fitted_model(session: Session, *, material_id: int, version: int) -> FittedModel:
    row = session.scalar(select(FittedModel).where(FittedModel.material_id == material_id,
                                                   FittedModel.version == version))
    if row is None:
        raise ApiError(404, f"material {material_id} has no fitted-model version {version}")
    return row


