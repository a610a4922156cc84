"""The typed result of a fit, its JSON form (FIT.json) and f_hom evaluation."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from carpaint import colour_table
from carpaint.brdf import CookTorrance

FIT_FORMAT = "paintlab-fit"
FIT_VERSION = 1


@dataclass(frozen=True)
class FitResult:
    """Everything a fit produced. ``success`` False means: do not trust ``brdf``.

    Attributes
    ----------
    brdf : the fitted f_CT (kd, lobes sorted by decreasing m: the last is the gloss).
    lobe_count : the chosen K.
    lobe_errors : held-out relative RMS intensity error for every K tried.
    colour : the chosen colour table; ``colour_errors`` has both tables' held-out errors.
    residuals : relative RMS error on each training set ("S_d", "S_s").
    sample_counts : sizes of S_d and S_s.
    iterations : optimiser iterations summed over all starts and stages.
    warnings : conditions a technician should know about, each one sentence.
    gloss_source : where the gloss lobe's samples came from: "highlights" (interior
        highlights, found and checked), "edge-highlights" (plus patches near mirror points
        at the sample's edge) or "near-specular" (plus S_d samples near the mirror
        direction); None where the fit stopped before choosing.
    gloss_samples : samples from each of those sources.
    confidence : of the gloss lobe: "high" (interior highlights), "medium" (enough
        samples near the peak from the other sources), "low" (extrapolated).
    quality : the held-out S_d error against the data's own noise-and-sparkle floor:
        held_out, floor, excess (beyond the floor, in quadrature), constant (the error of
        the best constant BRDF) and explained (1 - held_out^2 / constant^2).
    """

    success: bool
    status: str
    message: str
    brdf: CookTorrance | None
    lobe_count: int
    lobe_errors: dict[int, float]
    colour: colour_table.ColourTable | None
    colour_errors: dict[str, float]
    residuals: dict[str, float]
    sample_counts: dict[str, int]
    iterations: int
    method: str
    seed: int
    warnings: tuple[str, ...] = ()
    details: dict = field(default_factory=dict)
    gloss_source: str | None = None
    gloss_samples: dict[str, int] = field(default_factory=dict)
    confidence: str | None = None
    quality: dict[str, float] = field(default_factory=dict)

    def f_hom(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        """chi * f_CT (eq. 4): (..., 3) RGB in 1/sr for unit directions (..., 3)."""
        self._require()
        return self.colour(wi, wo) * self.brdf(wi, wo)[..., None]

    def _require(self) -> None:
        if self.brdf is None or self.colour is None:
            raise ValueError(f"this fit failed ({self.message}); it has no model to evaluate")

    def to_json(self) -> dict:
        return {
            "format": FIT_FORMAT,
            "version": FIT_VERSION,
            "success": self.success,
            "status": self.status,
            "message": self.message,
            "brdf": None if self.brdf is None else self.brdf.to_json(),
            "lobe_count": self.lobe_count,
            "lobe_errors": {str(k): v for k, v in self.lobe_errors.items()},
            "colour_table": None if self.colour is None else self.colour.to_json(),
            "colour_errors": self.colour_errors,
            "residuals": self.residuals,
            "sample_counts": self.sample_counts,
            "iterations": self.iterations,
            "method": self.method,
            "seed": self.seed,
            "warnings": list(self.warnings),
            "gloss": {"source": self.gloss_source, "samples": self.gloss_samples, "confidence": self.confidence},
            "quality": self.quality,
            "details": self.details,
        }

    @classmethod
    def from_json(cls, data: dict) -> FitResult:
        if not isinstance(data, dict):
            raise ValueError(f"not a paintlab fit: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != FIT_FORMAT:
            raise ValueError(f"not a paintlab fit: field 'format' is {data.get('format')!r}, "
                             f"expected {FIT_FORMAT!r}")
        if data.get("version") != FIT_VERSION:
            raise ValueError(f"unsupported fit version {data.get('version')!r}; expected {FIT_VERSION}")
        return cls(
            success=bool(data["success"]),
            status=data["status"],
            message=data["message"],
            brdf=None if data["brdf"] is None else CookTorrance.from_json(data["brdf"]),
            lobe_count=int(data["lobe_count"]),
            lobe_errors={int(k): float(v) for k, v in data["lobe_errors"].items()},
            colour=None if data["colour_table"] is None else colour_table.from_json(data["colour_table"]),
            colour_errors=data["colour_errors"],
            residuals=data["residuals"],
            sample_counts=data["sample_counts"],
            iterations=int(data["iterations"]),
            method=data["method"],
            seed=int(data["seed"]),
            warnings=tuple(data.get("warnings", ())),
            details=data.get("details", {}),
            gloss_source=(data.get("gloss") or {}).get("source"),
            gloss_samples=dict((data.get("gloss") or {}).get("samples") or {}),
            confidence=(data.get("gloss") or {}).get("confidence"),
            quality=dict(data.get("quality") or {}),
        )

    def save(self, path: str | Path) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1, allow_nan=True))
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> FitResult:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: cannot read fit ({error})") from None
        try:
            return cls.from_json(data)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None
        except (KeyError, TypeError, AttributeError) as error:
            raise ValueError(f"{path}: malformed fit, missing or bad field {error}") from None
