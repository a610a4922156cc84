"""Request and response bodies of materials and fitted models (Base / Create / Public per resource)."""

from __future__ import annotations

import datetime as dt
import json
import math
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, StringConstraints

from server.artifacts.schemas import ArtifactPublic
from server.deps import MAX_ID
from store.models import FittedModel, Material


def _text_problem(value: str) -> str | None:
    """Why ``value`` cannot be stored as text (NUL, or a lone UTF-16 surrogate such as ``"\\ud800"``), or None."""
    if "\x00" in value:
        return "NUL character"
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return "lone surrogate (not a character: \\ud800-\\udfff unpaired)"
    return None


def _no_nul(value: str) -> str:
    if problem := _text_problem(value):
        raise ValueError(f"text must not contain a {problem}")
    return value


Sha256 = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]
# The pattern says in the OpenAPI schema what the validator enforces (with its own, clearer message).
Text = Annotated[str, AfterValidator(_no_nul), Field(json_schema_extra={"pattern": "^[^\\u0000]*$"})]
# A tag is kept stripped and lower-case. The constraints come before the normalising validator (after it,
# pydantic leaves the pattern out of the OpenAPI schema); they check the normalised value, and the
# pattern, any case and spaced, describes what is accepted.
Tag = Annotated[str, StringConstraints(min_length=1, max_length=64,
                                       pattern=r"^\s*[A-Za-z0-9][A-Za-z0-9 ._:/+-]*\s*$"),
                BeforeValidator(lambda v: v.strip().lower() if isinstance(v, str) else v)]


def _finite(value: Any) -> Any:
    """Reject NaN and infinities (JSON has no such numbers), NULs, lone surrogates and non-JSON values anywhere in
    a JSON document, naming where. One pass of the C JSON encoder checks it all (a 5 MB model in ~50 ms, where
    pydantic's JsonValue and a Python walk took seconds on the event loop); only a document that fails is walked
    to name the place."""
    try:
        text = json.dumps(value, allow_nan=False, ensure_ascii=False, check_circular=False)
        text.encode("utf-8")
        if "\\u0000" not in text:
            return value
    except (ValueError, TypeError, UnicodeEncodeError, RecursionError):
        pass
    _walk(value, "")
    return value  # the encoder's doubt was a false alarm (an escaped backslash before u0000)


def _walk(value: Any, where: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"non-finite number {value!r} at {where or 'top level'}; JSON numbers must be finite")
    if isinstance(value, str):
        if problem := _text_problem(value):
            raise ValueError(f"{problem} in the text at {where or 'top level'}")
    elif isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str) or (problem := _text_problem(key)):
                raise ValueError(f"{problem or 'a key that is not text'} in a key at {where or 'top level'}")
            _walk(item, f"{where}.{key}" if where else key)
    elif isinstance(value, list):
        for index, item in enumerate(value):
            _walk(item, f"{where}.{index}" if where else str(index))
    elif not (value is None or isinstance(value, bool | int | float)):
        raise ValueError(f"a {type(value).__name__}, not a JSON value, at {where or 'top level'}")


JsonObject = Annotated[dict[str, Any], AfterValidator(_finite)]
EXAMPLE_SHA = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"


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
    model_config = ConfigDict(json_schema_extra={"examples": [{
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


class MaterialPage(BaseModel):
    items: list[MaterialPublic]
    total: int = Field(description="how many materials match the filters, over all pages")
    limit: int
    offset: int


class InputRef(BaseModel):
    """One input of a fit: a bundle, a calibration, a capture; by content hash."""

    model_config = ConfigDict(extra="forbid")

    role: Text = Field(min_length=1, max_length=64, description="what the input is to the fit, e.g. bundle")
    sha256: Sha256
    artifact_id: int | None = Field(default=None, ge=1, le=MAX_ID,
                                    description="the artifact holding it, when it is stored here")


class ProvenanceCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    inputs: list[InputRef] = Field(default_factory=list, max_length=1000)
    options: JsonObject = Field(default_factory=dict, description="the fit's settings")
    producer: Text | None = Field(default=None, max_length=200, description="program and version that fitted")


class Provenance(ProvenanceCreate):
    parameters_sha256: Sha256 = Field(description="SHA-256 of the parameters as canonical JSON (server-computed)")
    inputs_sha256: Sha256 = Field(description="SHA-256 of the sorted (role, sha256) inputs (server-computed)")


class FittedModelBase(BaseModel):
    parameters: JsonObject = Field(description="the fitted model, as paintlab fit writes it")
    diagnostics: JsonObject = Field(default_factory=dict, description="fit error, residuals, quality")
    pipeline_version: Text = Field(min_length=1, max_length=64, description="version of the pipeline that fitted")


class FittedModelCreate(FittedModelBase):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "parameters": {"kd": [0.05, 0.05, 0.06], "lobes": [{"ks": 0.4, "m": 0.3, "f0": 0.9}]},
        "diagnostics": {"relative_rms": 0.031, "lobes": 1},
        "pipeline_version": "0.1.0",
        "provenance": {"inputs": [{"role": "bundle", "sha256": EXAMPLE_SHA}], "options": {"method": "sr1"},
                       "producer": "paintlab fit 0.1.0"}}]})

    provenance: ProvenanceCreate = Field(default_factory=ProvenanceCreate)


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
