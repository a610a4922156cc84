"""Request and response bodies of materials and fitted models (Base / Create / Public per resource)."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field

from server.artifacts.schemas import ArtifactPublic
from server.pages import Page
from store.fitted_models import FittedModelBase, ProvenanceCreate
from store.models import FittedModel, Material
from store.types import Sha256, Tag, Text


class MaterialBase(BaseModel):
    name: Text = Field(min_length=1, max_length=200, description="what the sample is called in the lab")
    paint_code: Text | None = Field(default=None, max_length=64, description="the manufacturer's paint code")
    manufacturer: Text | None = Field(default=None, max_length=200)
    tags: list[Tag] = Field(default_factory=list, max_length=50, description="lower-case labels for filtering")
    notes: Text = Field(default="", max_length=20000)


class MaterialCreate(MaterialBase):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "name": "Silver metallic, panel 3", "paint_code": "LY7W", "manufacturer": "Reflex Coatings",
        "tags": ["metallic", "silver"], "notes": "fine aluminium flakes, 2K clear coat"}]})


class MaterialPublic(MaterialBase):
    model_config = ConfigDict(json_schema_serialization_defaults_required=True, json_schema_extra={"examples": [{
        "id": 7, "name": "Silver metallic, panel 3", "paint_code": "LY7W", "manufacturer": "Reflex Coatings",
        "tags": ["metallic", "silver"], "notes": "fine aluminium flakes, 2K clear coat",
        "created_at": "2025-12-13T10:00:00Z", "latest_version": 2}]})

    id: int
    created_at: dt.datetime
    latest_version: int | None = Field(description="the newest fitted-model version, null before the first fit")

    @classmethod
    def from_row(cls, material: Material, latest_version: int | None) -> MaterialPublic:
        return cls(id=material.id, name=material.name, paint_code=material.paint_code,
                   manufacturer=material.manufacturer, tags=material.tag_names, notes=material.notes,
                   created_at=material.created_at, latest_version=latest_version)


class Provenance(ProvenanceCreate):
    parameters_sha256: Sha256 = Field(description="SHA-256 of the parameters as canonical JSON (server-computed)")
    inputs_sha256: Sha256 = Field(description="SHA-256 of the sorted (role, sha256) inputs (server-computed)")


class SwatchColour(BaseModel):
    """The latest fitted model's colour at one aspecular angle (carpaint.multiangle: lit at 45 degrees)."""

    model_config = ConfigDict(json_schema_serialization_defaults_required=True)

    aspecular_deg: float = Field(description="from the mirror direction towards the light: 15 near specular, 45, "
                                             "110 the flop")
    radiance_factor: list[float] = Field(min_length=3, max_length=3,
                                         description="pi f_hom there: linear RGB, 1 for a white diffuser")
    hex: str = Field(pattern="^#[0-9a-f]{6}$", description="for display: sRGB, scaled down where a channel exceeds 1")


class MaterialListItem(MaterialPublic):
    """A material as the list shows it: with its latest model's colour swatch."""

    swatch: list[SwatchColour] | None = Field(
        description="the latest fitted model's colour at aspecular 15, 45 and 110 degrees; null before a "
                    "successful fit")

    @classmethod
    def listed(cls, material: Material, latest_version: int | None,
               swatch: list[SwatchColour] | None) -> MaterialListItem:
        return cls(**dict(MaterialPublic.from_row(material, latest_version)), swatch=swatch)


class MaterialPage(Page[MaterialListItem]):
    """Materials that match the search, in the order asked for."""


class FittedModelPublic(FittedModelBase):
    id: int
    material_id: int
    version: int = Field(description="1, 2, ... per material; a re-fit adds a version, never overwrites")
    provenance: Provenance
    created_at: dt.datetime

    @classmethod
    def from_row(cls, row: FittedModel) -> FittedModelPublic:
        return cls(id=row.id, material_id=row.material_id, version=row.version, parameters=row.parameters,
                   diagnostics=row.diagnostics, pipeline_version=row.pipeline_version,
                   provenance=Provenance.model_validate({**row.provenance, "parameters_sha256": row.parameters_sha256,
                                                         "inputs_sha256": row.inputs_sha256}),
                   created_at=row.created_at)


class FittedModelSummary(BaseModel):
    version: int
    pipeline_version: str
    parameters_sha256: Sha256
    inputs_sha256: Sha256
    created_at: dt.datetime


class MaterialDetail(MaterialPublic):
    latest_model: FittedModelPublic | None = Field(description="the newest fitted model, in full")
    versions: list[FittedModelSummary] = Field(description="every fitted-model version, oldest first")
    artifacts: list[ArtifactPublic]


class FittedModelPage(Page[FittedModelPublic]):
    """A material's fitted-model versions, oldest first."""
