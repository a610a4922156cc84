"""Service functions of materials and fitted models (keyword-only, the session first)."""

from __future__ import annotations

import datetime as dt
import enum
from collections.abc import Sequence
from dataclasses import dataclass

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


class MaterialSort(enum.StrEnum):
    """The orders of the materials list: a key, ``-`` for descending; the id breaks ties in the same direction."""

    created_at = "created_at"
    created_at_desc = "-created_at"
    name = "name"
    name_desc = "-name"
    fit_error = "fit_error"
    fit_error_desc = "-fit_error"


@dataclass(frozen=True, kw_only=True)
class MaterialSearch:
    """The filters of the materials list (and of its bulk export); ``None`` or empty: not filtered on.

    ``q`` matches name or notes and ``manufacturer`` the manufacturer, each a case-insensitive
    substring; each of ``tags`` must be present; ``paint_code`` is exact in any case;
    ``created_after`` is inclusive, ``created_before`` exclusive; the fit and lobe bounds are
    inclusive and read the latest fitted model (a material without one, or whose model reports
    no fit error or lobe count, matches none of them).
    """

    q: str | None = None
    tags: Sequence[str] = ()
    paint_code: str | None = None
    manufacturer: str | None = None
    created_after: dt.datetime | None = None
    created_before: dt.datetime | None = None
    min_fit_error: float | None = None
    max_fit_error: float | None = None
    lobes: int | None = None
    min_lobes: int | None = None
    max_lobes: int | None = None


def _latest_models():
    """(material id, latest version, its fit error, its lobe count) per material with a fitted model."""
    latest = (select(FittedModel.material_id, func.max(FittedModel.version).label("version"))
              .group_by(FittedModel.material_id).subquery())
    return (select(latest.c.material_id, latest.c.version.label("latest"), FittedModel.fit_error,
                   FittedModel.lobe_count)
            .join(FittedModel, (FittedModel.material_id == latest.c.material_id)
                  & (FittedModel.version == latest.c.version))
            .subquery())


def _filtered(query: Select, search: MaterialSearch, latest) -> Select:
    if search.q:
        needle = search.q.lower()
        query = query.where(or_(func.lower(Material.name).contains(needle, autoescape=True),
                                func.lower(Material.notes).contains(needle, autoescape=True)))
    for tag in dict.fromkeys(t.strip().lower() for t in search.tags):
        query = query.where(exists().where(MaterialTag.material_id == Material.id, MaterialTag.tag == tag))
    if search.paint_code:
        query = query.where(func.lower(Material.paint_code) == search.paint_code.lower())
    if search.manufacturer:
        query = query.where(func.lower(Material.manufacturer).contains(search.manufacturer.lower(), autoescape=True))
    if search.created_after is not None:
        query = query.where(Material.created_at >= search.created_after)
    if search.created_before is not None:
        query = query.where(Material.created_at < search.created_before)
    bounds = ((latest.c.fit_error, search.min_fit_error, search.max_fit_error),
              (latest.c.lobe_count, search.min_lobes, search.max_lobes),
              (latest.c.lobe_count, search.lobes, search.lobes))
    for column, low, high in bounds:
        if low is not None:
            query = query.where(column >= low)
        if high is not None:
            query = query.where(column <= high)
    return query


def _order(session: Session, sort: MaterialSort, latest) -> list:
    """ORDER BY of ``sort``: materials without a fit error last in both directions of ``fit_error``;
    names by lower case, byte order (PostgreSQL's locale collation would ignore punctuation and
    order differently from SQLite)."""
    key = sort.value.removeprefix("-")
    descending = sort.value.startswith("-")
    column = {"created_at": Material.created_at, "fit_error": latest.c.fit_error,
              "name": func.lower(Material.name)}[key]
    if key == "name" and session.get_bind().dialect.name == "postgresql":
        column = column.collate("C")
    direction = (lambda c: c.desc()) if descending else (lambda c: c.asc())
    nulls_last = [latest.c.fit_error.is_(None)] if key == "fit_error" else []
    return [*nulls_last, direction(column), direction(Material.id)]


def _joined(latest, *columns) -> Select:
    return select(*columns).select_from(Material).outerjoin(latest, latest.c.material_id == Material.id)


def search_materials(session: Session, *, search: MaterialSearch = MaterialSearch(),
                     sort: MaterialSort = MaterialSort.created_at_desc, limit: int = 50,
                     offset: int = 0) -> tuple[list[tuple[Material, int | None]], int]:
    """One page of the materials matching every filter of ``search``, in the order ``sort``, each with
    its latest model version; and how many match in all."""
    latest = _latest_models()
    total = session.scalar(_filtered(_joined(latest, func.count(Material.id)), search, latest)) or 0
    query = (_filtered(_joined(latest, Material, latest.c.latest), search, latest)
             .order_by(*_order(session, sort, latest)).limit(limit).offset(offset))
    rows = [(material, version) for material, version in session.execute(query).all()]
    return rows, total


def list_fitted_models(session: Session, *, material_id: int, limit: int = 50,
                       offset: int = 0) -> tuple[list[FittedModel], int]:
    """A page of a material's fitted-model versions, oldest first, and how many it has."""
    where = FittedModel.material_id == material_id
    total = session.scalar(select(func.count(FittedModel.id)).where(where)) or 0
    rows = session.scalars(select(FittedModel).where(where).order_by(FittedModel.version).limit(limit).offset(offset))
    return list(rows), total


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


