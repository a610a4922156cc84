"""Request and response bodies of variants: a designer's edit of a fitted model, kept as a new row each time.

An edit is colour adjustments (hue shift, saturation and lightness scales), an edited colour table in the
format ``carpaint.colour_table``'s ``to_json`` writes, or both; a variant may also take its flakes from
another material's fitted model (``flakes_from``). The JSON Schema says what it can (shapes, ranges); a
colour table is then loaded with ``carpaint.colour_table.from_json``, and one whose parts
do not fit together (a ``chi`` grid of another size than its nodes, nodes out of order, fewer ``chi`` than
points) is a 422 naming it; a half-diff table is also evaluated once, at three direction pairs.
"""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from carpaint import colour_table
from server.pages import Page
from store.models import Variant
from store.types import Text

HALF_PI = math.pi / 2
MAX_NODES = 256  # half-diff grid nodes per axis
MAX_POINTS = 20000  # scattered table points (a 40 x 40-image bundle gives about 6,000)

Angle = Annotated[float, Field(ge=0.0, le=HALF_PI, allow_inf_nan=False)]
Chi = Annotated[list[Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)]],
                Field(min_length=3, max_length=3, description="R, G, B over their mean (renormalised on use)")]
Point = Annotated[list[Angle], Field(min_length=3, max_length=3, description="theta_h, theta_d, phi_d (radians)")]


class HalfDiffTableJson(BaseModel):
    """The compact table over (theta_h, theta_d): ``chi[i][j]`` at ``theta_h_nodes_rad[i]``, ``theta_d_nodes_rad[j]``.
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["half-diff"]
    theta_h_nodes_rad: list[Angle] = Field(min_length=2, max_length=MAX_NODES, description="increasing")
    theta_d_nodes_rad: list[Angle] = Field(min_length=2, max_length=MAX_NODES, description="increasing")
    chi: list[Annotated[list[Chi], Field(min_length=2, max_length=MAX_NODES)]] = Field(
        min_length=2, max_length=MAX_NODES, description="one row per theta_h node, one RGB per theta_d node")


class ScatteredTableJson(BaseModel):
    """The seed paper's table: ``chi[k]`` at the measured direction pair ``points_rad[k]``."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["scattered"]
    points_rad: list[Point] = Field(min_length=1, max_length=MAX_POINTS)
    chi: list[Chi] = Field(min_length=1, max_length=MAX_POINTS, description="one RGB per point")


ColourTableJson = Annotated[HalfDiffTableJson | ScatteredTableJson, Field(discriminator="kind")]

# Direction pairs (wi, wo) a checked table is evaluated at: normal, oblique, grazing.
_PROBE_WI = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 0.866], [0.0, 0.9, 0.436]])
_PROBE_WO = np.array([[0.0, 0.0, 1.0], [-0.5, 0.0, 0.866], [0.7, -0.3, 0.648]])


def _increasing(name: str, nodes: np.ndarray) -> None:
    if nodes.ndim != 1 or not np.all(np.diff(nodes) > 0):
        raise ValueError(f"{name} must be strictly increasing")


def check_colour_table(table: HalfDiffTableJson | ScatteredTableJson) -> HalfDiffTableJson | ScatteredTableJson:
    """``table`` if ``carpaint.colour_table`` loads it, its parts fit together and it evaluates to finite
    colours; else ValueError saying what is wrong."""
    try:
        loaded = colour_table.from_json(table.model_dump())
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"not a colour table: {error}") from None
    chi = np.asarray(loaded.values, dtype=float)
    if isinstance(loaded, colour_table.HalfDiffTable):
        _increasing("theta_h_nodes_rad", loaded.theta_h_nodes)
        _increasing("theta_d_nodes_rad", loaded.theta_d_nodes)
        want = (loaded.theta_h_nodes.size, loaded.theta_d_nodes.size, 3)
        if chi.shape != want:
            raise ValueError(f"chi is {' x '.join(map(str, chi.shape))}; for {want[0]} theta_h and {want[1]} "
                             f"theta_d nodes it must be {want[0]} x {want[1]} x 3")
    elif chi.shape != loaded.points.shape:
        raise ValueError(f"chi has {chi.shape[0]} entries for {loaded.points.shape[0]} points; one RGB per point")
    if not np.all(chi.sum(axis=-1) > 0):
        raise ValueError("every chi entry needs a channel above zero (chi is RGB over its mean)")
    if isinstance(loaded, colour_table.ScatteredTable):
        # Evaluating one would tetrahedralise its points (seconds for 20,000); with the shapes and ranges
        # above it always evaluates (points on a plane fall back to the nearest point).
        return table
    try:
        probed = loaded(_PROBE_WI, _PROBE_WO)
    except (ValueError, IndexError, ArithmeticError) as error:
        raise ValueError(f"the colour table cannot be evaluated: {error}") from None
    if not np.all(np.isfinite(probed)):
        raise ValueError("the colour table evaluates to non-finite colours")
    return table


class VariantEdit(BaseModel):
    """What is changed: neutral values (0, 1, 1, no table) leave a part as fitted."""

    model_config = ConfigDict(extra="forbid")

    hue_shift_deg: float = Field(default=0.0, ge=-180.0, le=180.0, allow_inf_nan=False,
                                 description="rotation of the hue, degrees")
    saturation_scale: float = Field(default=1.0, gt=0.0, le=10.0, allow_inf_nan=False,
                                    description="factor on the saturation (1: unchanged)")
    lightness_scale: float = Field(default=1.0, gt=0.0, le=10.0, allow_inf_nan=False,
                                   description="factor on the lightness (1: unchanged)")
    colour_table: ColourTableJson | None = Field(
        default=None, description="an edited colour table replacing the fitted one, as "
                                  "carpaint.colour_table's to_json writes it (kind half-diff or scattered)")


class VariantEditCreate(VariantEdit):
    @field_validator("colour_table")
    @classmethod
    def _loads(cls, table: HalfDiffTableJson | ScatteredTableJson | None):
        return None if table is None else check_colour_table(table)


class ModelRef(BaseModel):
    """A fitted-model version: material id and version number."""

    model_config = ConfigDict(extra="forbid")

    material_id: int = Field(ge=1, le=2**31 - 1)
    version: int = Field(ge=1, le=2**31 - 1)


EXAMPLE_TABLE = {"kind": "half-diff", "theta_h_nodes_rad": [0.0, 0.3, 1.5707963],
                 "theta_d_nodes_rad": [0.0, 1.5707963],
                 "chi": [[[1.2, 1.0, 0.8], [1.1, 1.0, 0.9]], [[1.1, 1.0, 0.9], [1.0, 1.0, 1.0]],
                         [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]]}


class VariantCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"name": "Silver, warmer", "fitted_model_version": 2,
         "edit": {"hue_shift_deg": -8.0, "saturation_scale": 1.15, "lightness_scale": 1.0}},
        {"name": "Silver flakes under the pearl's colours", "edit": {"colour_table": EXAMPLE_TABLE},
         "flakes_from": {"material_id": 4, "version": 1}}]})

    name: Text = Field(min_length=1, max_length=200, description="what the designer calls it")
    fitted_model_version: int | None = Field(default=None, ge=1, le=2**31 - 1,
                                             description="the material's version it edits; default the latest")
    edit: VariantEditCreate = Field(default_factory=VariantEditCreate)
    flakes_from: ModelRef | None = Field(default=None, description="take the flakes from this fitted model "
                                                                   "(of any material), the colours from this one")


class VariantBase(BaseModel):
    id: int
    material_id: int
    fitted_model_version: int = Field(description="the version of the material's fitted model it edits")
    flakes_from: ModelRef | None = Field(description="the fitted model whose flakes it takes, if any; null also "
                                                     "when that model was deleted with its material")
    name: str
    created_at: dt.datetime
    created_by: str | None = Field(description="the user who saved it (null if that user was deleted)")


EXAMPLE_PUBLIC = {"id": 12, "material_id": 7, "fitted_model_version": 2, "flakes_from": None,
                  "name": "Silver, warmer", "created_at": "2025-12-15T09:30:00Z", "created_by": "dana"}


class VariantPublic(VariantBase):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        **EXAMPLE_PUBLIC, "edit": {"hue_shift_deg": -8.0, "saturation_scale": 1.15, "lightness_scale": 1.0,
                                   "colour_table": None}}]})

    edit: VariantEdit

    @classmethod
    def from_row(cls, row: Variant, *, version: int, flakes_from: ModelRef | None,
                 created_by: str | None) -> VariantPublic:
        return cls(id=row.id, material_id=row.material_id, fitted_model_version=version, flakes_from=flakes_from,
                   name=row.name, edit=VariantEdit.model_validate(row.edit), created_at=row.created_at,
                   created_by=created_by)


class VariantSummary(VariantBase):
    """A variant in a list: the edit's adjustments, and only the kind of its colour table."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        **EXAMPLE_PUBLIC, "hue_shift_deg": -8.0, "saturation_scale": 1.15, "lightness_scale": 1.0,
        "colour_table_kind": None}]})

    hue_shift_deg: float
    saturation_scale: float
    lightness_scale: float
    colour_table_kind: Literal["half-diff", "scattered"] | None = Field(
        description="the kind of its edited colour table, null if it keeps the fitted one")

    @classmethod
    def from_row(cls, row: Variant, *, version: int, flakes_from: ModelRef | None,
                 created_by: str | None) -> VariantSummary:
        edit = row.edit or {}
        table = edit.get("colour_table")
        return cls(id=row.id, material_id=row.material_id, fitted_model_version=version, flakes_from=flakes_from,
                   name=row.name, created_at=row.created_at, created_by=created_by,
                   hue_shift_deg=edit.get("hue_shift_deg", 0.0), saturation_scale=edit.get("saturation_scale", 1.0),
                   lightness_scale=edit.get("lightness_scale", 1.0),
                   colour_table_kind=table.get("kind") if isinstance(table, dict) else None)


class VariantPage(Page[VariantSummary]):
    """A material's variants, newest first."""
