"""A paint's colour at the aspecular angles of multi-angle colour measurement: near specular, 45 degrees, flop.

Multi-angle instruments for effect paints light the panel at 45 degrees from the normal
and view it in the plane of incidence at *aspecular* angles, measured from the mirror
direction towards the light: 15 degrees (near specular, the face), 45 degrees (the
panel seen from the normal) and 110 degrees (the flop, 65 degrees from the normal on the
light's side) [ASTME2194]. A metallic is bright at 15 degrees and dark at 110; a pearl
also changes hue. The dashboard's list of materials shows these three colours as a swatch.

The colour is the model's radiance factor ``pi * f_hom(wi, wo)`` (1 for a perfect white
diffuser under the same light, eq. 4 of DESIGN.md), in the camera's linear RGB, treated
as linear sRGB. For display it is scaled down, keeping its hue, where a channel exceeds
1 (a highlight), then sRGB-encoded [IEC61966].

Domain: aspecular angles in degrees in (0, incidence + 90) (the camera above the
horizon); incidence in [0, 90). Range: radiance factors >= 0, unbounded (a gloss peak);
display colours in [0, 1].

References
----------
[ASTME2194] ASTM E2194, "Standard Practice for Multiangle Color Measurement of Metal Flake
    Pigmented Materials" (aspecular angles 15, 45 and 110 degrees at 45 degrees' incidence).
[IEC61966] IEC 61966-2-1:1999, sRGB.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from carpaint.render.tonemap import srgb_encode

ASPECULAR_DEG = (15.0, 45.0, 110.0)
INCIDENCE_DEG = 45.0


def aspecular_directions(aspecular_deg: np.ndarray | tuple[float, ...] = ASPECULAR_DEG, *,
                         incidence_deg: float = INCIDENCE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """``(wi, wo)``, each ``(..., 3)``: the light at ``incidence_deg`` on the -x side, the camera at each
    aspecular angle from the mirror direction towards the light, in the x-z plane (``carpaint.frame``)."""
    gamma = np.radians(np.asarray(aspecular_deg, dtype=float))
    incidence = np.radians(float(incidence_deg))
    if not 0 <= incidence < np.pi / 2:
        raise ValueError(f"incidence_deg must be in [0, 90), got {incidence_deg}")
    if not np.all(np.isfinite(gamma) & (gamma > 0) & (gamma < incidence + np.pi / 2)):
        raise ValueError(f"aspecular_deg must be in (0, {incidence_deg + 90:g}) degrees (the camera above the "
                         f"horizon), got {aspecular_deg}")
    view = incidence - gamma  # the camera's polar angle, positive on the mirror side (+x)
    wo = np.stack([np.sin(view), np.zeros_like(view), np.cos(view)], axis=-1)
    wi = np.broadcast_to(np.array([-np.sin(incidence), 0.0, np.cos(incidence)]), wo.shape)
    return wi, wo


def radiance_factors(f_hom: Callable[[np.ndarray, np.ndarray], np.ndarray],
                     aspecular_deg: np.ndarray | tuple[float, ...] = ASPECULAR_DEG, *,
                     incidence_deg: float = INCIDENCE_DEG) -> np.ndarray:
    """``pi * f_hom`` at each aspecular angle: ``(..., 3)`` linear RGB (``f_hom(wi, wo)`` in 1/sr, eq. 4)."""
    wi, wo = aspecular_directions(aspecular_deg, incidence_deg=incidence_deg)
    return np.pi * np.asarray(f_hom(wi, wo), dtype=float)


def display_colours(radiance_factor: np.ndarray) -> np.ndarray:
    """Radiance factors ``(..., 3)`` as sRGB-encoded colours in [0, 1]: scaled down, hue kept, where a channel
    exceeds 1; negative or non-finite values as 0."""
    rgb = np.nan_to_num(np.asarray(radiance_factor, dtype=float), nan=0.0, posinf=0.0, neginf=0.0).clip(0.0, None)
    peak = rgb.max(axis=-1, keepdims=True)
    return srgb_encode(rgb / np.maximum(peak, 1.0))


def hex_colours(colours: np.ndarray) -> list[str]:
    """Colours ``(n, 3)`` in [0, 1] as ``#rrggbb``."""
    codes = np.round(np.clip(np.asarray(colours, dtype=float), 0.0, 1.0) * 255).astype(int).reshape(-1, 3)
    return [f"#{r:02x}{g:02x}{b:02x}" for r, g, b in codes]
