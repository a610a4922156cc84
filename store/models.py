"""The database tables: materials and their tags, fitted-model versions, artifacts, users and API keys;
rigs, calibrations, measurements, jobs, live events, schedules and variants.

A re-fit is a new :class:`FittedModel` row with the next version number; rows are never
updated in place. Artifacts point at immutable blobs by content hash (:mod:`store.blobs`).
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, BigInteger, Float, ForeignKey, Index, String, Text, UniqueConstraint, text
from sqlalchemy import Integer as sa_Integer
from sqlalchemy.orm import Mapped, mapped_column, relationship

from store.db import Base, UTCDateTime, utcnow
from store.enums import CalibrationRunState, JobState, MeasurementState, ScheduleRunState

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
    # Read from parameters and diagnostics when stored (store.fitted_models), for sorting and filtering:
    fit_error: Mapped[float | None] = mapped_column(Float)
    lobe_count: Mapped[int | None]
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
    # what its producer says about it (a compressed flake BTF: its size and the budget it met; a preview: its
    # scene and environment); ``metadata_`` because declarative classes reserve ``metadata``
    metadata_: Mapped[JsonObject | None] = mapped_column("metadata", JSON)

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


# ------------------------------------------------------------------ the lab: rigs, measurements, jobs


class Rig(Base):
    """A dome, reached through its rig daemon (``paintlab rig daemon``, JSON lines over TCP)."""

    __tablename__ = "rigs"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    daemon_host: Mapped[str] = mapped_column(String(255))
    daemon_port: Mapped[int]
    simulated: Mapped[bool] = mapped_column(default=False)
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)

    calibrations: Mapped[list[Calibration]] = relationship(back_populates="rig", cascade="all, delete-orphan",
                                                           order_by="Calibration.id")


class Calibration(Base):
    """One version of a rig's geometric or radiometric calibration, in force from ``valid_from``.

    The one in force at a date is the latest ``valid_from`` not after it. The calibration
    file itself (geometry.json or response.json) is a blob; ``summary`` holds its
    headline figures (reprojection error, flagged cameras, response fit error).
    """

    __tablename__ = "calibrations"

    id: Mapped[int] = mapped_column(primary_key=True)
    rig_id: Mapped[int] = mapped_column(ForeignKey("rigs.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(16))  # geometric | radiometric
    version: Mapped[int]
    valid_from: Mapped[dt.datetime] = mapped_column(UTCDateTime, index=True)
    sha256: Mapped[str] = mapped_column(String(64))
    summary: Mapped[JsonObject] = mapped_column(JSON, default=dict)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)

    rig: Mapped[Rig] = relationship(back_populates="calibrations")

    __table_args__ = (UniqueConstraint("rig_id", "kind", "version"),)


class CalibrationRun(Base):
    """A calibration of a rig under way outside the pipeline, as the client computing it reports it (the demo
    renders and fits its calibration in processes of its own): its stage and progress, until the kinds it
    announced are uploaded (``calibrations`` then maps each kind to its version's id), it fails, or nothing was
    heard from it before ``expires_at`` (``updated_at`` + ``timeout_s``)."""

    __tablename__ = "calibration_runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    rig_id: Mapped[int] = mapped_column(ForeignKey("rigs.id", ondelete="CASCADE"), index=True)
    kinds: Mapped[list[str]] = mapped_column(JSON, default=list)  # the kinds it will upload
    state: Mapped[str] = mapped_column(String(16), default=CalibrationRunState.running, index=True)
    stage: Mapped[str] = mapped_column(String(200), default="")
    progress: Mapped[float] = mapped_column(default=0.0)
    message: Mapped[str | None] = mapped_column(Text)
    calibrations: Mapped[JsonObject] = mapped_column(JSON, default=dict)  # kind -> calibration id, as uploaded
    operator_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    timeout_s: Mapped[int] = mapped_column(default=600)
    started_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    expires_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)

    # one running per rig, even when two clients announce at once (a partial unique index)
    __table_args__ = (Index("uq_calibration_runs_running_rig_id", "rig_id", unique=True,
                            sqlite_where=text("state = 'running'"), postgresql_where=text("state = 'running'")),)


class Measurement(Base):
    """One capture of a sample on a rig and its processing into a fitted model.

    ``state``: pending -> capturing (paused) -> processing -> completed, or failed / aborted.
    """

    __tablename__ = "measurements"

    id: Mapped[int] = mapped_column(primary_key=True)
    material_id: Mapped[int] = mapped_column(ForeignKey("materials.id", ondelete="CASCADE"), index=True)
    rig_id: Mapped[int | None] = mapped_column(ForeignKey("rigs.id", ondelete="SET NULL"), index=True)
    plan: Mapped[JsonObject] = mapped_column(JSON, default=dict)  # {"name": "measurement", "lights": [...]}
    state: Mapped[str] = mapped_column(String(16), default=MeasurementState.pending, index=True)
    progress: Mapped[float] = mapped_column(default=0.0)
    operator_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    capture_path: Mapped[str | None] = mapped_column(String(1000))
    manifest: Mapped[JsonObject] = mapped_column(JSON, default=dict)
    error: Mapped[str | None] = mapped_column(Text)
    fitted_model_id: Mapped[int | None] = mapped_column(ForeignKey("fitted_models.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)
    started_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    captured_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)

    material: Mapped[Material] = relationship()
    rig: Mapped[Rig | None] = relationship()


class Job(Base):
    """One unit of queued work: a pipeline stage for a measurement or a material.

    ``key`` is the hash of the kind and its inputs: enqueueing the same work again finds
    the existing row, so a retried or duplicated job never makes a second record.
    ``state``: queued -> running -> succeeded | failed | cancelled.
    """

    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(primary_key=True)
    key: Mapped[str] = mapped_column(String(64), unique=True)
    kind: Mapped[str] = mapped_column(String(32), index=True)
    state: Mapped[str] = mapped_column(String(16), default=JobState.queued, index=True)
    progress: Mapped[float] = mapped_column(default=0.0)
    attempts: Mapped[int] = mapped_column(default=0)
    max_attempts: Mapped[int] = mapped_column(default=3)
    timeout_s: Mapped[int] = mapped_column(default=3600)
    payload: Mapped[JsonObject] = mapped_column(JSON, default=dict)
    result: Mapped[JsonObject | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    log: Mapped[str] = mapped_column(Text, default="")
    worker: Mapped[str | None] = mapped_column(String(255))
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), index=True)
    measurement_id: Mapped[int | None] = mapped_column(ForeignKey("measurements.id", ondelete="CASCADE"),
                                                       index=True)
    material_id: Mapped[int | None] = mapped_column(ForeignKey("materials.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)
    started_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)


class Event(Base):
    """A live event (rig state, job progress, measurement state) on a channel, kept for SSE replay.

    The id is the SSE event id: a client reconnecting with Last-Event-ID gets every later
    event of its channels. Channels: ``rig:<id>``, ``measurement:<id>``, ``jobs``.
    """

    __tablename__ = "events"

    id: Mapped[int] = mapped_column(BigInteger().with_variant(sa_Integer(), "sqlite"), primary_key=True)
    channel: Mapped[str] = mapped_column(String(64))
    type: Mapped[str] = mapped_column(String(32))
    data: Mapped[JsonObject] = mapped_column(JSON, default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)

    __table_args__ = (Index("ix_events_channel_id", "channel", "id"),)


class Schedule(Base):
    """Scheduled batch reprocessing: at each time of ``cron`` re-run ``stage`` for every
    material that ``filter`` selects (for example ``{"pipeline_version_below": "2"}``)."""

    __tablename__ = "schedules"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    cron: Mapped[str] = mapped_column(String(100))
    stage: Mapped[str] = mapped_column(String(32))
    filter: Mapped[JsonObject] = mapped_column(JSON, default=dict)
    enabled: Mapped[bool] = mapped_column(default=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    last_run_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    next_run_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)


class ScheduleRun(Base):
    """One run of a schedule (or of ``paintlab reprocess`` once): what it re-ran and what changed."""

    __tablename__ = "schedule_runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    schedule_id: Mapped[int | None] = mapped_column(ForeignKey("schedules.id", ondelete="SET NULL"), index=True)
    stage: Mapped[str] = mapped_column(String(32))
    filter: Mapped[JsonObject] = mapped_column(JSON, default=dict)
    state: Mapped[str] = mapped_column(String(16), default=ScheduleRunState.running)
    report: Mapped[JsonObject] = mapped_column(JSON, default=dict)  # per material: version and error before/after
    started_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)


class Variant(Base):
    """A designer's edit of a fitted model: an edited colour table, or one paint's flakes under another's colours."""

    __tablename__ = "variants"

    id: Mapped[int] = mapped_column(primary_key=True)
    material_id: Mapped[int] = mapped_column(ForeignKey("materials.id", ondelete="CASCADE"), index=True)
    fitted_model_id: Mapped[int] = mapped_column(ForeignKey("fitted_models.id", ondelete="CASCADE"))
    flakes_from_id: Mapped[int | None] = mapped_column(ForeignKey("fitted_models.id", ondelete="SET NULL"))
    name: Mapped[str] = mapped_column(String(200))
    edit: Mapped[JsonObject] = mapped_column(JSON, default=dict)  # the edit itself (hue shift, colour table)
    # What the edit makes, computed once when it is saved: the edited colour table, entries brought into gamut,
    # Delta E 2000 at the aspecular angles (server.variants.schemas.VariantResult); null: the colours as fitted.
    result: Mapped[JsonObject | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
