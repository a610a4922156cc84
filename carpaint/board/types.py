"""What board detection returns, and how it refuses an image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class BoardNotFound(ValueError):
    """The image does not show the LED board well enough to identify its LEDs; the message says why."""


@dataclass(frozen=True)
class BoardDetection:
    """Identified LEDs of the calibration board in one image.

    points_px: (N, 2) float64 sub-pixel LED centres in OpenCV pixel coordinates (the centre
        of pixel column i, row j is (i, j)).
    ids: (N,) int row indices into ``rig_layout.BOARD_LEDS_M`` (0..121, 121 the marker), unique.
    board_m: (N, 2) float64 board-plane positions of those LEDs, ``BOARD_LEDS_M[ids]``.
    homography: (3, 3) board plane (metres) -> image (px), fitted to all N LEDs.
    residual_px: RMS distance of the centres from the homography's prediction.
    spacing_px: smallest image distance between neighbouring identified LEDs (along the
        board's axes and diagonals), from the homography.
    blob_count: candidate blobs found in the image (LEDs and anything else).
    """

    points_px: np.ndarray
    ids: np.ndarray
    board_m: np.ndarray
    homography: np.ndarray
    residual_px: float
    spacing_px: float
    blob_count: int
