"""Fitted-model versions: what a fit record holds, its provenance hashes, and the next version of a material.

Both the API (``POST /materials/{id}/models``) and the pipeline's record stage store a fit
through :func:`add_fitted_model`; earlier versions are never changed.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from store.db import NoFreeVersion, insert_next_version
from store.errors import Conflict, Invalid
from store.fit_file import EXAMPLE as FIT_EXAMPLE
from store.fit_file import FitParameters
from store.models import Artifact, FittedModel
from store.types import EXAMPLE_SHA, FINITE_JSON, MAX_ID, JsonObject, Sha256, Text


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


class FittedModelBase(BaseModel):
    model_config = ConfigDict(json_schema_serialization_defaults_required=True)  # answers always carry them

    parameters: Annotated[FitParameters, FINITE_JSON] = Field(
        description="the fitted model: FIT.json as `paintlab fit` writes it (a `FitFile`, checked against its "
                    "schema and stored as sent, NaN and infinities as null); an object without `format: "
                    "paintlab-fit` is stored as it is")
    diagnostics: JsonObject = Field(default_factory=dict, description="fit error, residuals, quality")
    pipeline_version: Text = Field(min_length=1, max_length=64, description="version of the pipeline that fitted")


class FittedModelCreate(FittedModelBase):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "parameters": FIT_EXAMPLE,
        "diagnostics": {"fit_error": FIT_EXAMPLE["lobe_errors"][str(FIT_EXAMPLE["lobe_count"])],
                        "lobes": FIT_EXAMPLE["lobe_count"]},
        "pipeline_version": "0.1.0",
        "provenance": {"inputs": [{"role": "bundle", "sha256": EXAMPLE_SHA}],
                       "options": {"method": FIT_EXAMPLE["method"]}, "producer": "paintlab fit 0.1.0"}}]})

    provenance: ProvenanceCreate = Field(default_factory=ProvenanceCreate)


def canonical_sha256(value: object) -> str:
    """SHA-256 of ``value`` as canonical JSON (sorted keys, no spaces, no NaN): the provenance hashes."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _finite(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) \
        and math.isfinite(value) else None


def reported_fit_error(parameters: JsonObject | None, diagnostics: JsonObject | None) -> float | None:
    """The fit error a model reports (relative, the paper's eq. 7 normalised), if it reports one.

    Read from ``diagnostics``, then ``parameters``: ``fit_error``, else ``relative_rms``, else the
    error of the chosen lobe count in ``lobe_errors`` (as ``paintlab fit`` writes it).
    """
    for source in (diagnostics or {}, parameters or {}):
        for key in ("fit_error", "relative_rms"):
            if (value := _finite(source.get(key))) is not None:
                return value
        errors, count = source.get("lobe_errors"), source.get("lobe_count")
        if isinstance(errors, dict) and count is not None and (value := _finite(errors.get(str(count)))) is not None:
            return value
    return None


def reported_lobe_count(parameters: JsonObject | None, diagnostics: JsonObject | None) -> int | None:
    """How many specular lobes a model has: ``diagnostics.lobes``, else ``parameters.lobe_count``,
    else the length of ``parameters.lobes`` (a list of lobes, as :mod:`carpaint.brdf` writes them)."""
    for value in ((diagnostics or {}).get("lobes"), (parameters or {}).get("lobe_count")):
        if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= MAX_ID:
            return value
    lobes = (parameters or {}).get("lobes")
    return len(lobes) if isinstance(lobes, list) else None


def latest_version(session: Session, *, material_id: int) -> int | None:
    return session.scalar(select(func.max(FittedModel.version)).where(FittedModel.material_id == material_id))


def check_inputs(session: Session, *, material_id: int, data: FittedModelCreate) -> None:
    """Every input that names an artifact names one of this material with that hash; else :class:`Invalid`."""
    for index, ref in enumerate(data.provenance.inputs):
        if ref.artifact_id is None:
            continue
        artifact = session.get(Artifact, ref.artifact_id)
        if artifact is None or artifact.material_id != material_id:
            raise Invalid(f"provenance.inputs.{index}: material {material_id} has no artifact {ref.artifact_id}")
        if artifact.sha256 != ref.sha256:
            raise Invalid(f"provenance.inputs.{index}: artifact {ref.artifact_id} has sha256 "
                          f"{artifact.sha256}, not {ref.sha256}")


def add_fitted_model(session: Session, *, material_id: int, data: FittedModelCreate,
                     created_by: int | None) -> FittedModel:
    """Store a fit as the material's next version (1 for the first). Earlier versions are untouched.

    :class:`Invalid` for an input that names a wrong artifact, :class:`Conflict` when every
    try at the next version lost a race with another writer."""
    check_inputs(session, material_id=material_id, data=data)
    provenance = data.provenance.model_dump(mode="json")
    parameters_sha256 = canonical_sha256(data.parameters)
    inputs_sha256 = canonical_sha256(sorted([ref.role, ref.sha256] for ref in data.provenance.inputs))
    try:
        return insert_next_version(
            session, lambda: latest_version(session, material_id=material_id),
            lambda version: FittedModel(material_id=material_id, version=version, parameters=data.parameters,
                                        diagnostics=data.diagnostics, pipeline_version=data.pipeline_version,
                                        provenance=provenance, parameters_sha256=parameters_sha256,
                                        inputs_sha256=inputs_sha256, created_by=created_by,
                                        fit_error=reported_fit_error(data.parameters, data.diagnostics),
                                        lobe_count=reported_lobe_count(data.parameters, data.diagnostics)))
    except NoFreeVersion:
        raise Conflict(f"could not allocate the next version of material {material_id}: too many concurrent "
                       f"writers; try again") from None
