"""Service functions of artifacts: the record is written only after its blob is committed."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.artifacts.schemas import ArtifactKind
from server.errors import ApiError
from store.blobs import StoredBlob
from store.models import Artifact, FittedModel, Material


def resolve_model(session: Session, *, material: Material, model_version: int | None) -> FittedModel | None:
    if model_version is None:
        return None
    row = session.scalar(select(FittedModel).where(FittedModel.material_id == material.id,
                                                   FittedModel.version == model_version))
    if row is None:
        raise ApiError(404, f"material {material.id} has no fitted-model version {model_version}")
    return row


def create_artifact(session: Session, *, material_id: int, fitted_model_id: int | None, kind: ArtifactKind,
                    blob: StoredBlob, media_type: str, filename: str, created_by: int | None) -> Artifact:
    row = Artifact(material_id=material_id, fitted_model_id=fitted_model_id, kind=kind.value, sha256=blob.sha256,
                   size_bytes=blob.size_bytes, media_type=media_type, filename=filename, created_by=created_by)
    session.add(row)
    session.commit()
    session.refresh(row, ["fitted_model"])
    return row


def list_artifacts(session: Session, *, material_id: int, limit: int = 50,
                   offset: int = 0) -> tuple[list[Artifact], int]:
    """A page of a material's artifacts, by id, and how many it has."""
    where = Artifact.material_id == material_id
    total = session.scalar(select(func.count(Artifact.id)).where(where)) or 0
    rows = session.scalars(select(Artifact).where(where).order_by(Artifact.id).limit(limit).offset(offset))
    return list(rows), total


def get_artifact(session: Session, *, artifact_id: int) -> Artifact:
    row = session.get(Artifact, artifact_id)
    if row is None:
        raise ApiError(404, f"no artifact with id {artifact_id}")
    return row
