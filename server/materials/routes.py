"""Routes of materials and fitted-model versions, under ``/api/v1/materials``."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.responses import StreamingResponse
from pydantic import StringConstraints

from server import __version__
from server.artifacts.schemas import ArtifactPublic
from server.deps import (
    MAX_ID,
    BlobsDep,
    Limit,
    MaterialDep,
    Offset,
    SessionDep,
    Writer,
    cached_json,
    etag_matches,
    json_response,
    requires,
    utc_query,
)
from server.errors import ApiError, error_responses
from server.materials import export, service
from server.materials.schemas import (
    FittedModelPage,
    FittedModelPublic,
    MaterialCreate,
    MaterialDetail,
    MaterialListItem,
    MaterialPage,
    MaterialPublic,
)
from server.materials.swatch import latest_swatches
from store.fitted_models import FittedModelCreate
from store.models import Material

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
    limit: Limit = 50,
    offset: Offset = 0,
) -> Response:
    rows, total = service.search_materials(session, search=search, sort=sort, limit=limit, offset=offset)
    swatches = latest_swatches(session, material_ids=[m.id for m, v in rows if v is not None])
    return json_response(MaterialPage(items=[MaterialListItem.listed(m, v, swatches.get(m.id)) for m, v in rows],
                                      total=total, limit=limit, offset=offset))


ZIP = {200: {"content": {"application/zip": {"schema": {"type": "string", "format": "binary"}}},
             "description": "a zip archive, streamed"}}


def _attachment(name: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{name}"'}


@router.get("/export", summary="Export the materials of a search as one zip archive",
            description=f"The filters and `sort` of `GET /materials`; one folder per material, as "
                        f"`GET /materials/{{id}}/export` makes it (its latest version), with `index.json` and a "
                        f"README at the root. At most {export.MAX_BULK_EXPORT} materials: a search matching more "
                        f"is a 422 naming the limit.",
            response_class=StreamingResponse, responses={**ZIP, **error_responses(401, 403, 422)}, **READ)
def export_materials(request: Request, session: SessionDep, blobs: BlobsDep, search: SearchDep,
                     sort: Annotated[service.MaterialSort, Query(description=SORT_DOC)] =
                     service.MaterialSort.created_at_desc) -> StreamingResponse:
    rows, total = service.search_materials(session, search=search, sort=sort, limit=export.MAX_BULK_EXPORT)
    if total > export.MAX_BULK_EXPORT:
        raise ApiError(422, f"the search matches {total} materials; one export holds at most "
                            f"{export.MAX_BULK_EXPORT}: narrow the filters", code="export_too_large")
    chosen = [(material.id, version) for material, version in rows]
    sessions = request.app.state.sessions

    def folders() -> Iterator[export.MaterialFolder]:
        with sessions() as own:  # the request's session closes before the body streams
            for material_id, version in chosen:
                material = own.get(Material, material_id)
                if material is not None:  # deleted since the search: left out
                    model = export.find_model(own, material_id=material_id, version=version)
                    yield export.material_folder(own, blobs, material=material, model=model,
                                                 software_version=__version__)
                own.expunge_all()

    index = [{"material_id": m.id, "name": m.name, "version": v,
              "folder": f"material-{m.id}" + (f"-v{v}" if v is not None else "")} for m, v in rows]
    top = {"README.txt": export.bulk_readme(count=len(rows), software_version=__version__,
                                            query=request.url.query),
           "index.json": export.bulk_index(index)}
    return StreamingResponse(export.stream_zip(folders(), blobs, top=top), media_type="application/zip",
                             headers=_attachment("materials-export.zip"))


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
            responses=error_responses(401, 403, 404, 422), **READ)
def list_models(material: MaterialDep, session: SessionDep, limit: Limit = 50, offset: Offset = 0) -> FittedModelPage:
    rows, total = service.list_fitted_models(session, material_id=material.id, limit=limit, offset=offset)
    return FittedModelPage(items=[FittedModelPublic.from_row(m) for m in rows], total=total, limit=limit,
                           offset=offset)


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


@router.get("/{material_id}/export", summary="Export a material as one self-describing zip archive",
            description="A folder `material-<id>-v<version>/` with README.txt, material.json, FIT.json and "
                        "FIT.schema.json, colour_table.csv, flake-btf.tar (when stored) and provenance.json "
                        "(docs/api.md, Export). `version`: that fitted-model version (default: the latest). "
                        "The archive depends only on what is stored: a strong ETag, `Cache-Control: private, "
                        "no-cache`; If-None-Match answers 304.",
            response_class=StreamingResponse,
            responses={**ZIP, **CACHING, **error_responses(401, 403, 404)}, **READ)
def export_material(material: MaterialDep, session: SessionDep, blobs: BlobsDep,
                    version: Annotated[int | None, Query(ge=1, le=MAX_ID, description="the fitted-model version "
                                                                                      "(default: the latest)")]
                    = None, if_none_match: IfNoneMatch = None) -> Response:
    model = export.find_model(session, material_id=material.id,
                              version=service.latest_version(session, material_id=material.id)
                              if version is None else version)
    if version is not None and model is None:
        raise ApiError(404, f"material {material.id} has no fitted-model version {version}")
    folder = export.material_folder(session, blobs, material=material, model=model, software_version=__version__)
    headers = {"ETag": export.etag(folder), "Cache-Control": "private, no-cache",
               **_attachment(f"{folder.folder}.zip")}
    if if_none_match is not None and etag_matches(if_none_match, headers["ETag"]):
        return Response(status_code=304, headers={k: v for k, v in headers.items() if k != "Content-Disposition"})
    return StreamingResponse(export.stream_zip([folder], blobs), media_type="application/zip", headers=headers)
