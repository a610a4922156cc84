"""The dome's fixed physical layout, in metres in the sample frame (z = 0 is the sample
plane, the sample is the 10 x 10 cm square around the origin).

These are properties of the lab's hardware, shared by processing (which needs to know
where the reflectance standards are and which LED is which) and by the simulated dome
(which renders them). A rig whose layout differs overrides them in its geometric
calibration file (``carpaint.geometric``).
"""

from __future__ import annotations

import numpy as np

SAMPLE_SIZE_M = (0.1, 0.1)

# Four Lambertian reflectance standards in a row below the sample (y < 0), darkest first.
STANDARDS_ALBEDO = (0.023, 0.20, 0.50, 0.969)
STANDARDS_CENTRES_M = tuple((-0.045 + 0.03 * n, -0.07) for n in range(4))
STANDARD_SIZE_M = 0.02

# The 11 x 11 LED calibration board on an 8 mm pitch, centred on the sample, plus one
# orientation marker LED one pitch beyond the (+5, +5) corner along +x, which makes the
# grid's order unambiguous under rotation.
BOARD_PITCH_M = 0.008
BOARD_GRID = 11
BOARD_MARKER = (6, 5)  # in pitch units
BOARD_LEDS_M = np.array([(i * BOARD_PITCH_M, j * BOARD_PITCH_M) for j in range(-5, 6) for i in range(-5, 6)]
                        + [(BOARD_MARKER[0] * BOARD_PITCH_M, BOARD_MARKER[1] * BOARD_PITCH_M)])
"""(122, 2) LED positions on the board: row-major from (-5, -5) to (+5, +5), then the marker."""

# Each camera's flash sits at a fixed offset from its lens, in the camera's frame
# (x right, y down, z along the optical axis): 3 cm above the lens.
FLASH_OFFSET_CAMERA_M = np.array([0.0, -0.03, 0.0])


def flash_position(camera_position_m: np.ndarray, rotation_world_to_camera: np.ndarray) -> np.ndarray:
    """Where a camera's flash is, from the camera's pose."""
    return np.asarray(camera_position_m) + np.asarray(rotation_world_to_camera).T @ FLASH_OFFSET_CAMERA_M
