"""HDR to LDR: through a measured camera response curve (as the paper), or a standard tone curve.

* :func:`through_response` - what the lab's camera would have recorded: the linear image
  times an exposure is the camera's linear exposure (1 at saturation, the convention of
  :class:`carpaint.radiometric.ResponseCurve`), the inverse of the measured inverse
  response gives the 12-bit DN per channel (monotonic interpolation of the table), and
  DN / saturation is the 8-bit value. The rendering then looks like a photograph from
  the measuring camera, whose images the paint was fitted to [Rump2008].
* :func:`filmic` - for display without a calibration: the ACES filmic curve in
  Narkowicz's fit [Narkowicz2015], then the sRGB transfer function [IEC61966].
* :func:`auto_exposure` - the exposure that maps a high percentile of the luminance to
  saturation (an auto-exposure; equal scenes get equal exposures).

Domain: HDR images (H, W, 3), linear, >= 0. Range: uint8 (H, W, 3).

References
----------
[Rump2008] M. Rump et al., CGF 27(2), 2008, section 6 (tone mapping with the camera's response).
[Narkowicz2015] K. Narkowicz, "ACES Filmic Tone Mapping Curve", 2015.
[IEC61966] IEC 61966-2-1:1999, sRGB.
"""

from __future__ import annotations

import numpy as np

from carpaint.radiometric import ResponseCurve
from carpaint.render.envmap import LUMINANCE


def auto_exposure(image: np.ndarray, *, percentile: float = 99.5) -> float:
    """Exposure such that the ``percentile`` of the image's luminance reaches 1."""
    lum = np.asarray(image, float) @ LUMINANCE
    level = float(np.percentile(lum[np.isfinite(lum)], percentile)) if np.isfinite(lum).any() else 0.0
    return 1.0 / level if level > 0 else 1.0


def through_response(image: np.ndarray, curve: ResponseCurve, *, exposure: float) -> np.ndarray:
    """The 8-bit image the camera of ``curve`` records at ``exposure`` (linear x exposure = 1 saturates)."""
    if not (np.isfinite(exposure) and exposure > 0):
        raise ValueError(f"exposure must be finite and > 0, got {exposure}")
    linear = np.clip(np.asarray(image, float) * exposure, 0.0, None)
    dn = np.empty(linear.shape)
    levels = np.arange(curve.inverse.shape[1], dtype=float)
    for c in range(3):
        # The inverse table is non-decreasing: its inverse is an interpolation with x = exposure.
        table, first = np.unique(curve.inverse[c], return_index=True)
        dn[..., c] = np.interp(linear[..., c], table, levels[first])
    return np.round(np.clip(dn / curve.saturation_dn, 0.0, 1.0) * 255).astype(np.uint8)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function of linear values in [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def filmic(image: np.ndarray, *, exposure: float) -> np.ndarray:
    """ACES filmic (Narkowicz's fit) then sRGB, to 8 bits."""
    x = np.clip(np.asarray(image, float) * exposure, 0.0, None)
    mapped = (x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14)
    return np.round(srgb_encode(mapped) * 255).astype(np.uint8)


TONE_CURVES = ("response", "filmic")
