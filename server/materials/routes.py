"""Routes of materials and fitted-model versions, under ``/api/v1/materials``."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Path, Query, Response
from pydantic import StringConstraints

from server.artifacts.schemas import ArtifactPublic
from server.deps import MAX_ID, MaterialDep, SessionDep, Writer, cached_json, json_response, requires, utc_query
from server.errors import ApiError, error_responses
from server.materials import service
from server.materials.schemas import (
    FittedModelPublic,
    MaterialCreate,
    MaterialDetail,
    MaterialPage,
    MaterialPublic,
)
from store.fitted_models import FittedModelCreate

router = APIRouter(prefix="/materials", tags=["materials"])

READ = requires("materials:read")
WRITE = requires("materials:write")
AUTH = error_responses(401, 403)
NO_NUL = r"^[^\u0000]*$"  # no NUL characters: PostgreSQL cannot compare text with them (SQLite could)


@router.post("", status_code=201, summary="Create a material", responses=error_responses(401, 403, 422), **WRITE)
def create_material(data: MaterialCreate, session: SessionDep, principal: Writer, response: Response) -> MaterialPublic:
    material = service.create_material(session, data=data, created_by=principal.user_id)
    response.headers["Location"] = f"/api/v1/materials/{material.id}"
    return MaterialPublic.from_row(material, None)


def search_filters(
    q: Annotated[str | None, Query(max_length=200, pattern=NO_NUL, description="text in the name or the notes")] = None,
    tag: Annotated[list[Annotated[str, StringConstraints(pattern=NO_NUL)]],
                   Query(max_length=20, description="has this tag (repeat for all of several)")] = [],  # noqa: B006
    paint_code: Annotated[str | None, Query(max_length=64, pattern=NO_NUL,
                                            description="paint code, exact, any case")] = None,
    manufacturer: Annotated[str | None, Query(max_length=200, pattern=NO_NUL,
                                              description="text in the manufacturer, any case")] = None,
    created_after: Annotated[dt.datetime | None, Query(description="created at or after (ISO 8601; UTC if no "
                                                                   "offset)")] = None,
    created_before: Annotated[dt.datetime | None, Query(description="created before")] = None,
    min_fit_error: Annotated[float | None, Query(ge=0, le=1e6, description="the latest model's fit error is at "
                                                                           "least this")] = None,
    max_fit_error: Annotated[float | None, Query(ge=0, le=1e6, description="the latest model's fit error is at "
                                                                           "most this")] = None,
    lobes: Annotated[int | None, Query(ge=0, le=MAX_ID, description="the latest model has this many lobes")] = None,
    min_lobes: Annotated[int | None, Query(ge=0, le=MAX_ID, description="... at least this many")] = None,
    max_lobes: Annotated[int | None, Query(ge=0, le=MAX_ID, description="... at most this many")] = None,
) -> service.MaterialSearch:
    """The filters of ``GET /materials`` and ``GET /materials/export``, as query parameters."""
    for low, high, name in ((min_fit_error, max_fit_error, "fit_error"), (min_lobes, max_lobes, "lobes")):
        if low is not None and high is not None and low > high:
            raise ApiError(422, f"min_{name} ({low}) is above max_{name} ({high}): nothing can match",
                           code="validation_error")
    return service.MaterialSearch(q=q, tags=tuple(tag), paint_code=paint_code, manufacturer=manufacturer,
                                  created_after=utc_query(created_after), created_before=utc_query(created_before),
                                  min_fit_error=min_fit_error, max_fit_error=max_fit_error, lobes=lobes,
                                  min_lobes=min_lobes, max_lobes=max_lobes)


SearchDep = Annotated[service.MaterialSearch, Depends(search_filters)]
SORT_DOC = ("the order: a key, `-` before it for descending; ties by id in the same direction; names in any case; "
            "materials without a fit error last either way")


@router.get("", summary="List and search materials", responses=error_responses(401, 403, 422),
            response_model=MaterialPage, **READ)
def list_materials(
    session: SessionDep,
    search: SearchDep,
    sort: Annotated[service.MaterialSort, Query(description=SORT_DOC)] = service.MaterialSort.created_at_desc,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
) -> Response:
    rows, total = service.search_materials(session, search=search, sort=sort, limit=limit, offset=offset)
    return json_response(MaterialPage(items=[MaterialPublic.from_row(m, v) for m, v in rows], total=total, limit=limit,
                              offset=offset))


CACHING = {304: {"description": "Not Modified: the client's copy (If-None-Match with the ETag) is current"}}
IfNoneMatch = Annotated[str | None, Header(description="an ETag of this answer: 304 if it is still current")]


@router.get("/{material_id}", summary="A material with its latest fitted model and version history",
            description="ETag: a hash of the answer; `Cache-Control: private, no-cache` (revalidate with "
                        "If-None-Match, 304 when unchanged).",
            responses={**CACHING, **error_responses(401, 403, 404)}, response_model=MaterialDetail, **READ)
def get_material(material: MaterialDep, session: SessionDep, if_none_match: IfNoneMatch = None) -> Response:
    versions = service.version_summaries(session, material_id=material.id)
    latest = (service.get_fitted_model(session, material_id=material.id, version=versions[-1].version)
              if versions else None)
    base = MaterialPublic.from_row(material, latest.version if latest else None)
    return cached_json(MaterialDetail(**base.model_dump(),
                                      latest_model=FittedModelPublic.from_row(latest) if latest else None,
                                      versions=versions,
                                      artifacts=[ArtifactPublic.from_row(a) for a in material.artifacts]),
                       if_none_match, immutable=False)


@router.get("/{material_id}/models", summary="Every fitted-model version of a material, oldest first",
            responses=error_responses(401, 403, 404), **READ)
def list_models(material: MaterialDep, session: SessionDep) -> list[FittedModelPublic]:
    return [FittedModelPublic.from_row(m) for m in service.list_fitted_models(session, material_id=material.id)]


@router.post("/{material_id}/models", status_code=201, summary="Add a fitted model as the next version",
             responses=error_responses(401, 403, 404, 409, 422), **WRITE)
def add_model(material: MaterialDep, data: FittedModelCreate, session: SessionDep, principal: Writer,
              response: Response) -> FittedModelPublic:
    row = service.add_fitted_model(session, material_id=material.id, data=data, created_by=principal.user_id)
    response.headers["Location"] = f"/api/v1/materials/{material.id}/models/{row.version}"
    return FittedModelPublic.from_row(row)


@router.get("/{material_id}/models/{version}", summary="One fitted-model version",
            description="A version never changes: a strong ETag and `Cache-Control: private, max-age=31536000, "
                        "immutable`; If-None-Match answers 304.",
            responses={**CACHING, **error_responses(401, 403, 404)}, response_model=FittedModelPublic, **READ)
def get_model(material: MaterialDep, version: Annotated[int, Path(ge=1, le=MAX_ID)],
              session: SessionDep, if_none_match: IfNoneMatch = None) -> Response:
    return cached_json(FittedModelPublic.from_row(service.get_fitted_model(session, material_id=material.id,
                                                                            version=version)),
                       if_none_match, immutable=True)
