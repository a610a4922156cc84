"""Request and response bodies of variants: a designer's edit of a fitted model, kept as a new row each time.

An edit is colour adjustments (hue shift, saturation and lightness scales), an edited colour table in the
format ``carpaint.colour_table``'s ``to_json`` writes, an affine map of the colour triangle (``chromaticity_map``,
applied by ``carpaint.recolour``), or several; a variant may also take its flakes from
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
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from carpaint import colour_table, recolour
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


Coordinate = Annotated[float, Field(ge=-1.0, le=2.0, allow_inf_nan=False)]
Chromaticity = Annotated[list[Coordinate], Field(min_length=2, max_length=2, description="r, g")]
MatrixRow = Annotated[list[Annotated[float, Field(ge=-100.0, le=100.0, allow_inf_nan=False)]],
                      Field(min_length=3, max_length=3)]
MAX_CONTROL_POINTS = 64
MATRIX_AGREEMENT = 1e-6  # a matrix sent with its control points is their solution to this


class ControlPoint(BaseModel):
    """One correspondence of the map: the chromaticity ``source`` goes to ``target``."""

    model_config = ConfigDict(extra="forbid")

    source: Chromaticity
    target: Chromaticity


class ChromaticityMap(BaseModel):
    """The affine map of the colour triangle (DESIGN.md eq. 7): r' = a r + b g + c, g' = d r + e g + f with
    ``matrix`` [[a, b, c], [d, e, f]], given directly or by ``control_points`` (three pairs define it, more are
    solved in least squares by ``carpaint.recolour.solve_affine``); with both, the matrix must be the points'
    solution (to 1e-6). The intensity of every entry is kept."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"matrix": [[1.1, 0.05, -0.03], [-0.02, 0.95, 0.02]]},
        {"control_points": [{"source": [0.3, 0.3], "target": [0.32, 0.3]},
                            {"source": [0.5, 0.2], "target": [0.53, 0.2]},
                            {"source": [0.2, 0.6], "target": [0.2, 0.58]}]}]})

    matrix: Annotated[list[MatrixRow], Field(min_length=2, max_length=2)] | None = Field(
        default=None, description="2 x 3: [[a, b, c], [d, e, f]]; default the control points' solution")
    control_points: list[ControlPoint] | None = Field(
        default=None, min_length=3, max_length=MAX_CONTROL_POINTS,
        description="source -> target chromaticity pairs the map was made from (kept for the editor)")


class ChromaticityMapCreate(ChromaticityMap):
    @model_validator(mode="after")
    def _solved(self) -> ChromaticityMapCreate:
        if self.control_points is None:
            if self.matrix is None:
                raise ValueError("give a matrix, control_points, or both")
            return self
        fit = recolour.solve_affine([p.source for p in self.control_points], [p.target for p in self.control_points])
        if not fit.success:
            raise ValueError(f"control_points: {fit.message}")
        if self.matrix is not None:
            off = float(np.max(np.abs(np.asarray(self.matrix) - fit.matrix)))
            if off > MATRIX_AGREEMENT:
                raise ValueError(f"the matrix is not the control points' solution (off by {off:.3g}; "
                                 f"{fit.matrix.round(9).tolist()} solves them): send one, or both agreeing")
        self.matrix = fit.matrix.tolist()
        return self


MAP_DESCRIPTION = ("an affine map of the colour triangle applied to every entry of the colour table (the edited "
                   "one if given, else the fitted one), entries it takes out of the triangle brought back in; "
                   "null: none")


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
    chromaticity_map: ChromaticityMap | None = Field(default=None, description=MAP_DESCRIPTION)


class VariantEditCreate(VariantEdit):
    chromaticity_map: ChromaticityMapCreate | None = Field(default=None, description=MAP_DESCRIPTION)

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


class VariantDraft(BaseModel):
    """An edit to preview: what it does to a version's colours, nothing stored."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"fitted_model_version": 2, "edit": {"chromaticity_map": {"matrix": [[1.1, 0.05, -0.03],
                                                                             [-0.02, 0.95, 0.02]]}}}]})

    fitted_model_version: int | None = Field(default=None, ge=1, le=2**31 - 1,
                                             description="the material's version it edits; default the latest")
    edit: VariantEditCreate = Field(default_factory=VariantEditCreate)


class VariantCreate(VariantDraft):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"name": "Silver, warmer", "fitted_model_version": 2,
         "edit": {"hue_shift_deg": -8.0, "saturation_scale": 1.15, "lightness_scale": 1.0}},
        {"name": "Silver flakes under the pearl's colours", "edit": {"colour_table": EXAMPLE_TABLE},
         "flakes_from": {"material_id": 4, "version": 1}}]})

    name: Text = Field(min_length=1, max_length=200, description="what the designer calls it")
    flakes_from: ModelRef | None = Field(default=None, description="take the flakes from this fitted model "
                                                                   "(of any material), the colours from this one")


class DeltaE(BaseModel):
    aspecular_deg: float = Field(description="the aspecular angle (ASTM E2194: 15 near specular, 45, 110 flop)")
    delta_e_2000: float = Field(description="CIE Delta E 2000 between the fitted and the edited colour there")


class VariantResult(BaseModel):
    """What an edit does to the colours: the colour table it makes and how far it moved them."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "colour_table": EXAMPLE_TABLE, "entries": 6, "out_of_gamut_entries": 1,
        "delta_e": [{"aspecular_deg": 15.0, "delta_e_2000": 3.1}, {"aspecular_deg": 45.0, "delta_e_2000": 4.0},
                    {"aspecular_deg": 110.0, "delta_e_2000": 4.6}]}]})

    colour_table: ColourTableJson = Field(description="the edited colour table (carpaint.colour_table's format)")
    entries: int = Field(description="how many entries the table has")
    out_of_gamut_entries: int = Field(description="entries the map took out of the colour triangle, brought back "
                                                  "in towards white (0 without a map)")
    delta_e: list[DeltaE] | None = Field(description="the colour difference to the fitted model at aspecular 15, "
                                                     "45 and 110 degrees; null if that model has no BRDF and colour "
                                                     "table to compare with")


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
                                   "colour_table": None, "chromaticity_map": None}, "result": None}]})

    edit: VariantEdit
    result: VariantResult | None = Field(description="the colour table the edit makes and its colour difference; "
                                                     "null for an edit that keeps the fitted colours")

    @classmethod
    def from_row(cls, row: Variant, *, version: int, flakes_from: ModelRef | None,
                 created_by: str | None) -> VariantPublic:
        return cls(id=row.id, material_id=row.material_id, fitted_model_version=version, flakes_from=flakes_from,
                   name=row.name, edit=VariantEdit.model_validate(row.edit), created_at=row.created_at,
                   created_by=created_by,
                   result=None if row.result is None else VariantResult.model_validate(row.result))


class VariantSummary(VariantBase):
    """A variant in a list: the edit's adjustments, and only the kind of its colour table."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        **EXAMPLE_PUBLIC, "hue_shift_deg": -8.0, "saturation_scale": 1.15, "lightness_scale": 1.0,
        "colour_table_kind": None, "delta_e": None}]})

    hue_shift_deg: float
    saturation_scale: float
    lightness_scale: float
    colour_table_kind: Literal["half-diff", "scattered"] | None = Field(
        description="the kind of its edited colour table, null if it keeps the fitted one")
    delta_e: list[DeltaE] | None = Field(description="its colour difference to the fitted model at aspecular 15, "
                                                     "45 and 110 degrees; null if it keeps the fitted colours")

    @classmethod
    def from_row(cls, row: Variant, *, version: int, flakes_from: ModelRef | None,
                 created_by: str | None) -> VariantSummary:
        edit = row.edit or {}
        table = edit.get("colour_table")
        return cls(id=row.id, material_id=row.material_id, fitted_model_version=version, flakes_from=flakes_from,
                   name=row.name, created_at=row.created_at, created_by=created_by,
                   hue_shift_deg=edit.get("hue_shift_deg", 0.0), saturation_scale=edit.get("saturation_scale", 1.0),
                   lightness_scale=edit.get("lightness_scale", 1.0),
                   colour_table_kind=table.get("kind") if isinstance(table, dict) else None,
                   delta_e=None if row.result is None else row.result.get("delta_e"))


class VariantPage(Page[VariantSummary]):
    """A material's variants, newest first."""
