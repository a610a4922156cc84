"""FIT.json, the file ``paintlab fit`` writes (:meth:`carpaint.fit.FitResult.to_json`): its one schema.

:class:`FitFile` is the definition. The CLI checks what it writes and what it reads against it
(:func:`save_fit`, :func:`load_fit`); the API's fitted models take it as their ``parameters``
(:data:`FitParameters`: a FIT.json is checked against it and stored as sent), so it is in the
OpenAPI schema and the dashboard's generated types; the export's FIT.schema.json refers to it.
:data:`EXAMPLE` is a real fit (``store/fit_example.json``, a 12-camera 8 x 8 synthetic bundle;
remade with ``python -m store.fit_file FIT.json store/fit_example.json``), checked against the schema by
tests/store/test_fit_file.py.

Numbers may be NaN or infinite in the file itself (the fit writes them so); the API's answers
never carry them (``None`` instead, :data:`store.types.JsonObject`).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, WrapValidator

from carpaint.fit.result import FIT_FORMAT, FIT_VERSION, FitResult

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
EXAMPLE_PATH = Path(__file__).with_name("fit_example.json")

Number = float | None  # None where the stored copy had NaN or an infinity


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FitLobe(_Strict):
    """One specular lobe of f_CT (carpaint/brdf.py, DESIGN.md eq. 1)."""

    ks: float = Field(description="specular weight")
    m: float = Field(description="Beckmann roughness")
    F0: float = Field(description="Schlick's reflectance at normal incidence")


class FitBrdf(_Strict):
    """The fitted multi-lobe Cook-Torrance f_CT: lobes by decreasing m, the last one the gloss."""

    kd: float = Field(description="diffuse albedo (grey: the colour table carries the colour)")
    lobes: list[FitLobe]


class HalfDiffColourTable(_Strict):
    """chi over (theta_h, theta_d), a grid evaluated bilinearly (carpaint.colour_table.HalfDiffTable)."""

    kind: Literal["half-diff"]
    theta_h_nodes_rad: list[float]
    theta_d_nodes_rad: list[float]
    chi: list[list[list[float]]] = Field(description="RGB chi at each (theta_h, theta_d) node")


class ScatteredColourTable(_Strict):
    """chi at the measured direction pairs, interpolated (carpaint.colour_table.ScatteredTable)."""

    kind: Literal["scattered"]
    points_rad: list[list[float]] = Field(description="(theta_h, theta_d, phi_d) of each point")
    chi: list[list[float]] = Field(description="RGB chi at each point")


class FitGloss(_Strict):
    source: Literal["highlights", "edge-highlights", "near-specular"] | None = Field(
        description="where the gloss lobe's samples came from; null where the fit stopped before choosing")
    samples: dict[str, int] = Field(description="samples from each source")
    confidence: Literal["high", "medium", "low"] | None = Field(description="of the gloss lobe")


class FitFile(_Strict):
    """FIT.json: the fitted f_hom = chi * f_CT of one material and how the fit went (docs/fitting.md)."""

    model_config = ConfigDict(title="FitFile")

    format: Literal["paintlab-fit"]
    version: Literal[1]
    success: bool = Field(description="false: do not trust brdf (the file still records the failure)")
    status: str
    message: str
    brdf: FitBrdf | None
    lobe_count: int = Field(description="the chosen number of lobes K")
    lobe_errors: dict[str, Number] = Field(description="held-out relative RMS intensity error for each K tried")
    colour_table: Annotated[HalfDiffColourTable | ScatteredColourTable, Field(discriminator="kind")] | None
    colour_errors: dict[str, Number] = Field(description="held-out error of each colour table tried")
    residuals: dict[str, Number] = Field(description="relative RMS error on each training set (S_d, S_s)")
    sample_counts: dict[str, int]
    iterations: int
    method: str
    seed: int
    warnings: list[str]
    gloss: FitGloss
    quality: dict[str, Number] = Field(description="held-out S_d error against the data's noise-and-sparkle "
                                                   "floor: held_out, floor, excess, constant, explained")
    details: dict[str, Any] = Field(description="the strategy's own notes")


assert (FIT_FORMAT, FIT_VERSION) == ("paintlab-fit", 1), "FitFile's format and version follow carpaint's"


def fit_schema() -> dict[str, Any]:
    """FIT.json's JSON Schema (2020-12)."""
    return {"$schema": JSON_SCHEMA_DIALECT, **FitFile.model_json_schema()}


def _problems(error: ValidationError) -> str:
    shown = [f"{'.'.join(map(str, e['loc'])) or 'top level'}: {e['msg']}" for e in error.errors()[:3]]
    more = error.error_count() - len(shown)
    return "; ".join(shown) + (f" (and {more} more)" if more > 0 else "")


def check_fit(data: object) -> FitFile:
    """``data`` as a :class:`FitFile`; ValueError naming the first fields that are wrong."""
    if not isinstance(data, dict):
        raise ValueError(f"not a paintlab fit: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != FIT_FORMAT:
        raise ValueError(f"not a paintlab fit: field 'format' is {data.get('format')!r}, expected {FIT_FORMAT!r}")
    try:
        return FitFile.model_validate(data)
    except ValidationError as error:
        raise ValueError(f"malformed fit: {_problems(error)}") from None


def save_fit(result: FitResult, path: str | Path) -> None:
    """Write FIT.json, after checking it against the schema (a fit that writes a bad file is a bug)."""
    check_fit(result.to_json())
    result.save(path)


def load_fit(path: str | Path) -> FitResult:
    """Read FIT.json, checked against the schema; ValueError naming the file and what is wrong."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: cannot read fit ({error})") from None
    try:
        check_fit(data)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
    return FitResult.from_json(data)


def _keep_as_sent(value: object, handler) -> object:
    """A FIT.json (``format`` paintlab-fit) must be a valid :class:`FitFile` and is kept as sent, byte for byte
    (its hash is the provenance's); any other object is taken as it is (models stored before the schema)."""
    if isinstance(value, dict) and value.get("format") == FIT_FORMAT:
        FitFile.model_validate(value)
        return value
    return handler(value)


FitParameters = Annotated[FitFile | dict[str, Any], WrapValidator(_keep_as_sent)]

EXAMPLE: dict[str, Any] = json.loads(EXAMPLE_PATH.read_text(encoding="utf-8"))


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def main(argv: list[str]) -> int:
    """``python -m store.fit_file FIT.json OUT.json``: OUT.json the example, from a real fit's FIT.json (the
    example's: ``paintlab synth solid-1-lobe -o B --cameras 12 --resolution 8 --no-flakes``, then
    ``paintlab fit B -o FIT.json``), checked, with NaN and infinities as null as the API stores them."""
    if len(argv) != 2:
        raise SystemExit("usage: python -m store.fit_file FIT.json OUT.json")
    data = _finite(json.loads(Path(argv[0]).read_text()))
    check_fit(data)
    Path(argv[1]).write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
