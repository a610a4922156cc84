"""The database tables: materials and their tags, fitted-model versions, artifacts, users and API keys.

A re-fit is a new :class:`FittedModel` row with the next version number; rows are never
updated in place. Artifacts point at immutable blobs by content hash (:mod:`server.blobs`).
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, BigInteger, ForeignKey, Index, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from server.db import Base, UTCDateTime, utcnow

JsonObject = dict[str, Any]


class Material(Base):
    """A paint sample: what was measured. Its fitted models and artifacts hang off it."""

    __tablename__ = "materials"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), index=True)
    paint_code: Mapped[str | None] = mapped_column(String(64), index=True)
    manufacturer: Mapped[str | None] = mapped_column(String(200))
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))

    tags: Mapped[list[MaterialTag]] = relationship(back_populates="material", cascade="all, delete-orphan",
                                                   order_by="MaterialTag.tag", lazy="selectin")
    fitted_models: Mapped[list[FittedModel]] = relationship(back_populates="material", cascade="all, delete-orphan",
                                                            order_by="FittedModel.version")
    artifacts: Mapped[list[Artifact]] = relationship(back_populates="material", cascade="all, delete-orphan",
                                                     order_by="Artifact.id")

    @property
    def tag_names(self) -> list[str]:
        return [t.tag for t in self.tags]


class MaterialTag(Base):
    """One tag of a material (a table, not a JSON list, so tag filters are indexed on every backend)."""

    __tablename__ = "material_tags"

    material_id: Mapped[int] = mapped_column(ForeignKey("materials.id", ondelete="CASCADE"), primary_key=True)
    tag: Mapped[str] = mapped_column(String(64), primary_key=True)

    material: Mapped[Material] = relationship(back_populates="tags")

    __table_args__ = (Index("ix_material_tags_tag", "tag"),)


class FittedModel(Base):
    """One version of a material's fitted car-paint model. Versions count 1, 2, ... per material."""

    __tablename__ = "fitted_models"

    id: Mapped[int] = mapped_column(primary_key=True)
    material_id: Mapped[int] = mapped_column(ForeignKey("materials.id", ondelete="CASCADE"), index=True)
    version: Mapped[int]
    parameters: Mapped[JsonObject] = mapped_column(JSON)
    diagnostics: Mapped[JsonObject] = mapped_column(JSON, default=dict)
    pipeline_version: Mapped[str] = mapped_column(String(64), index=True)
    provenance: Mapped[JsonObject] = mapped_column(JSON, default=dict)
    parameters_sha256: Mapped[str] = mapped_column(String(64))
    inputs_sha256: Mapped[str] = mapped_column(String(64), index=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))

    material: Mapped[Material] = relationship(back_populates="fitted_models")

    __table_args__ = (UniqueConstraint("material_id", "version"),)


class Artifact(Base):
    """A file belonging to a material (or to one of its model versions), stored by content hash."""

    __tablename__ = "artifacts"

    id: Mapped[int] = mapped_column(primary_key=True)
    material_id: Mapped[int] = mapped_column(ForeignKey("materials.id", ondelete="CASCADE"), index=True)
    fitted_model_id: Mapped[int | None] = mapped_column(ForeignKey("fitted_models.id", ondelete="SET NULL"))
    kind: Mapped[str] = mapped_column(String(32))
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    media_type: Mapped[str] = mapped_column(String(127))
    filename: Mapped[str] = mapped_column(String(255))
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))

    material: Mapped[Material] = relationship(back_populates="artifacts")
    fitted_model: Mapped[FittedModel | None] = relationship()


class User(Base):
    """A person or a service account. ``role`` decides the scopes (:data:`server.auth.ROLE_SCOPES`)."""

    __tablename__ = "users"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    role: Mapped[str] = mapped_column(String(32))
    password_hash: Mapped[str | None] = mapped_column(String(255))
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    disabled: Mapped[bool] = mapped_column(default=False)

    api_keys: Mapped[list[ApiKey]] = relationship(back_populates="owner", cascade="all, delete-orphan")


class ApiKey(Base):
    """A hashed API key ``pl_<prefix>_<secret>``: looked up by prefix, the secret checked against its hash."""

    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(primary_key=True)
    prefix: Mapped[str] = mapped_column(String(16), unique=True)
    secret_sha256: Mapped[str] = mapped_column(String(64))
    name: Mapped[str] = mapped_column(String(100))
    scopes: Mapped[list[str]] = mapped_column(JSON)
    owner_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    expires_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)

    owner: Mapped[User] = relationship(back_populates="api_keys", lazy="joined")
