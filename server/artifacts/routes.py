"""Routes of artifacts: upload (streamed into the blob store), metadata, download with ETag / If-None-Match."""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import APIRouter, Header, Path, Query, Request, Response
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from server.artifacts import service
from server.artifacts.schemas import ArtifactKind, ArtifactPage, ArtifactPublic
from server.deps import (
    MAX_ID,
    BlobsDep,
    Limit,
    MaterialDep,
    Offset,
    SessionDep,
    SettingsDep,
    Writer,
    etag_matches,
    requires,
)
from server.errors import ApiError, error_responses

router = APIRouter(tags=["artifacts"])

READ = requires("materials:read")
WRITE = requires("materials:write")

MEDIA_TYPE_RE = re.compile(r"^[a-z0-9][a-z0-9!#$&^_.+-]*/[a-z0-9][a-z0-9!#$&^_.+-]*$")
FILENAME_RE = re.compile(r"^[^/\\\x00-\x1f]{1,255}$")
UPLOAD_BODY = {"requestBody": {"required": True, "description": "the artifact's bytes, streamed",
                               "content": {"application/octet-stream": {"schema": {"type": "string",
                                                                                   "format": "binary"}}}}}


def _media_type(content_type: str | None) -> str:
    value = (content_type or "application/octet-stream").split(";")[0].strip().lower()
    if value.startswith("multipart/"):
        raise ApiError(415, "send the file's bytes as the request body, not multipart form data, with the file's "
                            "own Content-Type (e.g. application/octet-stream)")
    if len(value) > 127 or not MEDIA_TYPE_RE.match(value):
        raise ApiError(415, f"Content-Type {content_type!r} is not a single media type; send the file's bytes as the "
                            f"body with e.g. Content-Type: application/octet-stream")
    return value


@router.post("/materials/{material_id}/artifacts", status_code=201, summary="Upload an artifact of a material",
             description="The request body is the file itself (not multipart). It is streamed to the blob store, "
                         "hashed, and recorded only once complete. Send `X-Content-SHA256` to have it checked.",
             responses=error_responses(401, 403, 404, 411, 413, 415, 422, 507),
             dependencies=WRITE["dependencies"], openapi_extra={**WRITE["openapi_extra"], **UPLOAD_BODY})
async def upload_artifact(
    request: Request,
    material: MaterialDep,
    session: SessionDep,
    blobs: BlobsDep,
    settings: SettingsDep,
    principal: Writer,
    response: Response,
    kind: Annotated[ArtifactKind, Query(description="what the file is")],
    filename: Annotated[str | None, Query(max_length=255, description="name for downloads")] = None,
    model_version: Annotated[int | None, Query(ge=1, le=MAX_ID, description="its fitted-model version")] = None,
    content_type: Annotated[str | None, Header()] = None,
    content_length: Annotated[int | None, Header(ge=0)] = None,
    x_content_sha256: Annotated[str | None, Header(pattern=r"^[0-9a-f]{64}$",
                                                   description="expected SHA-256 of the body")] = None,
) -> ArtifactPublic:
    media_type = _media_type(content_type)
    if filename is not None and not FILENAME_RE.match(filename):
        raise ApiError(422, "filename must be 1 to 255 characters without slashes or control characters",
                       code="validation_error")
    if content_length is not None and content_length > settings.max_upload_bytes:
        raise ApiError(413, f"the upload is {content_length} bytes; the limit is {settings.max_upload_bytes}")
    model = await run_in_threadpool(service.resolve_model, session, material=material, model_version=model_version)
    blob = await blobs.put_async(request.stream(), expected_sha256=x_content_sha256,
                                 max_bytes=settings.max_upload_bytes)
    row = await run_in_threadpool(
        service.create_artifact, session, material_id=material.id, fitted_model_id=model.id if model else None,
        kind=kind, blob=blob, media_type=media_type, filename=filename or f"{kind.value}-{blob.sha256[:12]}",
        created_by=principal.user_id)
    response.headers["Location"] = f"/api/v1/artifacts/{row.id}"
    return ArtifactPublic.from_row(row)


@router.get("/materials/{material_id}/artifacts", summary="The artifacts of a material",
            responses=error_responses(401, 403, 404, 422), **READ)
def list_artifacts(material: MaterialDep, session: SessionDep, limit: Limit = 50, offset: Offset = 0) -> ArtifactPage:
    rows, total = service.list_artifacts(session, material_id=material.id, limit=limit, offset=offset)
    return ArtifactPage(items=[ArtifactPublic.from_row(a) for a in rows], total=total, limit=limit, offset=offset)


ArtifactId = Annotated[int, Path(ge=1, le=MAX_ID, description="artifact id")]


@router.get("/artifacts/{artifact_id}", summary="An artifact's metadata", responses=error_responses(401, 403, 404),
            **READ)
def get_artifact(artifact_id: ArtifactId, session: SessionDep) -> ArtifactPublic:
    return ArtifactPublic.from_row(service.get_artifact(session, artifact_id=artifact_id))


@router.get("/artifacts/{artifact_id}/content", summary="Download an artifact",
            description="ETag is the quoted SHA-256 of the content; If-None-Match with it answers 304.",
            response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {"schema": {"type": "string",
                                                                                  "format": "binary"}}},
                             "description": "the artifact's bytes"},
                       304: {"description": "Not Modified: the client's copy (If-None-Match) is current"},
                       **error_responses(401, 403, 404)},
            **READ)
def download_artifact(artifact_id: ArtifactId, session: SessionDep, blobs: BlobsDep,
                      if_none_match: Annotated[str | None, Header()] = None) -> Response:
    row = service.get_artifact(session, artifact_id=artifact_id)
    etag = f'"{row.sha256}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=86400"}
    if if_none_match is not None and etag_matches(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    path = blobs.path_for(row.sha256)
    if not path.is_file():
        raise ApiError(503, f"the content of artifact {row.id} (sha256 {row.sha256}) is missing from the blob store",
                       code="storage_unavailable")
    return FileResponse(path, media_type=row.media_type, filename=row.filename, headers=headers)
