"""Recolouring a paint on the colour triangle (DESIGN.md eq. 7, the seed paper's eq. 10).

A colour-table entry chi = (R, G, B) / I (eq. 2) is a point in the colour triangle, its
chromaticity r = R / (R + G + B), g = G / (R + G + B) (b = 1 - r - g). The designer's edit is
an affine 2D map of that plane,

    (r', g') = A (r, g) + t,   the 2 x 3 matrix M = [A | t],

applied to every entry, the intensity I (the channel mean) kept: chi' = 3 I (r', g', 1 - r' - g').
Three control-point pairs (source -> target) not on one line define M exactly; more are solved
in least squares (:func:`solve_affine`).

An entry mapped outside the triangle (a channel below zero: no paint reflects negative light)
is brought into it along the line towards the white point (1/3, 1/3), which keeps its hue and
lowers only its saturation, onto the triangle's edge; :func:`recolour_chi` counts those entries
so the editor can warn. The web editor (``web/src/recolour.ts``) is a line-by-line copy of
:func:`apply_affine` and :func:`into_gamut`, checked against this module to 1e-6 by a browser test.

The colour difference a designer reads is CIE Delta E 2000 [Sharma2005] of the radiance factors
``pi * f_hom`` at the aspecular angles of ``carpaint.multiangle`` (15, 45 and 110 degrees,
[ASTME2194]), the camera's linear RGB taken as linear sRGB (D65), through colour-science's
``delta_E`` [colour]: :func:`delta_e_at_angles`.

Domain: chi (..., 3) >= 0 with a positive channel sum; chromaticities (..., 2) anywhere (a map
may leave the triangle); M finite. Range: chromaticities in the closed triangle r, g >= 0,
r + g <= 1; chi' >= 0 with the same channel mean as chi; Delta E >= 0.

References
----------
[Rump2008] M. Rump et al., "Photo-realistic Rendering of Metallic Car Paint from Image-Based
    Measurements", CGF 27(2), 2008 (section 5, eq. 10: the affine map of the colour table).
[Sharma2005] G. Sharma, W. Wu, E. N. Dalal, "The CIEDE2000 Color-Difference Formula:
    Implementation Notes, Supplementary Test Data, and Mathematical Observations", Color Res.
    Appl. 30(1), 2005.
[ASTME2194] ASTM E2194, multiangle colour measurement of metal-flake pigmented materials.
[colour] colour-science, https://www.colour-science.org (``colour.delta_E``, ``colour.XYZ_to_Lab``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from carpaint.colour_table import ColourTable, HalfDiffTable, ScatteredTable
from carpaint.multiangle import ASPECULAR_DEG, radiance_factors

WHITE_RG = np.array([1.0 / 3.0, 1.0 / 3.0])
IDENTITY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# Control points closer than this to one line (the normalised design's smallest singular value) define no map.
RANK_TOLERANCE = 1e-9


def chromaticity(chi: np.ndarray) -> np.ndarray:
    """(r, g) = (R, G) / (R + G + B) of RGB (..., 3) with a positive sum: (..., 2)."""
    chi = np.asarray(chi, dtype=float)
    return chi[..., :2] / chi.sum(axis=-1, keepdims=True)


def from_chromaticity(rg: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """RGB (..., 3) of chromaticity (..., 2) and channel mean ``intensity`` (...,)."""
    rg = np.asarray(rg, dtype=float)
    rgb = np.concatenate([rg, 1.0 - rg.sum(axis=-1, keepdims=True)], axis=-1)
    return 3.0 * np.asarray(intensity, dtype=float)[..., None] * rgb


def check_matrix(matrix: np.ndarray | list) -> np.ndarray:
    """``matrix`` as a finite float (2, 3) array; ValueError naming what is wrong."""
    m = np.asarray(matrix, dtype=float)
    if m.shape != (2, 3):
        raise ValueError(f"matrix must be 2 x 3 ([[a, b, c], [d, e, f]]: r' = a r + b g + c, g' = d r + e g + f), "
                         f"got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("matrix entries must be finite")
    return m


def apply_affine(matrix: np.ndarray, rg: np.ndarray) -> np.ndarray:
    """(r', g') = A (r, g) + t for chromaticities (..., 2), M = [A | t] (2, 3)."""
    m = check_matrix(matrix)
    rg = np.asarray(rg, dtype=float)
    return rg @ m[:, :2].T + m[:, 2]


def into_gamut(rg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chromaticities (..., 2) brought into the triangle towards the white point (1/3, 1/3), and the mask
    (...,) of those that were outside. A point inside is returned unchanged; one outside moves to where the
    segment from white to it leaves the triangle (its hue kept, its saturation lowered); a NaN is left as it is."""
    rg = np.asarray(rg, dtype=float)
    rgb = np.concatenate([rg, 1.0 - rg.sum(axis=-1, keepdims=True)], axis=-1)
    # white + t (p - white) has channel c = 1/3 + t (p_c - 1/3): zero at t_c = (1/3) / (1/3 - p_c) for p_c < 0.
    below = rgb < 0.0
    t_c = np.where(below, (1.0 / 3.0) / np.where(below, 1.0 / 3.0 - rgb, 1.0), 1.0)
    t = t_c.min(axis=-1)
    outside = below.any(axis=-1)
    moved = WHITE_RG + t[..., None] * (rg - WHITE_RG)
    return np.where(outside[..., None], moved, rg), outside


@dataclass(frozen=True)
class Recoloured:
    """The edited entries ``chi`` (..., 3) and how many were brought into the triangle (``out_of_gamut``)."""

    chi: np.ndarray
    out_of_gamut: int


def recolour_chi(chi: np.ndarray, matrix: np.ndarray) -> Recoloured:
    """Apply the affine map ``matrix`` (2, 3) to the chromaticity of every entry of ``chi`` (..., 3), the
    channel mean kept, entries mapped out of the triangle brought into it."""
    chi = np.asarray(chi, dtype=float)
    if chi.shape[-1:] != (3,) or not np.all(np.isfinite(chi)) or np.any(chi < 0) or np.any(chi.sum(-1) <= 0):
        raise ValueError("chi must be (..., 3), finite, >= 0, with a positive channel sum per entry")
    mapped, outside = into_gamut(apply_affine(matrix, chromaticity(chi)))
    # An entry on the triangle's edge has a channel of 0 up to rounding (1 - r - g = -7e-16): clipped to 0.
    return Recoloured(np.maximum(from_chromaticity(mapped, chi.mean(axis=-1)), 0.0), int(outside.sum()))


@dataclass(frozen=True)
class RecolouredTable:
    table: ColourTable
    out_of_gamut: int


def recolour_table(table: ColourTable, matrix: np.ndarray) -> RecolouredTable:
    """A new table of the same kind and nodes (or points) with every entry recoloured (:func:`recolour_chi`)."""
    if not isinstance(table, HalfDiffTable | ScatteredTable):
        raise TypeError(f"not a colour table: {type(table).__name__}")
    done = recolour_chi(table.values, matrix)
    return RecolouredTable(replace(table, values=done.chi), done.out_of_gamut)


@dataclass(frozen=True)
class AffineFit:
    """The map solved from control points: ``matrix`` (2, 3), its RMS residual in chromaticity units, and
    ``success`` False (with ``message``) for points too few or on one line."""

    matrix: np.ndarray
    success: bool
    message: str
    residual_rms: float
    pairs: int


def solve_affine(source: np.ndarray, target: np.ndarray) -> AffineFit:
    """The affine map taking ``source`` (n, 2) chromaticities to ``target`` (n, 2): exact for three pairs not on
    one line, least squares for more. The points are centred on the sources' mean and scaled to unit RMS
    before solving (and the map undone after), and the design's rank is checked."""
    src, dst = np.asarray(source, dtype=float), np.asarray(target, dtype=float)
    if src.ndim != 2 or src.shape[1] != 2 or src.shape != dst.shape:
        raise ValueError(f"source and target must both be (n, 2), got {src.shape} and {dst.shape}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("control points must be finite")
    n = len(src)
    if n < 3:
        return AffineFit(IDENTITY.copy(), False, f"{n} control-point pairs: an affine map needs at least 3", np.nan,
                         n)
    centre = src.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((src - centre) ** 2, axis=1)))) or 1.0
    design = np.column_stack([(src - centre) / scale, np.ones(n)])
    singular = np.linalg.svd(design, compute_uv=False)
    if singular[-1] < RANK_TOLERANCE * singular[0]:
        return AffineFit(IDENTITY.copy(), False, "the source points lie on one line: three not on a line define "
                                                 "the map", np.nan, n)
    solution, *_ = np.linalg.lstsq(design, dst, rcond=None)  # (3, 2): rows a', b', t' of normalised coordinates
    linear = solution[:2].T / scale
    matrix = np.column_stack([linear, solution[2] - linear @ centre])
    residual = apply_affine(matrix, src) - dst
    return AffineFit(matrix, True, f"solved from {n} pairs", float(np.sqrt(np.mean(residual ** 2))), n)


def load_colour_library() -> None:
    """Import colour-science now (1-2 s on a busy machine): the server does so in the background at start, so
    the editor's first Delta E does not wait for it."""
    import colour  # noqa: F401


def linear_srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIELAB (..., 3) of linear sRGB (..., 3) relative to a white of 1 (D65) [colour]."""
    import colour  # imported on first use: the package takes about a second to import

    srgb = colour.RGB_COLOURSPACES["sRGB"]
    xyz = colour.RGB_to_XYZ(np.asarray(rgb, dtype=float), srgb, apply_cctf_decoding=False)
    return colour.XYZ_to_Lab(xyz, srgb.whitepoint)


def delta_e_2000(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """CIE Delta E 2000 [Sharma2005] between CIELAB colours (..., 3) (kL = kC = kH = 1)."""
    import colour

    return np.asarray(colour.delta_E(np.asarray(lab1, dtype=float), np.asarray(lab2, dtype=float),
                                     method="CIE 2000"), dtype=float)


def delta_e_at_angles(f_before: Callable[[np.ndarray, np.ndarray], np.ndarray],
                      f_after: Callable[[np.ndarray, np.ndarray], np.ndarray],
                      aspecular_deg: tuple[float, ...] = ASPECULAR_DEG) -> np.ndarray:
    """Delta E 2000 between two models ``f_hom(wi, wo)`` (1/sr) at each aspecular angle: (n,)."""
    before = linear_srgb_to_lab(radiance_factors(f_before, aspecular_deg))
    after = linear_srgb_to_lab(radiance_factors(f_after, aspecular_deg))
    return delta_e_2000(before, after)
