"""Detection and identification of the LED calibration board in one camera image.

The board (:mod:`carpaint.rig_layout`) is an 11 x 11 grid of LEDs on an 8 mm pitch plus
one orientation marker LED one pitch beyond the (+5, +5) corner along +x. Geometric
calibration needs, for every camera and board pose, the sub-pixel image position of each
LED *and which LED it is*. :func:`detect_board` finds both from the image alone (no
camera model), for any in-plane rotation, perspective, missing LEDs and occlusion, and
raises :class:`BoardNotFound` with the reason rather than return ids it cannot vouch for.

1. **Blobs.** The mean of the colour channels less its background by reconstruction: a
   grey opening with a 5 px disc removes everything narrower than the disc (one LED, or a
   row of LEDs merged into a line by foreshortening), geodesic dilation under the image
   then restores the large structures it clipped, so the reflectance standards vanish
   corners and all (a plain opening leaves their corners as LED-like specks). Local
   maxima above a noise floor and a fraction of the typical LED peak are candidates;
   maxima on one flat (saturated) top are merged; large flat blobs are remnants of a
   standard. Centres are intensity-weighted centroids of the top-hat in a 5 x 5 window
   (3 x 3 among neighbours closer than 4 px).
2. **Lattice.** The blobs' mean lattice vectors come from the power spectrum of the
   top-hat image, which peaks on the reciprocal lattice (immune to the centroids' small
   errors, which in crowded views make neighbour distances alternate between whole
   pixels). Refitted at a seed near the middle, they start a labelling of blobs with
   integer lattice coordinates that grows ring by ring: a model of the patch labelled so
   far (affine while it is small, then a homography, exact for a plane) predicts the
   sites up to two steps beyond it, and a blob within 0.35 lattice steps along both local
   axes takes a site, so single missing LEDs are bridged. A homography over all labels
   then re-predicts every site. Blobs much dimmer or brighter than their lattice
   neighbours (LEDs cut by an occluder, slivers of a standard) are dropped.
3. **Grid axes.** The unimodular change of lattice basis that packs the blobs into the
   smallest axis-aligned box gives the board's axes (a diagonal can be the shortest
   lattice vector); the handedness comes from the homography, since the cameras always
   see the board's front.
4. **Identity.** A placement of the layout (one of four rotations and an offset) is
   consistent if every blob falls on an LED of it. Exactly one consistent placement must
   see the marker, and if others fit too (LEDs can be missing) the found LEDs must form
   a solid patch, else the marker may be a corner LED whose row is missing.
5. **Centres and checks.** Each LED's centroid is taken again in its Voronoi cell of the
   image lattice at the homography's prediction (a square window reaches into a close
   neighbour on one side and pulls the centroid towards it). LEDs far from the final
   homography are dropped. The result is refused if the board is seen nearly edge-on,
   if neighbouring LEDs are closer than 2 px (the sampling limit) or not separated by a
   dip in the light between them (aliased rows of LEDs can fake a coarser lattice), or
   if the homography is not that of a square grid seen through a pinhole camera.

Centres are in OpenCV pixel coordinates: the centre of pixel (column i, row j) is (i, j).

References
----------
Vincent 1993 (morphological reconstruction); Hartley & Zisserman 2004, section 4.4
(normalised DLT homography), section 8.8 (the image of the absolute conic constrains a
plane's homography); Cohen 1993, section 2.6.1 (Lagrange-Gauss lattice reduction).
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from carpaint.rig_layout import BOARD_GRID, BOARD_LEDS_M

log = logging.getLogger(__name__)

OPENING_DIAMETER_PX = 5  # wider than a line of merged LEDs (~3 px), narrower than a standard seen obliquely
RECONSTRUCTION_STEPS = 12  # geodesic dilations: enough to restore a standard's corners
PEAK_SNR = 6.0  # candidate peaks stand this many pixel-noise sigmas above the background
PEAK_FRACTION = 0.2  # ... and above this fraction of the typical LED peak
REFERENCE_PEAKS = 60  # the typical LED peak is the median of this many brightest peaks
PLATEAU_REACH_PX = 5.0  # peaks this close ...
PLATEAU_RATIO = 0.85  # ... with no dip below this fraction of the lower one between them are one LED
FLAT_MIN_AREA_PX = 8  # a blob at least this large (and FLAT_AREA_FACTOR times the typical blob) ...
FLAT_AREA_FACTOR = 3.0
FLAT_MEAN_RATIO = 0.8  # ... whose mean is this close to its peak is a plateau, not an LED
CROWDED_PX = 4.0  # nearer neighbours than this shrink the centroid window from 5 x 5 to 3 x 3
MATCH_TOLERANCE = 0.35  # a blob takes a predicted site within this many lattice steps along both axes
OUTLIER_PX = 0.5  # an identified LED farther than this from the homography ...
OUTLIER_FACTOR = 4.0  # ... and this many times the median distance is dropped
SQUARE_TOLERANCE = 0.35  # |log aspect| + |cos angle| of the board's axes as the homography sees them
CELL_ITERATIONS = 2  # placements of the identified LEDs' Voronoi cells, each from a refitted homography
TRUNCATED_FRACTION = 0.5  # a blob with less light than this fraction of its lattice neighbours' is cut off ...
OVERBRIGHT_FACTOR = 2.0  # ... and one with more than this many times theirs is not an LED
MAX_FORESHORTENING = 10.0  # ratio of the homography's singular values: about 84 degrees from the board normal
MIN_SPACING_PX = 2.0  # identified LEDs closer than this are not trusted (a 2 px period is the sampling limit)
MIN_BASIS_PX = 1.5  # a lattice vector shorter than this is not an LED lattice
MAX_BRIDGE_RATIO = 0.45  # light halfway between neighbouring LEDs above this fraction of theirs: not resolved
MAX_GROW_ROUNDS = 40
SEEDS = 6  # growths tried from the blobs nearest the middle; the largest labelling wins
ENVELOPE_CYCLES = 4.0  # spectral peaks below this many cycles across the blob cloud are its envelope
OFF_LATTICE_UNITS = 0.4  # a blob this many lattice steps off every site lies between LEDs
OFF_LATTICE_FRACTION = 0.05  # more such blobs inside the board than this: not the board's lattice

HOLES_ALLOWED = 3  # missing LEDs among the found ones (inside their hull) that still make a solid patch ...
HOLES_FRACTION = 0.1  # ... or this fraction of the found ones

# The layout on the integer grid of pitch units: sites (122, 2), a lookup table site -> id
# over its bounding box.
_LAYOUT = np.round(BOARD_LEDS_M / (BOARD_LEDS_M[1, 0] - BOARD_LEDS_M[0, 0])).astype(int)
_LAYOUT_LOW, _LAYOUT_HIGH = _LAYOUT.min(axis=0), _LAYOUT.max(axis=0)
_LAYOUT_LOOKUP = np.full(tuple(_LAYOUT_HIGH - _LAYOUT_LOW + 1), -1)
_LAYOUT_LOOKUP[tuple((_LAYOUT - _LAYOUT_LOW).T)] = np.arange(len(_LAYOUT))
_SQUARE_3 = np.ones((3, 3), np.uint8)
# A disc symmetric under 90-degree rotations (OpenCV's MORPH_ELLIPSE is not), so that a
# rotated image gives the rotated result.
_DISC = (np.hypot(*np.mgrid[-(OPENING_DIAMETER_PX // 2): OPENING_DIAMETER_PX // 2 + 1,
                            -(OPENING_DIAMETER_PX // 2): OPENING_DIAMETER_PX // 2 + 1])
         <= OPENING_DIAMETER_PX / 2).astype(np.uint8)
_ROTATIONS = tuple(np.array(r) for r in ([[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]]))
# Changes of lattice basis tried when looking for the grid's axes: integer matrices with
# entries in [-3, 3] and determinant +1 (handedness is fixed separately).
_UNIMODULAR = np.array([m for m in itertools.product(range(-3, 4), repeat=4) if m[0] * m[3] - m[1] * m[2] == 1],
                       float).reshape(-1, 2, 2)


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


def detect_board(image: np.ndarray, *, min_leds: int = 40) -> BoardDetection:
    """Find and identify the LEDs of the calibration board in one frame.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
        The frame, any real dtype (the simulated dome's are 12-bit uint16 RGB); the LEDs
        must be brighter than their surroundings. Colour channels are averaged.
    min_leds : int, keyword-only
        Fewest identified LEDs (marker included) to accept.

    Returns
    -------
    BoardDetection

    Raises
    ------
    BoardNotFound
        No board, too few LEDs, blobs that do not form the board's grid, the orientation
        marker not found, or an ambiguous labelling; the message says which.
    ValueError, TypeError
        For an image that is not a finite 2-d or 3-d real array, or a bad ``min_leds``.

    References
    ----------
    Vincent 1993; Hartley & Zisserman 2004.
    """
    intensity = _intensity(image)
    if not isinstance(min_leds, (int, np.integer)) or isinstance(min_leds, bool) or min_leds < 4:
        raise ValueError(f"min_leds must be an integer >= 4, got {min_leds!r}")
    top = _top_hat(intensity)
    points, peaks = _find_blobs(top, intensity)
    count = len(points)
    if count < min_leds:
        raise BoardNotFound(f"only {count} bright blobs found, fewer than the {min_leds} LEDs required")
    basis = _lattice_basis(top, points, peaks)
    if basis is None:
        raise BoardNotFound(f"blobs do not form a grid: no lattice in the image of the {count} blobs")
    sites, members = _label_lattice(points, basis)
    if len(members) < min_leds:
        raise BoardNotFound(f"blobs do not form a grid: only {len(members)} of {count} blobs lie on one lattice")
    sites, members = _drop_odd_light(top, sites, members, points)
    if len(members) < min_leds:
        raise BoardNotFound(f"only {len(members)} of {len(BOARD_LEDS_M)} LEDs found (at least {min_leds} needed)")
    sites = _grid_axes(sites, points[members])
    ids = _identify(sites)
    order = np.argsort(ids)
    ids, points = ids[order], points[members][order]
    points = _cell_centroids(top, ids, points)
    ids, points, homography = _drop_outliers(ids, points)
    if len(ids) < min_leds:
        raise BoardNotFound(f"only {len(ids)} of {len(BOARD_LEDS_M)} LEDs found (at least {min_leds} needed)")
    board_m = BOARD_LEDS_M[ids]
    residual = np.sqrt(np.mean(np.sum((_apply(homography, board_m) - points) ** 2, axis=-1)))
    log.debug("board: %d LEDs identified of %d blobs, residual %.3f px", len(ids), count, residual)
    spacing = _check_resolved(top, homography, ids)
    _check_square(homography, intensity.shape)
    return BoardDetection(points_px=points, ids=ids, board_m=board_m, homography=homography,
                          residual_px=float(residual), spacing_px=float(spacing), blob_count=count)


def _cell_centroids(top: np.ndarray, ids: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Centroid (n, 2) of each identified LED's light in its own lattice cell.

    The cell is the LED's Voronoi cell in the image lattice (bounded halfway to each of
    its nearest neighbours, from the homography's local Jacobian) around the position the
    homography predicts, cut to 5 x 5 px, each pixel weighted by the fraction of it inside
    the cell. Where foreshortening packs LEDs 2-3 px apart a square window reaches into a
    neighbour on one side only (integer windows, non-integer spacing) and pulls the
    centroid towards it; the cell stops halfway to every neighbour, on every side. It is
    not re-centred on its own centroid, which would let a cell whose LED is mostly hidden
    walk towards a bright neighbour; instead the homography is refitted and the cells
    placed again.
    """
    sites = _LAYOUT[ids].astype(float)
    half = 2
    dy, dx = np.mgrid[-half: half + 1, -half: half + 1]
    offsets = np.stack([dx.ravel(), dy.ravel()], axis=-1)  # (25, 2)
    sub = (np.arange(3) - 1.0) / 3
    sub = np.stack(np.meshgrid(sub, sub), axis=-1).reshape(-1, 2)  # (9, 2) within a pixel
    padded = np.pad(np.maximum(top, 0.0), half + 1).astype(np.float64)
    size = np.array(top.shape[::-1])
    centres = points
    for _ in range(CELL_ITERATIONS):
        homography = _fit_homography(BOARD_LEDS_M[ids], centres)
        model = _board_model(homography)
        predicted, jacobian = model(sites), _jacobian(model, sites)  # px, px per board step
        # The Voronoi cell's faces are halfway along the reduced basis vectors and their sum
        # and difference; as board steps they are the same all over the board.
        middle = np.argmin(np.linalg.norm(sites - sites.mean(axis=0), axis=-1))
        _, steps = _reduce(jacobian[middle], coefficients=True)
        steps = np.stack([steps[:, 0], steps[:, 1], steps[:, 0] + steps[:, 1], steps[:, 0] - steps[:, 1]])
        faces = np.einsum("nab,kb->nka", jacobian, steps)  # (n, 4, 2) px
        reach = 0.5 * np.sum(faces**2, axis=-1)  # |x . v| <= |v|^2 / 2 inside the cell
        pixel = np.round(predicted).astype(int)[:, None] + offsets  # (n, 25, 2)
        inside = np.all((pixel >= 0) & (pixel < size), axis=-1)
        value = padded[pixel[..., 1] + half + 1, pixel[..., 0] + half + 1] * inside
        # Projections of the 9 points of each of the 25 pixels onto the 4 face normals: the
        # pixel centre's projection plus the sub-pixel offset's, (n, 25, 1, 4) + (n, 1, 9, 4).
        centre = np.einsum("npa,nka->npk", pixel - predicted[:, None], faces)[:, :, None]
        along = np.abs(centre + np.einsum("sa,nka->nsk", sub, faces)[:, None])
        coverage = np.mean(np.all(along <= reach[:, None, None, :], axis=-1), axis=-1)  # (n, 25)
        weight = value * coverage
        total = weight.sum(axis=1)
        moved = np.sum(weight[..., None] * pixel, axis=1) / np.where(total > 0, total, 1.0)[:, None]
        centres = np.where((total > 0)[:, None], moved, centres)
    return centres


def _drop_odd_light(top: np.ndarray, sites: np.ndarray, members: np.ndarray,
                    points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop labelled blobs much dimmer or brighter than their lattice neighbours.

    The LEDs' brightness varies smoothly over the board. A much dimmer blob is an LED cut
    by an occluder or the image border (its centroid is that of the part left in view); a
    much brighter one is not an LED (a sliver of a reflectance standard behind the tilted
    board). Either can land on a lattice site beyond the board's edge and pose as the marker.
    """
    pixel = np.round(points[members]).astype(int)
    padded = np.pad(np.maximum(top, 0.0), 1)
    light = sum(padded[pixel[:, 1] + 1 + dy, pixel[:, 0] + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1))
    near = np.abs(sites[:, None] - sites[None]).max(axis=-1) <= 2
    reference = np.nanmedian(np.where(near, light[None], np.nan), axis=1)
    keep = (light >= TRUNCATED_FRACTION * reference) & (light <= OVERBRIGHT_FACTOR * reference)
    return sites[keep], members[keep]


def _drop_outliers(ids: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop LEDs far from the board homography (cut by an occluder's edge, merged with a neighbour).

    Returns the kept ids, their centres and the homography (board metres -> px) fitted to them.
    """
    board_m = BOARD_LEDS_M[ids]
    keep = np.ones(len(ids), bool)
    for _ in range(3):
        homography = _fit_homography(board_m[keep], points[keep])
        error = np.linalg.norm(_apply(homography, board_m) - points, axis=-1)
        within = error <= max(OUTLIER_PX, OUTLIER_FACTOR * np.median(error[keep]))
        if np.array_equal(within, keep) or within.sum() < 4:
            break
        keep = within
    return ids[keep], points[keep], _fit_homography(board_m[keep], points[keep])


def _check_square(homography: np.ndarray, shape: tuple[int, ...]) -> None:
    """Raise unless the homography is that of a square grid seen by a pinhole camera.

    With square pixels and the principal point at the image centre, H = K [r1 r2 t] with
    K = diag(f, f, 1) after moving the origin to the centre: for some focal length f the
    first two columns, unscaled by K, must be orthogonal and of equal length. A labelling
    that has slipped or aliased by a row gives a rectangle or a parallelogram instead.
    """
    height, width = shape[:2]
    centre = np.array([[1.0, 0.0, (width - 1) / 2], [0.0, 1.0, (height - 1) / 2], [0.0, 0.0, 1.0]])
    columns = np.linalg.solve(centre, homography)[:, :2]
    focal = np.geomspace(0.05, 50.0, 240) * max(width, height)
    rays = columns[None] / np.stack([focal, focal, np.ones_like(focal)], axis=-1)[:, :, None]
    a, b = rays[..., 0], rays[..., 1]
    na = np.maximum(np.linalg.norm(a, axis=-1), 1e-300)
    nb = np.maximum(np.linalg.norm(b, axis=-1), 1e-300)
    deviation = np.abs(np.log(na / nb)) + np.abs(np.sum(a * b, axis=-1) / (na * nb))
    if deviation.min() > SQUARE_TOLERANCE:
        raise BoardNotFound(f"blobs do not form the image of a square grid (off by {deviation.min():.2f}): "
                            "the labelling is not trusted")


def _check_resolved(top: np.ndarray, homography: np.ndarray, ids: np.ndarray) -> float:
    """The identified LEDs' smallest spacing (px); raises if neighbouring LEDs are not resolved.

    Seen within a few degrees of edge-on (one board axis foreshortened ten times more than
    the other), closer than 2 px (the sampling limit along a pixel axis), or where the
    light halfway between neighbours (at the positions the identification predicts) is
    close to theirs, rows of LEDs are lines: a labelling can slip by a row, or aliasing
    can fake a coarser lattice, unnoticed.
    """
    sites = _LAYOUT[ids]
    model = _board_model(homography)
    singular = np.linalg.svd(_jacobian(model, sites), compute_uv=False)  # (n, 2)
    foreshortening = float(np.max(singular[:, 0] / np.maximum(singular[:, 1], 1e-12)))
    if foreshortening > MAX_FORESHORTENING:
        raise BoardNotFound(f"board seen nearly edge-on: its axes foreshortened {foreshortening:.0f}:1 "
                            f"(at most {MAX_FORESHORTENING:g}:1)")
    spacing = float(_model_spacing(model, sites).min())
    if spacing < MIN_SPACING_PX:
        raise BoardNotFound(f"LEDs too close to tell apart: {spacing:.2f} px between neighbours, "
                            f"{MIN_SPACING_PX:g} px needed")
    ratios = []
    for step in ((1, 0), (0, 1), (1, 1), (1, -1)):
        pairs = sites[_contains(sites, sites + step) & (ids < len(BOARD_LEDS_M) - 1)]
        pairs = pairs[_contains(_LAYOUT[:-1], pairs + step)]
        if not len(pairs):
            continue
        ends = [_sample(top, model(pairs)), _sample(top, model(pairs + step))]
        middle = _sample(top, model(pairs + 0.5 * np.array(step)))
        ratios.append(np.median(middle / np.maximum(0.5 * (ends[0] + ends[1]), 1e-12)))
    if ratios and max(ratios) > MAX_BRIDGE_RATIO:
        raise BoardNotFound(f"LEDs too close to tell apart: the light between neighbours is {max(ratios):.0%} "
                            f"of theirs ({spacing:.2f} px apart)")
    return spacing


def _board_model(homography: np.ndarray):
    """Image position (px) of board sites in pitch units, from a board (metres) -> image homography."""
    pitch_m = BOARD_LEDS_M[1, 0] - BOARD_LEDS_M[0, 0]

    def model(sites: np.ndarray) -> np.ndarray:
        return _apply(homography, np.asarray(sites, float) * pitch_m)

    return model


def _sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at (x, y) pixel coordinates."""
    p = points.astype(np.float32)
    return cv2.remap(image, p[:, :1].T.copy(), p[:, 1:].T.copy(), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0.0).ravel()


# --------------------------------------------------------------------------- blobs
def _intensity(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 3:
        if image.shape[-1] < 1:
            raise ValueError(f"image must have at least one channel, got shape {image.shape}")
        image = image.mean(axis=-1, dtype=np.float64 if image.dtype == np.float64 else np.float32)
    elif image.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
    if not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
        raise TypeError(f"image must be a real array, got dtype {image.dtype}")
    if min(image.shape) < 3:
        raise ValueError(f"image must be at least 3 x 3 pixels, got shape {image.shape}")
    intensity = image.astype(np.float32)
    if not np.all(np.isfinite(intensity)):
        raise ValueError("image must be finite")
    return intensity


def _top_hat(intensity: np.ndarray) -> np.ndarray:
    """The image less its background by reconstruction: point sources and thin lines stay."""
    background = cv2.morphologyEx(intensity, cv2.MORPH_OPEN, _DISC)
    for _ in range(RECONSTRUCTION_STEPS):
        grown = np.minimum(cv2.dilate(background, _SQUARE_3), intensity)
        if np.array_equal(grown, background):
            break
        background = grown
    return intensity - background


def _find_blobs(top: np.ndarray, intensity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel centres (n, 2) (x, y) and top-hat peaks (n,) of the LED-like blobs.

    Every step treats the image's two axes alike (no raster-order tie-breaks), so a
    rotated image gives the rotated blobs.
    """
    # Pixel noise from the differences of neighbouring pixels (robust to the few edges and LEDs).
    steps = np.r_[np.diff(intensity, axis=0).ravel(), np.diff(intensity, axis=1).ravel()]
    noise = 1.4826 * np.median(np.abs(steps)) / np.sqrt(2.0)
    floor = max(PEAK_SNR * noise, 1e-6 * float(np.abs(intensity).max()), np.finfo(np.float32).tiny)
    local_max = (top >= cv2.dilate(top, _SQUARE_3)) & (top > floor)
    if not local_max.any():
        return np.zeros((0, 2)), np.zeros(0)
    # A plateau (equal neighbouring maxima, a saturated LED) is one peak, at its middle.
    count, plateau, _, middles = cv2.connectedComponentsWithStats(local_max.astype(np.uint8), connectivity=8)
    ys, xs = np.nonzero(local_max)
    values = np.zeros(count)
    values[plateau[ys, xs]] = top[ys, xs]
    peaks, values = middles[1:], values[1:]
    reference = np.median(np.sort(values)[-REFERENCE_PEAKS:])
    threshold = max(floor, PEAK_FRACTION * reference)
    keep = values > threshold
    peaks, values = _merge_plateaus(top, peaks[keep], values[keep])
    if not len(peaks):
        return np.zeros((0, 2)), np.zeros(0)
    # Large flat blobs are what is left of a reflectance standard, not LEDs.
    count, labels, stats, _ = cv2.connectedComponentsWithStats((top > 0.5 * threshold).astype(np.uint8),
                                                                connectivity=8)
    sums = np.bincount(labels.ravel(), weights=top.ravel(), minlength=count)
    pixel = np.clip(np.round(peaks).astype(int), 0, np.array(top.shape[::-1]) - 1)
    blob = labels[pixel[:, 1], pixel[:, 0]]
    area = stats[blob, cv2.CC_STAT_AREA]
    large = np.maximum(FLAT_MIN_AREA_PX, FLAT_AREA_FACTOR * np.median(area))
    # A clipped (saturated) LED is flat too: its top reaches the image's highest value.
    clipped = intensity[pixel[:, 1], pixel[:, 0]] >= intensity.max()
    flat = (blob > 0) & (area >= large) & (sums[blob] / area >= FLAT_MEAN_RATIO * values) & ~clipped
    peaks, values = peaks[~flat], values[~flat]
    if not len(peaks):
        return np.zeros((0, 2)), np.zeros(0)
    return _centroids(np.maximum(top, 0.0), peaks), values


def _merge_plateaus(top: np.ndarray, peaks: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One peak for each LED whose top is flat (a saturated channel) with noise maxima on it.

    Two peaks a few pixels apart are one LED when the light between them never drops much
    below the lower of the two; neighbouring LEDs always leave a dip between them. Each
    group of such peaks becomes one at their value-weighted mean position.
    """
    if len(peaks) < 2:
        return peaks, values
    pairs = cKDTree(peaks).query_pairs(PLATEAU_REACH_PX, output_type="ndarray")
    if not len(pairs):
        return peaks, values
    fractions = np.linspace(0.25, 0.75, 3)
    between = peaks[pairs[:, :1]] + fractions[None, :, None] * (peaks[pairs[:, 1:]] - peaks[pairs[:, :1]])
    lowest = _sample(top, between.reshape(-1, 2)).reshape(len(pairs), -1).min(axis=1)
    same = pairs[lowest >= PLATEAU_RATIO * np.minimum(values[pairs[:, 0]], values[pairs[:, 1]])]
    if not len(same):
        return peaks, values
    graph = coo_matrix((np.ones(len(same)), (same[:, 0], same[:, 1])), shape=(len(peaks), len(peaks)))
    _, group = connected_components(graph, directed=False)
    weight = np.bincount(group, weights=values)
    merged = np.stack([np.bincount(group, weights=values * peaks[:, k]) for k in (0, 1)], axis=-1) / weight[:, None]
    highest = np.zeros(len(weight))
    np.maximum.at(highest, group, values)
    return merged, highest


def _centroids(weight: np.ndarray, peaks: np.ndarray) -> np.ndarray:
    """Intensity-weighted centroids around the peaks (x, y), in a window that shrinks for crowded peaks.

    The window holds the pixels within half + 1/2 px of the peak along each axis, so that
    it is symmetric about a peak between pixels (a saturated plateau's middle).
    """
    if len(peaks) > 1:
        nearest = cKDTree(peaks).query(peaks, k=2)[0][:, 1]
    else:
        nearest = np.full(1, np.inf)
    pad = 3
    padded = np.pad(weight, pad).astype(np.float64)
    centres = peaks.astype(np.float64).copy()
    for half, chosen in ((2, nearest >= CROWDED_PX), (1, nearest < CROWDED_PX)):
        if not chosen.any():
            continue
        base = np.floor(peaks[chosen]).astype(int) - half - 1  # (m, 2) lowest candidate pixel
        grid = np.arange(2 * half + 3)
        px, py = base[:, :1] + grid, base[:, 1:] + grid  # (m, k) candidate columns and rows
        in_x = np.abs(px - peaks[chosen, :1]) <= half + 0.5 + 1e-9
        in_y = np.abs(py - peaks[chosen, 1:]) <= half + 0.5 + 1e-9
        rows = np.clip(py + pad, 0, padded.shape[0] - 1)
        cols = np.clip(px + pad, 0, padded.shape[1] - 1)
        window = padded[rows[:, :, None], cols[:, None, :]] * (in_y[:, :, None] & in_x[:, None, :])
        total = window.sum(axis=(1, 2))
        ok = total > 0
        cx = (window * px[:, None, :]).sum(axis=(1, 2)) / np.where(ok, total, 1.0)
        cy = (window * py[:, :, None]).sum(axis=(1, 2)) / np.where(ok, total, 1.0)
        centres[chosen] = np.where(ok[:, None], np.stack([cx, cy], axis=-1), centres[chosen])
    return centres


# --------------------------------------------------------------------------- lattice
def _label_lattice(points: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer lattice coordinates (m, 2) of the blobs that lie on one lattice, and their indices (m,)."""
    tree = cKDTree(points)
    middle = np.median(points, axis=0)
    order = np.argsort(np.linalg.norm(points - middle, axis=-1), kind="stable")
    best = (np.zeros((0, 2), int), np.zeros(0, int))
    for seed in order[:SEEDS]:
        local = _local_basis(points, tree, seed, basis)
        if local is None:
            continue
        sites, members = _grow(points, tree, seed, local)
        if len(members) > len(best[1]):
            best = (sites, members)
        if len(members) >= 0.9 * len(points):
            break
    sites, members = best
    if len(members) < 4:
        return sites, members
    sites, members = _refine(points, tree, sites, members)
    _check_off_lattice(points, sites, members)
    return sites, members


def _lattice_basis(top: np.ndarray, points: np.ndarray, peaks: np.ndarray) -> np.ndarray | None:
    """The blobs' mean lattice vectors (columns of a 2 x 2 matrix, Lagrange-reduced), from the image's spectrum.

    The LEDs' image is periodic: its power spectrum peaks on the reciprocal lattice. The
    two strongest non-collinear peaks beyond the board's envelope (frequencies below a few
    cycles per board width, along each axis of the blob cloud) are reciprocal basis vectors
    k1, k2, and the lattice basis is [k1 k2]^-T. Unlike the nearest-neighbour vectors of the
    blob centres this is immune to the centroids' small errors, which under foreshortening
    to 2-3 px spacing make neighbour distances alternate between whole pixels.
    """
    if len(points) < 4:
        return None
    spread, axes = np.linalg.eigh(np.cov((points - points.mean(axis=0)).T))
    extent = np.sqrt(12.0 * np.maximum(spread, 1.0))  # of a uniform distribution with this variance
    clipped = np.clip(top, 0.0, np.median(peaks))  # every LED alike
    power = np.abs(np.fft.rfft2(clipped - clipped.mean())) ** 2
    ky, kx = np.meshgrid(np.fft.fftfreq(top.shape[0]), np.fft.rfftfreq(top.shape[1]), indexing="ij")
    k = np.stack([kx, ky], axis=-1)
    envelope = np.linalg.norm((k @ axes) * extent, axis=-1) < ENVELOPE_CYCLES
    power = np.where(envelope, 0.0, power).astype(np.float32)
    maxima = (power >= cv2.dilate(power, _SQUARE_3)) & (power > 0)
    rows, cols = np.nonzero(maxima)
    strength = power[rows, cols]
    strongest = np.argpartition(-strength, min(8, len(strength)) - 1)[:8] if len(strength) else strength.astype(int)
    order = strongest[np.argsort(-strength[strongest], kind="stable")]
    peaks_k = k[rows[order], cols[order]]
    if len(peaks_k) < 2:
        return None
    k1 = peaks_k[0]
    cross = np.abs(k1[0] * peaks_k[:, 1] - k1[1] * peaks_k[:, 0])
    sines = cross / (np.linalg.norm(peaks_k, axis=-1) * np.linalg.norm(k1))
    k2 = next((q for q, sine in zip(peaks_k[1:], sines[1:], strict=True) if sine > 0.3), None)
    if k2 is None:
        return None
    basis = _reduce(np.linalg.inv(np.stack([k1, k2], axis=-1)).T)
    if np.linalg.norm(basis[:, 0]) < MIN_BASIS_PX:
        return None
    return basis


def _local_basis(points: np.ndarray, tree: cKDTree, seed: int, basis: np.ndarray) -> np.ndarray | None:
    """The lattice vectors at ``seed``: the mean basis refitted to the blobs within a few lattice steps."""
    reach = 3.5 * np.linalg.norm(basis, axis=0).max()
    near = np.array(tree.query_ball_point(points[seed], reach))
    steps = np.linalg.solve(basis, (points[near] - points[seed]).T).T
    whole = np.round(steps)
    fits = (np.abs(steps - whole).max(axis=-1) < MATCH_TOLERANCE) & np.any(whole != 0, axis=-1)
    if fits.sum() < 3 or np.linalg.matrix_rank(whole[fits]) < 2:
        return None
    local = np.linalg.lstsq(whole[fits], points[near][fits] - points[seed], rcond=None)[0].T
    return local


def _reduce(basis: np.ndarray, *, coefficients: bool = False):
    """Lagrange-Gauss reduction: the two shortest vectors (columns) spanning the same lattice.

    With ``coefficients``, also the integer matrix C with reduced = basis @ C.
    """
    a, b = basis[:, 0], basis[:, 1]
    ca, cb = np.array([1, 0]), np.array([0, 1])
    for _ in range(32):
        if b @ b < a @ a:
            a, b, ca, cb = b, a, cb, ca
        mu = np.round((a @ b) / (a @ a))
        if mu == 0:
            break
        b, cb = b - mu * a, cb - int(mu) * ca
    reduced = np.stack([a, b], axis=-1)
    return (reduced, np.stack([ca, cb], axis=-1)) if coefficients else reduced


_RING_2 = np.array([(i, j) for i in range(-2, 3) for j in range(-2, 3) if (i, j) != (0, 0)])


def _grow(points: np.ndarray, tree: cKDTree, seed: int, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label blobs ring by ring from the seed; returns lattice sites (m, 2) and blob indices (m,)."""
    sites = np.zeros((1, 2), int)
    members = np.array([seed])
    used = np.zeros(len(points), bool)
    used[seed] = True
    fresh = sites  # sites labelled in the last round: the next candidates lie around them
    for _ in range(MAX_GROW_ROUNDS):
        candidates = _unkey(np.setdiff1d(_key(fresh[:, None] + _RING_2[None]), _key(sites)))
        if len(sites) < 3 or np.linalg.matrix_rank(sites - sites[0]) < 2:
            # Too few labels to fit a model: the seed's basis, from the nearest labelled site.
            nearest = np.argmin(np.abs(candidates[:, None] - sites[None]).max(axis=-1), axis=1)
            predicted = points[members[nearest]] + (candidates - sites[nearest]) @ basis.T
            jacobian = np.broadcast_to(basis, (len(candidates), 2, 2))
        else:
            model = _fit_model(sites, points[members])
            predicted, jacobian = model(candidates), _jacobian(model, candidates)
        rows, blobs = _match(points, tree, used, predicted, jacobian)
        if not len(rows):
            break
        fresh = candidates[rows]
        sites = np.r_[sites, fresh]
        members = np.r_[members, blobs]
        used[blobs] = True
    return sites, members


def _refine(points: np.ndarray, tree: cKDTree, sites: np.ndarray,
            members: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop labels the global homography does not explain, then add every blob it predicts."""
    for _ in range(3):
        model = _fit_model(sites, points[members])
        good = _lattice_error(model, sites, points[members]) < MATCH_TOLERANCE
        if not good.all() and good.sum() >= 4:
            sites, members = sites[good], members[good]
            model = _fit_model(sites, points[members])
        low, high = sites.min(axis=0) - 1, sites.max(axis=0) + 1
        grid = np.stack(np.meshgrid(np.arange(low[0], high[0] + 1), np.arange(low[1], high[1] + 1),
                                    indexing="ij"), axis=-1).reshape(-1, 2)
        grid = grid[~_contains(sites, grid)]
        used = np.zeros(len(points), bool)
        used[members] = True
        rows, blobs = _match(points, tree, used, model(grid), _jacobian(model, grid))
        if not len(rows) and good.all():
            break
        sites = np.r_[sites, grid[rows]]
        members = np.r_[members, blobs]
    return sites, members


def _check_off_lattice(points: np.ndarray, sites: np.ndarray, members: np.ndarray) -> None:
    """Bright blobs inside the labelled patch but halfway between its sites mean the lattice is too coarse."""
    others = np.setdiff1d(np.arange(len(points)), members)
    if not len(others):
        return
    homography = _fit_homography(sites.astype(float), points[members])
    try:
        inverse = np.linalg.inv(homography)
    except np.linalg.LinAlgError as error:
        raise BoardNotFound("blobs do not form a grid (degenerate lattice)") from error
    coords = _apply(inverse, points[others])
    inside = np.all((coords >= sites.min(axis=0) - 0.5) & (coords <= sites.max(axis=0) + 0.5), axis=-1)
    between = np.abs(coords - np.round(coords)).max(axis=-1) > OFF_LATTICE_UNITS
    stray = int(np.sum(inside & between))
    if stray > max(2, OFF_LATTICE_FRACTION * len(members)):
        raise BoardNotFound(f"blobs do not form a grid: {stray} blobs inside the board lie between its LEDs")


def _match(points: np.ndarray, tree: cKDTree, used: np.ndarray, predicted: np.ndarray,
           jacobian: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one assignment of free blobs to predicted sites, nearest in lattice units first.

    A blob takes a site if it lies within ``MATCH_TOLERANCE`` lattice steps of the prediction
    along both lattice axes (so the tolerance follows the local, foreshortened spacing).
    Returns the rows of ``predicted`` that got a blob and the blobs' indices.
    """
    if not len(predicted):
        return np.zeros(0, int), np.zeros(0, int)
    k = min(4, len(points))
    _, blob = tree.query(predicted, k=k)
    blob = blob.reshape(len(predicted), k)
    jacobian = np.array(jacobian, float)
    singular = np.abs(np.linalg.det(jacobian)) < 1e-9
    jacobian[singular] = np.eye(2)
    offset = np.einsum("mab,mkb->mka", np.linalg.inv(jacobian), points[blob] - predicted[:, None])
    error = np.where(used[blob] | singular[:, None], np.inf, np.abs(offset).max(axis=-1))
    best = np.argmin(error, axis=1)
    blob, error = blob[np.arange(len(blob)), best], error[np.arange(len(blob)), best]
    rows = np.flatnonzero(error < MATCH_TOLERANCE)
    rows = rows[np.argsort(error[rows], kind="stable")]
    _, first = np.unique(blob[rows], return_index=True)  # a blob goes to its nearest prediction
    rows = np.sort(rows[first])
    return rows, blob[rows]


def _lattice_error(model, sites: np.ndarray, image_points: np.ndarray) -> np.ndarray:
    """Distance (max over the two lattice axes, in lattice steps) of image points from their sites."""
    jacobian = _jacobian(model, sites)
    singular = np.abs(np.linalg.det(jacobian)) < 1e-9
    jacobian[singular] = np.eye(2)
    offset = np.einsum("mab,mb->ma", np.linalg.inv(jacobian), image_points - model(sites))
    return np.where(singular, np.inf, np.abs(offset).max(axis=-1))


_KEY = 1 << 16  # lattice sites as integer keys, for fast set operations


def _key(sites: np.ndarray) -> np.ndarray:
    sites = np.asarray(sites).reshape(-1, 2)
    return (sites[:, 0] + _KEY // 2) * _KEY + (sites[:, 1] + _KEY // 2)


def _unkey(keys: np.ndarray) -> np.ndarray:
    return np.stack([keys // _KEY - _KEY // 2, keys % _KEY - _KEY // 2], axis=-1)


def _contains(sites: np.ndarray, query: np.ndarray) -> np.ndarray:
    return np.isin(_key(query), _key(sites))


def _fit_model(sites: np.ndarray, image_points: np.ndarray):
    """Map lattice sites to image points: affine for a small patch, else a homography."""
    span = sites.max(axis=0) - sites.min(axis=0)
    if len(sites) >= 8 and span.min() >= 2:
        homography = _fit_homography(sites.astype(float), image_points)
        return lambda s: _apply(homography, np.asarray(s, float))
    design = np.c_[sites, np.ones(len(sites))]
    affine = np.linalg.lstsq(design, image_points, rcond=None)[0]
    return lambda s: np.c_[np.asarray(s, float), np.ones(len(s))] @ affine


def _jacobian(model, sites: np.ndarray) -> np.ndarray:
    """(m, 2, 2) image displacement per lattice step at each site, columns along the two lattice axes."""
    sites = np.asarray(sites, float)
    steps = [model(sites + e) - model(sites - e) for e in (np.array([0.5, 0.0]), np.array([0.0, 0.5]))]
    return np.stack(steps, axis=-1)


def _model_spacing(model, sites: np.ndarray) -> np.ndarray:
    """Smallest image distance from each site to its lattice neighbours (along the axes and diagonals)."""
    here = model(sites)
    steps = np.array([(1, 0), (0, 1), (1, 1), (1, -1)])
    return np.min([np.linalg.norm(model(sites + s) - here, axis=-1) for s in steps], axis=0)


def _fit_homography(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares homography (normalised DLT, OpenCV) from ``source`` (n, 2) to ``target`` (n, 2)."""
    homography, _ = cv2.findHomography(source.astype(np.float64), target.astype(np.float64), 0)
    if homography is None:
        raise BoardNotFound("blobs do not form a grid (degenerate homography)")
    return homography


def _apply(homography: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.c_[points, np.ones(len(points))] @ homography.T
    return p[:, :2] / p[:, 2:]


# --------------------------------------------------------------------------- identity
def _grid_axes(sites: np.ndarray, image_points: np.ndarray) -> np.ndarray:
    """Lattice coordinates along the grid's axes, with the board's handedness."""
    homography = _fit_homography(sites.astype(float), image_points)
    centre = sites.mean(axis=0)
    ends = _apply(homography, centre + np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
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


def _identify(sites: np.ndarray) -> np.ndarray:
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
