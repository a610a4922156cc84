"""Steps 3 and 4 of :func:`carpaint.board.detect_board`: the grid's axes among the lattice's bases, and the one
placement of the layout that sees the marker (the LEDs' identities)."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from carpaint.board.lattice import apply_homography, fit_homography
from carpaint.board.types import BoardNotFound
from carpaint.rig_layout import BOARD_GRID, BOARD_LEDS_M

HOLES_ALLOWED = 3  # missing LEDs among the found ones (inside their hull) that still make a solid patch ...
HOLES_FRACTION = 0.1  # ... or this fraction of the found ones

# The layout on the integer grid of pitch units: sites (122, 2), a lookup table site -> id
# over its bounding box.
LAYOUT = np.round(BOARD_LEDS_M / (BOARD_LEDS_M[1, 0] - BOARD_LEDS_M[0, 0])).astype(int)
_LAYOUT_LOW, _LAYOUT_HIGH = LAYOUT.min(axis=0), LAYOUT.max(axis=0)
_LAYOUT_LOOKUP = np.full(tuple(_LAYOUT_HIGH - _LAYOUT_LOW + 1), -1)
_LAYOUT_LOOKUP[tuple((LAYOUT - _LAYOUT_LOW).T)] = np.arange(len(LAYOUT))
_ROTATIONS = tuple(np.array(r) for r in ([[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]]))
# Changes of lattice basis tried when looking for the grid's axes: integer matrices with
# entries in [-3, 3] and determinant +1 (handedness is fixed separately).
_UNIMODULAR = np.array([m for m in itertools.product(range(-3, 4), repeat=4) if m[0] * m[3] - m[1] * m[2] == 1],
                       float).reshape(-1, 2, 2)


def grid_axes(sites: np.ndarray, image_points: np.ndarray) -> np.ndarray:
    """Lattice coordinates along the grid's axes, with the board's handedness."""
    homography = fit_homography(sites.astype(float), image_points)
    centre = sites.mean(axis=0)
    ends = apply_homography(homography, centre + np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    jacobian = np.stack([ends[1] - ends[0], ends[2] - ends[0]], axis=-1)
    # Image y points down: the board's (+x, +y) appear clockwise, so the Jacobian's
    # determinant is negative for lattice coordinates with the board's handedness.
    if np.linalg.det(jacobian) > 0:
        sites = sites[:, ::-1]
    transformed = np.einsum("kab,nb->kna", _UNIMODULAR, sites)
    size = np.prod(transformed.max(axis=1) - transformed.min(axis=1) + 1, axis=-1)
    best = np.flatnonzero(size == size.min())
    # Ties must be rotations of one another (the block's symmetry), else the axes are ambiguous.
    reference = _UNIMODULAR[best[0]]
    for other in best[1:]:
        relative = np.round(_UNIMODULAR[other] @ np.linalg.inv(reference))
        if not any(np.array_equal(relative, r) for r in _ROTATIONS):
            raise BoardNotFound("blobs do not form a grid: its axes are ambiguous")
    return np.round(transformed[best[0]]).astype(int)


def identify(sites: np.ndarray) -> np.ndarray:
    """Ids (m,) of the labelled blobs: the one placement of the board layout that sees the marker.

    A placement (one of four rotations and an offset) is consistent if every blob falls on
    an LED of the layout. Exactly one consistent placement must put a blob on the marker.
    Others that leave the marker unseen can fit too, since LEDs can be missing: a part of
    the block is also a part of a shifted block. Where the blobs form a solid patch (an
    occluder or the image border hides LEDs in one piece) such a placement would need an
    occluder shaped to hide one edge row of LEDs but its corner; where many LEDs are
    missing at random it is as likely as the marker's, since the true marker can be the
    missing one and a corner LED whose row is missing looks like it. The ids are then not
    known and nothing is returned.
    """
    candidates = []
    for rotation in _ROTATIONS:
        rotated = sites @ rotation.T
        low, high = _LAYOUT_LOW - rotated.min(axis=0), _LAYOUT_HIGH - rotated.max(axis=0)
        if np.any(high < low):
            continue
        offsets = np.stack(np.meshgrid(np.arange(low[0], high[0] + 1), np.arange(low[1], high[1] + 1),
                                       indexing="ij"), axis=-1).reshape(-1, 2)
        placed = rotated[None] + offsets[:, None] - _LAYOUT_LOW
        ids = _LAYOUT_LOOKUP[placed[..., 0], placed[..., 1]]  # (offsets, blobs), -1 off the layout
        candidates.extend(ids[np.all(ids >= 0, axis=1)])
    if not candidates:
        span = sites.max(axis=0) - sites.min(axis=0) + 1
        raise BoardNotFound(f"blobs do not form the board's grid: they span {span[0]} x {span[1]} sites, "
                            f"more than the {BOARD_GRID} x {BOARD_GRID} LEDs and the orientation marker")
    marker = len(BOARD_LEDS_M) - 1
    with_marker = [ids for ids in candidates if np.any(ids == marker)]
    if not with_marker:
        raise BoardNotFound("orientation marker not found")
    if len(with_marker) > 1:
        raise BoardNotFound(f"orientation ambiguous: {len(with_marker)} blobs could be the orientation marker")
    holes = _holes(sites)
    if len(candidates) > 1 and holes > max(HOLES_ALLOWED, HOLES_FRACTION * len(sites)):
        raise BoardNotFound(f"orientation ambiguous: {holes} LEDs missing among those found, so the blob taken "
                            f"for the orientation marker may be a corner LED")
    return with_marker[0]


def _holes(sites: np.ndarray) -> int:
    """Lattice sites inside the convex hull of the labelled sites that have no blob."""
    try:
        hull = ConvexHull(sites.astype(float))
    except QhullError:
        return 0  # collinear: no interior
    low, high = sites.min(axis=0), sites.max(axis=0)
    grid = np.stack(np.meshgrid(np.arange(low[0], high[0] + 1), np.arange(low[1], high[1] + 1),
                                indexing="ij"), axis=-1).reshape(-1, 2)
    inside = np.all(grid @ hull.equations[:, :2].T + hull.equations[:, 2] <= 1e-9, axis=1)
    return int(inside.sum()) - len(sites)
