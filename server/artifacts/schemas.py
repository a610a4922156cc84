"""Artifact bodies and the registry of artifact kinds."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field, JsonValue

from server.pages import Page
from store.enums import ArtifactKind
from store.models import Artifact


class ArtifactPublic(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 3, "material_id": 7, "model_version": 2, "kind": "fit-json",
        "sha256": "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08", "size_bytes": 2048,
        "media_type": "application/json", "filename": "fit.json", "created_at": "2025-12-13T10:00:00Z",
        "download_url": "/api/v1/artifacts/3/content", "metadata": None}]})

    id: int
    material_id: int
    model_version: int | None = Field(description="the fitted-model version it belongs to, if any")
    kind: ArtifactKind
    sha256: str = Field(description="SHA-256 of the content; also the download's ETag")
    size_bytes: int
    media_type: str
    filename: str
    created_at: dt.datetime
    download_url: str
    metadata: dict[str, JsonValue] | None = Field(
        default=None, description="what its producer says about it: for the pipeline's compressed flake BTF its size "
                                  "and the error budget it met, for a preview render its scene, environment and "
                                  "samples per pixel (docs/workers.md)")

    @classmethod
    def from_row(cls, row: Artifact) -> ArtifactPublic:
        return cls(id=row.id, material_id=row.material_id,
                   model_version=row.fitted_model.version if row.fitted_model is not None else None,
                   kind=ArtifactKind(row.kind), sha256=row.sha256, size_bytes=row.size_bytes,
                   media_type=row.media_type, filename=row.filename, created_at=row.created_at,
                   download_url=f"/api/v1/artifacts/{row.id}/content", metadata=row.metadata_)


class ArtifactPage(Page[ArtifactPublic]):
    """A material's artifacts, by id."""
